"""Scenario files (scenarios/*.toml): a simulation case (a pair, or a fleet with [fleet]) and the estimator
settings to run on it."""

from __future__ import annotations

import typing
from dataclasses import dataclass, fields, replace
from importlib import resources
from pathlib import Path

from relloc.io.toml import as_toml, read_toml, unknown_keys
from relloc.settings import CHOICES, Settings
from relloc.sim.fleet import FleetConfig
from relloc.sim.simulator import KINDS, SimConfig


def _scenario_dir() -> Path:
    """scenarios/, shipped inside the package as relloc.scenarios; in a source checkout run without
    installing it (PYTHONPATH), the checkout's own (a review's find: another checkout's, through its
    editable install, or where none is installed a ModuleNotFoundError)."""
    beside = Path(__file__).resolve().parents[2] / "scenarios"
    if (beside / "paper-mhekf.toml").is_file():
        return beside
    return Path(str(resources.files("relloc.scenarios")))


SCENARIO_DIR = _scenario_dir()
TOP_KEYS = {"name", "description", "simulation", "estimator", "fleet"}
REQUIRED = {  # [estimator]: any subset of Settings' fields, the rest at their defaults
    "simulation": ("kind", "duration", "rate", "sigma_v", "sigma_omega", "sigma_rho"),
    "estimator": (),
    "fleet": ("n_vehicles",),  # with [simulation]: each vehicle's motion, rates and noise
}


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    sim: SimConfig | None  # None: estimator settings only, for real logs
    settings: Settings
    path: Path | None = None
    fleet: FleetConfig | None = None  # a fleet's case, its motion `sim`; None: a pair's
    estimator_keys: frozenset = frozenset()  # the [estimator] keys the file sets (the rest: Settings' defaults)

    def with_settings(self, **changes) -> "Scenario":
        return replace(self, settings=self.settings.replace(**changes))


def _typed(cls, table: dict, section: str, path, exclude=()) -> dict:
    hints = typing.get_type_hints(cls)
    known = {f.name for f in fields(cls)} - set(exclude)
    unknown = sorted(set(table) - known)
    if unknown:
        raise ScenarioError(f"{path}: [{section}] unknown key(s) {unknown_keys(unknown, known)}; "
                            f"known: {', '.join(sorted(known))}")
    missing = [k for k in REQUIRED[section] if k not in table]
    if missing:
        raise ScenarioError(f"{path}: [{section}] missing key(s) {', '.join(missing)}")
    out = {}
    for key, value in table.items():
        hint = hints[key]
        wanted = tuple(t for t in typing.get_args(hint) if t is not type(None)) or (hint,)
        if typing.get_origin(hint) is tuple:  # a list of numbers
            good = isinstance(value, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                    for v in value)
            if not good:
                raise ScenarioError(f"{path}: [{section}] {key} must be a list of numbers, got {as_toml(value)}")
            out[key] = tuple(float(v) for v in value)
            continue
        if bool in wanted:
            good = isinstance(value, bool)
        elif int in wanted:  # Settings and FleetConfig say their own bounds
            good = isinstance(value, int) and not isinstance(value, bool) and (value >= 1 or cls in OWN_BOUNDS)
        elif float in wanted:
            good = isinstance(value, (int, float)) and not isinstance(value, bool)
            value = float(value) if good else value
        else:
            good = isinstance(value, str)
        if not good:
            kind = ("a whole number" + ("" if cls in OWN_BOUNDS else " >= 1") if int in wanted
                    else KINDS_SAID.get(wanted[0], wanted[0].__name__))
            raise ScenarioError(f"{path}: [{section}] {key} must be {kind}, got {as_toml(value)}")
        if float in wanted and value < 0 and cls not in OWN_BOUNDS and key not in getattr(cls, "POSITIVE", ()):
            # as Settings' sigmas >= 1e-06; those its class holds above 0 are its message's, the same for -5 and 0
            raise ScenarioError(f"{path}: [{section}] {key} must be >= 0, got {as_toml(value)}")
        out[key] = value
    return out


KINDS_SAID = {float: "a number", str: "text in quotes", bool: "true or false"}
OWN_BOUNDS = (Settings, FleetConfig)  # their values' bounds are their own checks', with their own messages


def load_scenario(path) -> Scenario:
    """Read a scenario file strictly; a name without a path is looked up in scenarios/. A sweep
    file's [sweep] table (relloc.studies.sweep) is left to the sweep: here it is the base case."""
    path = find_scenario(path)
    if not path.exists() and not path.suffix and path.parent == Path("."):  # a name, of none shipped
        shipped = sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))
        raise ScenarioError(f"{path}: no such scenario file, nor one of that name in scenarios/ ({', '.join(shipped)})")
    return parse_scenario(read_toml(path, ScenarioError, "scenario"), path, extra=("sweep",))


def find_scenario(path) -> Path:
    """A scenario file's path; a name without a path is looked up in scenarios/ (where no file of
    that name is here: a folder of a sweep's report named after it is not one)."""
    path = Path(path)
    if not path.is_file() and not path.suffix and (SCENARIO_DIR / f"{path}.toml").exists():
        return SCENARIO_DIR / f"{path}.toml"
    return path


def parse_scenario(data: dict, path, extra: tuple[str, ...] = ()) -> Scenario:
    """A scenario from a TOML file's tables; `extra` top-level keys are the caller's to read."""
    known = TOP_KEYS | set(extra)
    unknown = sorted(set(data) - known)
    if unknown:
        tables = {"estimator": set(Settings.names()), "simulation": {f.name for f in fields(SimConfig)},
                  "fleet": {f.name for f in fields(FleetConfig)}}
        key = next((k for k in unknown if any(k in names for names in tables.values())), None)
        homes = " or ".join(f"[{table}]" for table, names in tables.items() if key in names)
        hint = f" ({key} is a key of {homes}: put it under that table's header)" if key else ""
        raise ScenarioError(f"{path}: unknown key(s) {unknown_keys(unknown, known)}; known: {', '.join(sorted(known))}"
                            + hint)
    if "simulation" not in data and "estimator" not in data:
        raise ScenarioError(f"{path}: neither an [estimator] nor a [simulation] table")
    for section in ("simulation", "estimator", "fleet"):
        if not isinstance(data.get(section, {}), dict):
            raise ScenarioError(f"{path}: {section} must be a table [{section}]")
    sim = None
    if "simulation" in data:
        table = _typed(SimConfig, data["simulation"], "simulation", path)
        if table["kind"] not in KINDS:
            raise ScenarioError(f"{path}: [simulation] kind must be one of {', '.join(KINDS)}, got {as_toml(table['kind'])}")
        try:
            sim = SimConfig(**table)
        except ValueError as err:
            raise ScenarioError(f"{path}: [simulation] {err}") from None
    fleet = _fleet(data, sim, path) if "fleet" in data else None
    est = _typed(Settings, data.get("estimator", {}), "estimator", path)
    for key, options in CHOICES.items():
        if key in est and est[key] not in options:
            raise ScenarioError(f"{path}: [estimator] {key} must be one of {', '.join(options)}, got {as_toml(est[key])}")
    name = str(data.get("name", Path(path).stem))  # without a name: the file's
    try:
        settings = Settings(**est)
    except ValueError as err:
        raise ScenarioError(f"{path}: [estimator] {err}") from None
    return Scenario(name, str(data.get("description", "")), sim, settings, path, fleet, frozenset(est))


def _fleet(data: dict, sim: SimConfig | None, path) -> FleetConfig:
    """The [fleet] table: the fleet's own keys; [simulation] gives each vehicle's motion."""
    if sim is None:
        raise ScenarioError(f"{path}: a [fleet] table needs a [simulation] table (each vehicle's motion, rates, noise)")
    if "separation" in data["simulation"]:
        raise ScenarioError(f"{path}: [simulation] separation is a pair's; a fleet starts [fleet] spacing apart")
    table = _typed(FleetConfig, data["fleet"], "fleet", path, exclude=("motion",))
    try:
        return FleetConfig(motion=sim, **table)
    except ValueError as err:
        raise ScenarioError(f"{path}: [fleet] {err}") from None


def paper_scenarios() -> dict[str, Scenario]:
    """The paper's three cases of Table I, by file stem."""
    return {p.stem: load_scenario(p) for p in sorted(SCENARIO_DIR.glob("paper-*.toml"))}
