"""Receding-horizon closed loop: planner <-> simulator, laps, collisions, metrics.

As in the paper (Sec. V): every ``replan_period`` of simulated time the planner is called from
the **commanded** reference state (p, v, a) at that instant toward the current lap goal, and the
new trajectory replaces the old one. Simulated time pauses while planning; the planner's wall
latency is recorded. Goals advance when the vehicle comes within the course's ``goal_radius``;
a lap ends when the last goal (the start, closing the loop) is reached.

Real time (``realtime=True``): time does not pause. A replan that starts at ``t`` with latency
``L`` (``latency_s``, rounded up to whole control periods; ``None``: the plan's measured wall
time) is made from the state predicted for ``t + L`` on the *current* plan (latency
compensation); the vehicle flies the current plan until ``t + L`` and the new plan takes over
then (its reference time 0 is ``t + L``), so with a fixed latency the commanded reference is
continuous at every takeover. The next replan starts at ``t + replan_period``, or when this one
finishes if ``L >= replan_period``. ``latency_s = 0`` is exactly the paused loop. With the
measured latency the prediction uses the previous plan's measured latency (0 for the first plan
of a run); a plan that takes longer than that takes over when it is finished (a *late* plan,
counted: the reference may jump there). Such runs depend on the machine's speed and load and are
**not reproducible**; a fixed ``latency_s`` is (:attr:`ClosedLoopConfig.reproducible`).

Where a replan starts (``replan_from``):

* ``"commanded"`` (default): the commanded reference (p, v, a) at the takeover time -- the
  paper's receding-horizon choice; the reference stays continuous.
* ``"measured"``: the paper's "current state of the UAV": position and velocity from the
  odometry's current measurement (:attr:`sim.fly.QuadrotorBatch.measurement`: noisy and delayed,
  what the controller sees), acceleration from the reference. In real time the measured p, v are
  carried to the takeover time by the reference's change over the latency
  (``p_meas(t) + p_ref(t + L) - p_ref(t)``, likewise v; ``a = a_ref(t + L)``). The commanded
  reference then jumps by the tracking error at each takeover.

In-flight coverage of the bound: every executed plan *segment* (one plan being commanded within
one lap: from its takeover to the next takeover, the lap's end or a reset) compares the polyline
Hausdorff distance ``d_flown`` between commanded and flown positions (the record-rate samples
plus the exact states at the segment's ends, :func:`risk_models.hausdorff.polyline_hausdorff`)
with ``d_hat``: the planner's risk estimator (``planner.risk``) on the plan's full-horizon
trajectory. ``coverage_in_flight`` is the share of segments with ``d_flown <= d_hat`` (``None``
for planners without a risk estimator; ``d_flown`` is recorded for every planner, with the plan's
start state and waypoints, so any bound can be evaluated later).

Warm start: the first plan of every goal starts from waypoints along the next lap goals (the
paper's choice); later plans start from the previous solution shifted by the time flown since
it was made (:meth:`torch_mppi.planner.PlanResult.shifted`). Without a sensible warm start MPPI
can route a plan straight through a thin obstacle right after the goal switches. With
``PlannerConfig.warm_start_candidates`` (the default; off in ``PlannerConfig.paper()``) that warm
start is one candidate among the cost-to-go route, the straight line and a stop; the planner
starts from the cheapest, and each lap counts which one won (``LapMetrics.warm_start_wins``) and
what the planner's recovery ladder did (``recovery_entered`` / ``recovery_rescued``).

Safety under failure (Sec. IV-D): a plan flagged infeasible (or a start state the planner
rejects) is not sent; the vehicle keeps flying the previous trajectory, whose second segment
stops at r2. Every such fallback is a stall and is counted. A goal the planner finds unreachable
(ValueError at planning time) ends the run with that error instead of stalling forever.

Collisions: the course's obstacles are ghosts by default (contacts are detected, the vehicle is
not stopped), so a lap goes on and every collision *event* -- entering contact of the vehicle's
collision sphere with an obstacle or the flight-volume boundary, with time, position and
obstacle name -- is counted, as the paper counts red dots; each event carries its penetration
``depth`` (final: taken from the simulator's event list, which keeps deepening an ongoing
contact). ``physical=True`` makes contacts
real. Clearance is the exact signed distance of the collision sphere, as the simulator records
it (:attr:`sim.fly.Recording.distance`, the minimum over every control step of each record
interval); ``min_clearance_m`` (per lap and per run) is the minimum of that record, so a
collision always shows as a negative minimum.

Disturbances and online recalibration: ``disturbance`` (:mod:`sim.disturbances`) acts on the
simulated vehicle only (the planner, its bound and the controller keep the nominal model: that is
the shift). ``calibration="adaptive"`` wraps the planner's risk estimator (``planner.risk``, the
risk cost term's estimator, and the stop-clearance bound derived from it) in a fresh
:class:`risk_models.AdaptiveConformal` for the run (given back when the run ends): every executed
segment, when it ends, updates the offset from whether its ``d_flown`` exceeded its ``d_hat``
(the bound its plan was made with, offset included), and every plan made after that uses the new
offset. A segment ends when the next plan takes over. In the paused loop (and real time with
``latency_s = 0``) nothing is flown while planning, so the segment's outcome is known when the
plan that ends it starts: the update is made then, and that plan already uses it (it is undone
if the plan is not sent, a stall: the segment then goes on and is counted when it really ends).
In real time with a latency the segment ends after its successor was planned: that plan uses the
offset before the update (one segment of lag). The offset after each
update is recorded per lap (``LapMetrics.adaptive_offset_m``), the final state in
``ClosedLoopResult.calibration``.

A lap is *clean* when it is completed without a stall (a plan that fell back to the previous
trajectory: infeasible or unplannable) and without a collision.

A lap that exceeds ``lap_timeout`` is reported as not completed, and the vehicle is reset to the
start for the next lap.

One loop of named steps over the lap being flown (:class:`_Lap`): plan (in real time: fly the
latency, then plan and take over), fly the rest of the replanning period, advance the goals
along the recorded samples (which closes a lap when its last goal is reached), and close a
timed-out or diverged lap. A lap's :class:`LapMetrics` is made, complete, when it closes, and
``on_lap`` is called with it right then, before the next plan (in real time a plan whose
latency spans the lap's end is made, and counted, in the next lap).
"""

from __future__ import annotations

import copy
import math
import os
import statistics
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch

from risk_models.hausdorff import polyline_hausdorff
from torch_mppi import validate
from torch_mppi.planner import MPPIPlanner, PlanResult, StartStateError

from ..courses import Course
from ..disturbances import Disturbance, load_disturbance
from ..fly import CollisionEvent, QuadrotorBatch, Recording
from ..sensors import OdometryNoise

__all__ = [
    "ClosedLoopConfig",
    "LapMetrics",
    "ClosedLoopResult",
    "run_closed_loop",
    "lap_progress",
    "REPLAN_FROM",
    "CALIBRATIONS",
]

#: where a replan starts (:attr:`ClosedLoopConfig.replan_from`; see the module doc)
REPLAN_FROM = ("commanded", "measured")
#: how the bound is calibrated in flight (:attr:`ClosedLoopConfig.calibration`; see the module doc)
CALIBRATIONS = ("static", "adaptive")

#: the time-series columns of :attr:`ClosedLoopResult.series` (``progress`` is derived at the end)
_SERIES_KEYS = ("t", "pos", "vel", "cmd_pos", "cmd_vel", "clearance", "goal", "lap")


@dataclass(frozen=True)
class ClosedLoopConfig:
    """Closed-loop settings.

    Attributes:
        laps: laps to fly.
        replan_period: simulated time between replans [s] (paper: 1.0 s; >= one control period).
        lap_timeout: a lap taking longer [s] is not completed.
        physical: real contacts with obstacles (default: ghost obstacles, events counted).
        noise: odometry noise (default: ``OdometryNoise()``, the documented default; pass
            ``OdometryNoise.none()`` for perfect odometry).
        vehicle: vehicle name or path for :func:`sim.vehicle.load_vehicle` (the simulated vehicle;
            :func:`sim.evaluate.evaluate` builds the planner for the same one).
        record_rate: time-series rate [Hz] (must divide the control rate).
        realtime: time does not pause while planning (see the module doc); default: paused.
        latency_s: (real time only) the planner latency [s] to simulate, rounded up to whole
            control periods (reproducible); ``None``: each plan's measured wall time (runs are
            then **not reproducible**).
        replan_from: ``"commanded"`` (default: the commanded reference state) or
            ``"measured"`` (odometry position and velocity, reference acceleration).
        disturbance: a :class:`sim.disturbances.Disturbance` or its name (``DISTURBANCES``)
            acting on the simulated vehicle (the planner and controller keep the nominal model);
            ``None`` (default): none, exactly as before. A name is loaded at construction.
        calibration: ``"static"`` (default: the planner's bound as shipped) or ``"adaptive"``:
            the planner's risk estimator is wrapped in :class:`risk_models.AdaptiveConformal` for
            the run, updated after every executed segment (module doc). No effect on planners
            without a risk estimator.
        calibration_alpha: (adaptive) target miss rate in (0, 1).
        calibration_gamma: (adaptive) step size [m]; ``None``: AdaptiveConformal's default rule
            (``GAMMA_FRACTION`` times the first segment's bound).
        calibration_variant: (adaptive) ``"aci"`` (quantile tracking, default) or ``"pid"``
            (plus the conformal-PID integrator: faster on a sustained shift).
    """

    laps: int = 1
    replan_period: float = 1.0
    lap_timeout: float = 60.0
    physical: bool = False
    noise: OdometryNoise | None = field(default_factory=OdometryNoise)
    vehicle: str = "crazyflie2"
    record_rate: float = 50.0
    realtime: bool = False
    latency_s: float | None = None
    replan_from: str = "commanded"
    disturbance: Disturbance | str | None = None
    calibration: str = "static"
    calibration_alpha: float = 0.05
    calibration_gamma: float | None = None
    calibration_variant: str = "aci"

    def __post_init__(self):
        put = lambda name, value: object.__setattr__(self, name, value)  # frozen: canonical values
        put("laps", validate.integer(self.laps, "laps", min=1))
        for name in ("replan_period", "lap_timeout", "record_rate"):
            put(name, validate.number(getattr(self, name), name, positive=True))
        put("physical", validate.boolean(self.physical, "physical"))
        if self.noise is not None and not isinstance(self.noise, OdometryNoise):
            validate.fail("noise", "an OdometryNoise or None", self.noise)
        if not isinstance(self.vehicle, (str, os.PathLike)):
            validate.fail("vehicle", "a vehicle name or a path", self.vehicle)
        put("realtime", validate.boolean(self.realtime, "realtime"))
        if self.latency_s is not None:
            put("latency_s", validate.number(self.latency_s, "latency_s", nonneg=True))
            if not self.realtime:
                validate.fail("latency_s", "None unless realtime is true", self.latency_s)
        put("replan_from", validate.one_of(self.replan_from, "replan_from", REPLAN_FROM))
        if self.disturbance is not None:
            put("disturbance", load_disturbance(self.disturbance))
        put("calibration", validate.one_of(self.calibration, "calibration", CALIBRATIONS))
        alpha = validate.number(self.calibration_alpha, "calibration_alpha")
        if not 0.0 < alpha < 1.0:
            validate.fail("calibration_alpha", "in (0, 1)", self.calibration_alpha)
        put("calibration_alpha", alpha)
        if self.calibration_gamma is not None:
            put("calibration_gamma", validate.number(self.calibration_gamma, "calibration_gamma", positive=True))
        put("calibration_variant", validate.one_of(self.calibration_variant, "calibration_variant", ("aci", "pid")))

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
class LapMetrics:
    """One lap. Times in s, speeds in m/s, distances in m, latencies in ms.

    ``stalls``: plans that fell back to the previous trajectory (infeasible or unplannable; equal
    to ``infeasible_plans``); ``clean``: completed without a stall and without a collision;
    ``late_plans``: (real time, measured latency) plans that took longer than the latency they
    were predicted for; ``segments``: the executed plan segments (module doc), each a dict
    ``plan, t_start, t_end, samples, d_flown, d_hat, jump_pos_m, jump_vel_m_s, T, start (3, 3),
    waypoints (P, 3)``; ``coverage_in_flight``: share of segments with ``d_flown <= d_hat``
    (``None`` without a risk estimator or without segments). A plan belongs to the lap in which
    it takes over (or stalls). ``warm_start_wins``: how often each warm-start candidate
    (:attr:`torch_mppi.planner.PlanResult.warm_start`) won; ``recovery_entered`` /
    ``recovery_rescued``: per recovery stage, how often a plan entered it / was made feasible by
    it (:attr:`~torch_mppi.planner.PlanResult.recovery_tried`, ``.recovery``).
    ``adaptive_offset_m``: (``calibration="adaptive"`` with a risk estimator) the offset [m]
    after each of the lap's segments' updates, in order (one per segment); ``None`` otherwise.
    """

    lap: int
    completed: bool
    lap_time_s: float
    collisions: int
    mean_speed: float
    max_speed: float
    min_clearance_m: float
    infeasible_plans: int
    plans: int
    planner_latency_ms: dict
    events: list = field(default_factory=list)
    stalls: int = 0
    clean: bool = False
    late_plans: int = 0
    coverage_in_flight: float | None = None
    segments: list = field(default_factory=list)
    warm_start_wins: dict = field(default_factory=dict)
    recovery_entered: dict = field(default_factory=dict)
    recovery_rescued: dict = field(default_factory=dict)
    adaptive_offset_m: list | None = None


def _add_counts(laps, attr: str) -> dict:
    out: dict = {}
    for lap in laps:
        for k, v in getattr(lap, attr).items():
            out[k] = out.get(k, 0) + v
    return out


@dataclass
class ClosedLoopResult:
    """Everything one closed-loop run produced.

    ``series`` holds the time series at ``record_rate``: ``t (M,)``, true ``pos, vel (M, 3)``,
    commanded ``cmd_pos, cmd_vel (M, 3)``, ``clearance (M,)`` (signed, of the collision sphere, as
    :attr:`sim.fly.Recording.distance`), ``goal (M,)`` the goal being flown to, ``progress (M,)``
    lap progress in [0, 1], ``lap (M,)`` lap index. ``events`` are all collision events (with
    their final ``depth``); ``latencies_ms`` every plan's wall time; ``plans`` how many were
    made; ``config`` the loop's settings; ``calibration`` (adaptive calibration with a risk
    estimator) the final :meth:`risk_models.AdaptiveConformal.state`, else ``None``.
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

    @property
    def segments(self) -> list[dict]:
        """Every lap's executed plan segments, in time order."""
        return [s for l in self.laps for s in l.segments]

    @property
    def coverage_in_flight(self) -> float | None:
        """Share of all segments whose flown Hausdorff distance is within the bound."""
        return _coverage(self.segments)

    @property
    def laps_completed(self) -> int:
        return sum(l.completed for l in self.laps)

    @property
    def collisions(self) -> int:
        return len(self.events)

    def summary(self) -> dict:
        """Aggregate metrics (the ``results.json`` row of one planner)."""
        done = [l for l in self.laps if l.completed]
        clean = [l for l in self.laps if l.clean]
        speed = np.linalg.norm(self.series["vel"], axis=-1) if len(self.series["t"]) else np.zeros(0)
        return {
            "laps_flown": len(self.laps),
            "laps_completed": self.laps_completed,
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
            "max_penetration_m": max((float(e.depth) for e in self.events), default=0.0),
            "late_plans": sum(l.late_plans for l in self.laps),
            "warm_start_wins": _add_counts(self.laps, "warm_start_wins"),
            "recovery_entered": _add_counts(self.laps, "recovery_entered"),
            "recovery_rescued": _add_counts(self.laps, "recovery_rescued"),
            "loop": self.config.describe() if self.config is not None else None,
            "calibration": self.calibration,
            "laps": [asdict(l) for l in self.laps],
        }


def _coverage(segments: list[dict]) -> float | None:
    """Share of ``segments`` with a bound whose ``d_flown <= d_hat`` (``None``: no bound)."""
    bounded = [s for s in segments if s["d_hat"] is not None]
    return sum(s["d_flown"] <= s["d_hat"] for s in bounded) / len(bounded) if bounded else None


def latency_stats(ms: list[float]) -> dict:
    if not ms:
        return {"median": None, "p95": None, "max": None}
    s = sorted(ms)
    return {"median": statistics.median(s), "p95": s[min(len(s) - 1, int(math.ceil(0.95 * len(s))) - 1)], "max": s[-1]}


def lap_progress(points: np.ndarray, course: Course, goal_index: np.ndarray) -> np.ndarray:
    """Lap progress in [0, 1] of ``points (M, 3)`` heading for goal ``goal_index (M,)``: arc
    length along the lap polyline start -> goal_0 -> ... -> goal_{G-1}, of the point's
    projection onto the leg it is flying, divided by the lap length (x-y plane)."""
    nodes = np.vstack([np.asarray(course.start.position)[None], np.asarray(course.goals)])[:, :2]
    legs = np.diff(nodes, axis=0)
    length = np.linalg.norm(legs, axis=1)
    cum = np.r_[0.0, np.cumsum(length)]
    a, d = nodes[goal_index], legs[goal_index]
    L = np.maximum(length[goal_index], 1e-9)
    s = np.clip(((points[:, :2] - a) * d).sum(-1) / L, 0.0, L)
    return (cum[goal_index] + s) / max(cum[-1], 1e-9)


# ---------------------------------------------------------------------------- one lap
@dataclass
class _Lap:
    """The lap being flown: what it accumulates until it closes.

    ``t0`` is its start on the run's clock; ``goal`` the index of the goal it flies to;
    ``latencies_ms`` its plans' wall times; ``chunks`` its recorded samples (column ->
    pieces); ``events`` its collision events; ``segments`` its executed plan segments.
    """

    index: int
    t0: float
    goal: int = 0
    latencies_ms: list = field(default_factory=list)
    infeasible: int = 0
    chunks: dict = field(default_factory=lambda: {k: [] for k in _SERIES_KEYS})
    events: list = field(default_factory=list)
    stalls: int = 0
    late: int = 0
    segments: list = field(default_factory=list)
    event_refs: list = field(default_factory=list)
    warm_starts: dict = field(default_factory=dict)
    entered: dict = field(default_factory=dict)
    rescued: dict = field(default_factory=dict)
    offsets: list | None = None  # adaptive calibration: the offset after each segment's update

    def count_plan(self, result) -> None:
        """Warm-start and recovery counts of one plan (a PlanResult, or None: unplannable)."""
        if result is None:
            return
        self.warm_starts[result.warm_start] = self.warm_starts.get(result.warm_start, 0) + 1
        for s in result.recovery_tried:
            self.entered[s] = self.entered.get(s, 0) + 1
        if result.recovery is not None:
            self.rescued[result.recovery] = self.rescued.get(result.recovery, 0) + 1

    def add_samples(self, columns: dict[str, np.ndarray], lo: int, hi: int) -> None:
        """Samples ``lo:hi`` of one period's ``columns`` belong to this lap."""
        if hi > lo:
            for k in _SERIES_KEYS:
                self.chunks[k].append(columns[k][lo:hi])

    def metrics(self, t_end: float, completed: bool) -> LapMetrics:
        """The finished lap's metrics (speeds and clearance from its recorded samples)."""
        if self.chunks["vel"]:
            speed = np.linalg.norm(np.concatenate(self.chunks["vel"]), axis=-1)
            mean_speed, max_speed = float(speed.mean()), float(speed.max())
            min_clearance = float(np.concatenate(self.chunks["clearance"]).min())
        else:  # no sample recorded (cannot happen with lap_timeout >= one record period)
            mean_speed, max_speed, min_clearance = 0.0, 0.0, float("inf")
        return LapMetrics(
            lap=self.index,
            completed=completed,
            lap_time_s=float(t_end - self.t0),
            collisions=len(self.events),
            mean_speed=mean_speed,
            max_speed=max_speed,
            min_clearance_m=min_clearance,
            infeasible_plans=self.infeasible,
            plans=len(self.latencies_ms),
            planner_latency_ms=latency_stats(self.latencies_ms),
            events=[asdict(e) for e in self.events],
            stalls=self.stalls,
            clean=bool(completed and self.stalls == 0 and not self.events),
            late_plans=self.late,
            coverage_in_flight=_coverage(self.segments),
            segments=list(self.segments),
            warm_start_wins=dict(self.warm_starts),
            recovery_entered=dict(self.entered),
            recovery_rescued=dict(self.rescued),
            adaptive_offset_m=None if self.offsets is None else list(self.offsets),
        )


@dataclass
class _Segment:
    """The open executed segment of plan ``plan``: from ``t0``; commanded / flown points so far."""

    plan: int
    t0: float
    info: dict
    cmd: list = field(default_factory=list)
    pos: list = field(default_factory=list)

    def add(self, cmd: np.ndarray, pos: np.ndarray) -> None:
        """Points ``(n, 3)`` in time order."""
        if len(cmd):
            self.cmd.append(np.asarray(cmd, dtype=float).reshape(-1, 3))
            self.pos.append(np.asarray(pos, dtype=float).reshape(-1, 3))

    def record(self, t_end: float, end=None) -> dict:
        """The segment's record, ending at ``t_end`` with the exact commanded / flown ``end``
        points if given (the segment itself is not changed)."""
        cmd, pos = self.cmd, self.pos
        if end is not None:
            cmd = cmd + [np.asarray(end[0], dtype=float).reshape(-1, 3)]
            pos = pos + [np.asarray(end[1], dtype=float).reshape(-1, 3)]
        cmd, pos = np.concatenate(cmd), np.concatenate(pos)
        d = float(polyline_hausdorff(cmd[None], pos[None])[0])
        return {
            "plan": self.plan,
            "t_start": self.t0,
            "t_end": float(t_end),
            "samples": len(cmd),
            "d_flown": d,
            **self.info,
        }


def _steps(seconds: float, dt: float) -> int:
    """``seconds`` in whole control periods ``dt``, rounded up (a plan cannot take over before
    it exists; 1e-9 s tolerance)."""
    return max(0, int(math.ceil(seconds / dt - 1e-9)))


def _plan_or_none(planner: MPPIPlanner, p0, v0, a0, goal, warm, seed: int) -> PlanResult | None:
    """One plan from the commanded state, or ``None`` when that state cannot be planned from.

    "Unplannable" is exactly the planner's documented rejection of the start state
    (:class:`~torch_mppi.planner.StartStateError`: ``p0`` inside an obstacle or outside the flight
    volume); every other planner error propagates instead of being read as an infeasible plan.
    """
    try:
        return planner.plan(p0, v0, a0, goal, warm_start=warm, seed=seed)
    except StartStateError:
        return None


class _Flight:
    """State of one closed-loop run and its steps (see :func:`run_closed_loop`)."""

    def __init__(
        self,
        course: Course,
        planner: MPPIPlanner,
        config: ClosedLoopConfig,
        seed: int,
        on_lap: Callable[[LapMetrics], None] | None,
    ):
        self.course, self.planner, self.config, self.seed, self.on_lap = course, planner, config, seed, on_lap
        self.sim = QuadrotorBatch(
            1,
            vehicle=config.vehicle,
            noise=config.noise,
            seed=seed,
            world=course.world,
            physical=config.physical,
            record_rate=config.record_rate,
            disturbance=config.disturbance,
        )
        dt = self.sim.dt
        if abs(round(config.replan_period / dt) * dt - config.replan_period) > 1e-9:
            validate.fail("replan_period", f"a multiple of the control period {dt:g} s", config.replan_period)
        self.goals = torch.tensor(np.array(course.goals, dtype=float), dtype=planner.dtype)
        self.goals_np = np.asarray(course.goals, dtype=float)
        self.goal_r2 = float(course.goal_radius) ** 2
        self.start = np.asarray(course.start.position, dtype=float)[None]
        self.yaw = np.array([float(course.start.yaw)])
        self.done: list[_Lap] = []
        self.laps: list[LapMetrics] = []
        self.pending: list[tuple[int, int, float]] = []  # recorded events not yet given to a lap
        # collision events are referred to as (epoch, index into the simulator's event list of
        # that epoch, clock offset) and read when needed: the simulator keeps deepening an ongoing
        # contact's event; a reset starts a new epoch (its final list is kept)
        self.epoch_events: list[list[CollisionEvent]] = []
        self.segment: _Segment | None = None  # the executed plan segment being flown
        self.has_bound = planner.risk is not None
        self.period_steps = int(round(config.replan_period / self.sim.dt))
        self.flown_steps = 0  # control steps flown by the current plan() (latency)
        self.latency_estimate = 0  # steps: the latency the next measured-latency plan is predicted for
        self.offset = 0.0  # simulated time of the last reset: laps are flown back to back, one clock
        self.active: PlanResult | None = None  # the trajectory being flown
        self.active_t0 = 0.0
        self.fresh_goal = True  # the next plan is the first toward its goal
        self.plan_index = 0
        self.sim.reset(self.start, self.yaw)
        self.adaptive = None  # AdaptiveConformal wrapping the planner's estimator (adaptive calibration)
        self._counted: _Segment | None = None  # the open segment whose update was made early
        self._restore: list[tuple[object, str, object]] = []  # (object, attribute, original value)
        if config.calibration == "adaptive" and self.has_bound:
            self._wrap_estimator()
        self.lap = self._new_lap(0, 0.0)

    def _new_lap(self, index: int, t0: float) -> _Lap:
        return _Lap(index, t0, offsets=[] if self.adaptive is not None else None)

    # ------------------------------------------------------------------ adaptive calibration
    def _wrap_estimator(self) -> None:
        """Wrap ``planner.risk`` (and the risk cost term's estimator, the same object) in an
        :class:`~risk_models.AdaptiveConformal` for this run; :meth:`release` undoes it."""
        from risk_models.adaptive import AdaptiveConformal
        from torch_mppi.costs import RiskCost

        planner, c = self.planner, self.config
        self.adaptive = AdaptiveConformal(
            planner.risk, alpha=c.calibration_alpha, gamma=c.calibration_gamma, variant=c.calibration_variant
        )
        targets = [(planner, "risk")] + [(t, "estimator") for t in planner.terms if isinstance(t, RiskCost)]
        if planner.stop_bound is not None and any(isinstance(t, RiskCost) for t in planner.terms):
            targets.append((planner, "stop_bound"))  # the hover bound follows the offset
        self._restore = [(obj, name, getattr(obj, name)) for obj, name in targets]
        for obj, name, _ in self._restore:
            if name != "stop_bound":
                setattr(obj, name, self.adaptive)

    def _recalibrate(self, record: dict, counted: bool = False) -> None:
        """One adaptive update from an executed segment's ``d_flown`` and ``d_hat`` (the bound
        its plan was made with; ``counted``: already made by :meth:`_recalibrate_early`); every
        later plan uses the new offset."""
        a = self.adaptive
        if a is None or record["d_hat"] is None:
            return
        if not counted:
            self._update(record)
        self.lap.offsets.append(float(a.offset))

    def _update(self, record: dict) -> None:
        a = self.adaptive
        if a.gamma is not None or record["d_hat"] > 0:  # a zero first bound cannot set the default gamma
            a.update(record["d_flown"], record["d_hat"])
            if any(name == "stop_bound" for _, name, _ in self._restore):
                self.planner.stop_bound = self.planner.hover_bound()

    def _recalibrate_early(self, lead: int):
        """(adaptive, nothing flown while planning) Update from the open segment as it ends if
        the plan about to be made takes over now (module doc); returns what undoes it, or None."""
        c, seg, now = self.config, self.segment, self.now
        if (
            self.adaptive is None
            or lead
            or (c.realtime and c.latency_s is None)
            or seg is None
            or seg.info["d_hat"] is None
            or now - seg.t0 <= 1e-9
        ):
            return None
        undo = (copy.copy(self.adaptive), self.planner.stop_bound)
        self._update(seg.record(now, (self.sim.reference.pos[0], self.sim.state.pos[0])))
        self._counted = seg
        return undo

    def _undo_early(self, undo) -> None:
        """The plan was not sent: the segment goes on, its early update is undone."""
        if undo is not None:
            vars(self.adaptive).update(vars(undo[0]))
            self.planner.stop_bound = undo[1]
            self._counted = None

    def release(self) -> None:
        """Give the planner its own estimator (and stop bound) back."""
        for obj, name, value in reversed(self._restore):
            setattr(obj, name, value)
        self._restore = []

    @property
    def now(self) -> float:
        return self.offset + self.sim.time

    @property
    def finished(self) -> bool:
        return len(self.laps) >= self.config.laps

    # ------------------------------------------------------------------ steps
    def lap_failed(self) -> bool:
        """The lap ran past ``lap_timeout`` or the vehicle diverged."""
        return self.now - self.lap.t0 >= self.config.lap_timeout or bool(self.sim.diverged[0])

    def restart(self) -> None:
        """Close the failed lap and put the vehicle back at the start."""
        now = self.now
        end = (self.sim.reference.pos[0], self.sim.state.pos[0])
        self.close_lap(now, completed=False, end=end)
        self.offset, self.active, self.fresh_goal = now, None, True
        self.epoch_events.append(list(self.sim.events))  # final depths of the ending epoch
        self.sim.reset(self.start, self.yaw)

    def plan(self) -> None:
        """Plan from the commanded (or measured) state toward the current goal; send the plan if
        feasible, else keep flying the previous trajectory (its second segment stops at r2).

        In real time the vehicle first flies the current plan for the latency and the plan is
        made from the state predicted for its takeover (module doc); the paused loop is the
        latency-0 case. ``flown_steps`` says how long this call flew."""
        planner, goals, lap, now, dt = self.planner, self.goals, self.lap, self.now, self.sim.dt
        lead = self._lead_steps()
        key = (lap.index, lap.goal)
        goal = goals[lap.goal]
        measured = self.sim.measurement if self.config.replan_from == "measured" else None
        ref_then = self.sim.reference if measured is not None and lead else None
        if self.fresh_goal or self.active is None:
            G, P = len(goals), planner.config.P
            warm = torch.stack([goals[(lap.goal + k) % G] for k in range(P)])  # along the next lap goals
        else:
            warm = self.active.shifted(now + lead * dt - self.active_t0)
        self.flown_steps = 0
        undo = self._recalibrate_early(lead)
        if lead:  # the current plan is flown while the planner runs
            self.fly(lead)
            if self.finished:
                return
        p0, v0, a0 = (torch.as_tensor(x, dtype=planner.dtype) for x in self._start_state(measured, ref_then))
        t0 = time.perf_counter()
        result = _plan_or_none(planner, p0, v0, a0, goal, warm, self.seed * 100003 + self.plan_index)
        wall_s = time.perf_counter() - t0
        # the bound the plan was made with (before any update while a late plan is finished)
        d_hat = (
            self._bound(result, torch.stack([result.p0, result.v0, result.a0]))
            if result is not None and result.feasible
            else None
        )
        lap = self.lap  # the lap in which the plan takes over
        lap.latencies_ms.append(wall_s * 1e3)
        index = self.plan_index
        self.plan_index += 1
        if self.config.realtime and self.config.latency_s is None:  # measured latency
            need = _steps(wall_s, dt)
            self.latency_estimate = need
            if need > lead:  # late: it takes over when it is finished
                lap.late += 1
                self.fly(need - lead)
                if self.finished:
                    return
                lap = self.lap
        lap.count_plan(result)
        if result is not None and result.feasible:
            self._take_over(result, index, d_hat)
            if (self.lap.index, self.lap.goal) == key:
                self.fresh_goal = False
        else:
            self._undo_early(undo)
            lap.infeasible += 1
            lap.stalls += 1

    def _lead_steps(self) -> int:
        """Control steps the current plan is flown before a new plan can take over."""
        c = self.config
        if not c.realtime:
            return 0
        return _steps(c.latency_s, self.sim.dt) if c.latency_s is not None else self.latency_estimate

    def _start_state(self, measured, ref_then) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p0, v0, a0) of the next plan at the takeover time (now): the commanded reference, or
        the ``measured`` state (taken when planning started, carried forward by the reference's
        change since then, ``ref_then``) with the reference acceleration."""
        ref = self.sim.reference
        if measured is None:
            return ref.pos[0], ref.vel[0], ref.acc[0]
        p, v = measured.pos[0], measured.vel[0]
        if ref_then is not None:
            p, v = p + (ref.pos[0] - ref_then.pos[0]), v + (ref.vel[0] - ref_then.vel[0])
        return p, v, ref.acc[0]

    def _take_over(self, result: PlanResult, index: int, d_hat: float | None) -> None:
        """Command ``result`` from now: the open segment ends, the plan's segment starts
        (``d_hat``: the bound the plan was made with, :meth:`_bound`)."""
        now, sim = self.now, self.sim
        start = torch.stack([result.p0, result.v0, result.a0])
        before, state = sim.reference, sim.state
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
        }
        self.segment = _Segment(index, now, info)
        self.segment.add(after.pos, state.pos)

    def _bound(self, result: PlanResult, start) -> float | None:
        """``d_hat`` the planner's risk estimator gives the plan's full-horizon trajectory."""
        if not self.has_bound:
            return None
        with torch.inference_mode():
            batch = self.planner.trajectories(result.waypoints.unsqueeze(0), start)
            return float(self.planner.risk(batch).reshape(-1)[0])

    def _close_segment(self, t_end: float, end=None) -> None:
        """The open segment ends at ``t_end`` (with the exact commanded / flown ``end`` points,
        if given) and goes to the current lap; a segment of zero duration is dropped."""
        seg, self.segment = self.segment, None
        if seg is None:
            return
        if t_end - seg.t0 > 1e-9:
            record = seg.record(t_end, end)
            self.lap.segments.append(record)
            self._recalibrate(record, counted=seg is self._counted)
        self._counted = None

    def fly(self, steps: int) -> None:
        """Fly ``steps`` control periods and walk the goals along them."""
        self.flown_steps += steps
        self.advance_goals(self.fly_period(steps * self.sim.dt))

    def fly_period(self, duration: float | None = None) -> Recording:
        """Fly one replanning period (or ``duration`` [s]); its collision events wait for their lap."""
        offset, epoch, n0 = self.offset, len(self.epoch_events), len(self.sim.events)
        rec = self.sim.advance(self.config.replan_period if duration is None else duration)
        self.pending.extend((epoch, i, offset) for i in range(n0, len(self.sim.events)))
        return rec

    def rest_of_period(self) -> int:
        """Control steps to fly after a plan() until the next replan (0 when its latency used
        the period up: the next replan starts when this one has finished)."""
        return max(self.period_steps - self.flown_steps, 0)

    def _event(self, ref: tuple[int, int, float]) -> CollisionEvent:
        """The event ``ref`` as it stands now, on the run's clock."""
        epoch, i, offset = ref
        events = self.epoch_events[epoch] if epoch < len(self.epoch_events) else self.sim.events
        e = events[i]
        return replace(e, time=e.time + offset)

    def advance_goals(self, rec: Recording) -> None:
        """Walk the period's samples: a sample within ``goal_radius`` of the goal moves on to the
        next one; reaching the last closes the lap (and the run's last lap ends the run: samples
        after it are not kept)."""
        t = rec.t + self.offset
        n = len(t)
        columns = {
            "t": t,
            "pos": rec.pos[0],
            "vel": rec.vel[0],
            "cmd_pos": rec.commanded_pos[0],
            "cmd_vel": rec.commanded_vel[0],
            "clearance": rec.distance[0],
            "goal": np.empty(n, int),
            "lap": np.empty(n, int),
        }
        first = 0  # first sample of the current lap in this period
        for k in range(n):
            lap = self.lap
            columns["goal"][k], columns["lap"][k] = lap.goal, lap.index
            if float(((rec.pos[0, k] - self.goals_np[lap.goal]) ** 2).sum()) <= self.goal_r2:
                lap.goal, self.fresh_goal = lap.goal + 1, True
                if lap.goal == len(self.goals_np):
                    lap.add_samples(columns, first, k + 1)
                    self._segment_samples(columns, first, k + 1)
                    first = k + 1
                    segment = self.segment
                    self.close_lap(float(t[k]), completed=True)
                    if self.finished:
                        return
                    if segment is not None:  # the plan flies on into the next lap: a new segment
                        self.segment = _Segment(segment.plan, float(t[k]), segment.info)
                        self.segment.add(columns["cmd_pos"][k], columns["pos"][k])
        self.lap.add_samples(columns, first, n)
        self._segment_samples(columns, first, n)

    def _segment_samples(self, columns: dict[str, np.ndarray], lo: int, hi: int) -> None:
        if self.segment is not None and hi > lo:
            self.segment.add(columns["cmd_pos"][lo:hi], columns["pos"][lo:hi])

    def close_lap(self, t_end: float, completed: bool, end=None) -> None:
        """The lap ends at ``t_end``: its open plan segment ends (at the exact ``end`` points if
        given), it takes its collision events, its metrics are made and reported (``on_lap``),
        and the next lap starts."""
        self._close_segment(t_end, end)
        lap = self.lap
        n = sum(1 for r in self.pending if self._event(r).time <= t_end + 1e-9)  # laps partition one clock
        lap.event_refs, self.pending = self.pending[:n], self.pending[n:]
        lap.events = [self._event(r) for r in lap.event_refs]
        metrics = lap.metrics(t_end, completed)
        self.done.append(lap)
        self.laps.append(metrics)
        self.lap = self._new_lap(lap.index + 1, t_end)
        if self.on_lap is not None:
            self.on_lap(metrics)

    def result(self) -> ClosedLoopResult:
        for lap, metrics in zip(self.done, self.laps):  # final depths of contacts that went on
            lap.events = [self._event(r) for r in lap.event_refs]
            metrics.events = [asdict(e) for e in lap.events]
        series = {k: np.concatenate([c for lap in self.done for c in lap.chunks[k]]) for k in _SERIES_KEYS}
        series["progress"] = lap_progress(series["pos"], self.course, series["goal"])
        return ClosedLoopResult(
            course=self.course.name,
            seed=self.seed,
            laps=self.laps,
            series=series,
            events=[e for lap in self.done for e in lap.events],
            latencies_ms=[ms for lap in self.done for ms in lap.latencies_ms],
            infeasible_plans=sum(l.infeasible_plans for l in self.laps),
            config=self.config,
            calibration=None if self.adaptive is None else self.adaptive.state(),
        )


def run_closed_loop(
    course: Course,
    planner: MPPIPlanner,
    config: ClosedLoopConfig | None = None,
    seed: int = 0,
    on_lap: Callable[[LapMetrics], None] | None = None,
) -> ClosedLoopResult:
    """Fly ``config.laps`` laps of ``course`` with ``planner`` in the loop.

    Args:
        course: from :func:`sim.courses.load`; its world should be the planner's world.
        planner: an :class:`~torch_mppi.planner.MPPIPlanner` (risk-aware or not).
        config: :class:`ClosedLoopConfig`.
        seed: seeds the odometry noise; plan ``i`` uses planner seed ``seed * 100003 + i``, so a
            run is reproducible and two planners flown with the same seed see the same noise.
        on_lap: called with each lap's :class:`LapMetrics` as soon as the lap ends (before the
            next plan), e.g. for progress bars.
    """
    config = ClosedLoopConfig() if config is None else config
    if not isinstance(course, Course):
        validate.fail("course", "a sim.courses.Course", type(course).__name__)
    if not isinstance(planner, MPPIPlanner):
        validate.fail("planner", "an MPPIPlanner", type(planner).__name__)
    if not isinstance(config, ClosedLoopConfig):
        validate.fail("config", "a ClosedLoopConfig or None", type(config).__name__)
    seed = validate.integer(seed, "seed")
    if on_lap is not None and not callable(on_lap):
        validate.fail("on_lap", "callable or None", on_lap)
    flight = _Flight(course, planner, config, seed, on_lap)
    try:
        while not flight.finished:
            if flight.lap_failed():
                flight.restart()
                continue
            flight.plan()
            rest = flight.rest_of_period()
            if rest and not flight.finished:
                flight.fly(rest)
        return flight.result()
    finally:
        flight.release()
