"""Deprecated alias of the former ``sim.closed_loop`` (removed in 0.5): its public names, now in
:mod:`sim.loop.closed_loop` (the same objects). Patch that module, not this alias, to
change what the loop calls. Importing it raises a :class:`DeprecationWarning`."""

from __future__ import annotations

import warnings

from .loop.closed_loop import (
    CALIBRATIONS,
    REPLAN_FROM,
    ClosedLoopConfig,
    ClosedLoopResult,
    LapMetrics,
    lap_progress,
    latency_stats,
    run_closed_loop,
)

warnings.warn(
    "sim.closed_loop is deprecated and will be removed in 0.5; import from sim.loop.closed_loop",
    DeprecationWarning,
    stacklevel=2,
)

__all__ = [
    "ClosedLoopConfig",
    "LapMetrics",
    "ClosedLoopResult",
    "run_closed_loop",
    "lap_progress",
    "latency_stats",
    "REPLAN_FROM",
    "CALIBRATIONS",
]
