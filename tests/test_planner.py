"""MPPI planner: solution quality on seeded scenes, safety flags, determinism, bad input."""

import math

import pytest
import reference_costs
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
    return World(
        [
            Box(center=(2.0, -0.6, Z), size=(0.2, 2.8, 1.5), name="wall_south"),
            Box(center=(2.0, 2.35, Z), size=(0.2, 1.3, 1.5), name="wall_north"),
        ],
        bounds=BOUNDS,
        esdf_resolution=0.05,
    )


def dense(result, n=501):
    t = torch.linspace(0, result.horizon, n, dtype=torch.float64)
    return evaluate(result.coefficients.double(), result.T, t, derivatives=1)


def test_paper_preset_and_validation():
    c = PlannerConfig.paper()
    assert (c.P, c.T, c.N, c.n_iter, c.sigma) == (2, 2.5, 50, 200, (0.15, 0.15, 0.0))
    for bad in (
        dict(T=0.0),
        dict(N=0),
        dict(temperature=-1.0),
        dict(sigma=(0.0, 0.0, 0.0)),
        dict(n_iter=1.5),
        dict(w_risk=float("nan")),
    ):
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


def test_cost_breakdown_is_computed_on_first_read_and_survives_pickling(open_world):
    import pickle

    planner = MPPIPlanner(open_world, PlannerConfig.paper(n_iter=5))
    start = ((0.0, 0.0, Z), ZERO, ZERO)
    r = planner.plan(*start, (4.0, 0.0, Z), seed=1)
    copy = pickle.loads(pickle.dumps(r))  # pickling reads the breakdown: no closure is pickled
    assert r._breakdown is None and copy.cost_terms == r.cost_terms
    goal = torch.tensor([4.0, 0.0, Z])
    batch = planner.trajectories(r.waypoints.unsqueeze(0), torch.tensor(start))
    # the plan's total cost under the planner's own cost function
    assert r.cost == pytest.approx(float(planner.total_cost(batch, goal)[0]), rel=1e-5)
    fresh = planner.plan(*start, (4.0, 0.0, Z), seed=1)
    assert fresh._terms is None and fresh.cost_terms == r.cost_terms  # lazily, the same numbers
    import dataclasses

    bare = dataclasses.replace(fresh, _terms=None, _breakdown=None)  # not made by plan()
    with pytest.raises(ValueError, match="no cost breakdown"):
        _ = bare.cost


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


def test_large_constant_risk_keeps_away(gap_world):
    """A constant bound of 15 cm penalises every sample time spent within 15 cm of an obstacle
    (rho = d_hat / d_obs - 1 > 0 there), whatever the speed: so the plan's clearance grows. (A
    bound that grows with speed would slow the plan down instead; that is the learned models'
    effect, tested with them.)"""
    goal = torch.tensor([3.5, 1.0, Z])
    base = MPPIPlanner(gap_world, PlannerConfig.paper(w_risk=0.0))
    risky = MPPIPlanner(gap_world, PlannerConfig.paper(w_risk=20.0), risk=ConstantRisk(0.15))
    for seed in range(3):
        a = base.plan((0.5, 0.0, Z), ZERO, ZERO, goal, seed=seed)
        b = risky.plan((0.5, 0.0, Z), ZERO, ZERO, goal, seed=seed)
        assert b.cost_terms["risk"] >= 0.0 and "risk" not in a.cost_terms
        assert b.min_clearance > a.min_clearance, (seed, a.min_clearance, b.min_clearance)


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


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(p0=(0.0, 0.0)), "p0"),
        (dict(v0=(0.0, float("nan"), 0.0)), "v0"),
        (dict(a0="abc"), "a0"),
        (dict(goal=(10.0, 0.0, Z)), "goal"),
        (dict(p0=(2.0, 0.0, Z)), "p0"),  # inside the wall
        (dict(warm_start=torch.zeros(3, 3)), "warm_start"),
    ],
)
def test_bad_input_raises_value_error_naming_the_argument(kwargs, match):
    world = World([Box(center=(2.0, 0.0, Z), size=(0.2, 1.0, 1.5))], bounds=BOUNDS, esdf_resolution=0.05)
    planner = MPPIPlanner(world, PlannerConfig.paper(n_iter=2))
    args = dict(p0=(0.0, 0.0, Z), v0=ZERO, a0=ZERO, goal=(4.0, 0.0, Z))
    args.update(kwargs)
    with pytest.raises((ValueError, TypeError), match=match):
        planner.plan(**args)


# ---------------------------------------------------------------------------- issue #9: a planner that gets there
def test_default_preset_adds_our_changes_and_paper_keeps_the_paper():
    d, p = PlannerConfig(), PlannerConfig.paper()
    assert (d.goal_metric, p.goal_metric) == ("geodesic", "euclidean")
    assert d.w_penetration > 0 and p.w_penetration == 0
    assert d.warm_start_candidates and d.recovery and not p.warm_start_candidates and not p.recovery
    assert d.stop_clearance is None and p.stop_clearance is False
    for bad in (
        dict(goal_metric="manhattan"),
        dict(route_lookaheads=(1.0, -1.0)),
        dict(recovery_iters=0),
        dict(w_penetration=-1.0),
        dict(stop_clearance="yes"),
        dict(route_lookaheads=1.0),
    ):
        name = next(iter(bad))
        with pytest.raises(ValueError, match=f"PlannerConfig.{name}"):
            PlannerConfig(**bad)


def test_fast_total_cost_equals_the_per_term_reference_with_geodesic_and_penetration(gap_world):
    planner = MPPIPlanner(gap_world, PlannerConfig(n_iter=2), risk=ConstantRisk(0.05))
    goal = torch.tensor([3.5, 1.0, Z])
    g = torch.Generator().manual_seed(0)
    noise = 0.4 * torch.randn(64, 2, 3, generator=g) * torch.tensor([1, 1, 0])
    R = torch.tensor([[2.0, 1.0, Z], [3.5, 1.0, Z]]) + noise
    start = torch.tensor([[0.5, 0.0, Z], [0.5, 0.2, 0.0], [0.0, 0.0, 0.0]])
    batch = planner.trajectories(R, start)
    ref = reference_costs.total(planner.terms, batch, goal)
    fast = planner.plan_cost(planner.context(start, goal))(R)  # the MPPI hot path
    torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(sum(planner.cost_breakdown(batch, goal).values()), ref, rtol=1e-5, atol=1e-4)
    names = {t.name for t in planner.terms}
    assert {"goal", "progress", "penetration", "risk"} <= names
    # the geodesic goal term reads the cost-to-go: behind the wall it exceeds the Euclidean distance
    behind = torch.tensor([[1.5, -1.0, Z], [1.5, 1.0, Z]])
    d = planner.cost_to_go(goal).distance(behind)
    euclid = (behind - goal).norm(dim=-1)
    assert float(d[0]) > float(euclid[0]) + 0.5 and float(d[1]) == pytest.approx(float(euclid[1]), abs=0.05)


def test_warm_start_candidates_pick_the_route_when_the_straight_line_is_blocked(gap_world):
    planner = MPPIPlanner(gap_world, PlannerConfig(w_risk=0.0))
    goal = (3.5, 1.0, Z)
    r = planner.plan((0.5, -1.0, Z), ZERO, ZERO, goal, seed=0)
    assert r.warm_start.startswith("route") and r.feasible
    # the straight line to the goal crosses the wall: it is a candidate but never the cheapest
    r2 = planner.plan(
        (0.5, -1.0, Z), ZERO, ZERO, goal, warm_start=torch.tensor([[2.0, -0.5, Z], [3.5, 1.0, Z]]), seed=0
    )
    assert r2.warm_start not in ("straight", "given")
    # far from obstacles, the route is the straight line: some candidate reaches the goal
    open_planner = MPPIPlanner(World([], bounds=BOUNDS, esdf_resolution=0.05), PlannerConfig(w_risk=0.0))
    r3 = open_planner.plan((0.0, 0.0, Z), ZERO, ZERO, (4.0, 0.0, Z), seed=0)
    assert r3.feasible and float((r3.waypoints[-1] - torch.tensor([4.0, 0.0, Z])).norm()) < 0.15


def test_geodesic_progress_rule_accepts_a_detour_the_euclidean_rule_rejects(gap_world):
    # p0 west of the wall, the goal just east of it: r2 at (1.6, 1.0), in front of the gap, is
    # farther from the goal in a straight line than p0 (2.8 m vs 0.9 m) but nearer along the way
    # through the gap (~3.3 m vs ~5.4 m)
    p0, goal = (1.7, -1.6, Z), (2.6, -1.6, Z)
    R = torch.tensor([[1.6, 0.0, Z], [1.6, 1.0, Z]])
    kw = dict(n_iter=1, sigma=(1e-9, 1e-9, 0.0), warm_start_candidates=False, recovery=False, w_risk=0.0)
    geo = MPPIPlanner(gap_world, PlannerConfig(**kw)).plan(p0, ZERO, ZERO, goal, warm_start=R)
    euc = MPPIPlanner(gap_world, PlannerConfig(goal_metric="euclidean", **kw)).plan(p0, ZERO, ZERO, goal, warm_start=R)
    assert geo.progress_ok and not euc.progress_ok


def test_unreachable_goal_raises_naming_the_goal():
    ring = [
        Box(center=(3.0, 1.0, Z), size=(1.2, 0.2, 1.5)),
        Box(center=(3.0, -1.0, Z), size=(1.2, 0.2, 1.5)),
        Box(center=(2.5, 0.0, Z), size=(0.2, 2.2, 1.5)),
        Box(center=(3.5, 0.0, Z), size=(0.2, 2.2, 1.5)),
    ]
    planner = MPPIPlanner(World(ring, bounds=BOUNDS, esdf_resolution=0.05), PlannerConfig(n_iter=2))
    with pytest.raises(ValueError, match=r"goal \(3, 0, 0.75\) cannot be reached from p0"):
        planner.plan((0.5, 0.0, Z), ZERO, ZERO, (3.0, 0.0, Z))
    with pytest.raises(ValueError, match=r"goal \(2.65, 0, 0.75\) cannot be planned to"):  # in the inflation
        planner.plan((0.5, 0.0, Z), ZERO, ZERO, (2.65, 0.0, Z))


def test_stop_clearance_rejects_a_stop_next_to_an_obstacle(gap_world):
    kw = dict(n_iter=1, sigma=(1e-9, 1e-9, 0.0), warm_start_candidates=False, recovery=False)
    risky = MPPIPlanner(gap_world, PlannerConfig(**kw), risk=ConstantRisk(0.1))
    assert risky.stop_bound == pytest.approx(0.1)
    assert MPPIPlanner(gap_world, PlannerConfig(w_risk=0.0)).stop_bound is None
    assert MPPIPlanner(gap_world, PlannerConfig.paper(), risk=ConstantRisk(0.1)).stop_bound is None
    # a plan that stops 5 cm (sphere clearance) in front of the wall's west face at x = 1.9
    R = torch.tensor([[1.0, -0.5, Z], [1.9 - 0.06 - 0.05, -0.5, Z]])
    r = risky.plan((0.5, -0.5, Z), ZERO, ZERO, (3.5, 1.0, Z), warm_start=R)
    assert r.collision_free and r.progress_ok and not r.stop_ok and not r.feasible and r.stall
    lax = MPPIPlanner(
        gap_world, PlannerConfig(stop_clearance=False, bound_clearance=False, **kw), risk=ConstantRisk(0.1)
    )
    r2 = lax.plan((0.5, -0.5, Z), ZERO, ZERO, (3.5, 1.0, Z), warm_start=R)
    assert r2.feasible and r2.stop_ok


def test_bound_clearance_keeps_the_path_a_bound_away(gap_world):
    """The planner's half of the guarantee (torch_mppi.safety): a plan whose path passes closer
    to an obstacle than its bound is not sent, with or without the rule's counterpart in the
    cost; from a start already closer than the bound a plan may leave but not come closer."""
    kw = dict(n_iter=1, sigma=(1e-9, 1e-9, 0.0), warm_start_candidates=False, recovery=False, stop_clearance=False)
    strict = MPPIPlanner(gap_world, PlannerConfig(**kw), risk=ConstantRisk(0.1))
    lax = MPPIPlanner(gap_world, PlannerConfig(bound_clearance=False, **kw), risk=ConstantRisk(0.1))
    # passes 5 cm (sphere clearance) from the wall's west face at x = 1.9, then turns away
    R = torch.tensor([[1.9 - 0.06 - 0.05, -0.5, Z], [1.2, -1.5, Z]])
    a = strict.plan((0.5, -0.5, Z), ZERO, ZERO, (1.2, -1.6, Z), warm_start=R)
    b = lax.plan((0.5, -0.5, Z), ZERO, ZERO, (1.2, -1.6, Z), warm_start=R)
    assert a.collision_free and not a.feasible and b.feasible
    assert 0.0 < b.min_clearance < 0.1
    # from 5 cm away, moving away from the wall: allowed (never closer than it starts)
    start = (1.9 - 0.06 - 0.05, -0.5, Z)
    away = torch.tensor([[1.2, -0.5, Z], [0.8, -0.5, Z]])
    c = strict.plan(start, ZERO, ZERO, (0.5, -0.5, Z), warm_start=away)
    assert c.feasible and c.min_clearance == pytest.approx(0.05, abs=2e-3)


def test_extreme_inputs_are_blamed_on_themselves():
    import torch_mppi.planner as pl

    for bad, field in (
        (dict(sigma=(1e20, 0.1, 0.0)), "sigma"),
        (dict(temperature=1e-45), "temperature"),
        (dict(check_dt=1e300), "check_dt"),
        (dict(w_risk=1e30), "w_risk"),
    ):
        with pytest.raises(ValueError, match=f"PlannerConfig.{field}"):
            PlannerConfig(**bad)
    assert pl.MAX_CHECK_DT <= 0.02
    world = World([], bounds=((-1.0, -1.0, 0.0), (5.0, 1.0, 1.5)))
    planner = MPPIPlanner(world, PlannerConfig.paper(n_iter=2))
    with pytest.raises(ValueError, match="v0 must be"):
        planner.plan((0, 0, 0.75), (1e30, 0, 0), (0, 0, 0), goal=(4, 0, 0.75))
    with pytest.raises(ValueError, match="a0 must be"):
        planner.plan((0, 0, 0.75), (0, 0, 0), (0, 0, 1e6), goal=(4, 0, 0.75))


def test_exact_check_is_conservative_at_the_coarsest_step():
    """At check_dt = MAX_CHECK_DT the swept sphere is inflated by the chord bound: a plan that
    passes the coarse check also passes a fine one (never the other way round)."""
    from torch_mppi.planner import MAX_CHECK_DT
    from torch_mppi.world import Box

    world = World([Box(center=(2.0, 0.0, 0.75), size=(0.2, 1.0, 1.5))], bounds=((-1.0, -2.0, 0.0), (6.0, 2.0, 1.5)))
    coarse = MPPIPlanner(world, PlannerConfig.paper(check_dt=MAX_CHECK_DT, n_iter=30))
    fine = MPPIPlanner(world, PlannerConfig.paper(check_dt=0.001, n_iter=30))
    for seed in range(4):
        r = coarse.plan((0, 0, 0.75), (0.5, 0, 0), (0, 0, 0), goal=(4, 0.0, 0.75), seed=seed)
        if r.collision_free:
            assert fine.exact_check(r.coefficients)[1]


def test_learned_bound_refuses_a_planner_of_another_horizon():
    from pathlib import Path

    import risk_models

    mlp = risk_models.load(Path(__file__).resolve().parents[1] / "checkpoints" / "crazyflie2_mlp")
    world = World([], bounds=((-1.0, -1.0, 0.0), (5.0, 1.0, 1.5)))
    MPPIPlanner(world, PlannerConfig.paper(n_iter=1), risk=mlp)  # the trained 5 s horizon
    with pytest.raises(ValueError, match="horizon"):
        MPPIPlanner(world, PlannerConfig.paper(T=2.0, n_iter=1), risk=mlp)


def test_exact_check_verdict_equals_python_fcl_on_every_chord():
    """The shortcuts of the exact check (an overlapping sample decides; the Lipschitz chord bound
    skips far chords) give the verdict of python-fcl run on every chord's swept capsule."""
    import numpy as np

    from torch_mppi.trajectory import min_jerk_coefficients
    from torch_mppi.world import Cylinder, Sphere

    world = World(
        [
            Box(center=(1.5, 0.1, 0.75), size=(0.3, 0.6, 1.5), yaw=0.4),
            Cylinder(center=(2.6, -0.4, 0.75), radius=0.2, height=1.5),
            Sphere(center=(3.2, 0.4, 0.8), radius=0.25),
        ],
        bounds=((-1.0, -1.5, 0.0), (5.0, 1.5, 1.5)),
    )
    planner = MPPIPlanner(world, PlannerConfig.paper(n_iter=1))
    check = planner._safety
    gen = torch.Generator().manual_seed(3)
    start = torch.tensor([[0.0, 0.0, 0.75], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    verdicts = []
    for _ in range(60):
        R = torch.tensor([[2.0, 0.0, 0.75], [4.0, 0.0, 0.75]], dtype=torch.float64)
        R += torch.randn(2, 3, generator=gen, dtype=torch.float64) * torch.tensor([0.6, 0.6, 0.1])
        coeffs = min_jerk_coefficients(start[0], start[1], start[2], R, planner.config.T)
        clearance, free = planner.exact_check(coeffs)
        pos, _, acc, jerk = evaluate(coeffs, planner.config.T, check._t, derivatives=3)
        dt = check._dt
        swept = check.radius + (float(acc.norm(dim=-1).max()) + float(jerk.norm(dim=-1).max()) * dt) * dt * dt / 8
        p = pos.numpy()
        brute = not bool(np.asarray(world.collides_segments(p[:-1], p[1:], swept)).any())
        assert free == brute, (R, clearance)
        verdicts.append(free)
    assert 5 <= sum(verdicts) <= 55  # both verdicts are exercised
