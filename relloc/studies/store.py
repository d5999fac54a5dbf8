"""The result store of sweeps: one SQLite row per run, keyed by scenario hash, parameters and seed.

Each run is committed as it ends, so a sweep killed at any moment loses only the runs in flight,
and running it again does only the runs that are missing (a key stored twice is an error).
"""

from __future__ import annotations

import json
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

APPLICATION_ID = 0x72656C6C  # "rell": marks a file as a relloc result store
SCHEMA = """
CREATE TABLE IF NOT EXISTS scenarios (
    hash TEXT PRIMARY KEY, name TEXT NOT NULL, definition TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS runs (
    scenario TEXT NOT NULL REFERENCES scenarios(hash), params TEXT NOT NULL, seed INTEGER NOT NULL,
    status TEXT NOT NULL, error TEXT NOT NULL, metrics TEXT NOT NULL, seconds REAL NOT NULL,
    finished REAL NOT NULL, PRIMARY KEY (scenario, params, seed));
"""


class StoreError(ValueError):
    """A result store that cannot be opened or used; the message names the file."""


@dataclass(frozen=True)
class Run:
    scenario: str  # the scenario's name
    scenario_hash: str
    params: dict
    seed: int
    status: str  # "ok" or "failed"
    error: str
    metrics: dict
    seconds: float


class Store:
    def __init__(self, path, create: bool = True):
        self.path = Path(path)
        if not create and not self.path.is_file():
            raise StoreError(f"{self.path}: no such result store")
        if create:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.db = sqlite3.connect(self.path)
            app = self.db.execute("PRAGMA application_id").fetchone()[0]
            tables = self.db.execute("SELECT count(*) FROM sqlite_master").fetchone()[0]
            if app != APPLICATION_ID and (tables or not create):
                raise StoreError(f"{self.path}: an SQLite file but not a relloc result store")
            if create:
                with self.db:
                    self.db.execute(f"PRAGMA application_id = {APPLICATION_ID}")
                    self.db.executescript(SCHEMA)
        except sqlite3.Error as err:
            raise StoreError(f"{self.path}: not a relloc result store ({err})") from None

    def close(self) -> None:
        self.db.close()

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def add_scenario(self, key: str, name: str, definition: dict) -> None:
        with self.db:
            self.db.execute("INSERT OR REPLACE INTO scenarios VALUES (?, ?, ?)",
                            (key, name, json.dumps(definition, sort_keys=True)))

    def done(self, key: str) -> set[tuple[str, int]]:
        """(params, seed) of the runs of scenario `key` already stored."""
        return set(self.db.execute("SELECT params, seed FROM runs WHERE scenario = ?", (key,)))

    def forget_failed(self, key: str) -> int:
        """Remove scenario `key`'s failed runs (so that they run again); how many there were."""
        with self.db:
            return self.db.execute("DELETE FROM runs WHERE scenario = ? AND status != 'ok'", (key,)).rowcount

    def add(self, key: str, params: str, seed: int, result: dict) -> None:
        """Store and commit one run's result (experiment.run's dict)."""
        with self.db:
            self.db.execute("INSERT INTO runs VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                            (key, params, seed, result["status"], result["error"], json.dumps(result["metrics"]),
                             result["seconds"], time.time()))

    def runs(self) -> list[Run]:
        rows = self.db.execute("SELECT s.name, r.scenario, r.params, r.seed, r.status, r.error, r.metrics, r.seconds "
                               "FROM runs r JOIN scenarios s ON s.hash = r.scenario")
        return [Run(name, key, json.loads(p), seed, status, error, json.loads(m), seconds)
                for name, key, p, seed, status, error, m, seconds in rows]

    def definitions(self) -> dict[str, dict]:
        return {key: json.loads(d) for key, d in self.db.execute("SELECT hash, definition FROM scenarios")}
