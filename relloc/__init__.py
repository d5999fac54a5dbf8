"""relloc: where another vehicle is, and which way it points, from ranges and shared odometry.

The public API, by layer (each name is loaded on first use, so that `relloc --help` and a bad
input's error need not load numba, GTSAM or matplotlib):

- files (relloc.io.log): Log, Truth, LogError, read_log, read_truth, write_log, write_truth
- settings (relloc.settings): Settings
- the filter (relloc.filter): run_mhekf, run_bank, BankResult
- the smoother (relloc.smoother): Problem, choose, SmoothResult, Choice
- the pipeline (relloc.pipeline): process, write_outputs, Processed, Summary
- fleets (relloc.io.fleet, relloc.fleet_pipeline): FleetLog, read_fleet_log, read_world_truth,
  process_fleet, write_fleet_outputs
- scoring (relloc.evaluation.metrics): score, Accuracy
- simulation (relloc.sim.simulator): SimConfig, simulate
"""

from importlib import import_module

_HOMES = {
    "relloc.io.log": ("Log", "LogError", "Truth", "read_log", "read_truth", "write_log", "write_truth"),
    "relloc.settings": ("Settings",),
    "relloc.filter.bank": ("BankResult", "run_bank"),
    "relloc.filter.mhekf": ("run_mhekf",),
    "relloc.smoother.graph": ("Problem",),
    "relloc.smoother.solve": ("Choice", "SmoothResult", "choose"),
    "relloc.pipeline": ("Processed", "Summary", "process", "write_outputs"),
    "relloc.io.fleet": ("FleetLog", "read_fleet_log", "read_world_truth"),
    "relloc.fleet_pipeline": ("process_fleet", "write_fleet_outputs"),
    "relloc.evaluation.metrics": ("Accuracy", "score"),
    "relloc.sim.simulator": ("SimConfig", "simulate"),
}
_WHERE = {name: module for module, names in _HOMES.items() for name in names}
__all__ = tuple(sorted(_WHERE))
__version__ = "0.1.0"


def __getattr__(name: str):
    """A public name, imported from its module on first use (PEP 562)."""
    if name not in _WHERE:
        raise AttributeError(f"module 'relloc' has no attribute {name!r}")
    value = getattr(import_module(_WHERE[name]), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
