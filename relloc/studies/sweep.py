"""Sweep files (a scenario with a [sweep] table) and running their experiments into a result store.

A sweep file is a scenario file (scenarios/) whose [sweep] table sets the experiment's Params:
a value is fixed for every run, a list of values is an axis, and `seeds = "A:B"` gives the seeds
A..B-1. Every combination of the axes' values is run for every seed (relloc.studies.experiment.run).
A scenario with a [fleet] table is a fleet sweep: its runs are fleet runs, `n_vehicles` one more
axis, `range_loss` each link's, and the pair's other dropouts refused.
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import os
import random
import tempfile
import time
import typing
from concurrent.futures import as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, fields, replace

from relloc.io.gross import RULE as GROSS_RULE
from relloc.io.toml import as_toml, read_toml, unknown_keys
from relloc.progress import bar as progress_bar
from relloc.settings import CHOICES as SETTING_CHOICES
from relloc.settings import MOST_VEHICLES, RULE_ALIASES, RULES
from relloc.sim.dropouts import TARGETS
from relloc.sim.scenario import Scenario, ScenarioError, find_scenario, parse_scenario
from relloc.studies.experiment import Params, metric_names, run
from relloc.studies.store import Store
from relloc.workers import default_workers
from relloc.workers import pool as workers_pool

RESULTS_VERSION = 2  # part of the scenario hash: bump when a run's metrics change meaning
PARAM_NAMES = tuple(f.name for f in fields(Params))
CHOICES = {"burst_target": TARGETS, "rule": RULES + tuple(RULE_ALIASES), "late": SETTING_CHOICES["late"]}
RATES = {"range_loss": (0.0, 1.0, False), "odom1_loss": (0.0, 1.0, False), "outlier_share": (0.0, 1.0, True),
         "late_share": (0.0, 1.0, True)}
OVERRIDES = {"outlier_share": "simulation", "n_eta": "estimator", "late": "estimator"}  # set here or there, not both
FLEET_PARAMS = ("n_vehicles",)  # a fleet sweep's only (None in a pair's run)
PAIR_PARAMS = ("odom1_loss", "burst_count", "burst_length", "burst_target", "late_share", "late_delay",
               "late")  # a pair sweep's only: its dropouts, and late messages' policy
# the smoother's starts where messages arrive late: 2, the filter on the log in time order
# (filter.mhekf.offline_bank; 1, the filter as it met them); in a store key where runs have late messages
LATE_STARTS = 2
# parameters added after stores were first written: a run's key leaves each out at this value, so
# that those stores' keys still match (run_params puts them back)
KEY_DEFAULTS = {"n_vehicles": None, "late_share": 0.0, "late_delay": 0.0, "late": None}
# a parameter that changes nothing unless each of these is set (not 0) in the same run: a sweep that
# sets it where no run has them is refused (its values would be reported as cases of the same runs)
NEEDS = {"burst_length": ("burst_count",), "burst_count": ("burst_length",), "burst_target": ("burst_count",
         "burst_length"), "late_share": ("late_delay",), "late_delay": ("late_share",), "late": ("late_share",
         "late_delay")}
LOWEST = {"n_eta": 1, "n_vehicles": 2}  # whole numbers' least values (others: 0)


def axis_cases(fixed: Params, axes: dict) -> list[tuple[tuple, Params]]:
    """Each combination of the axes' values (in the axes' order) and its parameters, the others
    fixed; one whose runs an earlier one's are (its key's: no late messages, any policy) is left out."""
    cases, seen = [], set()
    for values in itertools.product(*axes.values()):
        p = replace(fixed, **dict(zip(axes, values)))
        key = params_key(p)
        if key not in seen:
            seen.add(key)
            cases.append((values, p))
    return cases


@dataclass(frozen=True)
class Sweep:
    scenario: Scenario
    fixed: Params  # every parameter's value where it has no axis (the base case's where unset)
    axes: dict  # parameter -> tuple of values, in the file's order
    seeds: range

    @property
    def key(self) -> str:
        """The content hash of the sweep's name and base case; not of its axes or seeds, so that
        a sweep given more values or seeds does only the new runs. Where a run has outliers, the
        gross-range rule's version too (io.gross.RULE: it decides which of their ranges are left
        out, so its runs' metrics change with it); where a run has late messages, the version of the
        smoother's starts (LATE_STARTS); a sweep without either keeps its hash."""
        base = {"name": self.scenario.name, "simulation": asdict(self.scenario.sim),
                "estimator": asdict(self.scenario.settings), "version": RESULTS_VERSION}
        if self.scenario.fleet is not None:  # a pair sweep's hash stays what it was
            base["fleet"] = asdict(self.scenario.fleet)
        if self.outliers:
            base["gross_rule"] = GROSS_RULE
        if self.late:
            base["late_starts"] = LATE_STARTS
        return hashlib.sha256(json.dumps(base, sort_keys=True).encode()).hexdigest()[:16]

    @property
    def outliers(self) -> bool:
        """Whether any run simulates non-line-of-sight ranges."""
        motion = self.scenario.fleet.motion if self.scenario.fleet is not None else self.scenario.sim
        return bool(motion.outlier_share or self.fixed.outlier_share or any(self.axes.get("outlier_share", ())))

    @property
    def late(self) -> bool:
        """Whether any run has late messages."""
        return bool(self.fixed.late_share or any(self.axes.get("late_share", ())))

    @property
    def case(self):
        """What a run simulates: the fleet's FleetConfig, or the pair's SimConfig."""
        return self.scenario.fleet if self.scenario.fleet is not None else self.scenario.sim

    def runs(self) -> list[tuple[Params, int]]:
        return [(p, seed) for _, p in axis_cases(self.fixed, self.axes) for seed in self.seeds]

    def missing(self, done: set) -> list[tuple[Params, int]]:
        """The sweep's runs not among `done`, a store's (params key, seed) of its base case (Store.done)."""
        return [(p, seed) for p, seed in self.runs() if (params_key(p), seed) not in done]

    def definition(self) -> dict:
        out = {"name": self.scenario.name, "description": self.scenario.description,
               "simulation": asdict(self.scenario.sim), "estimator": asdict(self.scenario.settings),
               "fixed": asdict(self.fixed), "axes": {k: list(v) for k, v in self.axes.items()},
               "seeds": [self.seeds.start, self.seeds.stop], "version": RESULTS_VERSION}
        if self.outliers:
            out["gross_rule"] = GROSS_RULE
        if self.late:
            out["late_starts"] = LATE_STARTS
        if self.scenario.fleet is not None:
            out["fleet"] = {k: v for k, v in asdict(self.scenario.fleet).items() if k != "motion"}
        return out


def params_key(p: Params) -> str:
    """The store's key of a run's parameters, less those at their KEY_DEFAULTS (a pair's n_vehicles,
    no late messages), so that the keys of runs stored before those parameters existed still match."""
    return stored_key(asdict(p))


def late_messages(params: dict) -> bool:
    """Whether a run's parameters (a dict) make messages late: a share and a delay."""
    return bool(params.get("late_share") and params.get("late_delay"))


def keyed(params: dict) -> dict:
    """A run's parameters (a dict) less those at their KEY_DEFAULTS: what its key holds. Without
    late messages it is one run whatever the late parameters: none kept."""
    late = late_messages(params)
    return {k: v for k, v in params.items()
            if not (k in KEY_DEFAULTS and (v == KEY_DEFAULTS[k] or (k.startswith("late") and not late)))}


def stored_key(params: dict) -> str:
    """params_key of a run's parameters as a dict (a stored run's, or asdict of Params)."""
    return json.dumps(keyed(params), sort_keys=True)


def run_params(stored: dict) -> dict:
    """A stored run's parameters with those its key leaves out at their defaults (KEY_DEFAULTS)."""
    return {**KEY_DEFAULTS, **stored}


def parse_seeds(text, where: str) -> range:
    """'A:B' -> range(A, B), 0 <= A < B."""
    try:
        a, b = (int(x) for x in str(text).split(":"))
    except ValueError:
        raise ScenarioError(f"{where}: seeds must be 'A:B' (seeds A to B-1), got {as_toml(text)}") from None
    if not 0 <= a < b:
        raise ScenarioError(f"{where}: seeds 'A:B' need 0 <= A < B, got {as_toml(text)}")
    return range(a, b)


def _value(name: str, value, where: str):
    """One parameter value, type-checked and range-checked."""
    hint = typing.get_type_hints(Params)[name]
    wanted = tuple(t for t in typing.get_args(hint) if t is not type(None)) or (hint,)
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if wanted[0] is str:
        if value not in CHOICES[name]:
            raise ScenarioError(f"{where} must be one of {', '.join(CHOICES[name])}, got {as_toml(value)}")
        return value
    if wanted[0] is int:
        low = LOWEST.get(name, 0)
        if not (number and isinstance(value, int)) or value < low:
            raise ScenarioError(f"{where} must be a whole number >= {low}, got {as_toml(value)}")
        if name == "n_vehicles" and value > MOST_VEHICLES:
            raise ScenarioError(f"{where} must be at most {MOST_VEHICLES}, got {as_toml(value)}")
        return value
    if not number:
        raise ScenarioError(f"{where} must be a number, got {as_toml(value)}")
    value = float(value)
    lo, hi, closed = RATES.get(name, (0.0, float("inf"), False))
    if not (lo <= value <= hi if closed else lo <= value < hi):
        raise ScenarioError(f"{where} must be in [{lo:g}, {hi:g}{']' if closed else ')'}, got {as_toml(value)}")
    return value


def parse_sweep(data: dict, path, seeds: str | None = None) -> Sweep:
    """A Sweep from a sweep file's TOML tables; `seeds` ('A:B') overrides the file's."""
    scenario = parse_scenario(data, path, extra=("sweep",))
    if scenario.sim is None:
        raise ScenarioError(f"{path}: a sweep needs a [simulation] table")
    table = data.get("sweep")
    if not isinstance(table, dict) or not table:
        raise ScenarioError(f"{path}: a sweep needs a [sweep] table with at least one axis or seeds")
    unknown = sorted(set(table) - set(PARAM_NAMES) - {"seeds"})
    if unknown:
        raise ScenarioError(f"{path}: [sweep] unknown key(s) {unknown_keys(unknown, [*PARAM_NAMES, 'seeds'])}; "
                            f"known: seeds, {', '.join(PARAM_NAMES)}")
    fixed = {"outlier_share": scenario.sim.outlier_share, "n_eta": scenario.settings.n_eta}
    fleet = scenario.fleet is not None
    if fleet:
        fixed["n_vehicles"] = scenario.fleet.n_vehicles
        refused = [k for k in PAIR_PARAMS if k in table]
        if refused:
            raise ScenarioError(f"{path}: [sweep] {refused[0]} is a pair sweep's only; a fleet's links come and go "
                                "by its [fleet] windows, and range_loss loses each link's ranges")
    else:
        refused = [k for k in FLEET_PARAMS if k in table]
        if refused:
            raise ScenarioError(f"{path}: [sweep] {refused[0]} is a fleet's: the scenario has no [fleet] table")
    axes = {}
    for name, value in table.items():
        if name == "seeds":
            continue
        where = f"{path}: [sweep] {name}"
        section = OVERRIDES.get(name)
        if section and name in data.get(section, {}):
            raise ScenarioError(f"{where}: also set in [{section}]; set it in one place")
        if isinstance(value, list):
            if not value:
                raise ScenarioError(f"{where} is an empty axis: give at least one value")
            values = tuple(_value(name, v, f"{where}[{i}]") for i, v in enumerate(value))
            if len(set(values)) < len(values):
                raise ScenarioError(f"{where} repeats a value: {list(value)}")
            axes[name] = values
        else:
            fixed[name] = _value(name, value, where)
    own = parse_seeds(table.get("seeds", "0:10"), f"{path}: [sweep] seeds")  # the file's, checked even under --seeds
    sweep = Sweep(scenario, Params(**fixed), axes, parse_seeds(seeds, "--seeds") if seeds else own)
    cases = [p for _, p in axis_cases(sweep.fixed, axes)] if not fleet else []
    for p in cases:
        if p.burst_count and p.burst_count * p.burst_length >= scenario.sim.duration:
            raise ScenarioError(f"{path}: [sweep] {p.burst_count} bursts of {p.burst_length:g} s do not fit "
                                f"in the {scenario.sim.duration:g} s simulation")
    defaults = asdict(Params())
    # every combination as given, not axis_cases': it merges those one run's key holds (late values without late messages)
    given = [{**defaults, **fixed, **dict(zip(axes, values))} for values in itertools.product(*axes.values())]
    for name, needed in NEEDS.items() if not fleet else ():
        if any(g[name] != defaults[name] for g in given) and not any(all(g[n] for n in needed) for g in given):
            them = " and ".join(needed)
            raise ScenarioError(f"{path}: [sweep] {name} is set but no run has {them} set, so it changes nothing: "
                                f"set {them} too (fixed, or as an axis)")
    return sweep


def load_sweep(path, seeds: str | None = None) -> Sweep:
    """Read a sweep file strictly; a name without a path is looked up in scenarios/."""
    path = find_scenario(path)
    return parse_sweep(read_toml(path, ScenarioError, "sweep"), path, seeds)


@dataclass(frozen=True)
class Outcome:
    done: int  # runs done now
    skipped: int  # runs already in the store
    failed: int  # of those done now, runs that raised (stored with their error)
    first_error: str
    seconds: float


def _serial(jobs, runner=run):
    for i, job in enumerate(jobs):
        yield i, runner(*job)


def _tracked(folder: str, i: int, runner, job):
    """run(*job) in a worker, leaving a mark while it runs: a worker that dies leaves it behind."""
    mark = os.path.join(folder, str(i))
    open(mark, "w").close()
    result = runner(*job)
    os.unlink(mark)
    return result


def _crashed(seconds: float, case) -> dict:
    return {"status": "failed", "error": "the worker process died during this run (a crash: a segfault, an abort "
            "or the kernel's out-of-memory killer)", "metrics": {k: float("nan") for k in metric_names(case)},
            "seconds": seconds}


def _pool(jobs, workers: int, runner=run):
    """Yield (index, result) of each job, run `workers` at a time in spawned processes. A run whose
    worker dies is recorded as failed: the runs in progress when a worker died are each run again
    alone, the one that dies there is the crash; the runs not yet started go on together."""
    together, alone = list(range(len(jobs))), []
    with tempfile.TemporaryDirectory(prefix="relloc-sweep-") as marks:
        while together or alone:
            batch, size = (together, min(workers, len(together))) if together else ([alone.pop(0)], 1)
            together, broken = [], []
            start = time.perf_counter()
            with workers_pool(size) as pool:
                futures = {pool.submit(_tracked, marks, i, runner, jobs[i]): i for i in batch}
                for future in as_completed(futures):
                    try:
                        result = future.result()
                    except BrokenProcessPool:
                        broken.append(futures[future])
                        continue
                    yield futures[future], result
            if size == 1 and broken:
                yield broken[0], _crashed(time.perf_counter() - start, jobs[broken[0]][0])
            elif broken:
                running = {int(name) for name in os.listdir(marks)}
                if not running:  # died before any run began: the same would happen again
                    raise ValueError("the sweep's worker processes died before running anything")
                for name in os.listdir(marks):
                    os.unlink(os.path.join(marks, name))
                alone += sorted(i for i in broken if i in running)
                together = sorted(i for i in broken if i not in running)


def _dask(jobs, address: str, runner=run):
    try:
        from distributed import Client, as_completed  # optional (the cluster extra), and slow to import
    except ImportError:
        raise ValueError("--scheduler needs Dask's distributed: pip install 'relloc[cluster]'") from None
    try:
        client = Client(address, timeout="20s")
    except (OSError, TimeoutError) as err:
        raise ValueError(f"cannot reach the Dask scheduler at {address}: {err}") from None
    try:
        futures = [client.submit(runner, *job, pure=False) for job in jobs]
        index = {f.key: i for i, f in enumerate(futures)}
        for future in as_completed(futures):
            yield index[future.key], future.result()
    finally:
        client.close()


def run_sweep(sweep: Sweep, store: Store, workers: int | None = None, scheduler: str | None = None,
              progress: bool | None = None, retry_failed: bool = False, runner=run) -> Outcome:
    """Do the sweep's runs missing from `store` (and its failed ones, with retry_failed),
    committing each as it ends: an interrupt keeps every finished run and stops the workers.

    workers 1 runs here; more, a local process pool; `scheduler`, a Dask cluster. progress: a bar
    on stderr (None: only on a terminal). runner: one run (experiment.run), a module-level function."""
    start = time.perf_counter()
    key = sweep.key
    store.add_scenario(key, sweep.scenario.name, sweep.definition())
    if retry_failed:
        store.forget_failed(key)
    todo = sweep.missing(store.done(key))
    # in a fixed shuffled order, so that the bar's time left is the whole sweep's: in the axes' order
    # a burst sweep's runs grew 1.7 s to 14-38 s long and the bar said 14 s where 91 s were left
    random.Random(0).shuffle(todo)
    jobs = [(sweep.case, sweep.scenario.settings, p, seed) for p, seed in todo]
    workers = workers or default_workers()
    if scheduler:
        results = _dask(jobs, scheduler, runner)
    elif workers == 1 or len(jobs) <= 1:
        results = _serial(jobs, runner)
    else:
        results = _pool(jobs, min(workers, len(jobs)), runner)
    failed, first_error = 0, ""
    total = len(sweep.runs())  # the bar counts the whole sweep's, those already stored from the start (a
    # review's: resumed, its lines said "3 of 8 runs" under a header of 20)
    with progress_bar(total, "run", sweep.scenario.name, progress, leave=True,
                      smoothing=0.1, initial=total - len(jobs)) as bar, \
            contextlib.closing(results):  # on an interrupt, the workers stop here
        for i, result in results:
            p, seed = todo[i]
            store.add(key, params_key(p), seed, result)
            if result["status"] != "ok":
                failed += 1
                first_error = first_error or f"{params_key(p)} seed {seed}: {result['error']}"
            bar.update()
    return Outcome(len(jobs), len(sweep.runs()) - len(jobs), failed, first_error, time.perf_counter() - start)

