"""The timing rules every flight-log reader shares (:mod:`train.logs` for CSV, :mod:`train.log_formats`
for ULog and ROS bags): the minimum rate, what counts as a gap, the contiguous pieces of a log and
derivatives within them."""

from __future__ import annotations

import numpy as np

__all__ = ["MIN_RATE", "RATE_SLACK", "GAP_PERIODS", "pieces", "piecewise_derivative"]

MIN_RATE = 50.0  # [Hz]
RATE_SLACK = 0.02  # a median period up to 2 % above 1 / MIN_RATE passes (logger jitter, clock drift)
GAP_PERIODS = 2.0  # a time step above this many median periods is a gap


def pieces(t: np.ndarray, period: float) -> tuple[np.ndarray, np.ndarray]:
    """The contiguous pieces ``[starts[p], ends[p])`` of the log, cut before each sample that
    follows a gap (a step above :data:`GAP_PERIODS` periods): ``starts[1:]`` are those samples."""
    cuts = np.flatnonzero(np.diff(t) > GAP_PERIODS * period) + 1
    return np.r_[0, cuts], np.r_[cuts, len(t)]


def piecewise_derivative(x: np.ndarray, t: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """The time derivative ``(n, 3)`` of ``x`` within each piece ``[starts[p], ends[p])``:
    second-order differences (np.gradient, edge_order 2), a difference quotient for a 2-sample
    piece, 0 for a lone sample (jerk from acceleration here; velocity and acceleration of the
    formats of :mod:`train.log_formats` that lack them)."""
    d = np.empty(np.shape(x), dtype=np.float64)
    for a, b in zip(starts, ends):
        if b - a >= 3:
            d[a:b] = np.gradient(x[a:b], t[a:b], axis=0, edge_order=2)
        elif b - a == 2:
            d[a:b] = (x[a + 1] - x[a]) / (t[a + 1] - t[a])
        else:
            d[a:b] = 0.0  # a lone sample: never part of a segment
    return d
