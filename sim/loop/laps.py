"""What a closed-loop lap accumulates while it is flown, and the metrics made when it closes.

:class:`LapRecord` is the lap being flown (its samples, plans, events and executed segments);
:class:`Segment` one executed plan *segment*: one plan being commanded within one lap, from its
takeover to the next takeover, the lap's end or a reset. Its record holds ``d_hat``, the bound the
plan was made with (``None`` for planners without a risk estimator), and two distances of the
flown window (the record-rate samples plus the exact states at the segment's ends):

* ``d_window_directed`` -- the label that keeps the vehicle out of obstacles (README, "Which
  guarantee holds where"): the directed distance from the flown window to the commanded path,
  the reference the plan took over from (the previous segment's commanded samples, or the
  reference point at takeover) followed by the plan's whole path
  (:func:`risk_models.hausdorff.directed_polyline_distance`);
* ``d_flown`` -- v0.3's quantity: the symmetric polyline Hausdorff distance between the commanded
  and the flown window (:func:`risk_models.hausdorff.polyline_hausdorff`).

``coverage_in_flight`` is the share of executed plans whose flown window lies inside its bound
(``d_window_directed <= d_hat``; for a time-varying bound, a tube, every flown point within the
tube at its time: ``tube_excess <= 0``, :func:`risk_models.hausdorff.window_excess`; a plan cut
by a lap boundary counts once, with the larger excess of its pieces), with its
Clopper-Pearson interval ``coverage_in_flight_ci``; ``coverage_window_symmetric`` is v0.3's
``coverage_in_flight``, the share of segments with ``d_flown <= d_hat``. :class:`LapMetrics` is
the closed lap, as ``results.json`` stores it.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from risk_models.hausdorff import point_polyline_distances, polyline_hausdorff, window_excess

from ..courses import Course
from ..fly import CollisionEvent
from . import reasons
from .stats import latency_stats, proportion

__all__ = [
    "LapMetrics",
    "LapRecord",
    "Segment",
    "SERIES_KEYS",
    "add_counts",
    "coverage",
    "coverage_interval",
    "latency_stats",
    "lap_progress",
]

#: the time-series columns of :attr:`ClosedLoopResult.series` (``progress`` is derived at the end)
SERIES_KEYS = ("t", "pos", "vel", "quat", "cmd_pos", "cmd_vel", "clearance", "goal", "lap")


@dataclass
class LapMetrics:
    """One lap. Times in s, speeds in m/s, distances in m, latencies in ms.

    ``stalls``: plans that fell back to the previous trajectory (infeasible or unplannable; equal
    to ``infeasible_plans``); ``clean``: completed without a stall and without a collision;
    ``late_plans``: (real time, measured latency) plans that took longer than the latency they
    were predicted for; ``segments``: the executed plan segments (module doc), each a dict
    ``plan, t_start, t_end, samples, d_flown, d_window_directed, d_hat, jump_pos_m, jump_vel_m_s,
    T, start (3, 3), waypoints (P, 3)``; ``coverage_in_flight``: share of the lap's plans with
    ``d_window_directed <= d_hat``, ``coverage_window_symmetric``: v0.3's, share of segments with
    ``d_flown <= d_hat`` (module doc; ``None`` without a risk estimator or without segments). A
    plan belongs to the lap in which it takes over (or stalls). ``warm_start_wins``: how often each warm-start candidate
    (:attr:`torch_mppi.planner.PlanResult.warm_start`) won; ``recovery_entered`` /
    ``recovery_rescued``: per recovery stage, how often a plan entered it / was made feasible by
    it (:attr:`~torch_mppi.planner.PlanResult.recovery_tried`, ``.recovery``).
    ``adaptive_offset_m``: (``calibration="adaptive"`` with a risk estimator) the offset [m]
    after each of the lap's segments' updates, in order (one per segment); ``None`` otherwise.

    Every refusal on record (:mod:`sim.loop.reasons`): ``refusals`` holds one entry
    ``{"plan": int, "failed": [str, ...], "late": bool}`` per plan of the lap that stalled
    (``failed``: the exact checks it failed in ``torch_mppi.planner.CHECKS`` order, or
    ``["unplannable"]``, or ``["other"]``) or that was sent late (``failed == []``);
    ``stalls_by_reason``: ``{reason: count}``, only the reasons that occurred, keys in the order
    of :data:`sim.loop.reasons.REASONS`: each stall under the first entry of its
    ``failed`` (these counts add up to ``stalls``), and ``"late"`` the late plans (equal to
    ``late_plans``; a late plan is a stall only if it was also refused, then it is counted under
    both). ``planner_latency_ms`` summarises the lap's plan latencies
    (:func:`~sim.loop.stats.latency_stats`); ``plan_latency_ms`` lists them, per plan in
    order, rounded to 0.01 ms (so that suites pool them).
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
    coverage_window_symmetric: float | None = None
    segments: list = field(default_factory=list)
    warm_start_wins: dict = field(default_factory=dict)
    recovery_entered: dict = field(default_factory=dict)
    recovery_rescued: dict = field(default_factory=dict)
    adaptive_offset_m: list | None = None
    refusals: list = field(default_factory=list)
    stalls_by_reason: dict = field(default_factory=dict)
    plan_latency_ms: list = field(default_factory=list)


def add_counts(laps, attr: str) -> dict:
    """The per-lap counts ``attr`` (a dict of counts) of ``laps``, added up."""
    out: dict = {}
    for lap in laps:
        for k, v in getattr(lap, attr).items():
            out[k] = out.get(k, 0) + v
    return out


def covered_windows(segments: list[dict], key: str, once_per_plan: bool) -> list[bool]:
    """Per bounded segment (or per plan: its pieces' largest ``key``) whether ``key <= d_hat``;
    for the window label, whether the window lies inside its tube (``tube_excess <= 0``, which
    for a constant bound is ``d_window_directed <= d_hat``) where the record has it."""
    bounded = [s for s in segments if s["d_hat"] is not None and s.get(key) is not None]
    if key == "d_window_directed":
        excess = [s.get("tube_excess", s[key] - s["d_hat"]) for s in bounded]
    else:
        excess = [s[key] - s["d_hat"] for s in bounded]
    if not once_per_plan:
        return [e <= 0 for e in excess]
    worst: dict = {}
    for s, e in zip(bounded, excess):
        worst[s["plan"]] = max(worst.get(s["plan"], -math.inf), e)
    return [e <= 0 for e in worst.values()]


def coverage(segments: list[dict], key: str = "d_window_directed", once_per_plan: bool = True) -> float | None:
    """Share of ``segments`` (records with a bound) whose ``key`` is within ``d_hat`` (``None``:
    no bound). Default: the window label, a plan cut by a lap boundary counted once;
    ``coverage(segments, "d_flown", once_per_plan=False)`` is v0.3's ``coverage_in_flight``."""
    c = covered_windows(segments, key, once_per_plan)
    return sum(c) / len(c) if c else None


def coverage_interval(segments: list[dict], alpha: float = 0.05) -> list[float] | None:
    """The Clopper-Pearson ``1 - alpha`` interval ``[low, high]`` of :func:`coverage`."""
    c = covered_windows(segments, "d_window_directed", True)
    if not c:
        return None
    p = proportion(sum(c), len(c), alpha)
    return [p["low"], p["high"]]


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


@dataclass
class LapRecord:
    """The lap being flown: what it accumulates until it closes.

    ``t0`` is its start on the run's clock; ``goal`` the index of the goal it flies to;
    ``latencies_ms`` its plans' wall times; ``chunks`` its recorded samples (column ->
    pieces); ``events`` its collision events; ``segments`` its executed plan segments;
    ``refusals`` its stalled or late plans (:class:`LapMetrics`, :meth:`record_plan`).
    """

    index: int
    t0: float
    goal: int = 0
    latencies_ms: list = field(default_factory=list)
    infeasible: int = 0
    chunks: dict = field(default_factory=lambda: {k: [] for k in SERIES_KEYS})
    events: list = field(default_factory=list)
    stalls: int = 0
    late: int = 0
    segments: list = field(default_factory=list)
    event_refs: list = field(default_factory=list)
    warm_starts: dict = field(default_factory=dict)
    entered: dict = field(default_factory=dict)
    rescued: dict = field(default_factory=dict)
    offsets: list | None = None  # adaptive calibration: the offset after each segment's update
    refusals: list = field(default_factory=list)

    def state_dict(self) -> dict:
        """The lap so far as plain values and arrays (copies; each column's pieces joined, the
        events as dicts): :meth:`from_state` makes it again (the closed loop's checkpoints)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["chunks"] = {k: [np.concatenate(v)] if v else [] for k, v in self.chunks.items()}
        out["events"] = [asdict(e) for e in self.events]
        return copy.deepcopy(out)

    @classmethod
    def from_state(cls, state: dict) -> LapRecord:
        s = copy.deepcopy(state)
        s["events"] = [CollisionEvent(**e) for e in s["events"]]
        s["event_refs"] = [tuple(r) for r in s["event_refs"]]
        return cls(**s)

    def count_plan(self, result) -> None:
        """Warm-start and recovery counts of one plan (a PlanResult, or None: unplannable)."""
        if result is None:
            return
        self.warm_starts[result.warm_start] = self.warm_starts.get(result.warm_start, 0) + 1
        for s in result.recovery_tried:
            self.entered[s] = self.entered.get(s, 0) + 1
        if result.recovery is not None:
            self.rescued[result.recovery] = self.rescued.get(result.recovery, 0) + 1

    def record_plan(self, index: int, result, late: bool) -> bool:
        """The outcome of plan ``index`` (a PlanResult, or ``None``: unplannable; ``late``: it
        took longer than predicted) in this lap: its warm-start and recovery counts
        (:meth:`count_plan`); a stall (``None`` or infeasible) counts in ``infeasible`` and
        ``stalls`` and enters ``refusals`` with why (:func:`sim.loop.reasons.failed`), a
        late plan that is sent enters it with ``failed == []``. Returns whether it is sent."""
        self.count_plan(result)
        why = reasons.failed(result)
        if why:
            self.infeasible += 1
            self.stalls += 1
        if why or late:
            self.refusals.append({"plan": int(index), "failed": why, "late": bool(late)})
        return not why

    def add_samples(self, columns: dict[str, np.ndarray], lo: int, hi: int) -> None:
        """Samples ``lo:hi`` of one period's ``columns`` belong to this lap."""
        if hi > lo:
            for k in SERIES_KEYS:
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
            coverage_in_flight=coverage(self.segments),
            coverage_window_symmetric=coverage(self.segments, "d_flown", once_per_plan=False),
            segments=list(self.segments),
            warm_start_wins=dict(self.warm_starts),
            recovery_entered=dict(self.entered),
            recovery_rescued=dict(self.rescued),
            adaptive_offset_m=None if self.offsets is None else list(self.offsets),
            refusals=[dict(r, failed=list(r["failed"])) for r in self.refusals],
            stalls_by_reason=reasons.by_reason(self.refusals, self.late),
            plan_latency_ms=[round(float(ms), 2) for ms in self.latencies_ms],
        )


@dataclass
class Segment:
    """The open executed segment of plan ``plan``: from ``t0``; commanded / flown points so far
    and their times ``t`` (the run's clock). ``info["t_takeover"]`` (default ``t0``) is the
    plan's takeover, from which the window's times count; ``info["tube"]`` (optional, not
    recorded) the plan's time-varying bound ``(times after takeover (n,), values (n,))``."""

    plan: int
    t0: float
    info: dict
    path: np.ndarray | None = None  # (L, 3) the commanded path: the reference taken over from + the plan
    cmd: list = field(default_factory=list)
    pos: list = field(default_factory=list)
    t: list = field(default_factory=list)

    def state_dict(self) -> dict:
        """The open segment as plain values and arrays (copies; the points joined)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out.update({k: [np.concatenate(getattr(self, k))] if getattr(self, k) else [] for k in ("cmd", "pos", "t")})
        return copy.deepcopy(out)

    @classmethod
    def from_state(cls, state: dict) -> Segment:
        return cls(**copy.deepcopy(state))

    def add(self, cmd: np.ndarray, pos: np.ndarray, t) -> None:
        """Points ``(n, 3)`` in time order, at times ``t (n,)`` (or a scalar for one point)."""
        if len(cmd):
            self.cmd.append(np.asarray(cmd, dtype=float).reshape(-1, 3))
            self.pos.append(np.asarray(pos, dtype=float).reshape(-1, 3))
            self.t.append(np.asarray(t, dtype=float).reshape(-1))

    def points(self, t_end: float | None = None, end=None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """The flown window: times after the plan's takeover ``(n,)`` [s], flown points ``(n, 3)``
        and each point's distance to the commanded path ``(n,)`` (the per-time label ``d(t)``;
        ``None`` without a path), with the exact flown ``end`` point at ``t_end`` if given."""
        pos, t = self.pos, self.t
        if end is not None:
            pos = pos + [np.asarray(end[1], dtype=float).reshape(-1, 3)]
            t = t + [np.array([float(t_end)])]
        pos, t = np.concatenate(pos), np.concatenate(t) - float(self.info.get("t_takeover", self.t0))
        d = None if self.path is None else point_polyline_distances(pos, self.path)
        return t, pos, d

    def record(self, t_end: float, end=None) -> dict:
        """The segment's record, ending at ``t_end`` with the exact commanded / flown ``end``
        points if given (the segment itself is not changed). With a bound, ``tube_excess`` [m]
        is how far the window leaves it (:func:`risk_models.hausdorff.window_excess`: <= 0
        inside; for a constant bound ``d_window_directed - d_hat``) and ``tube_mean`` [m] the
        bound's mean over the window."""
        cmd = self.cmd if end is None else self.cmd + [np.asarray(end[0], dtype=float).reshape(-1, 3)]
        cmd = np.concatenate(cmd)
        t, pos, d_t = self.points(t_end, end)
        d = float(polyline_hausdorff(cmd[None], pos[None])[0])
        window = None if d_t is None else float(d_t.max())
        info = {k: v for k, v in self.info.items() if k != "tube"}
        out = {
            "plan": self.plan,
            "t_start": self.t0,
            "t_end": float(t_end),
            "samples": len(cmd),
            "d_flown": d,
            "d_window_directed": window,
            **info,
        }
        d_hat, tube = self.info.get("d_hat"), self.info.get("tube")
        if d_t is not None and (d_hat is not None or tube is not None):
            if tube is None:
                out["tube_excess"], out["tube_mean"] = window - float(d_hat), float(d_hat)
            else:
                out["tube_excess"], out["tube_mean"] = window_excess(t, d_t, *tube)
        return out
