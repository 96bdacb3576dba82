"""Alias of the former ``sim.closed_loop``: its public names, now in
:mod:`sim.experiments.closed_loop`. Patch that module, not this alias, to change what the loop
calls."""

from __future__ import annotations

from .experiments.closed_loop import (
    CALIBRATIONS,
    REPLAN_FROM,
    ClosedLoopConfig,
    ClosedLoopResult,
    LapMetrics,
    lap_progress,
    latency_stats,
    run_closed_loop,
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
