"""Worker processes for independent runs (a sweep's, a fleet's pairwise MHEKFs): spawned, leaving
Ctrl-C to the parent, which kills them on an interrupt, and exiting once the parent is gone; forked
ones for a fleet's search and softer solves, which read a graph too large to send; and the
machine's resources (its cores, its free memory)."""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager


def free_memory() -> int | None:
    """The memory a run may still take, in bytes (None where the system does not say): Linux's
    MemAvailable (the page cache counts as free: a review's find, MemFree refused runs that fit),
    within a cgroup's limit where one is set; what a run that would not fit is refused against,
    before it swaps or is killed."""
    free = None
    try:
        with open("/proc/meminfo", encoding="ascii") as info:
            free = next(int(line.split()[1]) * 1024 for line in info if line.startswith("MemAvailable:"))
    except (OSError, StopIteration, ValueError, IndexError):
        try:
            free = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (AttributeError, ValueError, OSError):  # no such figure on this system
            pass
    try:  # cgroup v2: its limit less what the group holds
        with open("/sys/fs/cgroup/memory.max", encoding="ascii") as limit, \
                open("/sys/fs/cgroup/memory.current", encoding="ascii") as current:
            cap = limit.read().strip()
            if cap != "max":
                left = int(cap) - int(current.read().strip())
                free = left if free is None else min(free, left)
    except (OSError, ValueError):
        pass
    return free


def default_workers() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def worker_start(parent: int) -> None:
    """A worker leaves Ctrl-C to its parent, which stops it, and exits once the parent is gone (killed,
    say): no orphan carries on with its runs."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch():
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


@contextmanager
def pool(size: int, start: str = "spawn"):
    """`size` workers, spawned (not forked: GTSAM's and numba's state is not shared), or with
    start="fork" for work on state too large to send (a fleet's graph): each then inherits the
    parent's memory as it was at the first submit and only reads it. Left normally, the pool is
    shut down; left by an exception (an interrupt), its workers are killed, the runs in progress
    not waited for."""
    quiet_resource_tracker()
    executor = ProcessPoolExecutor(size, mp_context=multiprocessing.get_context(start), initializer=worker_start,
                                   initargs=(os.getpid(),))
    try:
        yield executor
    except BaseException:
        for process in list((getattr(executor, "_processes", None) or {}).values()):  # before shutdown clears it
            process.kill()  # Python 3.14 has executor.kill_workers()
        executor.shutdown(wait=False, cancel_futures=True)
        raise
    executor.shutdown(wait=True, cancel_futures=True)


def quiet_resource_tracker() -> None:
    """multiprocessing's resource tracker (a process of its own, started with the first pool, taking
    this environment) warns of the semaphores of workers an interrupt killed, then frees them: a
    warning with nothing for a user to do, after the command's one line."""
    quiet = "ignore::UserWarning:multiprocessing.resource_tracker"
    current = os.environ.get("PYTHONWARNINGS", "")
    if quiet not in current:
        os.environ["PYTHONWARNINGS"] = ",".join(filter(None, (current, quiet)))
