"""The cost sees what the exact check sees (issue #27): a sample the cost scores as clear and
within its bound passes the exact check.

Over random worlds (boxes with yaw, cylinders, spheres, thin walls, some below the ceiling so the
3-D layer is used), random starts in motion and random waypoint samples, every sample whose
obstacle and penetration terms are zero must be collision-free for the exact check (python-fcl on
the swept sphere), and of those whose bound-clearance term is zero too, >= 99.9 % must pass the
check's bound rule. The blind field (``clearance="samples"``, the ESDF at the sample times only)
must fail the same test: that is what makes it a test of the interval bound.
"""

from __future__ import annotations

import functools
import gc
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torch_mppi import Box, Cylinder, MPPIPlanner, PlannerConfig, Sphere, World
from torch_mppi.clearance import hermite_weights, interval_bound
from torch_mppi.costs import call_estimator
from torch_mppi.trajectory import evaluate, min_jerk_coefficients

BOUNDS = ((0.0, 0.0, 0.0), (6.0, 4.0, 1.5))


class SpeedBound:
    """A per-sample bound that grows with the sample's top speed (like the v_max-linear model)."""

    def __init__(self, base: float, slope: float):
        self.base, self.slope = base, slope

    def __call__(self, batch):
        return self.base + self.slope * batch.vel.norm(dim=-1).amax(-1)


def random_world(rng: np.random.Generator) -> World:
    obstacles = []
    for _ in range(int(rng.integers(6, 14))):
        c = rng.uniform((1.0, 0.3, 0.0), (5.5, 3.7, 0.0))
        kind = rng.integers(4)
        low = rng.random() < 0.25  # some stop below the ceiling: the ESDF's 3-D layer
        h = 0.9 if low else 1.5
        if kind == 0:
            obstacles.append(
                Box((c[0], c[1], h / 2), tuple(rng.uniform(0.05, 0.5, 2)) + (h,), yaw=rng.uniform(0, math.pi))
            )
        elif kind == 1:
            obstacles.append(Cylinder((c[0], c[1], h / 2), radius=float(rng.uniform(0.03, 0.2)), height=h))
        elif kind == 2:  # a thin wall
            obstacles.append(
                Box((c[0], c[1], h / 2), (0.02, float(rng.uniform(0.3, 1.0)), h), yaw=rng.uniform(0, math.pi))
            )
        else:
            obstacles.append(Sphere((c[0], c[1], float(rng.uniform(0.3, 1.2))), radius=float(rng.uniform(0.05, 0.2))))
    return World(obstacles, BOUNDS)


@functools.lru_cache(maxsize=32)
def world_of(seed: int) -> World:
    return random_world(np.random.default_rng(seed))


def scene(seed: int, clearance: str, n: int = 320, draw: int | None = None):
    """A world, a planner on it with a per-sample bound, a clear start in motion and ``n``
    waypoint samples around the line ahead (``draw``: another draw of the bound, start and
    samples in the same world; None: the world's own)."""
    world = world_of(seed)
    rng = np.random.default_rng([seed, 1] if draw is None else [seed, 2, draw])
    risk = SpeedBound(float(rng.uniform(0.005, 0.02)), float(rng.uniform(0.0, 0.01)))
    config = PlannerConfig.fast(
        clearance=clearance, N=n, goal_metric="euclidean", warm_start_candidates=False, recovery=False
    )
    planner = MPPIPlanner(world, config, risk=risk)
    while True:
        p0 = rng.uniform((0.4, 1.0, 0.5), (1.5, 3.0, 1.0))
        if float(world.signed_distance(torch.tensor(p0), radius=config.vehicle_radius)) > 0.02:
            break
    v0 = np.array([rng.uniform(0.5, 2.5), rng.uniform(-0.5, 0.5), 0.0])
    a0 = np.append(rng.normal(0, 1.0, 2), 0.0)
    r1 = p0 + np.array([rng.uniform(1.0, 2.0), rng.uniform(-0.5, 0.5), 0.0])
    R = torch.tensor(np.stack([r1, r1 + np.array([rng.uniform(1.0, 2.0), rng.uniform(-0.5, 0.5), 0.0])]))
    samples = R.float() + torch.from_numpy(rng.normal(0, (0.3, 0.3, 0.05), (n, 2, 3))).float()
    lo, hi = torch.tensor(BOUNDS[0]) + 0.3, torch.tensor(BOUNDS[1]) - 0.3
    samples = torch.maximum(torch.minimum(samples, hi), lo)
    start = torch.tensor(np.stack([p0, v0, a0]), dtype=torch.float32)
    return planner, start, samples


def scored(planner: MPPIPlanner, start: torch.Tensor, samples: torch.Tensor):
    """Per sample, as the planner's cost scores it: (clear, within its bound)."""
    terms = planner.plan_cost(planner.context(start, samples[0, -1])).breakdown(samples)
    return ((terms["obstacle"] == 0) & (terms["penetration"] == 0)).numpy(), (terms["bound"] == 0).numpy()


def exact(planner: MPPIPlanner, start: torch.Tensor, samples: torch.Tensor):
    """Per sample, as the exact check judges it: (collision-free, keeps the bound rule)."""
    d_hat = call_estimator(planner.risk, planner.trajectories(samples, start))
    r = planner.config.vehicle_radius
    d0 = float(planner.world.signed_distance(start[0].double(), radius=r))
    free, bound_ok = [], []
    p0, v0, a0 = start.double()
    for i in range(len(samples)):
        coeffs = min_jerk_coefficients(p0, v0, a0, samples[i].double(), planner.config.T)
        clearance, ok = planner.exact_check(coeffs)
        free.append(ok)
        bound_ok.append(ok and clearance >= min(float(d_hat[i]), d0) - 1e-9)
    return np.array(free), np.array(bound_ok)


def verdicts(planner: MPPIPlanner, start: torch.Tensor, samples: torch.Tensor):
    """Per sample: (scored clear, scored within bound, exact collision-free, exact bound rule)."""
    return (*scored(planner, start, samples), *exact(planner, start, samples))


@functools.lru_cache(maxsize=32)
def exact_of(seed: int):
    """The exact verdicts of a scene's samples: the same for both clearance modes (the check and
    the bound do not read the cost's clearance), so they are computed once per scene."""
    return exact(*scene(seed, "interval"))


def tally(clearance: str, seeds) -> dict:
    out = {"clear": 0, "clear_colliding": 0, "within": 0, "within_bound_failed": 0, "colliding": 0}
    for seed in seeds:
        clear, within = scored(*scene(seed, clearance))
        free, bound_ok = exact_of(seed)
        out["clear"] += int(clear.sum())
        out["clear_colliding"] += int((clear & ~free).sum())
        both = clear & within
        out["within"] += int(both.sum())
        out["within_bound_failed"] += int((both & ~bound_ok).sum())
        out["colliding"] += int((~free).sum())
    return out


SEEDS = range(12)


@pytest.fixture(scope="module", autouse=True)
def free_worlds():
    """The cached worlds (each with its ESDF) are freed when the module is done."""
    yield
    world_of.cache_clear()
    exact_of.cache_clear()
    gc.collect()


@pytest.fixture(scope="module")
def interval_tally():
    return tally("interval", SEEDS)


@pytest.mark.slow
def test_interval_cost_agrees_with_exact_check(interval_tally):
    t = interval_tally
    print("interval:", t)  # pytest -s shows the counts (docs/results/issue27/README.md)
    # the scenes are not trivial: many samples collide, many are clear
    assert t["colliding"] > 300 and t["clear"] > 1000 and t["within"] > 1000, t
    assert t["clear_colliding"] == 0, t
    assert t["within_bound_failed"] <= 0.001 * t["within"], t


def test_blind_cost_fails_the_same_test(interval_tally):
    t = tally("samples", SEEDS)
    print("samples:", t)
    assert t["clear_colliding"] > 0 or t["within_bound_failed"] > 0.001 * t["within"], t
    # and the interval bound does not buy its agreement by calling everything unclear
    assert interval_tally["clear"] >= 0.8 * t["clear"], (interval_tally, t)


@settings(max_examples=8, deadline=None, derandomize=True)
@given(seed=st.sampled_from(list(SEEDS)), draw=st.integers(0, 10**6))
def test_interval_cost_never_calls_a_colliding_sample_clear(seed, draw):
    """New bounds, starts and samples (the worlds, with their ESDFs, are the tally's)."""
    clear, _, free, _ = verdicts(*scene(seed, "interval", n=64, draw=draw))
    assert not (clear & ~free).any()


@pytest.mark.slow
def test_interval_bound_is_a_lower_bound_of_the_distance_to_a_set():
    """The ball cover (module doc) never exceeds the true minimum over the chord, for a point
    set: random points, chords and their exact minimum distance."""
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(40, 3, generator=g, dtype=torch.float64)
    a, b = torch.rand(2000, 3, generator=g, dtype=torch.float64), torch.rand(2000, 3, generator=g, dtype=torch.float64)
    s = torch.linspace(0, 1, 2001, dtype=torch.float64)
    chord = a[:, None] + s[None, :, None] * (b - a)[:, None]  # (M, S, 3)
    dist = lambda q: torch.cdist(q.reshape(-1, 3), pts).amin(-1).reshape(q.shape[:-1])  # noqa: E731
    true_min = dist(chord).amin(-1)
    bound = interval_bound(dist(a), dist(b), ((b - a) ** 2).sum(-1))
    assert bool((bound <= true_min + 1e-12).all())
    # and it is much tighter than the Lipschitz bound on average
    lips = (dist(a) + dist(b) - (b - a).norm(dim=-1)) / 2
    assert float((true_min - bound).mean()) < 0.5 * float((true_min - lips).mean())


def test_hermite_weights_reproduce_the_spline_inside_an_interval():
    c = min_jerk_coefficients(
        torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64),
        torch.tensor([1.0, 0.5, 0.0], dtype=torch.float64),
        torch.tensor([0.0, 2.0, 0.0], dtype=torch.float64),
        torch.tensor([[2.0, 1.0, 0.5], [3.0, -1.0, 0.5]], dtype=torch.float64),
        2.5,
    )
    W = hermite_weights(10, 0.1)
    for t0 in (0.0, 1.3, 2.45, 4.9):  # 2.45: across the waypoint at 2.5 s
        p, v, a = evaluate(c, 2.5, torch.tensor([t0, t0 + 0.1], dtype=torch.float64), 2)
        rows = torch.stack([p[0], p[1], v[0], v[1], a[0], a[1], torch.zeros(3), torch.zeros(3)])
        t = t0 + torch.arange(11, dtype=torch.float64) * 0.01
        assert torch.allclose(W @ rows, evaluate(c, 2.5, t, 0)[0], atol=1e-6)


def test_an_unfused_estimator_leaves_the_distance_on_the_batch():
    """The need is computed before the distance; a batch view made for an estimator without a
    fused form then must not stay without the distance (planner.trajectories, total_cost)."""
    planner, start, samples = scene(0, "interval", n=32)
    batch = planner.trajectories(samples, start)
    assert batch.distance is not None
    torch.testing.assert_close(batch.distance, planner.samples(samples, start).distance.t())
    goal = samples[0, -1]
    torch.testing.assert_close(planner.total_cost(batch, goal).isfinite(), torch.ones(32, dtype=torch.bool))


def test_each_plan_reads_its_own_d_hat():
    """The risk and bound terms of one plan share one fold (one d_hat per evaluation); another
    plan's context (other inputs) never reads a d_hat memoised for the first."""
    from torch_mppi.costs import d_hat_fold

    planner, start, samples = scene(1, "interval", n=16)
    a, b = planner.context(start), planner.context(start)
    assert d_hat_fold(planner.risk, a) is d_hat_fold(planner.risk, a)
    assert d_hat_fold(planner.risk, a) is not d_hat_fold(planner.risk, b)
    s = planner.samples(samples, start)
    first = s.memo(lambda _: torch.zeros(16))
    other = s.memo(lambda _: torch.ones(16))  # another function: its own value
    assert float(first.sum()) == 0 and float(other.sum()) == 16


def test_from_a_start_closer_than_its_bound_moving_away_is_within_the_bound():
    """The rule's second branch: from a start closer than d_hat the plan must never come closer
    than it starts. Leaving the wall is scored within the bound and passes the check; heading
    into it is priced and refused."""
    from torch_mppi import ConstantRisk

    world = World([Box((2.0, 2.0, 0.75), (2.0, 0.1, 1.5))], BOUNDS)  # a wall, faces at y = 1.95, 2.05
    planner = MPPIPlanner(world, PlannerConfig.fast(goal_metric="euclidean"), risk=ConstantRisk(0.04))
    r = planner.config.vehicle_radius
    p0 = (2.0, 2.05 + r + 0.01, 0.75)  # 1 cm from the wall, bound 4 cm
    start = torch.tensor([p0, (0.0, 0.5, 0.0), (0.0, 0.0, 0.0)])
    away = torch.tensor([[[2.3, 2.9, 0.75], [2.8, 3.5, 0.75]]])
    along_in = torch.tensor([[[3.0, 2.05 + r + 0.002, 0.75], [4.5, 2.05 + r + 0.002, 0.75]]])
    terms = planner.plan_cost(planner.context(start, away[0, -1])).breakdown(torch.cat([away, along_in]))
    assert float(terms["bound"][0]) == 0.0 and float(terms["bound"][1]) > 0.0
    p, v, a = start.double()
    d0 = float(world.signed_distance(p, radius=r))
    for R, accepted in ((away[0], True), (along_in[0], False)):
        clearance, free = planner.exact_check(min_jerk_coefficients(p, v, a, R.double(), planner.config.T))
        assert free and (clearance >= min(0.04, d0) - 1e-9) == accepted
