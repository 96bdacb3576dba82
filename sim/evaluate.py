"""Deprecated alias of the former ``sim.evaluate`` (removed in 0.5): its public names, now in
:mod:`sim.experiments`.

``evaluate``, ``EvaluationInterrupted`` and ``region_speeds`` live in
:mod:`sim.experiments.evaluate`; the planner registry and :func:`make_planner` in
:mod:`sim.loop.planners`; the output-folder helpers in :mod:`sim.experiments.outdir`;
``fan_out`` in :mod:`sim.loop.backends`; ``format_table`` and ``without_timing`` in
:mod:`sim.experiments.report`. Every name here is the object of its home module, except
:func:`run_key`: a thin wrapper that keeps the former signature (separate arguments instead of a
:class:`~sim.experiments.spec.RunSpec`) and warns. ``make_planner`` is
:func:`sim.loop.planners.make_planner` itself: it takes ``config`` as given (the former
alias put the crazyflie2's facts into it; pass ``vehicle="crazyflie2"`` for that). Importing
this module raises a :class:`DeprecationWarning`.
"""

from __future__ import annotations

import warnings

from .experiments import outdir
from .experiments.evaluate import EvaluationInterrupted, evaluate, region_speeds
from .experiments.outdir import check_output_dir, save_series, series_arrays
from .experiments.report import format_table, without_timing
from .experiments.spec import RunSpec
from .loop.backends import fan_out
from .loop.planners import (
    DEFAULT_CHECKPOINTS,
    DEFAULT_PRESET,
    PLANNER_PRESETS,
    PLANNERS,
    THRUST_AUTHORITY,
    make_planner,
    planner_preset,
    top_speed_bound,
    vehicle_planner_config,
)

warnings.warn(
    "sim.evaluate is deprecated and will be removed in 0.5; import from sim.experiments.evaluate "
    "(evaluate, EvaluationInterrupted, region_speeds), sim.loop.planners (make_planner, "
    "PLANNERS, PLANNER_PRESETS, ...), sim.experiments.outdir (run_key, save_series, ...), "
    "sim.loop.backends (fan_out) or sim.experiments.report (format_table, without_timing)",
    DeprecationWarning,
    stacklevel=2,
)

__all__ = [
    "PLANNERS",
    "DEFAULT_CHECKPOINTS",
    "THRUST_AUTHORITY",
    "make_planner",
    "vehicle_planner_config",
    "PLANNER_PRESETS",
    "DEFAULT_PRESET",
    "planner_preset",
    "top_speed_bound",
    "evaluate",
    "format_table",
    "save_series",
    "series_arrays",
    "region_speeds",
    "check_output_dir",
    "fan_out",
    "EvaluationInterrupted",
    "run_key",
    "without_timing",
]


def run_key(course, seed, laps, replan_period, loop=None, config=None, checkpoints=None) -> dict:
    """Deprecated (removed in 0.5): the former ``run_key``, a thin wrapper that warns and returns
    :func:`sim.experiments.outdir.run_key` of ``RunSpec.build(course, laps, replan_period,
    loop=loop, config=config, checkpoints=checkpoints, seed=seed)``."""
    warnings.warn(
        "sim.evaluate.run_key(course, seed, laps, replan_period, ...) is deprecated and will be removed "
        "in 0.5; use sim.experiments.outdir.run_key(sim.experiments.spec.RunSpec.build(course, laps, "
        "replan_period, loop=..., config=..., checkpoints=..., seed=seed))",
        DeprecationWarning,
        stacklevel=2,
    )
    spec = RunSpec.build(course, laps, replan_period, loop=loop, config=config, checkpoints=checkpoints, seed=seed)
    return outdir.run_key(spec)
