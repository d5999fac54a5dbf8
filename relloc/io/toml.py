"""Strict reading of the project's TOML files (scenarios, sweeps, topics)."""

from __future__ import annotations

import datetime
import difflib
import json
import re
import tomllib
from pathlib import Path

BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def read_toml(path: Path, error: type[Exception], what: str) -> dict:
    """A TOML file's tables; a missing, unreadable or invalid file raises `error` naming it."""
    try:
        return tomllib.loads(path.read_text(encoding="utf-8-sig"))  # a byte-order mark, as the CSV reader takes it
    except FileNotFoundError:
        raise error(f"{path}: no such {what} file") from None
    except IsADirectoryError:
        raise error(f"{path}: a folder, not a {what} file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise error(f"{path}: cannot read: {err}") from None
    except tomllib.TOMLDecodeError as err:
        raise error(f"{path}: not valid TOML: {err}") from None


def unknown_keys(unknown, known) -> str:
    """Unknown keys as an error lists them, each with the known one nearest its spelling where one is near."""
    return ", ".join(key + (f" (did you mean {near[0]}?)" if (near := difflib.get_close_matches(key, list(known), 1))
                            else "") for key in unknown)


def as_toml(value) -> str:
    """A value as TOML writes it (true, "a lot", [1, 2]), for messages about a TOML file's values."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(as_toml(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k if BARE_KEY.fullmatch(k) else json.dumps(k)} = {as_toml(v)}"
                               for k, v in value.items()) + "}"
    if isinstance(value, (datetime.date, datetime.time)):  # datetime.datetime is a date
        return value.isoformat()
    return repr(value)
