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
real. Clearance is the exact signed distance of the collision sphere at every control step.

A lap that exceeds ``lap_timeout`` is reported as not completed, and the vehicle is reset to the
start for the next lap.
"""
from __future__ import annotations

import math
import statistics
import time
from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np
import torch

from torch_mppi.planner import MPPIPlanner

from .courses import Course
from .fly import CollisionEvent, QuadrotorBatch
from .sensors import OdometryNoise

__all__ = ["ClosedLoopConfig", "LapMetrics", "ClosedLoopResult", "run_closed_loop", "lap_progress"]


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
        vehicle: vehicle name or path for :func:`sim.vehicle.load_vehicle`.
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
        if isinstance(self.laps, bool) or not isinstance(self.laps, (int, np.integer)) or self.laps < 1:
            raise ValueError(f"laps must be a positive integer, got {self.laps!r}")
        for name in ("replan_period", "lap_timeout", "record_rate"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be a positive number, got {v!r}")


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
    commanded ``cmd_pos, cmd_vel (M, 3)``, ``clearance (M,)`` (signed, of the collision sphere),
    ``progress (M,)`` lap progress in [0, 1], ``lap (M,)`` lap index. ``events`` are all collision
    events; ``latencies_ms`` every plan's wall time; ``plans`` how many were made.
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


def run_closed_loop(course: Course, planner: MPPIPlanner, config: ClosedLoopConfig | None = None, seed: int = 0,
                    on_lap: Callable[[LapMetrics], None] | None = None) -> ClosedLoopResult:
    """Fly ``config.laps`` laps of ``course`` with ``planner`` in the loop.

    Args:
        course: from :func:`sim.courses.load`; its world should be the planner's world.
        planner: an :class:`~torch_mppi.planner.MPPIPlanner` (risk-aware or not).
        config: :class:`ClosedLoopConfig`.
        seed: seeds the odometry noise; plan ``i`` uses planner seed ``seed * 100003 + i``, so a
            run is reproducible and two planners flown with the same seed see the same noise.
        on_lap: called with every finished lap (progress bars).
    """
    config = ClosedLoopConfig() if config is None else config
    if not isinstance(planner, MPPIPlanner):
        raise TypeError(f"planner must be an MPPIPlanner, got {type(planner).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    sim = QuadrotorBatch(1, vehicle=config.vehicle, noise=config.noise, seed=int(seed), world=course.world,
                         physical=config.physical, record_rate=config.record_rate)
    if abs(round(config.replan_period / sim.dt) * sim.dt - config.replan_period) > 1e-9:
        raise ValueError(f"replan_period must be a multiple of the control period {sim.dt:g} s, "
                         f"got {config.replan_period!r}")
    goals = torch.tensor(np.array(course.goals, dtype=float), dtype=planner.dtype)
    goals_np = np.asarray(course.goals, dtype=float)
    G, P = len(goals), planner.config.P
    start = np.asarray(course.start.position, dtype=float)[None]
    yaw = np.array([float(course.start.yaw)])
    goal_r2 = float(course.goal_radius) ** 2

    chunks: dict[str, list] = {k: [] for k in ("t", "pos", "vel", "cmd_pos", "cmd_vel", "clearance", "goal", "lap")}
    laps: list[LapMetrics] = []
    events: list[CollisionEvent] = []
    lap_plans: list[list[float]] = [[]]
    lap_infeasible = [0]
    offset = 0.0  # simulated time of the last reset: laps are flown back to back, one clock
    lap, gi, t_lap0 = 0, 0, 0.0
    active, active_t0, fresh_goal = None, 0.0, True
    sim.reset(start, yaw)
    plan_index = 0

    def close_lap(t_end: float, completed: bool) -> None:
        nonlocal lap, gi, t_lap0
        lap_events = [e for e in events if t_lap0 < e.time <= t_end + 1e-9]  # laps partition one clock
        laps.append(LapMetrics(lap=lap, completed=completed, lap_time_s=float(t_end - t_lap0),
                               collisions=len(lap_events), mean_speed=0.0, max_speed=0.0,
                               min_clearance_m=float("inf"), infeasible_plans=lap_infeasible[-1],
                               plans=len(lap_plans[-1]), planner_latency_ms=latency_stats(lap_plans[-1]),
                               events=[asdict(e) for e in lap_events]))
        lap, gi, t_lap0 = lap + 1, 0, t_end
        lap_plans.append([])
        lap_infeasible.append(0)

    while lap < config.laps:
        now = offset + sim.time
        if now - t_lap0 >= config.lap_timeout or bool(sim.diverged[0]):
            close_lap(now, completed=False)
            offset, active, fresh_goal = now, None, True
            sim.reset(start, yaw)
            continue
        ref = sim.reference
        p0, v0, a0 = (torch.as_tensor(x[0], dtype=planner.dtype) for x in (ref.pos, ref.vel, ref.acc))
        if fresh_goal or active is None:
            warm = torch.stack([goals[(gi + k) % G] for k in range(P)])  # along the next lap goals
        else:
            warm = active.shifted(now - active_t0)
        t0 = time.perf_counter()
        try:
            result = planner.plan(p0, v0, a0, goals[gi], warm_start=warm, seed=int(seed) * 100003 + plan_index)
            ok = result.feasible
        except ValueError:  # the commanded state is unplannable (e.g. inside an obstacle)
            result, ok = None, False
        lap_plans[-1].append((time.perf_counter() - t0) * 1e3)
        plan_index += 1
        if ok:
            sim.set_reference(result.coefficients.double().numpy()[None], result.T)
            active, active_t0, fresh_goal = result, now, False
        else:
            lap_infeasible[-1] += 1  # keep flying the previous trajectory (it stops at r2)
        rec = sim.advance(config.replan_period)
        t = rec.t + offset
        events.extend(CollisionEvent(0, e.time + offset, e.position, e.obstacle) for e in rec.events)
        goal_of, lap_of = np.empty(len(t), int), np.empty(len(t), int)
        stop = len(t)
        for k in range(len(t)):
            goal_of[k], lap_of[k] = gi, lap
            if float(((rec.pos[0, k] - goals_np[gi]) ** 2).sum()) <= goal_r2:
                gi, fresh_goal = gi + 1, True
                if gi == G:
                    close_lap(float(t[k]), completed=True)
                    if lap == config.laps:
                        stop = k + 1
                        break
        for key, val in (("t", t), ("pos", rec.pos[0]), ("vel", rec.vel[0]), ("cmd_pos", rec.commanded_pos[0]),
                         ("cmd_vel", rec.commanded_vel[0]), ("clearance", rec.distance[0]), ("goal", goal_of),
                         ("lap", lap_of)):
            chunks[key].append(val[:stop])

    series = {k: np.concatenate(v) for k, v in chunks.items()}
    series["progress"] = lap_progress(series["pos"], course, series["goal"])
    for m in laps:  # per-lap speed and clearance from the recorded series
        sel = series["lap"] == m.lap
        if sel.any():
            speed = np.linalg.norm(series["vel"][sel], axis=-1)
            m.mean_speed, m.max_speed = float(speed.mean()), float(speed.max())
            m.min_clearance_m = float(series["clearance"][sel].min())
        if on_lap is not None:
            on_lap(m)
    latencies = [ms for l in lap_plans for ms in l]
    t_end = t_lap0  # end of the last lap: events after it (the rest of the last period) are not flown laps
    return ClosedLoopResult(course=course.name, seed=int(seed), laps=laps, series=series,
                            events=[e for e in events if e.time <= t_end + 1e-9],
                            latencies_ms=latencies, infeasible_plans=sum(l.infeasible_plans for l in laps))
