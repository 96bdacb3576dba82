"""Receding-horizon closed loop on a small course: laps, metrics consistency, failure handling."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from sim.courses import load
from sim.loop.closed_loop import ClosedLoopConfig, plan_or_none, run_closed_loop
from sim.sensors import OdometryNoise
from torch_mppi.planner import MPPIPlanner, PlannerConfig

SMALL_COURSE = Path(__file__).parent / "data" / "small_loop.toml"  # a lap round one block
TIGHT_COURSE = Path(__file__).parent / "data" / "tight_loop.toml"  # thin posts in narrow corridors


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
    # one plan at t = 0, 1, 2, ... s (replan_period 1 s) until the lap ends
    assert lap.plans == len(r.latencies_ms) == math.ceil(lap.lap_time_s / 1.0 - 1e-9)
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
    r = run_closed_loop(
        small_course, planner, ClosedLoopConfig(laps=1, lap_timeout=8.0, noise=OdometryNoise.none()), seed=0
    )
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
    with pytest.raises(ValueError, match="laps must be an integer >= 1, got 0"):
        ClosedLoopConfig(laps=0)
    with pytest.raises(ValueError, match=r"replan_period must be > 0, got -1.0"):
        ClosedLoopConfig(replan_period=-1.0)
    with pytest.raises(ValueError, match="lap_timeout must be finite"):
        ClosedLoopConfig(lap_timeout=float("inf"))
    with pytest.raises(ValueError, match="laps must be an integer, got 2.0"):
        ClosedLoopConfig(laps=2.0)
    with pytest.raises(ValueError, match="physical must be true or false"):
        ClosedLoopConfig(physical=1)
    with pytest.raises(ValueError, match="noise must be an OdometryNoise or None"):
        ClosedLoopConfig(noise="none")
    assert type(ClosedLoopConfig(laps=np.int64(2)).laps) is int


def test_run_argument_validation(small_course):
    planner = MPPIPlanner(small_course.world, PlannerConfig.paper(n_iter=5, w_risk=0.0))
    with pytest.raises(ValueError, match="planner must be an MPPIPlanner, got 'str'"):
        run_closed_loop(small_course, "planner")
    with pytest.raises(ValueError, match="course must be a sim.courses.Course"):
        run_closed_loop("small_loop", planner)
    with pytest.raises(ValueError, match="seed must be an integer, got 1.5"):
        run_closed_loop(small_course, planner, seed=1.5)
    with pytest.raises(ValueError, match="on_lap must be callable or None"):
        run_closed_loop(small_course, planner, on_lap=3)
    with pytest.raises(ValueError, match="replan_period must be a multiple of the control period"):
        run_closed_loop(small_course, planner, ClosedLoopConfig(replan_period=0.0031))


def test_unplannable_start_is_the_only_planner_error_read_as_infeasible(small_course):
    planner = MPPIPlanner(small_course.world, PlannerConfig.paper(n_iter=5, w_risk=0.0))
    zero, goal = torch.zeros(3), torch.tensor(small_course.goals[0], dtype=torch.float32)
    inside = torch.tensor([1.5, 1.5, 0.5])  # inside the block
    assert plan_or_none(planner, inside, zero, zero, goal, None, 0) is None
    with pytest.raises(ValueError, match="inside an obstacle"):  # the planner refuses the same state
        planner.plan(inside, zero, zero, goal)
    start = torch.tensor(small_course.start.position, dtype=torch.float32)
    with pytest.raises(ValueError, match="warm_start"):  # any other planner error propagates
        plan_or_none(planner, start, zero, zero, goal, torch.full((2, 3), float("nan")), 0)


class CountingPlanner(MPPIPlanner):
    """Counts its plan() calls."""

    calls = 0

    def plan(self, *args, **kwargs):
        self.calls += 1
        return super().plan(*args, **kwargs)


@pytest.fixture(scope="module")
def tight_course():
    return load(TIGHT_COURSE)


def grazing_planner(course, cls=MPPIPlanner):
    """A no-risk planner whose collision sphere is 5 mm smaller than the vehicle's: its plans graze
    the posts, so some laps collide and some do not."""
    return cls(course.world, PlannerConfig.paper(n_iter=20, w_risk=0.0, v_max=4.0, vehicle_radius=0.055))


@pytest.mark.slow
def test_on_lap_fires_after_each_lap_before_the_next_plan(tight_course):
    planner = grazing_planner(tight_course, CountingPlanner)
    seen = []
    r = run_closed_loop(
        tight_course,
        planner,
        ClosedLoopConfig(laps=3, lap_timeout=40.0),
        seed=0,
        on_lap=lambda m: seen.append((m, planner.calls)),
    )
    assert [m.lap for m, _ in seen] == [0, 1, 2] and [m for m, _ in seen] == r.laps
    # at lap i's call, exactly the plans of laps 0..i have been made (none of lap i+1 yet)
    assert [calls for _, calls in seen] == list(np.cumsum([m.plans for m in r.laps]))
    assert planner.calls == len(r.latencies_ms) == sum(m.plans for m in r.laps)
    assert all(m.completed for m in r.laps)
    for m in r.laps:  # one plan per replanning period the lap spans (laps start mid-period)
        assert abs(m.plans - m.lap_time_s / 1.0) <= 1.0


@pytest.mark.parametrize("seed", [0, 2, 5])
@pytest.mark.slow
def test_collisions_iff_negative_clearance_per_lap(tight_course, seed):
    """A lap has a collision event exactly when its recorded minimum clearance is negative (the
    recorded distance is the minimum over every control step of each record interval)."""
    r = run_closed_loop(
        tight_course, grazing_planner(tight_course), ClosedLoopConfig(laps=3, lap_timeout=40.0), seed=seed
    )
    s = r.series
    outcomes = []
    for m in r.laps:
        sel = s["lap"] == m.lap
        assert m.min_clearance_m == float(s["clearance"][sel].min())
        assert m.collisions == len(m.events)
        assert (m.collisions > 0) == (m.min_clearance_m < 0), (m.lap, m.collisions, m.min_clearance_m)
        t0, t1 = s["t"][sel][0] - 1.0 / 50.0, s["t"][sel][-1]
        assert all(t0 < e["time"] <= t1 + 1e-9 for e in m.events)
        # every negative clearance belongs to a contact: the deepest event is the lap's minimum
        # (final depths, also for a contact that went on after the period it started in)
        assert all(e["depth"] > 0 for e in m.events)
        if m.events:
            assert max(e["depth"] for e in m.events) == -m.min_clearance_m
        assert m.stalls == m.infeasible_plans
        assert m.clean == (m.completed and m.stalls == 0 and m.collisions == 0)
        outcomes.append(m.collisions > 0)
    assert r.collisions == sum(m.collisions for m in r.laps)
    summary = r.summary()
    assert summary["min_clearance_m"] == min(m.min_clearance_m for m in r.laps)
    assert (r.collisions > 0) == (summary["min_clearance_m"] < 0)
    assert summary["max_penetration_m"] == max([e.depth for e in r.events], default=0.0)
    assert summary["max_penetration_m"] == (-summary["min_clearance_m"] if r.collisions else 0.0)
    assert [e["depth"] for m in summary["laps"] for e in m["events"]] == [e.depth for e in r.events]
    clean = [m.lap_time_s for m in r.laps if m.clean]
    assert summary["clean"] == len(clean) and summary["stalls"] == sum(m.stalls for m in r.laps)
    assert summary["clean_mean_lap_time_s"] == (pytest.approx(np.mean(clean)) if clean else None)
    assert summary["coverage_in_flight"] is None  # no risk estimator
    assert any(outcomes) and not all(outcomes)  # both kinds of lap on every seed (the test can fail)
