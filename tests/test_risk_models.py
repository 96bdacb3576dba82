"""risk_models: features, VmaxLinear, MLPRisk, conformal calibration, checkpoints, training.

All data are synthetic with known quantiles; the simulator is not needed.
"""

from __future__ import annotations

import hashlib
import json
import math
import pickle

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import risk_models
from risk_models import Calibrated, FeatureSpec, MLPRisk, VmaxLinear, conformal_offset, trajectory_features
from risk_models.checkpoint import load, metadata_sha256, save
from risk_models.conformal import conformal_rank
from risk_models.features import FeatureExtractor, dataset_features, feature_names
from risk_models.fit import (
    dataset_hash,
    evaluate_bound,
    fit_mlp,
    fit_vmax_linear,
    pinball_loss,
    predict,
    split_by_group,
)
from risk_models.mlp import QuantileNet
from torch_mppi.trajectory import TrajectoryBatch, min_jerk_coefficients

T = 2.5
T_SAMPLES = torch.linspace(0.0, 5.0, 51)


def random_coefficients(M: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    """Random 2-waypoint min-jerk trajectories (M, 2, 6, 3) with speeds up to ~3 m/s."""
    g = torch.Generator().manual_seed(seed)
    p0 = torch.randn(M, 3, generator=g, dtype=dtype)
    v0 = torch.randn(M, 3, generator=g, dtype=dtype) * 0.5
    a0 = torch.randn(M, 3, generator=g, dtype=dtype) * 0.5
    u = torch.nn.functional.normalize(torch.randn(M, 3, generator=g, dtype=dtype), dim=-1)
    dist = torch.rand(M, 1, generator=g, dtype=dtype) * 5.0
    w1 = p0 + u * dist * 0.5 + torch.randn(M, 3, generator=g, dtype=dtype) * 0.3
    w2 = p0 + u * dist
    return min_jerk_coefficients(p0, v0, a0, torch.stack([w1, w2], -2), T)


def synthetic_dh(coeffs: torch.Tensor, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """d_H = 0.01 + 0.005 v_max^2 + sigma |eps|, sigma = 0.002 + 0.08 f^6, f = vertical fraction
    of the displacement: the spread depends on more than v_max (large for steep climbs/descents
    only), so a v_max line must be loose everywhere.  Returns (d_h, v_max, true q95)."""
    b = TrajectoryBatch.from_coefficients(coeffs, T, T_SAMPLES.to(coeffs.dtype))
    vmax = b.vel.norm(dim=-1).amax(-1).numpy()
    disp = (b.pos[:, -1] - b.pos[:, 0]).numpy()
    vfrac = np.abs(disp[:, 2]) / (np.linalg.norm(disp, axis=-1) + 1e-9)
    sigma = 0.002 + 0.08 * vfrac**6
    eps = np.abs(np.random.default_rng(seed).standard_normal(vmax.shape[0]))
    base = 0.01 + 0.005 * vmax**2
    q95 = base + sigma * 1.959964  # half-normal 95 % quantile = Phi^-1(0.975)
    return base + sigma * eps, vmax, q95


def batch_of(coeffs: torch.Tensor, t=T_SAMPLES) -> TrajectoryBatch:
    return TrajectoryBatch.from_coefficients(coeffs, T, t.to(coeffs.dtype))


@pytest.fixture(scope="module")
def data():
    M = 4000
    C = random_coefficients(M, seed=1)
    d, v, q = synthetic_dh(C, seed=2)
    groups = np.arange(M) // 20
    tr, ca, te = split_by_group(groups, (0.6, 0.2, 0.2), seed=0)
    return dict(C=C, d=d, v=v, q=q, groups=groups, tr=tr, ca=ca, te=te)


@pytest.fixture(scope="module")
def trained(data):
    X = dataset_features(data["C"][data["tr"]], T, T_SAMPLES)
    mlp, hist = fit_mlp(
        X, data["d"][data["tr"]], groups=data["groups"][data["tr"]], seed=0, max_epochs=150, patience=20
    )
    lin = fit_vmax_linear(data["v"][data["tr"]], data["d"][data["tr"]], 0.95)
    return mlp, lin, hist


@pytest.fixture(scope="module")
def small_mlp():
    """An untrained, seeded MLPRisk with non-trivial normalisation (for interface tests)."""
    spec = FeatureSpec()
    X = dataset_features(random_coefficients(256, seed=5), T, T_SAMPLES)
    net = QuantileNet(
        spec.n_features,
        (16, 16),
        (0.5, 0.95),
        X.mean(0),
        X.std(0).clamp_min(1e-3),
        0.05,
        generator=torch.Generator().manual_seed(3),
    )
    with torch.no_grad():
        for lin in net.layers:
            lin.weight.normal_(0, 0.3, generator=torch.Generator().manual_seed(4))
    return MLPRisk.from_net(net, spec)


# ------------------------------------------------------------------ pinball loss, conformal
def test_pinball_minimiser_is_the_quantile():
    y = torch.from_numpy(np.random.default_rng(0).exponential(1.0, 20001))
    grid = torch.linspace(2.0, 4.0, 401, dtype=torch.float64)
    losses = torch.stack([pinball_loss(torch.full_like(y, c), y, 0.95) for c in grid])
    best = float(grid[losses.argmin()])
    assert abs(best - math.log(20.0)) < 0.05  # exponential(1) 95 % quantile = ln 20
    # value at a point: tau * r for r >= 0, (tau - 1) r for r < 0
    assert float(pinball_loss(torch.tensor([0.0, 2.0]), torch.tensor([1.0, 1.0]), 0.9)) == pytest.approx(
        (0.9 + 0.1) / 2
    )
    q = pinball_loss(torch.zeros(2, 2), torch.ones(2), [0.5, 0.9])
    assert float(q) == pytest.approx(0.5 + 0.9)
    with pytest.raises(ValueError, match="tau"):
        pinball_loss(torch.zeros(3), torch.zeros(3), 1.0)


def test_conformal_offset_is_the_kth_score():
    scores = np.random.default_rng(1).permutation(np.arange(1, 100, dtype=float))  # 1..99, n = 99
    # k = ceil(100 * 0.95) = 95 -> 95th smallest score = 95
    assert conformal_rank(99, 0.05) == 95
    assert conformal_offset(scores, np.zeros(99), 0.05) == 95.0
    assert conformal_offset(scores + 2.0, np.full(99, 2.0), 0.05) == 95.0
    assert conformal_rank(19, 0.05) == 19  # smallest valid set for alpha = 0.05
    with pytest.raises(ValueError, match="calibration set too small"):
        conformal_offset(np.zeros(18), np.zeros(18), 0.05)
    with pytest.raises(ValueError, match="same shape"):
        conformal_offset(np.zeros(30), np.zeros(31), 0.05)


def test_conformal_coverage_on_held_out_data():
    """Miscalibrated bound (too tight), n = 199 calibration points, many resplits: the average
    coverage is >= 1 - alpha within binomial tolerance, and each split's is close to it."""
    rng = np.random.default_rng(7)
    alpha, n_cal, n_test, reps = 0.05, 199, 2000, 300
    covs = []
    for _ in range(reps):
        x = rng.uniform(0, 3, n_cal + n_test)
        d = 0.02 + 0.03 * x * rng.exponential(1.0, x.shape)  # true q95 = 0.02 + 0.03 x ln 20
        bound = 0.02 + 0.03 * x  # the mean: badly under-covering (~63 %)
        off = conformal_offset(d[:n_cal], bound[:n_cal], alpha)
        covs.append(np.mean(d[n_cal:] <= np.maximum(bound[n_cal:] + off, 0)))
    covs = np.array(covs)
    # E[coverage] = k / (n + 1) = 190 / 200 = 0.95 exactly; sd of the mean over reps ~ 0.015 / sqrt(300)
    assert covs.mean() >= 1 - alpha - 3 * 0.0153 / math.sqrt(reps)
    assert covs.mean() <= 0.95 + 0.01
    assert np.mean(covs < 0.90) < 0.02


def test_calibrated_wrapper_clamps_and_keeps_dtype(data):
    lin = VmaxLinear(0.01, 0.02)
    b = batch_of(data["C"][:10])
    cal = Calibrated(lin, -1.0)
    out = cal(b)
    assert out.dtype == torch.float64 and out.shape == (10,) and bool((out == 0).all())
    cal2 = Calibrated(lin, 0.005)
    assert torch.allclose(cal2(b), lin(b) + 0.005)
    assert isinstance(cal2, risk_models.RiskEstimator)
    with pytest.raises(ValueError, match="offset"):
        Calibrated(lin, float("nan"))


# ------------------------------------------------------------------ VmaxLinear
def test_vmax_linear_recovers_known_quantile_line():
    rng = np.random.default_rng(3)
    v = rng.uniform(0, 3, 3000)
    d = 0.02 + 0.05 * v + rng.normal(0, 0.01, v.shape)  # q95 = 0.02 + 0.01 * 1.645 + 0.05 v
    lin = fit_vmax_linear(v, d, 0.95)
    assert lin.slope == pytest.approx(0.05, abs=0.003)
    assert lin.intercept == pytest.approx(0.02 + 0.01 * 1.6449, abs=0.003)
    below = np.mean(d <= lin.bound_from_vmax(torch.from_numpy(v)).numpy())
    assert abs(below - 0.95) < 0.002  # LP optimum: ~tau of the points on or below the line
    with pytest.raises(ValueError, match="v_max"):
        fit_vmax_linear(v[:10], d[:11])


def test_vmax_linear_reads_max_speed(data):
    b = batch_of(data["C"][:64])
    lin = VmaxLinear(0.01, 0.02)
    vmax = b.vel.norm(dim=-1).amax(-1)
    assert torch.allclose(lin(b), 0.01 + 0.02 * vmax)
    assert lin(batch_of(data["C"][:8].float())).dtype == torch.float32


# ------------------------------------------------------------------ features
def test_feature_shape_names_and_k_independence(data):
    spec = FeatureSpec()
    C = data["C"][:64]
    f51 = trajectory_features(batch_of(C), spec)
    f26 = trajectory_features(batch_of(C, torch.linspace(0, 5, 26)), spec)
    assert f51.shape == f26.shape == (64, spec.n_features) == (64, len(feature_names(spec)))
    # different K: same features up to interpolation error (min-jerk curves are smooth)
    scale = f51.abs().amax(0) + 1e-3
    assert float(((f51 - f26).abs() / scale).amax()) < 0.25
    assert float(((f51 - f26).abs() / scale).mean()) < 0.02
    names = feature_names(spec)
    vmax_i, v0_i = names.index("v_max"), names.index("speed0")
    b = batch_of(C)
    assert torch.allclose(f51[:, vmax_i], b.vel.norm(dim=-1).amax(-1))
    assert torch.allclose(f51[:, v0_i], b.vel[:, 0].norm(dim=-1))
    # heading frame: initial velocity along +x'
    vx0, vy0 = names.index("vel@0s_x"), names.index("vel@0s_y")
    moving = b.vel[:, 0, :2].norm(dim=-1) > 0.1
    assert bool((f51[moving, vy0].abs() < 1e-9).all()) and bool((f51[moving, vx0] > 0).all())


def test_feature_copy_path_equals_view_path(data):
    b = batch_of(data["C"][:16])
    b2 = TrajectoryBatch(b.pos.clone(), b.vel.clone(), b.acc.clone(), b.jerk.clone(), b.t)
    assert torch.equal(trajectory_features(b), trajectory_features(b2))


def test_estimators_under_inference_mode_and_reused_t(small_mlp, data):
    """The planner calls under torch.inference_mode with one t tensor; t may also be an
    inference tensor (no version counter) or modified in place between calls."""
    C = data["C"][:8].float()
    ref = small_mlp(batch_of(C))
    with torch.inference_mode():
        t_inf = torch.linspace(0.0, 5.0, 51)
        for _ in range(2):
            assert torch.allclose(small_mlp(TrajectoryBatch.from_coefficients(C, T, t_inf)), ref)
    t = torch.linspace(0.0, 5.0, 51)
    b = TrajectoryBatch.from_coefficients(C, T, t)
    small_mlp(b)
    out = small_mlp(b)  # fast path
    assert torch.allclose(out, ref)
    out.add_(1.0)  # outputs are ordinary tensors the caller may modify


def test_feature_extractor_cache_follows_the_values_of_t(data):
    """The extractor keys its t constants on t's values (not identity): an in-place change of the
    same tensor, or another tensor with the same values, give the uncached function's result."""
    from risk_models.features import FeatureExtractor

    C = data["C"][:8].float()
    ex = FeatureExtractor(FeatureSpec(), cache_size=2)
    t = torch.linspace(0.0, 5.0, 51)
    b = TrajectoryBatch.from_coefficients(C, T, t)
    assert torch.equal(ex(b), trajectory_features(b)) and torch.equal(ex(b), trajectory_features(b))
    c0 = ex.constants(t)
    assert ex.constants(torch.linspace(0.0, 5.0, 51)) is c0  # equal values: a hit
    t.mul_(1.2)  # same tensor object, new sample times: b's t changed in place
    assert ex.constants(t) is not c0
    assert torch.equal(ex(b), trajectory_features(b))
    assert ex.constants(t.double()) is not ex.constants(t)  # dtype is part of the key
    with pytest.raises(ValueError, match="horizon"):
        ex(TrajectoryBatch.from_coefficients(C, T, torch.linspace(0.0, 4.0, 41)))


def test_feature_view_path_planner_layout(data):
    """The planner's component-major (N, 3, 4K) buffer: vel/acc/jerk are blocks of one strided
    view (no copy of the stack needed); the result equals the copy path."""
    b = batch_of(data["C"][:16])
    K = b.t.shape[0]
    X = torch.cat([b.pos, b.vel, b.acc, b.jerk], 1).transpose(1, 2).contiguous()  # (N, 3, 4K)
    Xt = X.transpose(1, 2)
    b3 = TrajectoryBatch(Xt[:, :K], Xt[:, K : 2 * K], Xt[:, 2 * K : 3 * K], Xt[:, 3 * K :], b.t)
    assert torch.equal(trajectory_features(b3), trajectory_features(b))
    shuffled = TrajectoryBatch(Xt[:, :K], Xt[:, 2 * K : 3 * K], Xt[:, K : 2 * K], Xt[:, 3 * K :], b.t)  # vel <-> acc
    b_sw = TrajectoryBatch(b.pos, b.acc, b.vel, b.jerk, b.t)
    assert torch.equal(trajectory_features(shuffled), trajectory_features(b_sw))


def test_features_reject_short_horizon(data):
    b = batch_of(data["C"][:4], torch.linspace(0, 4, 41))
    with pytest.raises(ValueError, match="horizon"):
        trajectory_features(b)


def _rotz(th: float) -> torch.Tensor:
    c, s = math.cos(th), math.sin(th)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    yaw=st.floats(-math.pi, math.pi),
    shift=st.lists(st.floats(-20, 20), min_size=3, max_size=3),
    v0=st.lists(st.floats(-3, 3), min_size=3, max_size=3),
    a0=st.lists(st.floats(-3, 3), min_size=3, max_size=3),
    wp=st.lists(st.floats(-5, 5), min_size=6, max_size=6),
)
def test_translation_and_yaw_invariance(small_mlp, yaw, shift, v0, a0, wp):
    v0, a0 = torch.tensor(v0, dtype=torch.float64), torch.tensor(a0, dtype=torch.float64)
    wp = torch.tensor(wp, dtype=torch.float64).view(2, 3)
    hv = float(v0[:2].norm())
    hm = float((wp[1, :2]).norm()) / 5.0
    # away from the heading blend's edges (where the heading is exactly rotation-equivariant
    # anyway, but rounding could straddle the clamp) and from the fallback region
    assume(abs(hv - 0.05) > 1e-6 and abs(hv - 0.1) > 1e-6 and (hv > 0.1 or hm > 0.04 + 1e-6))
    p0 = torch.zeros(3, dtype=torch.float64)
    C1 = min_jerk_coefficients(p0, v0, a0, wp, T)
    R, d = _rotz(yaw), torch.tensor(shift, dtype=torch.float64)
    C2 = min_jerk_coefficients(p0 @ R.T + d, v0 @ R.T, a0 @ R.T, wp @ R.T + d, T)
    f1, f2 = trajectory_features(batch_of(C1[None])), trajectory_features(batch_of(C2[None]))
    assert torch.allclose(f1, f2, atol=1e-7 * (1 + float(f1.abs().max())))
    y1, y2 = small_mlp(batch_of(C1[None])), small_mlp(batch_of(C2[None]))
    assert torch.allclose(y1, y2, rtol=1e-6, atol=1e-9)


def test_heading_at_rest_uses_the_end_point():
    p0 = torch.zeros(3, dtype=torch.float64)
    wp = torch.tensor([[1.0, 1.0, 0.0], [2.0, 2.0, 0.5]], dtype=torch.float64)
    C = min_jerk_coefficients(p0, torch.zeros(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64), wp, T)
    f = trajectory_features(batch_of(C[None]))[0]
    names = feature_names()
    assert float(f[names.index("vel@mean_y")]) == pytest.approx(0.0, abs=1e-12)
    assert float(f[names.index("vel@mean_x")]) == pytest.approx(math.hypot(2, 2) / 5.0)


@pytest.mark.parametrize(
    "v0", [(0.8, 0.3, 0.1), (0.07, 0.02, 0.0), (0.0, 0.0, 0.3)], ids=["moving", "slow-heading-blend", "vertical"]
)
def test_plan_features_are_the_features_of_the_samples(v0):
    """The time-major form (FeatureExtractor.for_plan) assembled as its docstring says (rows
    ``offset + weights @ (r - p0)`` per axis, rotated to the heading, then the summaries) equals
    the generic features of the same samples, for a start in motion (one heading), a slow one
    (heading blended per sample) and a vertical one (world-x fallback)."""
    from torch_mppi.planner import MPPIPlanner, PlannerConfig
    from torch_mppi.world import World

    f64 = torch.float64
    planner = MPPIPlanner(World([], ((-5.0, -5.0, -1.0), (10.0, 10.0, 3.0))), PlannerConfig.paper(N=64), dtype=f64)
    start = torch.tensor([[0.5, 0.5, 0.75], v0, [0.5, -1.0, 0.4]], dtype=f64)
    g = torch.Generator().manual_seed(0)
    R = torch.tensor([[2.0, 2.0, 0.75], [5.0, 3.0, 0.75]], dtype=f64) + 1.5 * torch.randn(
        64, 2, 3, generator=g, dtype=f64
    )
    R[:8, -1] = start[0] + 0.01 * torch.randn(8, 3, generator=g, dtype=f64)  # mean velocity below the thresholds
    s = planner.samples(R, start)
    plan = FeatureExtractor().for_plan(planner.context(start))
    P, N = plan.P, s.N
    assert (plan.heading is not None) == (v0[0] == 0.8) and plan.weights.shape == (plan.R, P)
    x = plan.inputs(s, torch.empty(plan.n_inputs + 2, N, dtype=f64))
    rows = plan.offset.T[:, None] + (plan.weights @ x[: 3 * P].view(P, 3, N).permute(1, 0, 2)).transpose(1, 2)
    hd = plan.heading_of(x) if plan.heading is None else plan.heading.expand(N, 2)
    co, si = hd[:, :1], hd[:, 1:]
    summaries = torch.cat([x[3 * P : plan.n_inputs].T, plan.start_norms.expand(N, 2)], 1)
    f = torch.cat([co * rows[0] + si * rows[1], co * rows[1] - si * rows[0], rows[2], summaries], 1)
    ref = trajectory_features(s.batch)
    assert torch.allclose(f, ref, rtol=0.0, atol=1e-9 * float(ref.abs().max()))


# ------------------------------------------------------------------ MLP
def test_mlp_batched_equals_per_sample_and_dtype(small_mlp, data):
    C = data["C"][:20].float()
    b = batch_of(C)
    out = small_mlp(b)
    assert out.shape == (20,) and out.dtype == torch.float32 and bool((out >= 0).all())
    single = torch.stack([small_mlp(batch_of(C[i : i + 1]))[0] for i in range(20)])
    assert torch.allclose(out, single, rtol=1e-5, atol=1e-7)
    # leading batch shape (2, 10)
    b2 = TrajectoryBatch(
        b.pos.view(2, 10, 51, 3), b.vel.view(2, 10, 51, 3), b.acc.view(2, 10, 51, 3), b.jerk.view(2, 10, 51, 3), b.t
    )
    assert torch.allclose(small_mlp(b2).reshape(20), out, rtol=1e-5, atol=1e-7)
    assert small_mlp(batch_of(C.double())).dtype == torch.float64


def test_mlp_matches_its_training_net(small_mlp, data):
    X = dataset_features(data["C"][:50], T, T_SAMPLES)
    net = small_mlp.to_net()
    with torch.no_grad():
        q = net(X)
    assert bool((q[:, 1] >= q[:, 0]).all())  # non-crossing
    assert torch.allclose(small_mlp.predict_features(X), q[:, 1], rtol=1e-4, atol=1e-6)


def test_mlp_learns_heteroscedastic_target_tighter_than_linear(data, trained):
    mlp, lin, hist = trained
    ca, te, C, d = data["ca"], data["te"], data["C"], data["d"]
    res = {}
    for name, est in (("mlp", mlp), ("lin", lin)):
        cal = Calibrated.fit(est, predict(est, C[ca], T, T_SAMPLES), d[ca], 0.05)
        res[name] = evaluate_bound(predict(cal, C[te], T, T_SAMPLES), d[te])
    n = res["mlp"]["n"]
    tol = 3 * math.sqrt(0.05 * 0.95 / n) + 0.01  # calibration-set spread + binomial test spread
    for name in res:
        assert res[name]["coverage"] >= 0.95 - tol, res
    assert res["mlp"]["mean_bound"] < 0.75 * res["lin"]["mean_bound"], res
    # tracks the true 95 % quantile function (2400 training samples: a rough but clear fit)
    raw = predict(mlp, C[te], T, T_SAMPLES)
    assert np.corrcoef(raw, data["q"][te])[0, 1] > 0.75
    assert np.median(np.abs(raw - data["q"][te]) / data["q"][te]) < 0.4
    assert hist["best_epoch"] >= 0 and len(hist["val_loss"]) == hist["epochs"]


def test_training_is_deterministic(data):
    X = dataset_features(data["C"][:600], T, T_SAMPLES)
    d = data["d"][:600]
    kw = dict(hidden=(16, 16), max_epochs=4, patience=2, seed=11)
    m1, h1 = fit_mlp(X, d, **kw)
    m2, h2 = fit_mlp(X, d, **kw)
    m3, _ = fit_mlp(X, d, **{**kw, "seed": 12})
    assert h1["val_loss"] == h2["val_loss"]
    for k, v in m1.tensors().items():
        assert torch.equal(v, m2.tensors()[k])
    assert not torch.equal(m1.tensors()["layers.0.weight"], m3.tensors()["layers.0.weight"])


def test_split_by_group_keeps_groups_whole():
    groups = np.repeat(np.arange(50), 40)
    parts = split_by_group(groups, (0.6, 0.2, 0.2), seed=3)
    assert sum(p.size for p in parts) == groups.size
    sets = [set(groups[p]) for p in parts]
    assert not (sets[0] & sets[1] or sets[0] & sets[2] or sets[1] & sets[2])
    assert [abs(p.size / groups.size - f) < 0.03 for p, f in zip(parts, (0.6, 0.2, 0.2))] == [True] * 3
    assert all(np.array_equal(a, b) for a, b in zip(parts, split_by_group(groups, (0.6, 0.2, 0.2), seed=3)))
    with pytest.raises(ValueError, match="too few"):
        split_by_group(np.zeros(10), (0.5, 0.5))
    with pytest.raises(ValueError, match="fractions"):
        split_by_group(groups, (0.6, 0.6))


def test_evaluate_bound_and_hash():
    m = evaluate_bound(np.array([1.0, 2.0, 3.0, 4.0]), np.array([0.5, 2.5, 3.0, 1.0]))
    assert m["coverage"] == 0.75 and m["false_safe_rate"] == 0.25 and m["mean_bound"] == 2.5
    assert m["tightness"] == pytest.approx(2.5 / 1.75)
    a = {"x": np.arange(3), "y": np.ones(2)}
    assert dataset_hash(a) == dataset_hash(dict(reversed(a.items())))
    assert dataset_hash(a) != dataset_hash({"x": np.arange(3), "y": np.zeros(2)})


# ------------------------------------------------------------------ checkpoints
def test_save_load_round_trip(tmp_path, small_mlp, data):
    b = batch_of(data["C"][:32].float())
    for est in (small_mlp, VmaxLinear(0.012, 0.034)):
        cal = Calibrated(est, 0.0031, 0.05, 200)
        base = tmp_path / est.kind
        st_path, js_path = save(
            base, cal, {"dataset_hash": "sha256:abc", "metrics": {"coverage": 0.95}, "vehicle": "crazyflie2"}
        )
        assert st_path.name == f"{est.kind}.safetensors" and js_path.name == f"{est.kind}.json"
        for p in (base, str(js_path), st_path):
            loaded = load(p)
            assert isinstance(loaded, Calibrated) and loaded.offset == 0.0031 and loaded.alpha == 0.05
            assert torch.equal(loaded(b), cal(b))
        doc = json.loads(js_path.read_text())
        assert doc["kind"] == est.kind and doc["vehicle"] == "crazyflie2" and doc["format_version"] == 2
        assert not list(tmp_path.glob("*.tmp"))


def test_an_interrupted_save_over_a_checkpoint_leaves_the_old_pair(tmp_path, monkeypatch):
    """Issue 30: a save that fails or is interrupted after its tensors are written (e.g. `python
    -m train.rescale` rewriting its checkpoint, Ctrl-C) leaves the old pair byte for byte, and no
    temporary file (before, the new tensors were already in place next to the old JSON: a pair
    whose hash mismatch made the checkpoint unloadable)."""
    import risk_models.checkpoint as ckpt

    base = tmp_path / "m"
    save(base, Calibrated(VmaxLinear(0.004, 0.012), 0.001, 0.05, 100), {"vehicle": "a"})
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    real = json.dumps

    def interrupted(obj, *a, **k):
        if k.get("indent") == 1:
            raise KeyboardInterrupt
        return real(obj, *a, **k)

    monkeypatch.setattr(ckpt.json, "dumps", interrupted)
    with pytest.raises(KeyboardInterrupt):
        save(base, Calibrated(VmaxLinear(0.005, 0.02), 0.002, 0.05, 100), {"vehicle": "b"})
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    assert load(base).offset == 0.001


_HELD_CTRL_C = r"""
import os, signal, sys
from pathlib import Path
from risk_models import files

signal.signal(signal.SIGINT, signal.default_int_handler)  # a background job inherits SIGINT ignored
tmp = Path(sys.argv[1])
srcs = [tmp / f"s{i}" for i in range(3)]
for i, p in enumerate(srcs):
    p.write_text(str(i))
real, calls = os.replace, []

def replace(a, b):
    calls.append(b)
    if len(calls) == 1:
        signal.raise_signal(signal.SIGINT)  # Ctrl-C after the first of three
    real(a, b)

files.os.replace = replace
try:
    files.replace_together([(p, tmp / f"d{i}") for i, p in enumerate(srcs)])
except KeyboardInterrupt:
    print("interrupted after", len(calls), "moves")
print([(tmp / f"d{i}").read_text() for i in range(3)])
print(signal.getsignal(signal.SIGINT) is signal.default_int_handler)
"""


def test_a_ctrl_c_while_files_are_moved_into_place_waits_for_the_last(tmp_path):
    """:func:`risk_models.files.replace_together` holds a Ctrl-C back until every file of the set is
    in place, then delivers it (a KeyboardInterrupt as before). In a fresh interpreter with
    Python's own SIGINT handler, whatever the test process's signal state (a test run started
    as a background job, ``make test &``, inherits SIGINT ignored: a Ctrl-C is then rightly never
    delivered, which failed the in-process version of this test)."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = subprocess.run(
        [sys.executable, "-c", _HELD_CTRL_C, str(tmp_path)], cwd=root, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == ["interrupted after 3 moves", "['0', '1', '2']", "True"]


def test_risk_models_load_is_exported(tmp_path, small_mlp):
    save(tmp_path / "crazyflie2_mlp", Calibrated(small_mlp, 0.01), {})
    assert isinstance(risk_models.load(str(tmp_path / "crazyflie2_mlp")), Calibrated)


class _Exploit:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_tampered_pickle_checkpoint_executes_nothing(tmp_path, small_mlp):
    base = tmp_path / "ckpt"
    st_path, js_path = save(base, Calibrated(small_mlp, 0.01), {})
    marker = tmp_path / "PWNED"
    payload = pickle.dumps(_Exploit(str(marker)))
    # 1) a pickle renamed to the tensor file
    st_path.write_bytes(payload)
    with pytest.raises(ValueError, match="ckpt.safetensors"):
        load(base)
    # 2) ... with the hash "fixed" in the JSON, so the safetensors parser sees it
    doc = json.loads(js_path.read_text())
    doc["safetensors_sha256"] = hashlib.sha256(payload).hexdigest()
    doc["metadata_sha256"] = metadata_sha256(doc)
    js_path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="ckpt.safetensors"):
        load(base)
    # 3) a torch.save (pickle zip) file in its place
    torch.save({"layers.0.weight": _Exploit(str(marker))}, st_path)
    doc["safetensors_sha256"] = hashlib.sha256(st_path.read_bytes()).hexdigest()
    doc["metadata_sha256"] = metadata_sha256(doc)
    js_path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="ckpt.safetensors"):
        load(base)
    # 4) a pickle renamed to the JSON
    js_path.write_bytes(payload)
    with pytest.raises(ValueError, match="ckpt.json"):
        load(base)
    assert not marker.exists()


def test_wrong_version_missing_file_and_shape_mismatch(tmp_path, small_mlp):
    base = tmp_path / "m"
    st_path, js_path = save(base, Calibrated(small_mlp, 0.01), {})
    doc = json.loads(js_path.read_text())
    js_path.write_text(json.dumps({**doc, "format_version": 99}))
    with pytest.raises(ValueError, match=r"m\.json.*format_version"):
        load(base)
    # shape mismatch: a consistent pair whose tensors do not fit the declared architecture
    from safetensors.torch import save_file

    t = small_mlp.tensors()
    t["layers.0.weight"] = torch.zeros(16, 7)
    save_file(t, str(st_path))
    doc["safetensors_sha256"] = hashlib.sha256(st_path.read_bytes()).hexdigest()
    doc["metadata_sha256"] = metadata_sha256(doc)
    js_path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=r"m\.safetensors.*shapes"):
        load(base)
    # corrupt bytes
    st_path.write_bytes(st_path.read_bytes()[:-10])
    with pytest.raises(ValueError, match=r"m\.safetensors"):
        load(base)
    st_path.unlink()
    with pytest.raises(ValueError, match=r"m\.safetensors.*not exist"):
        load(base)
    with pytest.raises(ValueError, match=r"nothere\.json.*not exist"):
        load(tmp_path / "nothere")
    with pytest.raises(ValueError, match="reserved"):
        save(tmp_path / "x", small_mlp, {"kind": "mlp"})


def test_errors_named_names_the_destination_and_leaves_other_errors_alone(tmp_path):
    """Hostile pass #134: a write that finds no space names no file (Python's ``write``) or words it
    (safetensors, '(os error 28)'); :func:`risk_models.files.errors_named` names the destination.
    An error naming another file, or not an OS error, goes through unchanged."""
    import errno

    from safetensors import SafetensorError

    from risk_models.files import errors_named

    dest, tmp = tmp_path / "a.json", tmp_path / ".a.json.x.tmp"
    for raised in (OSError(errno.ENOSPC, "No space left on device"), OSError(errno.ENOSPC, "No space", str(tmp))):
        with pytest.raises(OSError) as e, errors_named(dest, tmp):
            raise raised
        assert (e.value.errno, e.value.filename) == (errno.ENOSPC, str(dest))
    with pytest.raises(OSError) as e, errors_named(dest, tmp):
        raise SafetensorError("Error while serializing: I/O error: No space left on device (os error 28)")
    assert (e.value.errno, e.value.strerror, e.value.filename) == (errno.ENOSPC, "No space left on device", str(dest))
    with pytest.raises(FileNotFoundError) as e, errors_named(dest, tmp):
        raise FileNotFoundError(errno.ENOENT, "No such file or directory", "/elsewhere")
    assert e.value.filename == "/elsewhere"
    with pytest.raises(SafetensorError, match="header too large"), errors_named(dest):
        raise SafetensorError("header too large")


def test_save_on_a_full_disk_names_the_checkpoint_file(tmp_path, monkeypatch):
    """checkpoint.save: no space left while the tensors are written names PATH.safetensors (not a
    temporary file, and not safetensors' own exception type), and leaves no file behind."""
    import errno

    from safetensors import SafetensorError

    import risk_models.checkpoint as ckpt

    def save_file(*a, **k):
        raise SafetensorError("Error while serializing: I/O error: No space left on device (os error 28)")

    monkeypatch.setattr(ckpt, "save_file", save_file)
    with pytest.raises(OSError) as e:
        save(tmp_path / "m", Calibrated(VmaxLinear(0.004, 0.012), 0.001, 0.05, 100), {})
    assert (e.value.errno, e.value.filename) == (errno.ENOSPC, str(tmp_path / "m.safetensors"))
    assert list(tmp_path.iterdir()) == []
