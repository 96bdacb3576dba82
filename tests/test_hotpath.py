"""The planner's fused hot path (issue #11 §2) equals the generic per-term / per-feature reference.

The planner samples trajectories time-major (:class:`torch_mppi.samples.Samples`, ``X (3, 4K, N)``);
every cost term has one time-major integrand and the risk estimators a per-plan fused form (the
MLP's features and first layer folded into one product).  Here every fast result is compared with
the same quantity computed by the readable reference forms (``tests/reference_costs.py``) from a
plain ``TrajectoryBatch`` holding contiguous copies of the same samples, to float32 rounding.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import reference_costs as reference
import torch

import risk_models
from risk_models.features import trajectory_features
from torch_mppi.costs import ConstantRisk
from torch_mppi.planner import MPPIPlanner, PlannerConfig
from torch_mppi.trajectory import TrajectoryBatch
from torch_mppi.world import Box, Cylinder, World

ROOT = Path(__file__).resolve().parents[1]
Z = 0.75
BOUNDS = ((0.0, 0.0, 0.0), (6.0, 4.0, 1.5))


@pytest.fixture(scope="module")
def world():
    return World(
        [
            Box(center=(2.5, 1.5, 0.75), size=(0.4, 0.6, 1.5), yaw=0.3),
            Cylinder(center=(4.0, 2.8, 0.75), radius=0.15, height=1.5),
            Box(center=(3.2, 0.8, 0.4), size=(0.3, 0.3, 0.8)),
        ],
        BOUNDS,
    )


@pytest.fixture(scope="module")
def mlp():
    return risk_models.load(
        str(ROOT / "checkpoints" / "crazyflie2_mlp_scalar_issue19")
    )  # a scalar MLP (tubes: test_tube)


def _inner(risk):
    """The MLPRisk inside a calibrated wrapper (or the estimator itself)."""
    return getattr(risk, "estimator", risk)


def random_waypoints(N, seed, spread=0.6):
    g = torch.Generator().manual_seed(seed)
    R = torch.tensor([[2.0, 2.0, Z], [5.0, 3.0, Z]]) + spread * torch.randn(N, 2, 3, generator=g) * torch.tensor(
        [1, 1, 0.3]
    )
    start = torch.tensor([[0.5, 0.5, Z], [0.8, 0.3, 0.1], [0.5, -1.0, 0.4]])
    return R, start


def generic_batch(b: TrajectoryBatch) -> TrajectoryBatch:
    """The same samples in a plain batch (contiguous copies)."""
    return TrajectoryBatch(
        pos=b.pos.contiguous().clone(),
        vel=b.vel.contiguous().clone(),
        acc=b.acc.contiguous().clone(),
        jerk=b.jerk.contiguous().clone(),
        t=b.t.clone(),
        weights=b.weights.clone(),
        distance=b.distance.contiguous().clone(),
    )


def assert_close(fast, ref, rel=1e-5):
    scale = max(1.0, float(ref.abs().max()))
    assert float((fast - ref).abs().max()) <= rel * scale, (float((fast - ref).abs().max()), scale)


@pytest.mark.parametrize(
    "config", [PlannerConfig.paper(), PlannerConfig(w_penetration=1000.0)], ids=["paper", "default"]
)
def test_every_fast_term_and_the_total_equal_the_reference(world, mlp, config):
    planner = MPPIPlanner(world, config, risk=mlp)
    goal = torch.tensor([5.5, 3.5, Z])
    R, start = random_waypoints(257, 1)
    with torch.inference_mode():
        ctx = planner.context(start, goal)
        cost = planner.plan_cost(ctx)
        s = cost.samples(R)
        X_before = s.X.clone()
        ref = generic_batch(s.batch)
        speed, thrust, jerk, fz = s.kinematics
        for fast_q, ref_q in ((speed, ref.speed), (thrust, ref.thrust_norm), (jerk, ref.jerk_norm)):
            assert_close(fast_q.t(), ref_q)
        assert_close(fz.t(), ref.thrust[..., 2])
        assert_close(
            s.sq.view(3, s.K, -1).permute(2, 0, 1),
            torch.stack([(x * x).sum(-1) for x in (ref.vel, ref.acc, ref.jerk)], 1),
        )
        total_ref = 0
        for term in planner.terms:
            c_ref = reference.cost(term, ref, goal)
            # the term's integrand for this plan, integrated with its weights (tiled over its blocks)
            I = term.prepare(ctx)(s)
            assert I.shape == (term.time_major_rows * s.K, s.N)
            w = (term.weight * term.quadrature(s.weights)).repeat(term.time_major_rows)
            assert_close(I.t() @ w, c_ref)
            assert_close(term(ref, goal), c_ref)  # on a batch from elsewhere: the same integrand, converted
            total_ref = total_ref + c_ref
        # the MPPI hot path: each integrand once, accumulated group by group
        assert_close(cost.total(s), total_ref)
        out = torch.empty(R.shape[0])
        cost(R, out=out)
        assert_close(out, total_ref)
        assert_close(planner.total_cost(s, goal), total_ref)
        assert_close(planner.total_cost(ref, goal), total_ref)  # a batch without a common start
        parts = cost.breakdown(R)
        assert_close(sum(parts.values()), total_ref)
        for name in ("goal", "progress", "risk"):
            assert_close(parts[name], sum(reference.cost(t, ref, goal) for t in planner.terms if t.name == name))
        # nothing in the hot path writes into the samples
        assert torch.equal(s.X, X_before)
    names = {t.name for t in planner.terms}
    assert {"goal", "progress", "constraints", "obstacle", "risk"} <= names


@pytest.mark.parametrize("N", [2, 64, 1000])
@pytest.mark.parametrize(
    "v0",
    [(0.8, 0.3, 0.1), (0.07, 0.02, 0.0), (0.0, 0.0, 0.3)],
    ids=["moving", "slow-heading-blend", "vertical-fallback"],
)
def test_fused_mlp_bound_equals_the_reference(world, mlp, N, v0):
    """The MLP's per-plan fused form (features and first layer folded into one product) gives
    the bound of the reference features -> net, for a start in motion (heading folded), a slow
    start (heading blended per sample) and a vertical one (world-x fallback), through the
    calibrated wrapper and on the planner's batch views."""
    planner = MPPIPlanner(world, PlannerConfig.paper(N=max(N, 2)), risk=mlp)
    est = _inner(mlp)
    R, start = random_waypoints(N, N, spread=1.5)  # fast and slow, turning trajectories
    start[1] = torch.tensor(v0)
    if N >= 64:  # some samples with r_P near p0: mean velocity below the heading thresholds
        R[: N // 8, -1] = start[0] + 0.01 * torch.randn(N // 8, 3)
    with torch.inference_mode():
        ctx = planner.context(start)
        s = planner.samples(R, start)
        ref = generic_batch(s.batch)
        f_ref = trajectory_features(ref, est.spec)
        assert f_ref.shape == (N, est.spec.n_features)
        assert_close(est.features(s.batch), f_ref)  # the generic features on the strided views
        assert_close(est(s.batch), est(ref))
        assert_close(est.fused(ctx)(s), est(ref), rel=2e-5)
        assert_close(mlp.fused(ctx)(s), mlp(ref), rel=2e-5)
        risk_term = next(t for t in planner.terms if t.name == "risk")
        assert_close(risk_term.prepare(ctx)(s).t() @ s.weights, reference.cost(risk_term, ref, None) / risk_term.weight)


def test_a_plan_cost_only_sees_samples_of_its_own_start(world, mlp):
    """A folding is only valid for the start it was made for (applied to samples from another
    start it is wrong), so a plan's cost builds its samples itself, from its context's start:
    two plans from two starts each equal their own reference, whatever the order."""
    planner = MPPIPlanner(world, PlannerConfig.paper(), risk=mlp)
    R, start = random_waypoints(64, 7)
    other = start.clone()
    other[1] = torch.tensor([-0.4, 0.9, 0.0])
    risk_term = next(t for t in planner.terms if t.name == "risk")
    goal = torch.tensor([5.5, 3.5, Z])
    with torch.inference_mode():
        s_other = planner.samples(R, other)
        stale = mlp.fused(planner.context(start))(s_other)
        assert float((stale - mlp(generic_batch(s_other.batch))).abs().max()) > 1e-4  # the reason
        costs = {tuple(x.flatten().tolist()): planner.plan_cost(planner.context(x, goal)) for x in (start, other)}
        for x in (other, start, other):
            cost = costs[tuple(x.flatten().tolist())]
            s = cost.samples(R)
            assert torch.equal(s.start, x)
            ref = reference.cost(risk_term, generic_batch(s.batch), None)
            assert_close(cost.breakdown(R)["risk"], ref, rel=2e-5)


def test_fused_estimators_follow_their_state(world):
    """Wrappers read their offset at every call (the adaptive one changes it between plans) and
    an estimator without a fused form is called on the batch views."""
    from risk_models.adaptive import AdaptiveConformal
    from torch_mppi.costs import fused_estimator

    planner = MPPIPlanner(world, PlannerConfig.paper(), risk=ConstantRisk(0.03))
    R, start = random_waypoints(16, 4)
    ctx = planner.context(start)
    s = planner.samples(R, start)
    calls = []

    def plain(batch):
        calls.append(batch.pos.shape)
        return batch.pos.new_full(batch.pos.shape[:-2], 0.02)

    f = fused_estimator(plain, ctx)
    assert float(f(s)[0]) == pytest.approx(0.02) and calls == [(16, s.K, 3)]
    lin = risk_models.load(str(ROOT / "checkpoints" / "crazyflie2_vmax_linear"))
    with torch.inference_mode():
        assert_close(fused_estimator(lin, ctx)(s), lin(generic_batch(s.batch)))  # v_max from the squared speeds
    ad = AdaptiveConformal(ConstantRisk(0.03), alpha=0.05)
    g = fused_estimator(ad, ctx)
    before = float(g(s)[0])
    ad.update(d_flown=0.05, d_hat=0.03)  # a miss: the offset grows, through the public update
    assert ad.offset > 0 and float(g(s)[0]) == pytest.approx(before + ad.offset)


def test_fast_paths_do_not_depend_on_a_previous_call(world):
    """Two batches of different sizes in turn: each result equals its own reference."""
    planner = MPPIPlanner(world, PlannerConfig.paper(), risk=ConstantRisk(0.03))
    goal = torch.tensor([5.5, 3.5, Z])
    with torch.inference_mode():
        for N, seed in ((31, 0), (300, 1), (31, 2)):
            R, start = random_waypoints(N, seed)
            cost = planner.plan_cost(planner.context(start, goal))
            ref = reference.total(planner.terms, generic_batch(cost.samples(R).batch), goal)
            torch.testing.assert_close(cost(R), ref, rtol=1e-5, atol=1e-5)


def test_fast_flatness_and_goal_integrands_with_every_limit_active(world):
    """Tight limits so that all four excesses are non-zero somewhere: the fused integrand is the
    sum of :meth:`FlatnessConstraints.violations` (the per-part reference) on both layouts."""
    from torch_mppi.costs import FlatnessConstraints, GoalCost, ProgressCost

    planner = MPPIPlanner(world, PlannerConfig.paper(), risk=None)
    R, start = random_waypoints(64, 3, spread=1.5)
    term = FlatnessConstraints(1.0, v_max=0.5, thrust_max=10.0, tilt_max=0.05, body_rate_max=0.05)
    goal = torch.tensor([5.5, 3.5, Z])
    with torch.inference_mode():
        s = planner.samples(R, start)
        ref = generic_batch(s.batch)
        parts = reference.violations(term, ref)  # (N, 4, K)
        assert bool((parts.amax(dim=(0, 2)) > 0).all())  # every part active
        K = s.K
        tm = term.time_major(s, goal).view(4, K, -1)  # rows speed, thrust, tilt, body rate
        assert_close(tm.permute(2, 0, 1), parts)
        assert_close(term.violations(ref), parts)
        assert_close(term.integrand(ref, goal), parts.sum(dim=-2))
        for t in (GoalCost(1.0), ProgressCost(1.0)):
            assert_close(t.time_major(s, goal).t(), (ref.pos - goal).norm(dim=-1))
            assert_close(t.integrand(ref, goal), (ref.pos - goal).norm(dim=-1))


def test_planning_leaves_the_allocator_alone_until_asked(monkeypatch):
    """The library changes no process-wide setting by itself: a plan never calls mallopt; the
    explicit opt-in does, once, and can be switched off from the environment."""
    import ctypes

    from torch_mppi import allocator, tune_allocator

    calls = []
    real_cdll = ctypes.CDLL

    def spy(name, *a, **kw):
        lib = real_cdll(name, *a, **kw)
        calls.append(name)
        return lib

    monkeypatch.setattr(ctypes, "CDLL", spy)
    allocator.forget_outcome()
    w = World([Box(center=(2.5, 1.5, 0.75), size=(0.4, 0.6, 1.5))], BOUNDS)
    MPPIPlanner(w, PlannerConfig.paper(n_iter=2), risk=ConstantRisk(0.03)).plan(
        (0.5, 0.5, Z), (0, 0, 0), (0, 0, 0), (5.0, 3.0, Z)
    )
    assert calls == [] and allocator.outcome() is None
    monkeypatch.setenv("TORCH_MPPI_KEEP_HEAP", "0")
    assert tune_allocator() is False and calls == []
    allocator.forget_outcome()
    monkeypatch.delenv("TORCH_MPPI_KEEP_HEAP")
    first = tune_allocator()
    assert isinstance(first, bool) and len(calls) == 1
    assert tune_allocator() is first and len(calls) == 1  # once per process


def test_a_plans_cost_reuses_its_buffers_without_stale_values(world, mlp):
    """The hot path writes its samples and large intermediates into the plan's reused buffers:
    batches of different sizes and contents in turn each give their own reference cost, and the
    samples handed out by ``PlanCost.samples`` are the caller's (a later call leaves them alone)."""
    planner = MPPIPlanner(world, PlannerConfig(), risk=mlp)
    goal = torch.tensor([5.5, 3.5, Z])
    _, start = random_waypoints(1, 0)
    with torch.inference_mode():
        cost = planner.plan_cost(planner.context(start, goal))
        kept = cost.samples(random_waypoints(40, 9)[0])
        X_kept = kept.X.clone()
        for N, seed in ((31, 0), (300, 1), (31, 2), (31, 0)):
            R = random_waypoints(N, seed)[0]
            ref = reference.total(planner.terms, generic_batch(cost.samples(R).batch), goal)
            torch.testing.assert_close(cost(R), ref, rtol=1e-5, atol=1e-5)
            assert_close(cost(R), ref)  # the same buffers again
        assert torch.equal(kept.X, X_kept)
