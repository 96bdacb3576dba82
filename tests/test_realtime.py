"""Real-time closed loop: latency compensation, takeover continuity, reproducibility, where a
replan starts, and the in-flight coverage of the bound (short partial laps on a small course)."""

from pathlib import Path

import numpy as np
import pytest
import torch

import sim.loop.closed_loop as closed_loop
from risk_models.hausdorff import polyline_hausdorff
from sim.courses import load
from sim.fly import QuadrotorBatch
from sim.loop.closed_loop import ClosedLoopConfig, run_closed_loop
from sim.sensors import OdometryNoise
from torch_mppi.planner import MPPIPlanner, PlannerConfig
from torch_mppi.trajectory import evaluate, min_jerk_coefficients

SMALL_COURSE = Path(__file__).parent / "data" / "small_loop.toml"
DT = 0.002  # the Crazyflie's control period


@pytest.fixture(scope="module")
def course():
    return load(SMALL_COURSE)


def planner_for(course, cls=MPPIPlanner, **kw):
    return cls(course.world, PlannerConfig.paper(n_iter=10, w_risk=0.0), **kw)


class RecordingPlanner(MPPIPlanner):
    """Remembers the start state of every plan() call."""

    def plan(self, p0, v0, a0, *args, **kwargs):
        self.starts = getattr(self, "starts", []) + [(p0.clone(), v0.clone(), a0.clone())]
        return super().plan(p0, v0, a0, *args, **kwargs)


class TakeoverLog(QuadrotorBatch):
    """Logs the commanded reference just before and just after every new trajectory."""

    log: list = []

    def set_reference(self, coefficients, T):
        before = self.reference
        super().set_reference(coefficients, T)
        TakeoverLog.log.append((self.step_count, before, self.reference))


@pytest.fixture
def takeovers(monkeypatch):
    TakeoverLog.log = []
    monkeypatch.setattr(closed_loop, "QuadrotorBatch", TakeoverLog)
    return TakeoverLog.log


def same_run(a, b):
    assert a.series.keys() == b.series.keys()
    for k in a.series:
        np.testing.assert_array_equal(a.series[k], b.series[k], err_msg=k)
    assert [l.plans for l in a.laps] == [l.plans for l in b.laps]
    assert [e.time for e in a.events] == [e.time for e in b.events]
    assert [(s["t_start"], s["t_end"], s["d_flown"]) for s in a.segments] == [
        (s["t_start"], s["t_end"], s["d_flown"]) for s in b.segments
    ]


def test_zero_latency_is_the_paused_loop(course):
    planner = planner_for(course)
    paused = run_closed_loop(course, planner, ClosedLoopConfig(lap_timeout=2.5), seed=4)
    rt = run_closed_loop(course, planner, ClosedLoopConfig(lap_timeout=2.5, realtime=True, latency_s=0.0), seed=4)
    same_run(paused, rt)
    assert len(paused.series["t"]) > 100 and len(paused.segments) >= 2


def test_fixed_latency_is_reproducible_and_differs_from_paused(course):
    planner = planner_for(course)
    cfg = ClosedLoopConfig(lap_timeout=2.0, replan_period=0.2, realtime=True, latency_s=0.05)
    assert cfg.reproducible and not ClosedLoopConfig(realtime=True).reproducible
    a, b = (run_closed_loop(course, planner, cfg, seed=1) for _ in range(2))
    same_run(a, b)
    paused = run_closed_loop(course, planner, ClosedLoopConfig(lap_timeout=2.0, replan_period=0.2), seed=1)
    assert not np.array_equal(a.series["cmd_pos"], paused.series["cmd_pos"])
    assert a.summary()["loop"] == {
        "realtime": True,
        "latency_s": 0.05,
        "replan_from": "commanded",
        "replan_period": 0.2,
        "reproducible": True,
    }


def test_latency_compensation_keeps_the_reference_continuous(course, takeovers):
    """Plans start at 0, 0.2, 0.4, ... s and take over 0.05 s later, from the state the current
    plan commands then: no jump in position or velocity, although the vehicle moved meanwhile."""
    r = run_closed_loop(
        course,
        planner_for(course),
        ClosedLoopConfig(lap_timeout=2.0, replan_period=0.2, realtime=True, latency_s=0.05),
        seed=0,
    )
    assert len(takeovers) == r.laps[0].plans - r.laps[0].stalls >= 8
    assert [step % 100 for step, _, _ in takeovers] == [25] * len(takeovers)
    moved = []
    for step, before, after in takeovers:
        assert np.linalg.norm(after.pos - before.pos) < 1e-6
        assert np.linalg.norm(after.vel - before.vel) < 1e-6
        s = r.series  # the commanded position 0.05 s before the takeover differs
        k = np.searchsorted(s["t"], step * DT - 0.05 - 1e-9)
        if k < len(s["t"]) and abs(s["t"][k] - (step * DT - 0.05)) < 1e-9:
            moved.append(np.linalg.norm(s["cmd_pos"][k] - before.pos[0]))
    assert len(moved) >= 5 and max(moved) > 0.02  # planning from t instead of t + L would jump
    assert max(seg["jump_pos_m"] for seg in r.segments) < 1e-6


def test_latency_longer_than_the_period_replans_when_the_last_plan_is_done(course, takeovers):
    r = run_closed_loop(
        course,
        planner_for(course),
        ClosedLoopConfig(lap_timeout=1.5, replan_period=0.2, realtime=True, latency_s=0.29),
        seed=0,
    )  # 145 steps
    steps = [step for step, _, _ in takeovers]
    # plans start at 0, 0.29, ..., 1.16 s (each when the previous one is done), 0.29 s to take over;
    # the one started at 1.45 s would take over at 1.74 s, past the lap timeout: the lap ends at 1.5 s
    assert steps == [145 * (i + 1) for i in range(5)] and r.laps[0].plans == 5
    assert r.laps[0].lap_time_s == pytest.approx(1.5)


class FakeClock:
    """Stands in for the loop's ``time``: plan ``i`` takes ``durations[i]`` of wall time."""

    def __init__(self, durations):
        self.durations, self.calls, self.now = list(durations), 0, 100.0

    def perf_counter(self):
        if self.calls % 2:  # the end of a plan
            self.now += self.durations[self.calls // 2]
        self.calls += 1
        return self.now


def test_measured_latency_predicts_the_last_latency_and_counts_late_plans(course, takeovers, monkeypatch):
    """Each plan is predicted for the previous plan's latency (0 for the first); a slower plan
    takes over when it is done (late), a faster one at the predicted time."""
    monkeypatch.setattr(closed_loop, "time", FakeClock([0.03, 0.01, 0.05, 0.05]))
    cfg = ClosedLoopConfig(lap_timeout=0.4, replan_period=0.1, realtime=True)
    assert not cfg.reproducible
    r = run_closed_loop(course, planner_for(course), cfg, seed=0)
    lap = r.laps[0]
    assert r.summary()["loop"]["reproducible"] is False
    assert lap.plans == 4 and lap.late_plans == 2  # plans 0 (predicted 0 s) and 2 (predicted 0.01 s)
    assert lap.stalls_by_reason.get("late") == 2  # late plans are on record too (stalls only if also refused)
    assert [e["plan"] for e in lap.refusals if e["late"]] == [0, 2]
    assert [step for step, _, _ in takeovers] == [15, 65, 125, 175]
    jumps = [float(np.linalg.norm(after.pos - before.pos)) for _, before, after in takeovers]
    assert jumps[0] < 1e-6 and jumps[1] < 1e-6 and jumps[3] < 1e-6  # on time: continuous
    assert jumps[2] > 1e-6  # late: the plan starts where the reference was 0.04 s earlier


@pytest.mark.parametrize("realtime", [False, True])
def test_one_control_period_replan_is_accepted(course, realtime):
    cfg = ClosedLoopConfig(lap_timeout=0.03, replan_period=DT, realtime=realtime, latency_s=DT if realtime else None)
    r = run_closed_loop(course, planner_for(course), cfg, seed=0)
    assert r.laps[0].plans == 15 and len(r.series["t"]) == 1


def test_measured_mode_starts_from_the_odometry(course):
    noise = OdometryNoise()
    planner = planner_for(course, RecordingPlanner)
    cfg = ClosedLoopConfig(lap_timeout=3.0, replan_from="measured", noise=noise)
    r = run_closed_loop(course, planner, cfg, seed=7)
    odo = QuadrotorBatch(1, vehicle=cfg.vehicle, noise=noise, seed=7, world=course.world, record_rate=50.0)
    odo.reset(np.asarray(course.start.position, dtype=float)[None], np.array([course.start.yaw]))
    meas = odo.measurement
    p0, v0, a0 = planner.starts[0]
    assert torch.equal(p0, torch.tensor(meas.pos[0], dtype=torch.float32))
    assert torch.equal(v0, torch.tensor(meas.vel[0], dtype=torch.float32))
    assert not np.allclose(meas.pos[0], course.start.position, atol=1e-4)  # noise: not the commanded
    # later plans start off the commanded reference (by the tracking error plus noise)
    s = r.series
    for i, (p, _, _) in enumerate(planner.starts[1:3], start=1):
        k = int(np.argmin(abs(s["t"] - i * 1.0)))
        assert 1e-5 < float(np.linalg.norm(p.double().numpy() - s["cmd_pos"][k])) < 0.1
    assert max(seg["jump_pos_m"] for seg in r.segments) > 1e-5  # the reference jumps at takeovers


class SpeedRisk:
    """A bound that depends on the trajectory: 1.5 cm per m/s of peak speed."""

    def __call__(self, batch):
        return 0.015 * batch.vel.norm(dim=-1).amax(dim=-1)


def test_in_flight_coverage_per_segment(course):
    # w_risk = 0: the bound is not in the cost, but the planner has an estimator to evaluate
    planner = MPPIPlanner(course.world, PlannerConfig.paper(n_iter=10, w_risk=0.0), risk=SpeedRisk())
    r = run_closed_loop(course, planner, ClosedLoopConfig(lap_timeout=4.0), seed=2)
    segs, s = r.segments, r.series
    assert len(segs) == r.laps[0].plans - r.laps[0].stalls >= 3 and all(seg["d_hat"] is not None for seg in segs)
    t = [(seg["t_start"], seg["t_end"]) for seg in segs]
    assert t[0][0] == 0.0 and all(a[1] == pytest.approx(b[0]) for a, b in zip(t, t[1:]))
    for seg in segs:
        # the bound of the executed plan's full horizon, evaluated independently
        start = torch.tensor(seg["start"], dtype=torch.float64)
        c = min_jerk_coefficients(
            start[0][None],
            start[1][None],
            start[2][None],
            torch.tensor(seg["waypoints"], dtype=torch.float64)[None],
            seg["T"],
        )[0]
        _, vel = evaluate(c, seg["T"], torch.linspace(0, c.shape[0] * seg["T"], 2001, dtype=torch.float64), 1)
        assert seg["d_hat"] == pytest.approx(0.015 * float(vel.norm(dim=-1).max()), rel=0.02)
        # paused, 1 s period on the record grid: the segment is the series between its ends
        sel = (s["t"] >= seg["t_start"] - 1e-9) & (s["t"] <= seg["t_end"] + 1e-9)
        if seg["t_start"] > 0.0:  # (the first one starts at the reset, before the first sample)
            ref = polyline_hausdorff(s["cmd_pos"][sel][None], s["pos"][sel][None])[0]
            assert seg["d_flown"] == pytest.approx(ref, abs=1e-6)
        assert 0 < seg["d_flown"] < 0.2
        # the window label: the flown window against the commanded path, which holds the window's
        # commanded samples (up to the polylines' chord error), so it never exceeds d_flown
        assert 0 < seg["d_window_directed"] <= seg["d_flown"] + 1e-4
    old = np.mean([seg["d_flown"] <= seg["d_hat"] for seg in segs])
    summary = r.summary()
    assert summary["coverage_window_symmetric"] == pytest.approx(old) == r.laps[0].coverage_window_symmetric
    cov = np.mean([seg["d_window_directed"] <= seg["d_hat"] for seg in segs])  # one lap: a plan, a segment
    assert summary["coverage_in_flight"] == pytest.approx(cov) == r.laps[0].coverage_in_flight
    lo, hi = summary["coverage_in_flight_ci"]
    assert 0.0 <= lo <= cov <= hi <= 1.0 and hi - lo > 0.1  # a handful of segments: a wide interval
    assert 0.0 < old <= cov  # the bound covers something; the window label covers at least as much
    none = run_closed_loop(course, planner_for(course), ClosedLoopConfig(lap_timeout=2.0), seed=2)
    assert none.summary()["coverage_in_flight"] is None and all(seg["d_hat"] is None for seg in none.segments)
    assert none.summary()["coverage_in_flight_ci"] is None and none.summary()["coverage_window_symmetric"] is None
    assert all(seg["d_flown"] > 0 for seg in none.segments)


def test_realtime_config_validation():
    with pytest.raises(ValueError, match="latency_s must be None unless realtime is true, got 0.1"):
        ClosedLoopConfig(latency_s=0.1)
    with pytest.raises(ValueError, match="latency_s must be >= 0"):
        ClosedLoopConfig(realtime=True, latency_s=-0.1)
    with pytest.raises(ValueError, match="replan_from must be one of 'commanded', 'measured', got 'odometry'"):
        ClosedLoopConfig(replan_from="odometry")
    with pytest.raises(ValueError, match="realtime must be true or false"):
        ClosedLoopConfig(realtime=1)


def test_coverage_figure_is_written_only_with_a_bound(tmp_path):
    from types import SimpleNamespace

    from sim.experiments.plots import plot_coverage

    seg = lambda d, h: {"d_flown": d, "d_hat": h}
    results = {
        "risk": SimpleNamespace(segments=[seg(0.01, 0.02), seg(0.03, 0.02)]),
        "no-risk": SimpleNamespace(segments=[seg(0.01, None)]),
    }
    path = plot_coverage(results, tmp_path / "coverage.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
