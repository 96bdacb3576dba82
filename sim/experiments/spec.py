"""The run specification: everything that makes a closed-loop run, in one frozen object.

:class:`RunSpec` is what :func:`sim.experiments.evaluate.evaluate` and the suites build once
and pass around: the course, the loop settings (:class:`ClosedLoopConfig`, whose ``laps`` and
``replan_period`` are the only ones), the planner preset, the checkpoints and the noise seed.
From them it derives, once, the flown vehicle's parameters and the planner config for that
vehicle (``preset.for_vehicle(vehicle)``). The planner names are not part of it: each planner's
run depends only on the spec.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from torch_mppi import validate
from torch_mppi.planner import PlannerConfig

from ..courses import Course
from ..loop.closed_loop import ClosedLoopConfig, check_timing
from ..loop.planners import checkpoints_with_defaults
from ..vehicle import VehicleParams, load_vehicle

__all__ = ["RunSpec", "loop_config"]


def loop_config(loop: ClosedLoopConfig | None = None, laps: int | None = None, replan_period: float | None = None):
    """``loop`` (default ``ClosedLoopConfig()``) with ``laps`` and ``replan_period`` where they
    are given (not ``None``): the one place where the experiments' ``laps`` / ``replan_period``
    arguments meet the loop's fields of the same names."""
    loop = ClosedLoopConfig() if loop is None else loop
    if not isinstance(loop, ClosedLoopConfig):
        validate.fail("loop", "a ClosedLoopConfig or None", type(loop).__name__)
    given = {k: v for k, v in (("laps", laps), ("replan_period", replan_period)) if v is not None}
    return replace(loop, **given) if given else loop


@dataclass(frozen=True)
class RunSpec:
    """What makes a closed-loop run (paired across planners: every planner flies the same spec).

    Attributes:
        course: the course flown.
        loop: the closed-loop settings (laps, replan period, noise, flown vehicle, ...).
        preset: the planner config as chosen (a preset such as ``PlannerConfig.fast()``), before
            the vehicle's facts are put in; it is what the run key records.
        checkpoints: risk checkpoints, kind -> path, over the shipped ones
            (:func:`~sim.loop.planners.checkpoints_with_defaults`).
        seed: the noise seed.
        vehicle: (derived) the flown vehicle's parameters, ``load_vehicle(loop.vehicle)``.
        planner_config: (derived) ``preset.for_vehicle(vehicle)``: the config every planner of
            the run is built from.
    """

    course: Course
    loop: ClosedLoopConfig = field(default_factory=ClosedLoopConfig)
    preset: PlannerConfig = field(default_factory=PlannerConfig)
    checkpoints: dict = field(default_factory=dict)
    seed: int = 0
    vehicle: VehicleParams = field(init=False)
    planner_config: PlannerConfig = field(init=False)

    def __post_init__(self):
        put = lambda name, value: object.__setattr__(self, name, value)  # frozen: canonical values
        if not isinstance(self.course, Course):
            validate.fail("course", "a Course", type(self.course).__name__)
        if not isinstance(self.loop, ClosedLoopConfig):
            validate.fail("loop", "a ClosedLoopConfig", type(self.loop).__name__)
        if not isinstance(self.preset, PlannerConfig):
            validate.fail("config", "a PlannerConfig or None", type(self.preset).__name__)
        put("checkpoints", checkpoints_with_defaults(self.checkpoints))
        put("seed", validate.integer(self.seed, "seed", min=0, max=2**32 - 1))
        put("vehicle", load_vehicle(self.loop.vehicle))
        put("planner_config", self.preset.for_vehicle(self.vehicle))
        # the loop's timing rules, here: before evaluate writes anything (a stub would block the rerun)
        rate = self.vehicle.control_rate
        check_timing(self.loop.replan_period, self.loop.latency_s, 1.0 / rate, self.planner_config.horizon)
        ratio = rate / self.loop.record_rate
        if ratio < 1 or abs(ratio - round(ratio)) > 1e-6:
            validate.fail("record_rate", f"a divisor of control_rate {rate:g} Hz", self.loop.record_rate)

    @classmethod
    def build(
        cls,
        course: Course,
        laps: int | None = None,
        replan_period: float | None = None,
        *,
        loop: ClosedLoopConfig | None = None,
        config: PlannerConfig | None = None,
        checkpoints: dict | None = None,
        seed: int = 0,
    ) -> RunSpec:
        """The spec of the experiments' keyword arguments: ``loop`` with ``laps`` and
        ``replan_period`` where given (:func:`loop_config`), ``config`` (default
        ``PlannerConfig()``) as the preset."""
        return cls(
            course,
            loop_config(loop, laps, replan_period),
            PlannerConfig() if config is None else config,
            checkpoints or {},
            seed,
        )
