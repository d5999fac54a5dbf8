"""The filter against the smoother where there is no truth: how far apart their answers lie, and
the filter's NEES with the smoother's answer taken for the truth. Simulated, that NEES follows the
filter's own against the truth (the smoother being far the closer to it), so a real log too says
whether the filter's covariance holds its errors."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from relloc.evaluation.metrics import chi2_quantile, errors, nees, rmse
from relloc.io.log import Truth

OUTSIDE = chi2_quantile(0.99, 3)  # a difference's squared distance outside the filter's 99 % region


@dataclass(frozen=True)
class Agreement:
    """The filter's answer less the smoother's, over the filter's times inside the smoother's span."""

    position_rms_apart: float  # m
    heading_rms_apart: float  # rad, each difference wrapped
    final_position_apart: float  # m, at the last of those times
    final_heading_apart: float  # rad, its magnitude
    filter_nees: float  # mean of the difference's NEES under the filter's covariance (3 where it holds)
    outside_share: float  # share of the times the smoother lies outside the filter's 99 % region

    def to_json(self) -> dict:
        return asdict(self)


def agreement(filtered, smoothed) -> Agreement | None:
    """filtered (t, x, P), smoothed (t, x, ...): their Agreement, the smoother interpolated at the
    filter's times; None where no filter time lies inside the smoother's span."""
    t, x, P = (np.asarray(a, dtype=float) for a in filtered)
    reference = Truth(np.asarray(smoothed[0], dtype=float), np.asarray(smoothed[1], dtype=float))
    inside = reference.covers(t)
    if not inside.any():
        return None
    d = errors(t[inside], x[inside], reference)
    n = nees(d, P[inside])
    position, heading = rmse(d)
    return Agreement(position, heading, float(np.hypot(d[-1, 0], d[-1, 1])), float(abs(d[-1, 2])),
                     float(np.mean(n)), float(np.mean(n > OUTSIDE)))
