"""MPPI planner: solution quality on seeded scenes, safety flags, determinism, bad input."""
import math

import numpy as np
import pytest
import torch

from torch_mppi.costs import ConstantRisk
from torch_mppi.planner import MPPIPlanner, PlannerConfig, PlanResult
from torch_mppi.trajectory import evaluate
from torch_mppi.world import Box, World

BOUNDS = ((-1.0, -2.0, 0.0), (6.0, 3.0, 1.5))
Z = 0.75
ZERO = (0.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def open_world():
    return World([], bounds=BOUNDS, esdf_resolution=0.05)


@pytest.fixture(scope="module")
def gap_world():
    """A wall across the whole volume at x = 2 with one 0.4 m gap centred at y = 1."""
    return World([Box(center=(2.0, -0.6, Z), size=(0.2, 2.8, 1.5), name="wall_south"),
                  Box(center=(2.0, 2.35, Z), size=(0.2, 1.3, 1.5), name="wall_north")],
                 bounds=BOUNDS, esdf_resolution=0.05)


def dense(result, n=501):
    t = torch.linspace(0, result.horizon, n, dtype=torch.float64)
    return evaluate(result.coefficients.double(), result.T, t, derivatives=1)


def test_paper_preset_and_validation():
    c = PlannerConfig.paper()
    assert (c.P, c.T, c.N, c.n_iter, c.sigma) == (2, 2.5, 50, 200, (0.15, 0.15, 0.0))
    for bad in (dict(T=0.0), dict(N=0), dict(temperature=-1.0), dict(sigma=(0.0, 0.0, 0.0)),
                dict(n_iter=1.5), dict(w_risk=float("nan"))):
        name = next(iter(bad))
        with pytest.raises(ValueError, match=f"PlannerConfig.{name}"):
            PlannerConfig(**bad)


def test_open_goal_straight_line(open_world):
    planner = MPPIPlanner(open_world, PlannerConfig.paper())
    goal = torch.tensor([4.0, 0.0, Z])
    r = planner.plan((0.0, 0.0, Z), ZERO, ZERO, goal, seed=0)
    assert isinstance(r, PlanResult) and r.feasible and r.source == "mean"
    assert r.waypoints.shape == (2, 3) and r.coefficients.shape == (2, 6, 3)
    pos, vel = dense(r)
    assert float((pos[-1] - goal.double()).norm()) < 0.15  # reaches the open goal
    assert float(pos[:, 1].abs().max()) < 0.15  # along the straight line
    assert float(vel.norm(dim=-1).max()) <= planner.config.v_max + 1e-3
    assert r.cost_history.shape == (200,) and bool(torch.isfinite(r.cost_history).all())
    assert float(r.cost_history[-1]) < float(r.cost_history[0])  # MPPI improved the plan
    assert 1.0 <= r.ess <= 50.0
    assert set(r.cost_terms) == {"goal", "progress", "obstacle", "constraints"}
    assert r.cost == pytest.approx(sum(r.cost_terms.values()), rel=1e-6)


def test_plans_through_the_gap_to_a_goal_behind_the_wall(gap_world):
    planner = MPPIPlanner(gap_world, PlannerConfig.paper())
    goal = torch.tensor([3.5, 1.0, Z])
    feasible = 0
    for seed in range(3):
        r = planner.plan((0.5, 0.0, Z), ZERO, ZERO, goal, seed=seed)
        pos, _ = dense(r)
        d = gap_world.signed_distance(pos, radius=planner.config.vehicle_radius)
        assert r.collision_free == bool(d.min() > 0) or abs(float(d.min())) < 1e-3
        if r.feasible:
            feasible += 1
            assert float(d.min()) > 0
            crossing = pos[(pos[:, 0] - 2.0).abs() < 0.1]
            assert len(crossing) and float(crossing[:, 1].min()) > 0.86 - 0.06  # went through the gap
            assert float((pos[-1] - goal.double()).norm()) < float((pos[0] - goal.double()).norm())
    assert feasible >= 2


def test_large_constant_risk_keeps_away_or_slows_down(gap_world):
    goal = torch.tensor([3.5, 1.0, Z])
    base = MPPIPlanner(gap_world, PlannerConfig.paper(w_risk=0.0))
    risky = MPPIPlanner(gap_world, PlannerConfig.paper(w_risk=20.0), risk=ConstantRisk(0.15))
    clearance_gain, slower = [], []
    for seed in range(3):
        a = base.plan((0.5, 0.0, Z), ZERO, ZERO, goal, seed=seed)
        b = risky.plan((0.5, 0.0, Z), ZERO, ZERO, goal, seed=seed)
        assert b.cost_terms["risk"] >= 0.0 and "risk" not in a.cost_terms
        clearance_gain.append(b.min_clearance - a.min_clearance)
        pa, va = dense(a)
        pb, vb = dense(b)
        near_a = gap_world.signed_distance(pa) < 0.3
        near_b = gap_world.signed_distance(pb) < 0.3
        slower.append(float(vb.norm(dim=-1)[near_b].mean()) - float(va.norm(dim=-1)[near_a].mean()))
    assert np.mean(clearance_gain) > 0.0 or np.mean(slower) < 0.0


def test_same_seed_same_plan_different_seed_different(gap_world):
    planner = MPPIPlanner(gap_world, PlannerConfig.paper(n_iter=30))
    args = ((0.5, 0.0, Z), ZERO, ZERO, (3.5, 1.0, Z))
    a, b = planner.plan(*args, seed=7), planner.plan(*args, seed=7)
    c = planner.plan(*args, seed=8)
    assert torch.equal(a.waypoints, b.waypoints) and torch.equal(a.cost_history, b.cost_history)
    assert not torch.equal(a.waypoints, c.waypoints)
    g = torch.Generator().manual_seed(7)
    assert torch.equal(planner.plan(*args, generator=g).waypoints, a.waypoints)


def test_warm_start_and_shift(open_world):
    planner = MPPIPlanner(open_world, PlannerConfig.paper(n_iter=1, sigma=(1e-9, 1e-9, 0.0)))
    R0 = torch.tensor([[1.0, 1.0, Z], [2.0, -1.0, Z]])
    r = planner.plan((0.0, 0.0, Z), ZERO, ZERO, (3.0, 0.0, Z), warm_start=R0)
    torch.testing.assert_close(r.waypoints, R0, atol=1e-6, rtol=0)  # one near-zero-noise step
    r2 = planner.plan((0.0, 0.0, Z), ZERO, ZERO, (3.0, 0.0, Z), warm_start=r)
    torch.testing.assert_close(r2.waypoints, R0, atol=1e-6, rtol=0)
    shifted = r.shifted(1.0)
    p, _, _ = r.state_at(3.5)
    torch.testing.assert_close(shifted[0], p, atol=1e-5, rtol=0)
    torch.testing.assert_close(shifted[1], R0[1], atol=1e-5, rtol=0)  # clamped at the end point


def test_infeasible_start_is_flagged_never_nan():
    world = World([Box(center=(1.0, 0.0, Z), size=(0.2, 4.0, 1.5))], bounds=BOUNDS, esdf_resolution=0.05)
    planner = MPPIPlanner(world, PlannerConfig.paper(n_iter=20))
    # the vehicle's sphere (r = 0.06) already overlaps the wall at t = 0
    r = planner.plan((0.86, 0.0, Z), ZERO, ZERO, (3.0, 0.0, Z), seed=0)
    assert not r.feasible and not r.collision_free
    assert r.min_clearance < 0
    assert bool(torch.isfinite(r.waypoints).all()) and bool(torch.isfinite(r.coefficients).all())
    assert math.isfinite(r.cost)


@pytest.mark.parametrize("kwargs, match", [
    (dict(p0=(0.0, 0.0)), "p0"),
    (dict(v0=(0.0, float("nan"), 0.0)), "v0"),
    (dict(a0="abc"), "a0"),
    (dict(goal=(10.0, 0.0, Z)), "goal"),
    (dict(p0=(2.0, 0.0, Z)), "p0"),  # inside the wall
    (dict(warm_start=torch.zeros(3, 3)), "warm_start"),
])
def test_bad_input_raises_value_error_naming_the_argument(kwargs, match):
    world = World([Box(center=(2.0, 0.0, Z), size=(0.2, 1.0, 1.5))], bounds=BOUNDS, esdf_resolution=0.05)
    planner = MPPIPlanner(world, PlannerConfig.paper(n_iter=2))
    args = dict(p0=(0.0, 0.0, Z), v0=ZERO, a0=ZERO, goal=(4.0, 0.0, Z))
    args.update(kwargs)
    with pytest.raises((ValueError, TypeError), match=match):
        planner.plan(**args)
