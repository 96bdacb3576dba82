"""The risk estimator's plan-time inputs (issue 19 §3): the estimated tracking error at takeover
(heading frame) and the window length, folded into the fused first layer's bias."""

from __future__ import annotations

import math

import pytest
import torch
from test_hotpath import BOUNDS, Z, assert_close, generic_batch, random_waypoints  # noqa: F401

import risk_models
from risk_models.features import FeatureSpec, PlanInputs, feature_names, trajectory_features
from risk_models.mlp import MLPRisk, QuantileNet
from torch_mppi.planner import MPPIPlanner, PlannerConfig
from torch_mppi.trajectory import TrajectoryBatch
from torch_mppi.world import Box, World


def _random_mlp(seed: int = 0) -> MLPRisk:
    spec = FeatureSpec(plan_inputs=True, default_window=0.5)
    F = spec.n_features
    g = torch.Generator().manual_seed(seed)
    std = 0.5 + torch.rand(F, generator=g)
    std[-7:] = torch.tensor([0.01, 0.01, 0.01, 0.05, 0.05, 0.05, 0.3])  # the inputs' scales: they matter
    net = QuantileNet(F, (32, 16), (0.95,), torch.randn(F, generator=g) * 0.1, std, 0.02)
    with torch.no_grad():
        for layer in net.layers:
            layer.weight.copy_(torch.randn(layer.weight.shape, generator=g) / math.sqrt(layer.weight.shape[1]))
            layer.bias.copy_(torch.randn(layer.bias.shape, generator=g) * 0.1)
    return MLPRisk.from_net(net, spec)


@pytest.fixture(scope="module")
def world():
    return World([Box(center=(2.5, 1.5, 0.75), size=(0.4, 0.6, 1.5))], BOUNDS)


INPUTS = PlanInputs(position_error=(0.012, -0.004, 0.003), velocity_error=(-0.03, 0.05, 0.01), window=0.35)


def test_spec_with_plan_inputs_names_seven_more_features():
    spec = FeatureSpec(plan_inputs=True)
    assert spec.n_features == FeatureSpec().n_features + 7
    assert feature_names(spec)[-7:] == ["e_pos_x", "e_pos_y", "e_pos_z", "e_vel_x", "e_vel_y", "e_vel_z", "window_s"]
    # a spec without them is stored as v0.3 wrote it (old checkpoints read back the same)
    assert "plan_inputs" not in FeatureSpec().to_dict()
    assert FeatureSpec.from_dict(spec.to_dict()) == spec


@pytest.mark.parametrize("v0", [(0.8, 0.3, 0.1), (0.07, 0.02, 0.0)], ids=["heading-folded", "heading-blended"])
def test_fused_bound_with_plan_inputs_equals_the_reference(world, v0):
    """The inputs enter the fused form as a constant of the plan (the first layer's bias), and
    it equals features -> net on a plain batch, whether the heading is folded or blended."""
    mlp = _random_mlp()
    planner = MPPIPlanner(world, PlannerConfig.paper(N=64), risk=mlp)
    R, start = random_waypoints(64, 3, spread=1.5)
    start[1] = torch.tensor(v0)
    with torch.inference_mode():
        ctx = planner.context(start, inputs=INPUTS)
        s = planner.samples(R, start)
        ref = generic_batch(s.batch)
        want = mlp(ref, inputs=INPUTS)
        assert_close(mlp.fused(ctx)(s), want, rel=2e-5)
        cal = risk_models.Calibrated(mlp, 0.003)
        assert_close(cal.fused(ctx)(s), cal(ref, inputs=INPUTS), rel=2e-5)
        # and the inputs matter: without them (zero error, the default window) the bound differs
        none = mlp.fused(planner.context(start))(s)
        assert float((none - want).abs().max()) > 1e-4  # 5x the tolerance above
        assert_close(none, mlp(ref), rel=2e-5)


def test_errors_are_read_in_the_heading_frame():
    """Rotating a trajectory and its tracking error together about z leaves the features alone."""
    spec = FeatureSpec(plan_inputs=True)
    coeffs = torch.zeros(1, 2, 6, 3, dtype=torch.float64)
    coeffs[0, 0, 1] = torch.tensor([0.7, 0.2, 0.0])  # v0
    coeffs[0, 0, 2] = torch.tensor([0.1, 0.3, 0.05])
    coeffs[0, 1, 0] = torch.tensor([1.5, 0.6, 0.1])
    t = torch.linspace(0, 5.0, 251, dtype=torch.float64)
    c, s = math.cos(0.9), math.sin(0.9)
    Rz = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    x = INPUTS.vector()
    xr = torch.cat([Rz @ x[:3], Rz @ x[3:6], x[6:]])
    f = trajectory_features(TrajectoryBatch.from_coefficients(coeffs, 2.5, t), spec, x)
    fr = trajectory_features(TrajectoryBatch.from_coefficients(coeffs @ Rz.T, 2.5, t), spec, xr)
    assert torch.allclose(f, fr, atol=1e-9)
    assert float(f[0, -1]) == pytest.approx(0.35)  # the window, as given


def test_plan_inputs_are_checked():
    with pytest.raises(ValueError, match="PlanInputs.window"):
        PlanInputs(window=0.0)
    with pytest.raises(ValueError, match="position_error"):
        PlanInputs(position_error=(float("nan"), 0.0, 0.0))


def test_planner_hands_the_inputs_on_and_reports_them(world):
    mlp = _random_mlp(1)
    planner = MPPIPlanner(world, PlannerConfig.paper(N=32, n_iter=2), risk=mlp)
    a = planner.plan((0.5, 0.5, Z), (0.5, 0.2, 0), (0, 0, 0), (5.0, 3.0, Z), seed=1, inputs=INPUTS)
    b = planner.plan((0.5, 0.5, Z), (0.5, 0.2, 0), (0, 0, 0), (5.0, 3.0, Z), seed=1)
    assert a.inputs == INPUTS and b.inputs is None
    assert planner.bound(a) != planner.bound(b)
    with pytest.raises(TypeError, match="PlanInputs"):
        planner.plan((0.5, 0.5, Z), (0, 0, 0), (0, 0, 0), (5.0, 3.0, Z), inputs=(0.1, 0.2))
