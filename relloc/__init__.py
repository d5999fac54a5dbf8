"""relloc: where another vehicle is, and which way it points, from ranges and shared odometry.

The public API, by module (each name is loaded on first use, so that `relloc --help` and a bad
input's error need not load numba, GTSAM or matplotlib):

- files (relloc.io.log): Log, Truth, LogError, read_log, read_truth, write_log, write_truth,
  read_estimates (filter.csv and smoother.csv back),
  log_settings (the settings `relloc process` uses for a log given none), ODOM, RANGE, HEADING
  (a Log's row types)
- settings (relloc.settings): Settings
- the filter (relloc.filter.bank, relloc.filter.mhekf): run_mhekf, run_bank, BankResult,
  offline_bank (the bank the smoother starts from where messages arrived late)
- the smoother (relloc.smoother.graph, relloc.smoother.solve): Problem, choose, SmoothResult, Choice
- the pipeline (relloc.pipeline): process, write_outputs, Processed, Summary
- fleets (relloc.io.fleet, relloc.fleet_pipeline, relloc.smoother.fleet): FleetLog, read_fleet_log,
  read_world_truth, write_fleet_log, write_world_truth, process_fleet, write_fleet_outputs,
  FleetProcessed, FleetResult
- scoring (relloc.evaluation.metrics): score, Accuracy
- simulation (relloc.sim): SimConfig, simulate, Simulation, load_scenario, Scenario (the shipped
  cases by name: paper-mhekf, mrclam, fleet-4, ...), Dropouts, PAPER_DROPOUTS, FleetConfig,
  simulate_fleet
"""

from importlib import import_module

_HOMES = {
    "relloc.io.log": ("HEADING", "Log", "LogError", "ODOM", "RANGE", "Truth", "log_settings", "read_estimates", "read_log",
                      "read_truth", "write_log", "write_truth"),
    "relloc.settings": ("Settings",),
    "relloc.filter.bank": ("BankResult", "run_bank"),
    "relloc.filter.mhekf": ("offline_bank", "run_mhekf"),
    "relloc.smoother.graph": ("Problem",),
    "relloc.smoother.solve": ("Choice", "SmoothResult", "choose"),
    "relloc.pipeline": ("Processed", "Summary", "process", "write_outputs"),
    "relloc.io.fleet": ("FleetLog", "read_fleet_log", "read_world_truth", "write_fleet_log", "write_world_truth"),
    "relloc.fleet_pipeline": ("FleetProcessed", "process_fleet", "write_fleet_outputs"),
    "relloc.smoother.fleet": ("FleetResult",),
    "relloc.evaluation.metrics": ("Accuracy", "score"),
    "relloc.sim.simulator": ("SimConfig", "Simulation", "simulate"),
    "relloc.sim.scenario": ("Scenario", "load_scenario"),
    "relloc.sim.dropouts": ("Dropouts", "PAPER_DROPOUTS"),
    "relloc.sim.fleet": ("FleetConfig", "simulate_fleet"),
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
