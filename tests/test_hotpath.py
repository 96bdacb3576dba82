"""The planner's fused hot path (issue #11 §2) equals the generic per-term / per-feature reference.

The planner's batches (``TrajectoryBatch.from_stacked``) carry the component-major ``X (N, 3, 4K)``
and the squared norms; the cost terms and the risk features then take fast paths.  Here every fast
result is compared with the same quantity computed from a plain ``TrajectoryBatch`` holding copies
of the same samples (no fast-path attributes), to float32 rounding.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

import risk_models
from risk_models.features import FeatureExtractor, trajectory_features
from torch_mppi import _heap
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
    return risk_models.load(str(ROOT / "checkpoints" / "crazyflie2_mlp"))


def _inner(risk):
    """The MLPRisk inside a calibrated wrapper (or the estimator itself)."""
    return getattr(risk, "estimator", risk)


def _samples(N, seed, spread=0.6):
    g = torch.Generator().manual_seed(seed)
    R = torch.tensor([[2.0, 2.0, Z], [5.0, 3.0, Z]]) + spread * torch.randn(N, 2, 3, generator=g) * torch.tensor(
        [1, 1, 0.3]
    )
    start = torch.tensor([[0.5, 0.5, Z], [0.8, 0.3, 0.1], [0.5, -1.0, 0.4]])
    return R, start


def _generic(b: TrajectoryBatch) -> TrajectoryBatch:
    """The same samples in a plain batch (contiguous copies, no fast-path attributes)."""
    g = TrajectoryBatch(
        pos=b.pos.clone(),
        vel=b.vel.clone(),
        acc=b.acc.clone(),
        jerk=b.jerk.clone(),
        t=b.t.clone(),
        weights=b.weights.clone(),
        distance=b.distance.clone(),
    )
    assert "component_major" not in g.__dict__
    return g


def _close(fast, ref, rel=1e-5):
    scale = max(1.0, float(ref.abs().max()))
    assert float((fast - ref).abs().max()) <= rel * scale, (float((fast - ref).abs().max()), scale)


@pytest.mark.parametrize(
    "config", [PlannerConfig.paper(), PlannerConfig(w_penetration=1000.0)], ids=["paper", "default"]
)
def test_every_fast_term_and_the_total_equal_the_generic_reference(world, mlp, config):
    planner = MPPIPlanner(world, config, risk=mlp)
    goal = torch.tensor([5.5, 3.5, Z])
    planner.bind_goal(goal)
    R, start = _samples(257, 1)
    with torch.inference_mode():
        fast = planner.trajectories(R, start)
        assert fast.__dict__.get("component_major") is not None
        X_before = fast.component_major.clone()
        ref = _generic(fast)
        for name in ("speed", "thrust_norm", "jerk_norm", "thrust", "kinematics"):
            _close(getattr(fast, name), getattr(ref, name))
        _close(fast.sq_norms, torch.cat([(x * x).sum(-1) for x in (ref.vel, ref.acc, ref.jerk)], -1))
        total_ref = 0
        for term in planner.terms:
            c_fast, c_ref = term(fast, goal), term(ref, goal)
            _close(c_fast, c_ref)
            total_ref = total_ref + c_ref
        # the MPPI hot path: each integrand once, accumulated term by term
        _close(planner.total_cost(fast, goal), total_ref)
        S = torch.empty(R.shape[0])
        planner.total_cost(planner._batch(planner._start_term(start), R), goal, out=S)
        _close(S, total_ref)
        # nothing in the hot path writes into the batch's samples
        assert torch.equal(fast.component_major, X_before)
    names = {t.name for t in planner.terms}
    assert {"goal", "progress", "constraints", "obstacle", "risk"} <= names


@pytest.mark.parametrize("N", [2, 64, 1000])
def test_component_major_features_equal_the_reference_features(world, mlp, N):
    planner = MPPIPlanner(world, PlannerConfig.paper(N=max(N, 2)), risk=mlp)
    est = _inner(mlp)
    R, start = _samples(N, N, spread=1.5)  # fast and slow, turning trajectories
    with torch.inference_mode():
        fast = planner.trajectories(R, start)
        ref = _generic(fast)
        f_fast = est.features(fast)
        f_ref = trajectory_features(ref, est.spec)
        assert f_fast.shape == (N, est.spec.n_features) and f_fast.is_contiguous()
        _close(f_fast, f_ref)
        _close(est(fast), est(ref))
        _close(mlp(fast), mlp(ref))
        # a hovering start (heading from the mean velocity / the world-x fallback) as well
        hover = torch.tensor([[0.5, 0.5, Z], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
        R2 = torch.tensor([[0.5, 0.5, Z], [0.5, 0.5, Z + 0.001]]).expand(N, 2, 3).clone()
        R2[: N // 2, 1, :2] += torch.linspace(0.0, 0.2, N // 2).unsqueeze(-1)
        fh = planner.trajectories(R2, hover)
        _close(FeatureExtractor(est.spec)(fh), trajectory_features(_generic(fh), est.spec))


def test_fast_paths_do_not_depend_on_a_previous_call(world):
    """Two batches of different sizes in turn: each result equals its own reference."""
    planner = MPPIPlanner(world, PlannerConfig.paper(), risk=ConstantRisk(0.03))
    goal = torch.tensor([5.5, 3.5, Z])
    with torch.inference_mode():
        for N, seed in ((31, 0), (300, 1), (31, 2)):
            R, start = _samples(N, seed)
            b = planner.trajectories(R, start)
            ref = sum(term(_generic(b), goal) for term in planner.terms)
            _close(planner.total_cost(b, goal), ref)


def test_keep_heap_is_once_per_process_and_can_be_switched_off(monkeypatch):
    assert isinstance(_heap.keep_heap(), bool)
    monkeypatch.setattr(_heap, "_done", None)
    monkeypatch.setenv("TORCH_MPPI_KEEP_HEAP", "0")
    assert _heap.keep_heap() is False
    assert _heap.keep_heap() is False  # remembered: no second attempt


def test_fast_flatness_and_goal_integrands_with_every_limit_active(world):
    """Tight limits so that all four excesses are non-zero somewhere: the fused integrand is the
    sum of :meth:`FlatnessConstraints.violations` (the per-part reference) on both layouts."""
    from torch_mppi.costs import FlatnessConstraints, GoalCost, ProgressCost

    planner = MPPIPlanner(world, PlannerConfig.paper(), risk=None)
    R, start = _samples(64, 3, spread=1.5)
    term = FlatnessConstraints(1.0, v_max=0.5, thrust_max=10.0, tilt_max=0.05, body_rate_max=0.05)
    goal = torch.tensor([5.5, 3.5, Z])
    with torch.inference_mode():
        fast = planner.trajectories(R, start)
        ref = _generic(fast)
        parts = term.violations(ref)  # (N, 4, K)
        assert bool((parts.amax(dim=(0, 2)) > 0).all())  # every part active
        _close(term.integrand(fast, goal), parts.sum(dim=-2))
        _close(term.integrand(ref, goal), parts.sum(dim=-2))
        for t in (GoalCost(1.0), ProgressCost(1.0)):
            _close(t.integrand(fast, goal), (ref.pos - goal).norm(dim=-1))
