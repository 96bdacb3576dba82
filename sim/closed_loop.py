"""Receding-horizon closed loop: planner <-> simulator, laps, collisions, metrics.

As in the paper (Sec. V): every ``replan_period`` of simulated time the planner is called from
the **commanded** reference state (p, v, a) at that instant toward the current lap goal, and the
new trajectory replaces the old one. Simulated time pauses while planning; the planner's wall
latency is recorded. Goals advance when the vehicle comes within the course's ``goal_radius``;
a lap ends when the last goal (the start, closing the loop) is reached.

Warm start: the first plan of every goal starts from waypoints along the next lap goals (the
paper's choice); later plans start from the previous solution shifted by the time flown since
it was made (:meth:`torch_mppi.planner.PlanResult.shifted`). Without a sensible warm start MPPI
can route a plan straight through a thin obstacle right after the goal switches.

Safety under failure (Sec. IV-D): a plan flagged infeasible (or a start state the planner
rejects) is not sent; the vehicle keeps flying the previous trajectory, whose second segment
stops at r2. These events are counted.

Collisions: the course's obstacles are ghosts by default (contacts are detected, the vehicle is
not stopped), so a lap goes on and every collision *event* -- entering contact of the vehicle's
collision sphere with an obstacle or the flight-volume boundary, with time, position and
obstacle name -- is counted, as the paper counts red dots. ``physical=True`` makes contacts
real. Clearance is the exact signed distance of the collision sphere, as the simulator records
it (:attr:`sim.fly.Recording.distance`); ``min_clearance_m`` (per lap and per run) is the minimum
of that record.

A lap that exceeds ``lap_timeout`` is reported as not completed, and the vehicle is reset to the
start for the next lap.

One loop of named steps over the lap being flown (:class:`_Lap`): plan, fly one replanning
period, advance the goals along the recorded samples (which closes a lap when its last goal is
reached), and close a timed-out or diverged lap. A lap's :class:`LapMetrics` is made, complete,
when it closes, and ``on_lap`` is called with it right then, before the next plan.
"""
from __future__ import annotations

import math
import os
import statistics
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from torch_mppi import validate
from torch_mppi.planner import MPPIPlanner, PlanResult

from .courses import Course
from .fly import CollisionEvent, QuadrotorBatch, Recording
from .sensors import OdometryNoise

__all__ = ["ClosedLoopConfig", "LapMetrics", "ClosedLoopResult", "run_closed_loop", "lap_progress"]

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
    """

    laps: int = 1
    replan_period: float = 1.0
    lap_timeout: float = 60.0
    physical: bool = False
    noise: OdometryNoise | None = field(default_factory=OdometryNoise)
    vehicle: str = "crazyflie2"
    record_rate: float = 50.0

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


@dataclass
class LapMetrics:
    """One lap. Times in s, speeds in m/s, distances in m, latencies in ms."""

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


@dataclass
class ClosedLoopResult:
    """Everything one closed-loop run produced.

    ``series`` holds the time series at ``record_rate``: ``t (M,)``, true ``pos, vel (M, 3)``,
    commanded ``cmd_pos, cmd_vel (M, 3)``, ``clearance (M,)`` (signed, of the collision sphere, as
    :attr:`sim.fly.Recording.distance`), ``goal (M,)`` the goal being flown to, ``progress (M,)``
    lap progress in [0, 1], ``lap (M,)`` lap index. ``events`` are all collision events;
    ``latencies_ms`` every plan's wall time; ``plans`` how many were made.
    """

    course: str
    seed: int
    laps: list[LapMetrics]
    series: dict[str, np.ndarray]
    events: list[CollisionEvent]
    latencies_ms: list[float]
    infeasible_plans: int

    @property
    def laps_completed(self) -> int:
        return sum(l.completed for l in self.laps)

    @property
    def collisions(self) -> int:
        return len(self.events)

    def summary(self) -> dict:
        """Aggregate metrics (the ``results.json`` row of one planner)."""
        done = [l for l in self.laps if l.completed]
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
            "laps": [asdict(l) for l in self.laps],
        }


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
    pieces); ``events`` its collision events.
    """

    index: int
    t0: float
    goal: int = 0
    latencies_ms: list = field(default_factory=list)
    infeasible: int = 0
    chunks: dict = field(default_factory=lambda: {k: [] for k in _SERIES_KEYS})
    events: list = field(default_factory=list)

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
        return LapMetrics(lap=self.index, completed=completed, lap_time_s=float(t_end - self.t0),
                          collisions=len(self.events), mean_speed=mean_speed, max_speed=max_speed,
                          min_clearance_m=min_clearance, infeasible_plans=self.infeasible,
                          plans=len(self.latencies_ms), planner_latency_ms=latency_stats(self.latencies_ms),
                          events=[asdict(e) for e in self.events])


def _plan_or_none(planner: MPPIPlanner, p0, v0, a0, goal, warm, seed: int) -> PlanResult | None:
    """One plan from the commanded state, or ``None`` when that state cannot be planned from.

    The one place that decides "unplannable": the commanded position lies inside an obstacle or
    outside the flight volume (the planner refuses such a ``p0``; its check, repeated here
    first so that every other planner error propagates instead of being read as unplannable).
    """
    if float(planner.world.signed_distance(p0.double())) < 0:
        return None
    return planner.plan(p0, v0, a0, goal, warm_start=warm, seed=seed)


class _Flight:
    """State of one closed-loop run and its steps (see :func:`run_closed_loop`)."""

    def __init__(self, course: Course, planner: MPPIPlanner, config: ClosedLoopConfig, seed: int,
                 on_lap: Callable[[LapMetrics], None] | None):
        self.course, self.planner, self.config, self.seed, self.on_lap = course, planner, config, seed, on_lap
        self.sim = QuadrotorBatch(1, vehicle=config.vehicle, noise=config.noise, seed=seed, world=course.world,
                                  physical=config.physical, record_rate=config.record_rate)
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
        self.pending: list[CollisionEvent] = []  # recorded, not yet given to a lap
        self.offset = 0.0  # simulated time of the last reset: laps are flown back to back, one clock
        self.active: PlanResult | None = None  # the trajectory being flown
        self.active_t0 = 0.0
        self.fresh_goal = True  # the next plan is the first toward its goal
        self.plan_index = 0
        self.lap = _Lap(0, 0.0)
        self.sim.reset(self.start, self.yaw)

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
        self.close_lap(now, completed=False)
        self.offset, self.active, self.fresh_goal = now, None, True
        self.sim.reset(self.start, self.yaw)

    def plan(self) -> None:
        """Plan from the commanded state toward the current goal; send the plan if feasible,
        else keep flying the previous trajectory (its second segment stops at r2)."""
        planner, goals, lap, now = self.planner, self.goals, self.lap, self.now
        ref = self.sim.reference
        p0, v0, a0 = (torch.as_tensor(x[0], dtype=planner.dtype) for x in (ref.pos, ref.vel, ref.acc))
        if self.fresh_goal or self.active is None:
            G, P = len(goals), planner.config.P
            warm = torch.stack([goals[(lap.goal + k) % G] for k in range(P)])  # along the next lap goals
        else:
            warm = self.active.shifted(now - self.active_t0)
        t0 = time.perf_counter()
        result = _plan_or_none(planner, p0, v0, a0, goals[lap.goal], warm, self.seed * 100003 + self.plan_index)
        lap.latencies_ms.append((time.perf_counter() - t0) * 1e3)
        self.plan_index += 1
        if result is not None and result.feasible:
            self.sim.set_reference(result.coefficients.double().numpy()[None], result.T)
            self.active, self.active_t0, self.fresh_goal = result, now, False
        else:
            lap.infeasible += 1

    def fly_period(self) -> Recording:
        """Fly one replanning period; its collision events wait for their lap."""
        offset = self.offset
        rec = self.sim.advance(self.config.replan_period)
        self.pending.extend(CollisionEvent(0, e.time + offset, e.position, e.obstacle) for e in rec.events)
        return rec

    def advance_goals(self, rec: Recording) -> None:
        """Walk the period's samples: a sample within ``goal_radius`` of the goal moves on to the
        next one; reaching the last closes the lap (and the run's last lap ends the run: samples
        after it are not kept)."""
        t = rec.t + self.offset
        n = len(t)
        columns = {"t": t, "pos": rec.pos[0], "vel": rec.vel[0], "cmd_pos": rec.commanded_pos[0],
                   "cmd_vel": rec.commanded_vel[0], "clearance": rec.distance[0],
                   "goal": np.empty(n, int), "lap": np.empty(n, int)}
        first = 0  # first sample of the current lap in this period
        for k in range(n):
            lap = self.lap
            columns["goal"][k], columns["lap"][k] = lap.goal, lap.index
            if float(((rec.pos[0, k] - self.goals_np[lap.goal]) ** 2).sum()) <= self.goal_r2:
                lap.goal, self.fresh_goal = lap.goal + 1, True
                if lap.goal == len(self.goals_np):
                    lap.add_samples(columns, first, k + 1)
                    first = k + 1
                    self.close_lap(float(t[k]), completed=True)
                    if self.finished:
                        return
        self.lap.add_samples(columns, first, n)

    def close_lap(self, t_end: float, completed: bool) -> None:
        """The lap ends at ``t_end``: it takes its collision events, its metrics are made and
        reported (``on_lap``), and the next lap starts."""
        lap = self.lap
        mine = [e for e in self.pending if e.time <= t_end + 1e-9]  # laps partition one clock
        lap.events, self.pending = mine, self.pending[len(mine):]
        metrics = lap.metrics(t_end, completed)
        self.done.append(lap)
        self.laps.append(metrics)
        self.lap = _Lap(lap.index + 1, t_end)
        if self.on_lap is not None:
            self.on_lap(metrics)

    def result(self) -> ClosedLoopResult:
        series = {k: np.concatenate([c for lap in self.done for c in lap.chunks[k]]) for k in _SERIES_KEYS}
        series["progress"] = lap_progress(series["pos"], self.course, series["goal"])
        return ClosedLoopResult(course=self.course.name, seed=self.seed, laps=self.laps, series=series,
                                events=[e for lap in self.done for e in lap.events],
                                latencies_ms=[ms for lap in self.done for ms in lap.latencies_ms],
                                infeasible_plans=sum(l.infeasible_plans for l in self.laps))


def run_closed_loop(course: Course, planner: MPPIPlanner, config: ClosedLoopConfig | None = None, seed: int = 0,
                    on_lap: Callable[[LapMetrics], None] | None = None) -> ClosedLoopResult:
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
    while not flight.finished:
        if flight.lap_failed():
            flight.restart()
            continue
        flight.plan()
        flight.advance_goals(flight.fly_period())
    return flight.result()
