"""Receding-horizon closed loop on a small course: laps, metrics consistency, failure handling."""
from pathlib import Path

import numpy as np
import pytest

from sim.closed_loop import ClosedLoopConfig, run_closed_loop
from sim.courses import load
from sim.sensors import OdometryNoise
from torch_mppi.planner import MPPIPlanner, PlannerConfig

SMALL_COURSE = Path(__file__).parent / "data" / "small_loop.toml"  # a lap round one block


@pytest.fixture(scope="module")
def small_course():
    return load(SMALL_COURSE)


@pytest.fixture(scope="module")
def one_lap(small_course):
    planner = MPPIPlanner(small_course.world, PlannerConfig.paper(n_iter=60, w_risk=0.0))
    return run_closed_loop(small_course, planner, ClosedLoopConfig(laps=1, lap_timeout=40.0), seed=3)


def test_one_lap_completes_with_consistent_metrics(one_lap, small_course):
    r = one_lap
    assert r.laps_completed == 1 and len(r.laps) == 1
    lap = r.laps[0]
    s = r.series
    n = len(s["t"])
    assert all(len(s[k]) == n for k in ("pos", "vel", "cmd_pos", "cmd_vel", "clearance", "progress", "lap"))
    assert np.all(np.diff(s["t"]) > 0)
    # the lap ends when the vehicle is within goal_radius of the last goal (= the start)
    assert np.linalg.norm(s["pos"][-1] - np.asarray(small_course.goals[-1])) <= small_course.goal_radius + 1e-9
    assert lap.lap_time_s == pytest.approx(s["t"][-1], abs=1e-9)
    # collisions equal the contact events, and agree with the recorded clearance
    assert lap.collisions == len(r.events) == len(lap.events)
    assert (lap.collisions > 0) == bool(s["clearance"].min() < 0)
    assert lap.min_clearance_m == pytest.approx(float(s["clearance"].min()))
    speed = np.linalg.norm(s["vel"], axis=1)
    assert lap.max_speed == pytest.approx(float(speed.max())) and 0.2 < lap.mean_speed < lap.max_speed
    assert lap.plans == len(r.latencies_ms) and lap.plans >= lap.lap_time_s // 1.0
    assert 0 <= lap.infeasible_plans <= lap.plans
    assert s["progress"].min() >= 0 and s["progress"].max() <= 1 and s["progress"][-1] > 0.9
    summary = r.summary()
    assert summary["laps_completed"] == 1 and summary["collisions"] == lap.collisions
    assert summary["planner_latency_ms"]["median"] <= summary["planner_latency_ms"]["max"]


def test_tracking_follows_the_commanded_reference(one_lap):
    err = np.linalg.norm(one_lap.series["pos"] - one_lap.series["cmd_pos"], axis=1)
    assert np.percentile(err, 95) < 0.05  # the controller tracks the plans closely


class FailingPlanner(MPPIPlanner):
    """Feasible first plan, then every plan flagged infeasible."""

    def plan(self, *args, **kwargs):
        result = super().plan(*args, **kwargs)
        self.calls = getattr(self, "calls", 0) + 1
        if self.calls > 1:
            result.feasible = False
        return result


def test_infeasible_plans_keep_the_previous_trajectory_which_stops(small_course):
    planner = FailingPlanner(small_course.world, PlannerConfig.paper(n_iter=30, w_risk=0.0))
    r = run_closed_loop(small_course, planner, ClosedLoopConfig(laps=1, lap_timeout=8.0,
                                                                noise=OdometryNoise.none()), seed=0)
    lap = r.laps[0]
    assert not lap.completed and lap.infeasible_plans == lap.plans - 1 >= 6
    # the first plan's stopping segment ends at r2: the vehicle comes to rest there
    s = r.series
    assert np.linalg.norm(s["vel"][-1]) < 0.05
    assert np.linalg.norm(s["cmd_vel"][-1]) < 1e-6


def test_same_seed_same_flight(small_course):
    planner = MPPIPlanner(small_course.world, PlannerConfig.paper(n_iter=20, w_risk=0.0))
    cfg = ClosedLoopConfig(laps=1, lap_timeout=3.0)
    a, b = (run_closed_loop(small_course, planner, cfg, seed=5) for _ in range(2))
    c = run_closed_loop(small_course, planner, cfg, seed=6)
    np.testing.assert_array_equal(a.series["pos"], b.series["pos"])
    assert not np.array_equal(a.series["pos"], c.series["pos"])


def test_config_validation():
    with pytest.raises(ValueError, match="laps"):
        ClosedLoopConfig(laps=0)
    with pytest.raises(ValueError, match="replan_period"):
        ClosedLoopConfig(replan_period=-1.0)
