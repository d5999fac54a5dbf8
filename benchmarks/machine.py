"""The machine a benchmark ran on: cores, platform, numpy and its BLAS, thread pools."""

from __future__ import annotations

import json
import os
from pathlib import Path

from relloc.studies import tables

RESULTS = Path(__file__).resolve().parent / "results"
# MR.CLAM Dataset 6, as the real-data tests find it (tests/mrclam_data.py)
MRCLAM = Path(os.environ.get("RELLOC_MRCLAM", Path(__file__).resolve().parents[2] / "shared" / "data" / "mrclam6"))


def machine() -> dict:
    """relloc.studies.tables.machine, with the thread pools numpy and numba use."""
    info = tables.machine()
    try:
        import threadpoolctl
        info["threadpools"] = [{k: p[k] for k in ("internal_api", "version", "num_threads")}
                               for p in threadpoolctl.threadpool_info()]
    except ImportError:
        pass
    return info


def write_results(name: str, quick: bool, data: dict) -> Path:
    """A benchmark's JSON in benchmarks/results/ (NAME-quick.json for its short mode), with the machine."""
    RESULTS.mkdir(exist_ok=True)
    out = RESULTS / (f"{name}-quick.json" if quick else f"{name}.json")
    out.write_text(json.dumps({"machine": machine(), **data}, indent=2))
    print(f"wrote {out}")
    return out


class Stolen:
    """The share of the machine's CPU time taken by its host (steal, from /proc/stat) and this
    process's own CPU seconds between start and stop: on a shared virtual machine the wall time
    of the same work moves by a factor of two with the first, the second much less."""

    def __enter__(self):
        self._counters, self._cpu = _proc_stat(), _own_cpu()
        return self

    def __exit__(self, *exc):
        after = _proc_stat()
        self.cpu_s = _own_cpu() - self._cpu
        if self._counters is None or after is None:
            self.share = None
        else:
            delta = [b - a for a, b in zip(self._counters, after)]
            self.share = delta[7] / max(sum(delta[:8]), 1)  # user nice system idle iowait irq softirq steal
        return False


def share_text(share) -> str:
    """A steal share (Stolen.share) for a report line."""
    return "unknown" if share is None else f"{100 * share:.0f} %"


def _own_cpu() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _proc_stat():
    try:
        with open("/proc/stat") as f:
            return [int(v) for v in f.readline().split()[1:9]]
    except (OSError, ValueError):
        return None
