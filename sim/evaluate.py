"""Alias of the former ``sim.evaluate``: its public names, now in :mod:`sim.experiments`.

``evaluate``, ``EvaluationInterrupted`` and ``region_speeds`` live in
:mod:`sim.experiments.evaluate`; the planner registry in :mod:`sim.experiments.planners`; the
output-folder helpers in :mod:`sim.experiments.outdir`; ``fan_out`` in
:mod:`sim.experiments.backends`; ``format_table`` and ``without_timing`` in
:mod:`sim.experiments.report`. Two names keep their former signatures here: :func:`make_planner`
(it puts the vehicle's facts into ``config``) and :func:`run_key` (separate arguments instead of
a :class:`~sim.experiments.spec.RunSpec`). Patch the modules of :mod:`sim.experiments`, not
this alias, to change what the experiments call.
"""

from __future__ import annotations

from .experiments import outdir, planners
from .experiments.backends import fan_out
from .experiments.evaluate import EvaluationInterrupted, evaluate, region_speeds
from .experiments.outdir import check_output_dir, save_series, series_arrays
from .experiments.planners import (
    DEFAULT_CHECKPOINTS,
    DEFAULT_PRESET,
    PLANNER_PRESETS,
    PLANNERS,
    THRUST_AUTHORITY,
    planner_preset,
    top_speed_bound,
    vehicle_planner_config,
)
from .experiments.report import format_table, without_timing
from .experiments.spec import RunSpec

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


def make_planner(name, course, config=None, checkpoints=None, vehicle="crazyflie2"):
    """The former ``make_planner``: :func:`sim.experiments.planners.make_planner` with the
    vehicle applied by default (``vehicle="crazyflie2"``): its collision radius and thrust limit
    replace ``config.vehicle_radius`` and ``config.thrust_max``."""
    return planners.make_planner(name, course, config, checkpoints, vehicle=vehicle)


def run_key(course, seed, laps, replan_period, loop=None, config=None, checkpoints=None) -> dict:
    """The former ``run_key``: :func:`sim.experiments.outdir.run_key` of
    ``RunSpec.build(course, laps, replan_period, loop=loop, config=config,
    checkpoints=checkpoints, seed=seed)``."""
    spec = RunSpec.build(course, laps, replan_period, loop=loop, config=config, checkpoints=checkpoints, seed=seed)
    return outdir.run_key(spec)
