"""Receding-horizon closed loop: planner <-> simulator, laps, collisions, metrics.

As in the paper (Sec. V): every ``replan_period`` of simulated time the planner is called from
the **commanded** reference state (p, v, a) at that instant toward the current lap goal, and the
new trajectory replaces the old one. Simulated time pauses while planning (or not: real time,
:mod:`sim.loop.latency`); the planner's wall latency is recorded. Goals advance when the
vehicle comes within the course's ``goal_radius``; a lap ends when the last goal (the start,
closing the loop) is reached. A lap is *clean* when it is completed without a stall and without a
collision; a lap that exceeds ``lap_timeout`` is reported as not completed, and the vehicle is
reset to the start for the next lap.

Where a replan starts (``replan_from``): ``"commanded"`` (default) the commanded reference at the
takeover time (the paper's choice; the reference stays continuous), or ``"measured"``: position
and velocity from the odometry's current measurement (:attr:`sim.fly.QuadrotorBatch.measurement`,
noisy and delayed), acceleration from the reference; in real time carried to the takeover time by
the reference's change over the latency (``p_meas(t) + p_ref(t + L) - p_ref(t)``, likewise v).

Warm start: the first plan of every goal starts from waypoints along the next lap goals (the
paper's choice); later plans from the previous solution shifted by the time flown since it was
made (:meth:`torch_mppi.planner.PlanResult.shifted`), one candidate among the planner's own when
``PlannerConfig.warm_start_candidates`` is on (each lap counts which won, and what the recovery
ladder did).

Safety under failure (Sec. IV-D): a plan flagged infeasible (or a start state the planner
rejects) is not sent; the vehicle keeps flying the previous trajectory, whose second segment stops
at r2: a counted stall. A goal the planner finds unreachable (ValueError) ends the run.

Collisions: obstacles are ghosts by default (contacts detected, the vehicle not stopped), so every
collision *event* is counted (:mod:`sim.loop.collisions`); ``physical=True`` makes contacts
real. Clearance is the exact signed distance of the collision sphere as the simulator records it
(the minimum over every control step of each record interval), so a collision always shows as a
negative ``min_clearance_m``.

In-flight coverage of the bound and the executed segments: :mod:`sim.loop.laps`. The
disturbance (:mod:`sim.disturbances`) acts on the simulated vehicle only; online recalibration
of the bound: :mod:`sim.loop.recalibration`.

One loop of named steps over the lap being flown: plan (in real time: fly the latency, then plan
and take over), fly the rest of the replanning period, advance the goals along the recorded
samples (which closes a lap when its last goal is reached), and close a timed-out or diverged
lap. A lap's :class:`LapMetrics` is made when it closes; at the end of that replanning period
(before the next plan starts) the flight's whole state is handed to ``on_checkpoint`` and the
lap to ``on_lap``. A run goes on from such a state with ``resume`` (:mod:`sim.loop.flight_state`).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from risk_models.adaptive import VARIANTS
from risk_models.features import PlanInputs
from torch_mppi import validate
from torch_mppi.config import Composed
from torch_mppi.planner import MPPIPlanner, PlanResult, StartStateError
from torch_mppi.trajectory import evaluate

from ..courses import Course
from ..disturbances import Disturbance, load_disturbance
from ..fly import CollisionEvent, QuadrotorBatch, Recording
from ..sensors import OdometryNoise
from ..vehicle import VehicleParams
from . import flight_state
from .collisions import CollisionLog
from .laps import (
    SERIES_KEYS,
    LapMetrics,
    LapRecord,
    Segment,
    add_counts,
    coverage,
    coverage_interval,
    lap_progress,
    latency_stats,
)
from .latency import Latency
from .latency import steps as latency_steps
from .recalibration import Recalibrator
from .stats import lap_outcomes

__all__ = [
    "ClosedLoopConfig",
    "LapMetrics",
    "ClosedLoopResult",
    "Period",
    "run_closed_loop",
    "plan_or_none",
    "one_vehicle",
    "simulator_options",
    "check_timing",
    "lap_progress",
    "latency_stats",
    "REPLAN_FROM",
    "CALIBRATIONS",
    "MAX_RUN_SEED",
]

#: [s] spacing of the plan's path in a segment's commanded path (:attr:`Segment.path`): the chord
#: error of the polyline is at most a_max dt^2 / 8 (0.12 mm at 1 g)
PATH_DT = 0.01

#: upper bounds of :class:`ClosedLoopConfig` (the CLI's flags have the same)
MAX_LAPS = 10_000
MAX_LAP_TIMEOUT = 3600.0  # [s] of simulated time

#: the largest noise seed of a run: plan ``i``'s planner seed ``seed * 100003 + i`` stays a seed
#: torch's generators take (below 2**64; a larger one failed at the first plan, naming no argument)
MAX_RUN_SEED = 2**63 // 100003
#: where a replan starts (:attr:`ClosedLoopConfig.replan_from`; see the module doc)
REPLAN_FROM = ("commanded", "measured")
#: how the bound is calibrated in flight (:attr:`ClosedLoopConfig.calibration`; see the module doc)
CALIBRATIONS = ("static", "adaptive")


@dataclass(frozen=True)
class SimulatorConfig:
    """The simulated vehicle and what is recorded of it."""

    #: real contacts with obstacles (default: ghost obstacles, events counted)
    physical: bool = False
    #: odometry noise (``OdometryNoise.none()``: perfect odometry)
    noise: OdometryNoise | None = field(default_factory=OdometryNoise)
    #: vehicle name, path or :class:`~sim.vehicle.VehicleParams` (the planner is built for the same one)
    vehicle: str | os.PathLike | VehicleParams = "crazyflie2"
    #: time-series rate [Hz] (must divide the control rate)
    record_rate: float = 50.0
    #: a :class:`sim.disturbances.Disturbance` or its name acting on the vehicle (None: none)
    disturbance: Disturbance | str | None = None
    #: every segment record also carries its flown window (``window_points``, numpy; the collector's)
    keep_windows: bool = False

    def __post_init__(self):
        put = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731 - frozen: canonical values
        put("physical", validate.boolean(self.physical, "physical"))
        if self.noise is not None and not isinstance(self.noise, OdometryNoise):
            validate.fail("noise", "an OdometryNoise or None", self.noise)
        if not isinstance(self.vehicle, (str, os.PathLike, VehicleParams)):
            validate.fail("vehicle", "a vehicle name, a path or a VehicleParams", self.vehicle)
        put("record_rate", validate.number(self.record_rate, "record_rate", positive=True))
        if self.disturbance is not None:
            put("disturbance", load_disturbance(self.disturbance))
        put("keep_windows", validate.boolean(self.keep_windows, "keep_windows"))


@dataclass(frozen=True)
class TimingConfig:
    """When plans are made and taken over (module doc)."""

    #: simulated time between replans [s] (paper: 1 s; a whole number of control periods)
    replan_period: float = 1.0
    #: time does not pause while planning (default: paused)
    realtime: bool = False
    #: (real time) the planner latency [s] to simulate; None: each plan's wall time (not reproducible)
    latency_s: float | None = None
    #: ``"commanded"`` (the reference state) or ``"measured"`` (odometry position and velocity)
    replan_from: str = "commanded"

    def __post_init__(self):
        put = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731
        put("replan_period", validate.number(self.replan_period, "replan_period", positive=True))
        put("realtime", validate.boolean(self.realtime, "realtime"))
        if self.latency_s is not None:
            put("latency_s", validate.number(self.latency_s, "latency_s", nonneg=True))
            if not self.realtime:
                validate.fail("latency_s", "None unless realtime is true", self.latency_s)
        put("replan_from", validate.one_of(self.replan_from, "replan_from", REPLAN_FROM))


@dataclass(frozen=True)
class LapsConfig:
    """How many laps, and how long one may take."""

    #: laps to fly
    laps: int = 1
    #: a lap taking longer [s of simulated time] is not completed
    lap_timeout: float = 60.0

    def __post_init__(self):
        object.__setattr__(self, "laps", validate.integer(self.laps, "laps", min=1, max=MAX_LAPS))
        object.__setattr__(self, "lap_timeout", validate.number(self.lap_timeout, "lap_timeout", positive=True))
        if self.lap_timeout > MAX_LAP_TIMEOUT:
            validate.fail("lap_timeout", f"<= {MAX_LAP_TIMEOUT:g} s", self.lap_timeout)


@dataclass(frozen=True)
class CalibrationConfig:
    """The bound as shipped, or recalibrated online after every executed segment."""

    #: ``"static"`` (as shipped) or ``"adaptive"`` (:class:`risk_models.AdaptiveConformal`, fresh per run)
    calibration: str = "static"
    #: (adaptive) target miss rate in (0, 1)
    calibration_alpha: float = 0.05
    #: (adaptive) step size [m]; None: AdaptiveConformal's rule (a share of the first bound)
    calibration_gamma: float | None = None
    #: (adaptive) ``"aci"`` (an offset, default), ``"pid"`` (plus an integrator) or ``"ratio"`` (a factor)
    calibration_variant: str = "aci"

    def __post_init__(self):
        put = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731
        put("calibration", validate.one_of(self.calibration, "calibration", CALIBRATIONS))
        alpha = validate.number(self.calibration_alpha, "calibration_alpha")
        if not 0.0 < alpha < 1.0:
            validate.fail("calibration_alpha", "in (0, 1)", self.calibration_alpha)
        put("calibration_alpha", alpha)
        if self.calibration_gamma is not None:
            put("calibration_gamma", validate.number(self.calibration_gamma, "calibration_gamma", positive=True))
        put("calibration_variant", validate.one_of(self.calibration_variant, "calibration_variant", VARIANTS))


@dataclass(frozen=True, init=False)
class ClosedLoopConfig(Composed):
    """Closed-loop settings, composed of four sections (simulator, timing, laps, calibration);
    built and read flat as well (``ClosedLoopConfig(laps=3, replan_period=0.5)``,
    ``config.laps``, ``dataclasses.replace(config, laps=2)``), like
    :class:`~torch_mppi.config.PlannerConfig`."""

    simulator: SimulatorConfig
    timing: TimingConfig
    lap_settings: LapsConfig
    calibration_settings: CalibrationConfig

    SECTIONS = {
        "simulator": SimulatorConfig,
        "timing": TimingConfig,
        "lap_settings": LapsConfig,
        "calibration_settings": CalibrationConfig,
    }
    FLAT_ORDER = (
        "laps replan_period lap_timeout physical noise vehicle record_rate realtime latency_s replan_from "
        "disturbance calibration calibration_alpha calibration_gamma calibration_variant keep_windows"
    ).split()

    @property
    def reproducible(self) -> bool:
        """Same seed -> same run: false only for real time with the measured wall latency."""
        return not (self.realtime and self.latency_s is None)

    def describe(self) -> dict:
        """The loop's timing settings for ``results.json``, plus the disturbance's name and the
        calibration where they are not the defaults (none, static)."""
        out = {
            "realtime": self.realtime,
            "latency_s": self.latency_s,
            "replan_from": self.replan_from,
            "replan_period": self.replan_period,
            "reproducible": self.reproducible,
        }
        if self.disturbance is not None:
            out["disturbance"] = self.disturbance.name
        if self.calibration != "static":
            out["calibration"] = {
                "mode": self.calibration,
                "alpha": self.calibration_alpha,
                "gamma_m": self.calibration_gamma,
                "variant": self.calibration_variant,
            }
        return out


@dataclass
class ClosedLoopResult:
    """Everything one closed-loop run produced.

    ``series`` holds the time series at ``record_rate``: ``t (M,)``, true ``pos, vel (M, 3)``,
    true attitude ``quat (M, 4)`` (w, x, y, z; body -> world), commanded ``cmd_pos, cmd_vel
    (M, 3)``, ``clearance (M,)`` (signed, of the collision sphere, as
    :attr:`sim.fly.Recording.distance`), ``goal (M,)`` the goal being flown to, ``progress (M,)``
    lap progress in [0, 1], ``lap (M,)`` lap index. ``events`` are all collision events (with
    their final ``depth``); ``latencies_ms`` every plan's wall time (as many as plans were
    made); ``config`` the loop's settings; ``calibration`` (adaptive calibration with a risk
    estimator) the final :meth:`risk_models.AdaptiveConformal.state`, else ``None``; ``plans``
    every plan that was commanded (taken over), in time order, as ``{"plan": index, "t":
    takeover time [s], "d_hat": bound [m] or None, "T": segment duration [s], "coefficients":
    (P, 6, 3)}`` (what a replay needs, :mod:`sim.experiments.replay`; not in :meth:`summary`).
    """

    course: str
    seed: int
    laps: list[LapMetrics]
    series: dict[str, np.ndarray]
    events: list[CollisionEvent]
    latencies_ms: list[float]
    infeasible_plans: int
    config: ClosedLoopConfig | None = None
    calibration: dict | None = None
    plans: list[dict] = field(default_factory=list)

    @property
    def segments(self) -> list[dict]:
        """Every lap's executed plan segments, in time order."""
        return [s for l in self.laps for s in l.segments]

    @property
    def coverage_in_flight(self) -> float | None:
        """Share of the executed plans whose flown window stayed within the bound of the commanded
        path (``d_window_directed <= d_hat``; a plan cut by a lap boundary counts once)."""
        return coverage(self.segments)

    @property
    def coverage_window_symmetric(self) -> float | None:
        """v0.3's ``coverage_in_flight``: share of segments with ``d_flown <= d_hat``."""
        return coverage(self.segments, "d_flown", once_per_plan=False)

    @property
    def laps_completed(self) -> int:
        return sum(l.completed for l in self.laps)

    @property
    def collisions(self) -> int:
        return len(self.events)

    def summary(self) -> dict:
        """Aggregate metrics (the ``results.json`` row of one planner).

        User outcomes first: ``lap_time_all_laps_s`` (:func:`~sim.loop.stats.summary` of
        the lap times of all completed laps, clean or not), ``laps_with_stall`` (share of laps
        with a stall, Clopper-Pearson), ``stalls_by_reason`` (:mod:`sim.loop.reasons`),
        and ``planner_latency_ms`` (median, p95, max, p95 / median over every plan,
        :func:`~sim.loop.stats.latency_stats`). The paired ratios against the other
        planners of a run (``lap_time_ratio_all_laps``) are added by the report that holds them
        (:func:`sim.experiments.evaluate.evaluate_spec`)."""
        done = [l for l in self.laps if l.completed]
        clean = [l for l in self.laps if l.clean]
        speed = np.linalg.norm(self.series["vel"], axis=-1) if len(self.series["t"]) else np.zeros(0)
        laps = [asdict(l) for l in self.laps]
        outcomes = lap_outcomes(laps)
        return {
            "laps_flown": len(self.laps),
            "laps_completed": self.laps_completed,
            "lap_time_all_laps_s": outcomes["lap_time_all_laps_s"],
            "laps_with_stall": outcomes["laps_with_stall"],
            "stalls_by_reason": outcomes["stalls_by_reason"],
            "collisions": self.collisions,
            "collisions_per_lap": self.collisions / max(1, len(self.laps)),
            "mean_lap_time_s": float(np.mean([l.lap_time_s for l in done])) if done else None,
            "mean_speed": float(speed.mean()) if len(speed) else 0.0,
            "max_speed": float(speed.max()) if len(speed) else 0.0,
            "min_clearance_m": float(self.series["clearance"].min()) if len(self.series["t"]) else None,
            "planner_latency_ms": latency_stats(self.latencies_ms),
            "infeasible_plans": self.infeasible_plans,
            "plans": len(self.latencies_ms),
            "stalls": sum(l.stalls for l in self.laps),
            "clean": sum(l.clean for l in self.laps),
            "clean_mean_lap_time_s": float(np.mean([l.lap_time_s for l in clean])) if clean else None,
            "coverage_in_flight": self.coverage_in_flight,
            "coverage_in_flight_ci": coverage_interval(self.segments),
            "coverage_window_symmetric": self.coverage_window_symmetric,
            "max_penetration_m": max((float(e.depth) for e in self.events), default=0.0),
            "late_plans": sum(l.late_plans for l in self.laps),
            "warm_start_wins": add_counts(self.laps, "warm_start_wins"),
            "recovery_entered": add_counts(self.laps, "recovery_entered"),
            "recovery_rescued": add_counts(self.laps, "recovery_rescued"),
            "loop": self.config.describe() if self.config is not None else None,
            "calibration": self.calibration,
            "laps": laps,
        }


@dataclass(frozen=True)
class Period:
    """What one replanning period of a watched run did (``run_closed_loop(on_period=...)``).

    Times are on the run's one clock [s] (laps back to back); positions in the world frame [m].

    Attributes:
        t: ``(M,)`` the record times flown since the previous period (the latency, if any, and
            the rest of the period; all samples, also those after a lap's end), with the true
            ``pos, vel (M, 3)``, attitude ``quat (M, 4)`` (w, x, y, z; body -> world),
            commanded ``cmd_pos (M, 3)`` and ``clearance (M,)`` (signed, of the collision
            sphere, :attr:`sim.fly.Recording.distance`).
        now: the clock at the period's end.
        lap, goal: the lap being flown and the index of its goal (after the period).
        plan: the plan made in this period (its :attr:`~torch_mppi.planner.PlanResult.samples`
            kept), ``None`` when none was made (start state rejected, or the lap ended first);
            ``taken_over``: it was sent (feasible), else the previous trajectory flies on.
        latency_ms: that plan's wall time.
        active, active_t0, d_hat: the trajectory being flown, the clock when it took over, and
            the bound [m] it was made with (``None`` without a risk estimator).
        collisions: collision events so far in the run.
    """

    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    quat: np.ndarray
    cmd_pos: np.ndarray
    clearance: np.ndarray
    now: float
    lap: int
    goal: int
    plan: PlanResult | None
    taken_over: bool
    latency_ms: float | None
    active: PlanResult | None
    active_t0: float
    d_hat: float | None
    collisions: int

    @classmethod
    def from_records(cls, records: list, **state) -> Period:
        """The period of the flown ``records`` (``(Recording, clock offset)`` pairs) and the run's
        ``state`` (the other attributes)."""
        cat = lambda f, shape: np.concatenate([f(r) for r in records]) if records else np.zeros(shape)  # noqa: E731
        return cls(
            t=cat(lambda r: r[0].t + r[1], (0,)),
            pos=cat(lambda r: r[0].pos[0], (0, 3)),
            vel=cat(lambda r: r[0].vel[0], (0, 3)),
            quat=cat(lambda r: r[0].quat[0], (0, 4)),
            cmd_pos=cat(lambda r: r[0].commanded_pos[0], (0, 3)),
            clearance=cat(lambda r: r[0].distance[0], (0,)),
            **state,
        )


def _fresh_watch() -> dict:
    """What a watched run keeps of one period until :meth:`_Flight.period` hands it on."""
    return {"records": [], "plan": None, "latency_ms": None, "taken_over": False}


def _period_columns(rec: Recording, offset: float) -> dict[str, np.ndarray]:
    """One period's record samples of vehicle 0 as the lap's columns (times on the run's clock;
    ``goal`` and ``lap`` to be filled)."""
    n = len(rec.t)
    return {
        "t": rec.t + offset,
        "pos": rec.pos[0],
        "vel": rec.vel[0],
        "quat": rec.quat[0],
        "cmd_pos": rec.commanded_pos[0],
        "cmd_vel": rec.commanded_vel[0],
        "clearance": rec.distance[0],
        "goal": np.empty(n, int),
        "lap": np.empty(n, int),
    }


def _plan_inputs(estimate, ref, window: float) -> tuple[PlanInputs, dict]:
    """The risk estimator's plan-time inputs (:class:`~torch_mppi.PlanInputs`): the state
    ``estimate`` minus the commanded state ``ref`` now, and the ``window`` [s] the plan will be
    flown (the replan period plus the latency); and what the segment records of them."""
    e_p, e_v = estimate.pos[0] - ref.pos[0], estimate.vel[0] - ref.vel[0]
    known = {
        "estimate_pos": estimate.pos[0].tolist(),
        "estimate_vel": estimate.vel[0].tolist(),
        "commanded_pos_at_plan": ref.pos[0].tolist(),
        "commanded_vel_at_plan": ref.vel[0].tolist(),
        "window_s": window,
    }
    return PlanInputs(tuple(e_p.tolist()), tuple(e_v.tolist()), window), known


def _start_state(ref, measured, ref_then) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(p0, v0, a0) of the next plan at the takeover time: the commanded reference ``ref``, or the
    ``measured`` state (taken when planning started, carried forward by the reference's change
    since then, ``ref_then``) with the reference acceleration."""
    if measured is None:
        return ref.pos[0], ref.vel[0], ref.acc[0]
    p, v = measured.pos[0], measured.vel[0]
    if ref_then is not None:
        p, v = p + (ref.pos[0] - ref_then.pos[0]), v + (ref.vel[0] - ref_then.vel[0])
    return p, v, ref.acc[0]


def _commanded_path(taken: list, result: PlanResult) -> np.ndarray:
    """``(L, 3)`` the commanded path a plan's window is measured against: the reference ``taken``
    over from (a list of ``(n, 3)`` arrays) followed by the plan's whole path (every ``PATH_DT``)."""
    horizon = result.horizon
    t = torch.linspace(0.0, horizon, max(2, int(math.ceil(horizon / PATH_DT)) + 1), dtype=torch.float64)
    plan = evaluate(result.coefficients.double(), result.T, t, derivatives=0)[0].numpy()
    return np.concatenate(taken + [plan])


def check_timing(replan_period: float, latency_s: float | None, dt: float, horizon: float, names=None) -> None:
    """The loop's timing rules, in one place (the loop, ``evaluate``, a run spec and ``view`` call
    it): the replan period and the latency are at most the planner horizon ``horizon`` [s] (a plan
    must cover the time it is flown, and take over before the one flown ends), and the period is
    a whole number of control periods ``dt`` [s]. ``names``: how to call the two settings in the
    error (default ``replan_period`` and ``latency_s``; the CLI's flags for ``view``)."""
    names = {"replan_period": "replan_period", "latency_s": "latency_s", **(names or {})}
    if not replan_period >= dt - 1e-12:  # (NaN too) a period of no control step would never fly on
        raise ValueError(
            f"{names['replan_period']} must be at least one control period {dt:g} s, got {replan_period!r}"
        )
    if replan_period > horizon:
        raise ValueError(
            f"{names['replan_period']} must be <= the planner horizon {horizon:g} s (P * T: a plan must "
            f"cover the period it is flown), got {replan_period:g}"
        )
    if latency_s is not None and latency_s > horizon:
        raise ValueError(
            f"{names['latency_s']} must be <= the planner horizon {horizon:g} s (--latency-ms {horizon * 1e3:g}: "
            f"a plan must take over before the one flown ends), got {latency_s:g}"
        )
    if abs(round(replan_period / dt) * dt - replan_period) > 1e-9:
        raise ValueError(
            f"{names['replan_period']} must be a multiple of the control period {dt:g} s, got {replan_period!r}"
        )


def simulator_options(course: Course, config: ClosedLoopConfig) -> dict:
    """The simulator arguments every flight of ``course`` under ``config`` shares (vehicle, noise
    model, world, record rate, disturbance): :func:`one_vehicle`'s and the lockstep batch's
    (:mod:`sim.loop.lockstep`), so the two cannot drift apart."""
    return dict(
        vehicle=config.vehicle,
        noise=config.noise,
        world=course.world,
        record_rate=config.record_rate,
        disturbance=config.disturbance,
    )


def one_vehicle(course: Course, config: ClosedLoopConfig, seed: int) -> QuadrotorBatch:
    """The simulator a run flies: one vehicle in ``course``'s world, noise seeded by ``seed``."""
    return QuadrotorBatch(1, seed=seed, physical=config.physical, **simulator_options(course, config))


def plan_or_none(
    planner: MPPIPlanner, p0, v0, a0, goal, warm, seed: int, inputs=None, keep_samples: bool = False
) -> PlanResult | None:
    """One plan from the commanded state, or ``None`` when that state cannot be planned from.

    "Unplannable" is exactly the planner's documented rejection of the start state
    (:class:`~torch_mppi.planner.StartStateError`: ``p0`` inside an obstacle or outside the flight
    volume); every other planner error propagates instead of being read as an infeasible plan.
    ``keep_samples``: :meth:`~torch_mppi.planner.MPPIPlanner.plan`'s (for a watched run).
    """
    try:
        return planner.plan(p0, v0, a0, goal, warm_start=warm, seed=seed, inputs=inputs, keep_samples=keep_samples)
    except StartStateError:
        return None


class _Flight:
    """State of one closed-loop run and its steps (see :func:`run_closed_loop`): the parts are the
    simulator, the lap being flown (:class:`~sim.loop.laps.LapRecord`), the open executed
    segment (:class:`~sim.loop.laps.Segment`), the collision log, the latency model and the
    recalibrator."""

    def __init__(
        self,
        course: Course,
        planner: MPPIPlanner,
        config: ClosedLoopConfig,
        seed: int,
        on_lap: Callable[[LapMetrics], None] | None,
        watched: bool = False,
        on_checkpoint: Callable[[dict], None] | None = None,
        simulator: Callable | None = None,
    ):
        self.course, self.config, self.seed, self.on_lap = course, config, seed, on_lap
        self.on_checkpoint, self.closed = on_checkpoint, []  # closed: laps not yet reported (report_laps)
        self.watched = watched  # keep what a Period shows: the plans' samples, the flown records
        self.watch = _fresh_watch()
        self.sim = (one_vehicle if simulator is None else simulator)(course, config, seed)
        dt = self.sim.dt
        check_timing(config.replan_period, config.latency_s, dt, planner.config.horizon)
        self.planner, self.recal = Recalibrator.for_run(planner, config)
        self.goals = torch.tensor(np.array(course.goals, dtype=float), dtype=planner.dtype)
        self.goals_np = np.asarray(course.goals, dtype=float)
        self.goal_r2 = float(course.goal_radius) ** 2
        self.start = np.asarray(course.start.position, dtype=float)[None]
        self.yaw = np.array([float(course.start.yaw)])
        self.done: list[LapRecord] = []
        self.laps: list[LapMetrics] = []
        self.collisions = CollisionLog(self.sim)
        self.latency = Latency(config.realtime, config.latency_s, dt)
        self.segment: Segment | None = None  # the executed plan segment being flown
        self.has_bound = planner.risk is not None
        self.period_steps = int(round(config.replan_period / dt))
        self.flown_steps = 0  # control steps flown by the current plan() (latency)
        self.offset = 0.0  # simulated time of the last reset: laps are flown back to back, one clock
        self.active: PlanResult | None = None  # the trajectory being flown
        self.active_t0 = 0.0
        self.fresh_goal = True  # the next plan is the first toward its goal
        self.plan_index = 0
        self.commanded: list[dict] = []  # every plan taken over (ClosedLoopResult.plans)
        self.sim.reset(self.start, self.yaw)
        self.lap = self._new_lap(0, 0.0)

    def _new_lap(self, index: int, t0: float) -> LapRecord:
        return LapRecord(index, t0, offsets=self.recal.lap_offsets())

    @property
    def now(self) -> float:
        return self.offset + self.sim.time

    @property
    def finished(self) -> bool:
        return len(self.laps) >= self.config.laps

    def _ends(self):
        """The exact commanded and flown positions now."""
        return self.sim.reference.pos[0], self.sim.state.pos[0]

    # ------------------------------------------------------------------ steps
    def lap_failed(self) -> bool:
        """The lap ran past ``lap_timeout`` or the vehicle diverged."""
        return self.now - self.lap.t0 >= self.config.lap_timeout or bool(self.sim.diverged[0])

    def restart(self) -> None:
        """Close the failed lap and put the vehicle back at the start."""
        now = self.now
        self.close_lap(now, completed=False, end=self._ends())
        self.offset, self.active, self.fresh_goal = now, None, True
        self.collisions.new_epoch()
        self.sim.reset(self.start, self.yaw)

    def plan(self) -> None:
        """Plan toward the current goal and send the plan if feasible, else fly the previous one on
        (its second segment stops at r2). In real time the current plan is flown for the latency
        first (module doc); ``flown_steps`` says how long this call flew."""
        lap, now = self.lap, self.now
        lead = self.latency.lead()
        key, goal = (lap.index, lap.goal), self.goals[lap.goal]
        estimate = self.sim.measurement  # what the planner can see now: delayed, noisy odometry
        inputs, known = _plan_inputs(estimate, self.sim.reference, self.config.replan_period + lead * self.sim.dt)
        measured = estimate if self.config.replan_from == "measured" else None
        ref_then = self.sim.reference if measured is not None and lead else None
        warm = self._warm_start(lead)
        self.flown_steps = 0
        undo = self.recal.early(self.segment, lead, now, self._ends)
        if lead:  # the current plan is flown while the planner runs
            if not self.fly_within_lap(lead) or self.finished:
                return
        result, wall_s = self._plan_now(goal, warm, measured, ref_then, inputs)
        # the bound the plan was made with (before any update while a late plan is finished)
        d_hat = self._bound(result) if result is not None and result.feasible else None
        self.lap.latencies_ms.append(wall_s * 1e3)  # the lap in which the plan takes over
        index = self.plan_index
        self.plan_index += 1
        late = False
        if self.latency.measured:
            need = self.latency.observe(wall_s)
            if need > lead:  # late: it takes over when it is finished
                late = True
                self.lap.late += 1
                if not self.fly_within_lap(need - lead) or self.finished:
                    return
        if self.lap.record_plan(index, result, late):  # counted, and a stall recorded with why
            self._take_over(result, index, d_hat, known)
            if (self.lap.index, self.lap.goal) == key:
                self.fresh_goal = False
        else:
            self.recal.undo(undo)

    def _warm_start(self, lead: int):
        """Waypoints along the next lap goals for a goal's first plan, else the active plan
        shifted to the takeover time."""
        if self.fresh_goal or self.active is None:
            G, P, g = len(self.goals), self.planner.config.P, self.lap.goal
            return torch.stack([self.goals[(g + k) % G] for k in range(P)])
        return self.active.shifted(self.now + lead * self.sim.dt - self.active_t0)

    def _plan_now(self, goal, warm, measured, ref_then, inputs) -> tuple[PlanResult | None, float]:
        """One plan from the takeover state, and its wall time [s]."""
        dtype = self.planner.dtype
        p0, v0, a0 = (torch.as_tensor(x, dtype=dtype) for x in _start_state(self.sim.reference, measured, ref_then))
        t0 = time.perf_counter()
        seed = self.seed * 100003 + self.plan_index
        result = plan_or_none(self.planner, p0, v0, a0, goal, warm, seed, inputs, keep_samples=self.watched)
        wall = time.perf_counter() - t0
        if self.watched:
            self.watch.update(plan=result, latency_ms=wall * 1e3, taken_over=result is not None and result.feasible)
        return result, wall

    def _take_over(self, result: PlanResult, index: int, d_hat: float | None, known: dict) -> None:
        """Command ``result`` from now: the open segment ends, the plan's segment starts
        (``d_hat``: the bound the plan was made with, :meth:`_bound`; ``known``: what the planner
        knew at plan time, :meth:`_plan_inputs`; the true state at takeover is recorded too)."""
        now, sim = self.now, self.sim
        start = torch.stack([result.p0, result.v0, result.a0])
        before, state = sim.reference, sim.state
        taken = self.segment.cmd if self.segment is not None else []
        path = _commanded_path([*taken, np.asarray(before.pos[0], float).reshape(1, 3)], result)
        self._close_segment(now, end=(before.pos[0], state.pos[0]))
        sim.set_reference(result.coefficients.double().numpy()[None], result.T)
        self.active, self.active_t0 = result, now
        after = sim.reference
        info = {
            "d_hat": d_hat,
            "jump_pos_m": float(np.linalg.norm(after.pos[0] - before.pos[0])),
            "jump_vel_m_s": float(np.linalg.norm(after.vel[0] - before.vel[0])),
            "T": float(result.T),
            "start": start.tolist(),
            "waypoints": result.waypoints.tolist(),
            **known,
            "true_pos": state.pos[0].tolist(),
            "true_vel": state.vel[0].tolist(),
        }
        tube = self._tube(result)
        if tube is not None:
            info["tube"] = tube
        info["t_takeover"] = now
        self.segment = Segment(index, now, info, path)
        self.segment.add(after.pos, state.pos, now)
        coefficients = result.coefficients.double().numpy().copy()
        self.commanded.append(
            {"plan": index, "t": now, "d_hat": d_hat, "T": float(result.T), "coefficients": coefficients}
        )

    def _bound(self, result: PlanResult) -> float | None:
        """``d_hat`` of the plan (:meth:`~torch_mppi.planner.MPPIPlanner.bound`), None without one."""
        return self.planner.bound(result) if self.has_bound else None

    def _tube(self, result: PlanResult):
        """A tube's ``(t, d_hat)`` of the plan (:meth:`~torch_mppi.planner.MPPIPlanner.tube`), else None."""
        return self.planner.tube(result) if self.has_bound else None

    def _close_segment(self, t_end: float, end=None) -> None:
        """The open segment ends at ``t_end`` (with the exact commanded / flown ``end`` points,
        if given) and goes to the current lap; a segment of zero duration is dropped."""
        seg, self.segment = self.segment, None
        if seg is None:
            return
        record = seg.record(t_end, end) if t_end - seg.t0 > 1e-9 else None
        if record is not None:
            if self.config.keep_windows:
                record["window_points"] = seg.points(t_end, end)
            self.lap.segments.append(record)
        self.recal.segment_closed(seg, record, self.lap.offsets)

    def fly(self, steps: int) -> None:
        """Fly ``steps`` control periods and walk the goals along them."""
        self.flown_steps += steps
        rec = self.collisions.advance(steps * self.sim.dt, self.offset)
        if self.watched:
            self.watch["records"].append((rec, self.offset))
        self.advance_goals(rec)

    def fly_within_lap(self, steps: int) -> bool:
        """Fly a latency of ``steps`` control periods, but not past the lap timeout (simulated
        time, whatever the latency): False if the lap timed out first (the plan is dropped)."""
        left = latency_steps(self.lap.t0 + self.config.lap_timeout - self.now, self.sim.dt)
        self.fly(min(steps, left))
        if steps > left:  # the lap is over: no rest of the period either
            self.flown_steps = max(self.flown_steps, self.period_steps)
        return steps <= left

    def rest_of_period(self) -> int:
        """Control steps to fly after a plan() until the next replan (0 when its latency used
        the period up: the next replan starts when this one has finished)."""
        return max(self.period_steps - self.flown_steps, 0)

    def advance_goals(self, rec: Recording) -> None:
        """Walk the period's samples: a sample within ``goal_radius`` of the goal moves on to the
        next one; reaching the last closes the lap (and the run's last lap ends the run: samples
        after it are not kept)."""
        columns = _period_columns(rec, self.offset)
        t, n = columns["t"], len(rec.t)
        first = 0  # first sample of the current lap in this period
        for k in range(n):
            lap = self.lap
            columns["goal"][k], columns["lap"][k] = lap.goal, lap.index
            if float(((rec.pos[0, k] - self.goals_np[lap.goal]) ** 2).sum()) <= self.goal_r2:
                lap.goal, self.fresh_goal = lap.goal + 1, True
                if lap.goal == len(self.goals_np):
                    self._add_samples(columns, first, k + 1)
                    first = k + 1
                    segment = self.segment
                    self.close_lap(float(t[k]), completed=True)
                    if self.finished:
                        return
                    if segment is not None:  # the plan flies on into the next lap: a new segment
                        self.segment = Segment(segment.plan, float(t[k]), segment.info, segment.path)
                        self.segment.add(columns["cmd_pos"][k], columns["pos"][k], t[k])
        self._add_samples(columns, first, n)

    def _add_samples(self, columns: dict[str, np.ndarray], lo: int, hi: int) -> None:
        """Samples ``lo:hi`` of one period's ``columns`` go to the lap and the open segment."""
        self.lap.add_samples(columns, lo, hi)
        if self.segment is not None and hi > lo:
            self.segment.add(columns["cmd_pos"][lo:hi], columns["pos"][lo:hi], columns["t"][lo:hi])

    def close_lap(self, t_end: float, completed: bool, end=None) -> None:
        """The lap ends at ``t_end``: its open plan segment ends (at the exact ``end`` points if
        given), it takes its collision events, its metrics are made and reported (``on_lap``),
        and the next lap starts."""
        self._close_segment(t_end, end)
        lap = self.lap
        lap.event_refs = self.collisions.take_until(t_end)
        lap.events = [self.collisions.event(r) for r in lap.event_refs]
        metrics = lap.metrics(t_end, completed)
        self.done.append(lap)
        self.laps.append(metrics)
        self.closed.append(metrics)
        self.lap = self._new_lap(lap.index + 1, t_end)

    def report_laps(self) -> None:
        """After a replanning period in which laps closed: the checkpoint of the flight state
        (``on_checkpoint``, :func:`sim.loop.flight_state.capture`), then ``on_lap`` for each lap."""
        closed, self.closed = self.closed, []
        if closed and self.on_checkpoint is not None:
            self.on_checkpoint(flight_state.capture(self))
        for metrics in closed if self.on_lap is not None else ():
            self.on_lap(metrics)

    def period(self) -> Period:
        """What was flown and planned since the last call (a watched run only), then forgotten."""
        w, self.watch = self.watch, _fresh_watch()
        seg = self.segment
        return Period.from_records(
            w["records"],
            now=self.now,
            lap=self.lap.index,
            goal=self.lap.goal,
            plan=w["plan"],
            taken_over=w["taken_over"],
            latency_ms=w["latency_ms"],
            active=self.active,
            active_t0=self.active_t0,
            d_hat=None if seg is None else seg.info.get("d_hat"),
            collisions=sum(l.collisions for l in self.laps) + len(self.collisions.pending),
        )


def _result(flight: _Flight) -> ClosedLoopResult:
    """The run's result from its finished flight."""
    for lap, metrics in zip(flight.done, flight.laps):  # final depths of contacts that went on
        lap.events = [flight.collisions.event(r) for r in lap.event_refs]
        metrics.events = [asdict(e) for e in lap.events]
    series = {k: np.concatenate([c for lap in flight.done for c in lap.chunks[k]]) for k in SERIES_KEYS}
    series["progress"] = lap_progress(series["pos"], flight.course, series["goal"])
    return ClosedLoopResult(
        course=flight.course.name,
        seed=flight.seed,
        laps=flight.laps,
        series=series,
        events=[e for lap in flight.done for e in lap.events],
        latencies_ms=[ms for lap in flight.done for ms in lap.latencies_ms],
        infeasible_plans=sum(l.infeasible_plans for l in flight.laps),
        config=flight.config,
        calibration=flight.recal.state(),
        plans=flight.commanded,
    )


def run_closed_loop(
    course: Course,
    planner: MPPIPlanner,
    config: ClosedLoopConfig | None = None,
    seed: int = 0,
    on_lap: Callable[[LapMetrics], None] | None = None,
    on_period: Callable[[Period], None] | None = None,
    on_checkpoint: Callable[[dict], None] | None = None,
    resume: dict | None = None,
    simulator: Callable | None = None,
) -> ClosedLoopResult:
    """Fly ``config.laps`` laps of ``course`` with ``planner`` in the loop.

    Args:
        course: from :func:`sim.courses.load`; its world should be the planner's world.
        planner: an :class:`~torch_mppi.planner.MPPIPlanner` (risk-aware or not).
        config: :class:`ClosedLoopConfig`.
        seed: seeds the odometry noise; plan ``i`` uses planner seed ``seed * 100003 + i``, so a
            run is reproducible and two planners flown with the same seed see the same noise.
        on_lap: called with each lap's :class:`LapMetrics` at the end of the replanning period
            in which the lap ended (after ``on_checkpoint``, before the next plan starts), e.g.
            for progress bars.
        on_period: called with a :class:`Period` after every replanning period (and after a
            failed lap's reset), e.g. for a live view (:mod:`sim.experiments.view`); the run's
            plans then also keep their last MPPI iteration's samples. It may block (the
            simulated clock waits: pause); an exception it raises ends the run and propagates.
            ``None`` (default): nothing is kept, the run is exactly as without it.
        on_checkpoint: called, at the end of every replanning period in which a lap ended, with
            the flight's whole state then (:func:`sim.loop.flight_state.capture`: plain values,
            arrays and tensors; :func:`sim.loop.flight_state.save` stores it), before ``on_lap``.
        resume: such a state: the run goes on from it instead of from the start (the planner
            and ``config``, ``course`` and ``seed`` must be the run's that made it; ValueError
            otherwise). Where the run is reproducible (``config.reproducible``) the result is
            bit-identical to an uninterrupted run's (timing fields aside); with the measured
            latency it is a valid continuation, not a copy (:mod:`sim.loop.flight_state`).
        simulator: ``(course, config, seed) ->`` the one-vehicle simulator flown (default
            :func:`one_vehicle`): the lockstep runner's vehicle of a shared batch
            (:mod:`sim.loop.lockstep`), which flies it exactly as :func:`one_vehicle`'s.
    """
    config = ClosedLoopConfig() if config is None else config
    if not isinstance(course, Course):
        validate.fail("course", "a sim.courses.Course", type(course).__name__)
    if not isinstance(planner, MPPIPlanner):
        validate.fail("planner", "an MPPIPlanner", type(planner).__name__)
    if not isinstance(config, ClosedLoopConfig):
        validate.fail("config", "a ClosedLoopConfig or None", type(config).__name__)
    seed = validate.integer(seed, "seed", min=0, max=MAX_RUN_SEED)
    if on_lap is not None and not callable(on_lap):
        validate.fail("on_lap", "callable or None", on_lap)
    if on_period is not None and not callable(on_period):
        validate.fail("on_period", "callable or None", on_period)
    if on_checkpoint is not None and not callable(on_checkpoint):
        validate.fail("on_checkpoint", "callable or None", on_checkpoint)
    if simulator is not None and not callable(simulator):
        validate.fail("simulator", "callable or None", simulator)
    flight = _Flight(course, planner, config, seed, on_lap, on_period is not None, on_checkpoint, simulator)
    if resume is not None:
        flight_state.restore(flight, resume)
    while not flight.finished:
        if flight.lap_failed():
            flight.restart()
        else:
            flight.plan()
            rest = flight.rest_of_period()
            if rest and not flight.finished:
                flight.fly(rest)
        flight.report_laps()
        if on_period is not None:
            on_period(flight.period())
    return _result(flight)
