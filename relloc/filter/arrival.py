"""How an online filter meets a log whose messages arrive late (Log.arrival): in order of arrival."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from relloc.io.log import Log
from relloc.settings import CHOICES

LATE_POLICIES = CHOICES["late"]


def on_time(log):
    """The log (a pair's or a fleet's) with every message arrived when measured: what an offline
    estimator has at hand, so the smoother's starts do not depend on when messages arrived."""
    return replace(log, arrival=log.t.copy()) if log.has_late else log


def as_received(log: Log, policy: str = "use") -> Log:
    """The log as an online filter meets it: in order of arrival. "use": a late message is taken
    when it arrives, as if measured then (the filter cannot go back); "drop": a message measured
    before one already taken is dropped."""
    if policy not in LATE_POLICIES:
        raise ValueError(f"unknown late {policy!r} (one of {', '.join(LATE_POLICIES)})")
    order = np.lexsort((log.t, log.arrival))  # by arrival, ties by measurement time
    t = log.t[order]
    running = np.maximum.accumulate(t)
    if policy == "drop":
        return log.select(order[t >= running])
    return replace(log.select(order), t=running)
