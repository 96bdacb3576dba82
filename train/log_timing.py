"""The timing rules every flight-log reader shares (:mod:`train.logs` for CSV, :mod:`train.log_formats`
for ULog and ROS bags): the order of the samples, the minimum rate, what counts as a gap, the
contiguous pieces of a log and derivatives within them.

**Order**: a log's times must increase strictly in the order they were logged (a CSV's rows, a
ULog topic's messages, a bag topic's messages as recorded). A step back or a repeated time is
refused, naming the sample and both times (:func:`order_problem`), in every format: it is never
re-sorted, because a clock that steps back means two clocks or two sources mixed in one stream
(a re-sorted ULog whose clock jumped back 3 s interleaves two stretches of flight: its commanded
path jumps metres between neighbouring samples)."""

from __future__ import annotations

import numpy as np

__all__ = ["MIN_RATE", "RATE_SLACK", "GAP_PERIODS", "order_problem", "pieces", "piecewise_derivative"]

MIN_RATE = 50.0  # [Hz]
RATE_SLACK = 0.02  # a median period up to 2 % above 1 / MIN_RATE passes (logger jitter, clock drift)
GAP_PERIODS = 2.0  # a time step above this many median periods is a gap


def order_problem(t: np.ndarray) -> tuple[int, str] | None:
    """The first sample ``i`` of ``t (n,)`` whose time is not after the one before (the order rule
    of the module doc) and what is wrong with it, ``(i, text)``; None where ``t`` increases
    strictly. The text names both times (and the size of a step back)."""
    t = np.asarray(t, dtype=np.float64)
    bad = np.flatnonzero(~(np.diff(t) > 0))  # a NaN time fails too
    if not bad.size:
        return None
    i = int(bad[0]) + 1
    a, b = float(t[i]), float(t[i - 1])
    back = f"; a step back of {b - a:.6g} s" if a < b else ""
    return i, (
        f"time {a!r} s is not after the previous sample's {b!r} s (t must increase strictly, in the "
        f"order logged{back}: two clocks or sources mixed? it is not re-sorted)"
    )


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
