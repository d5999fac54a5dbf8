"""Measured tables written into the docs by the scripts that measure them, between markers:

    <!-- table:NAME begin (written by COMMAND) -->
    ...
    <!-- table:NAME end -->

so that a page cannot drift from its measurement. Each table ends with the machine it ran on."""

from __future__ import annotations

import os
import platform
import re
from pathlib import Path

import numpy as np

from relloc.io.log import atomic_write


def machine() -> dict:
    """The machine a measurement ran on: cores, processor, platform, Python, numpy and its BLAS."""
    info = {"cpu_count": os.cpu_count(), "processor": _cpu_model(), "platform": platform.platform(),
            "python": platform.python_version(), "numpy": np.__version__}
    try:
        blas = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
        info["numpy_blas"] = f"{blas.get('name')} {blas.get('version')}"
    except Exception:  # noqa: BLE001 - older numpy has no dict mode
        info["numpy_blas"] = "unknown"
    return info


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_line(info: dict | None = None) -> str:
    """One line naming the machine, for under a table."""
    m = info or machine()
    return (f"*Measured on {m['cpu_count']} cores of {m.get('processor', 'unknown')}, Python {m['python']}, "
            f"numpy {m['numpy']} ({m.get('numpy_blas', 'unknown')}).*")


def names_on(path) -> set[str]:
    """The names of the tables a page has markers for."""
    return set(re.findall(r"<!-- table:([\w-]+) begin", Path(path).read_text(encoding="utf-8")))


def write_tables(path, tables: dict[str, str], info: dict | None = None) -> None:
    """Replace the named tables of the page at `path`, each followed by the machine line; a name
    without its markers on the page is an error (nothing is written then)."""
    path = Path(path)
    text = path.read_text(encoding="utf-8")
    for name, table in tables.items():
        pattern = re.compile(rf"(<!-- table:{re.escape(name)} begin[^>]*-->\n).*?(<!-- table:{re.escape(name)} end -->)",
                             re.S)
        if not pattern.search(text):
            raise ValueError(f"{path}: no markers for table {name!r}")
        body = f"\n{table.strip()}\n\n{machine_line(info)}\n\n"
        text = pattern.sub(lambda m: m.group(1) + body + m.group(2), text)
    with atomic_write(path) as handle:
        handle.write(text)
