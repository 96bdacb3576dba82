"""The risk-estimator contract (torch_mppi.estimator): one base class, defaults the planner reads
directly, one wrapper base, and plain callables accepted at one place only."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import torch

import risk_models
from risk_models import AdaptiveConformal, Calibrated
from risk_models.tube import SpeedTube
from torch_mppi import DerivedBound, PlanInputs, RiskEstimator
from torch_mppi.costs import ConstantRisk
from torch_mppi.estimator import CallableEstimator, as_estimator, call_estimator, fused_estimator
from torch_mppi.planner import MPPIPlanner, PlannerConfig
from torch_mppi.world import Box, World

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def world():
    return World([Box((2.5, 1.5, 0.75), (0.6, 0.6, 1.5))], bounds=((0, 0, 0), (5, 3, 1.5)))


def test_the_base_class_gives_every_optional_member_a_default():
    class Plain(RiskEstimator):
        def __call__(self, batch, inputs=None):
            return batch.pos.new_full(batch.pos.shape[:-2], 0.01)

    e = Plain()
    assert (e.kind, e.tube, e.takes_plan_inputs, e.state_key, e.needs) == ("custom", False, False, None, None)
    assert e.fused(None) is None and e.check_horizon(5.0) is None
    with pytest.raises(NotImplementedError, match="must implement __call__"):
        RiskEstimator()(None)


def test_every_shipped_estimator_and_wrapper_is_a_risk_estimator():
    for name in ("crazyflie2_mlp", "crazyflie2_mlp_scalar", "crazyflie2_speed_tube", "crazyflie2_vmax_linear"):
        model = risk_models.load(ROOT / "checkpoints" / name)
        assert isinstance(model, Calibrated) and isinstance(model, DerivedBound)
        assert isinstance(model.estimator, RiskEstimator) and not isinstance(model.estimator, DerivedBound)
        # the wrapper forwards what it does not change
        assert model.kind == model.estimator.kind and model.tube == model.estimator.tube
        adaptive = AdaptiveConformal(model)
        assert isinstance(adaptive, DerivedBound) and adaptive.kind == "adaptive_conformal"
        assert adaptive.tube == model.tube and adaptive.takes_plan_inputs == model.takes_plan_inputs
        assert adaptive.state_key == (0.0, 1.0) and model.state_key is None
    assert ConstantRisk(0.01).kind == "constant"


def test_a_derived_bound_forwards_the_horizon_check():
    mlp = risk_models.load(ROOT / "checkpoints" / "crazyflie2_mlp")
    with pytest.raises(ValueError, match="horizon"):
        AdaptiveConformal(mlp).check_horizon(2.0)
    AdaptiveConformal(mlp).check_horizon(mlp.estimator.spec.horizon)  # fits


def test_a_plain_callable_is_wrapped_once_and_checked(world):
    fn = lambda batch: 0.015 * batch.vel.norm(dim=-1).amax(dim=-1)  # noqa: E731
    planner = MPPIPlanner(world, PlannerConfig.fast(N=32, n_iter=2), risk=fn)
    assert isinstance(planner.risk, CallableEstimator) and planner.risk.fn is fn
    assert as_estimator(planner.risk) is planner.risk  # a RiskEstimator is taken as is
    r = planner.plan((0.5, 0.5, 0.75), (0, 0, 0), (0, 0, 0), (4.5, 2.5, 0.75), seed=0)
    start = torch.stack([r.p0, r.v0, r.a0])
    expected = float(fn(planner.trajectories(r.waypoints.unsqueeze(0), start))[0])
    assert expected > 0.0 and planner.bound(r) == pytest.approx(expected, rel=1e-6)
    # a tube-shaped output from a plain callable is a clear error, not a silent broadcast
    tube_fn = lambda batch: batch.pos.new_full(batch.pos.shape[:-1], 0.01)  # noqa: E731
    with pytest.raises(ValueError, match="one bound per trajectory; a tube subclasses"):
        MPPIPlanner(world, PlannerConfig.fast(N=32, n_iter=2), risk=tube_fn).plan(
            (0.5, 0.5, 0.75), (0, 0, 0), (0, 0, 0), (4.5, 2.5, 0.75), seed=0
        )
    with pytest.raises(TypeError, match="risk must be a torch_mppi.RiskEstimator"):
        MPPIPlanner(world, PlannerConfig.fast(), risk=0.02)
    with pytest.raises(TypeError, match="estimator must be a torch_mppi.RiskEstimator"):
        Calibrated("not a model", 0.0)


def test_plan_inputs_are_the_planners_type_and_checked(world):
    assert risk_models.PlanInputs is PlanInputs  # re-exported, one class
    planner = MPPIPlanner(world, PlannerConfig.fast(N=32, n_iter=2), risk=ConstantRisk(0.01))
    with pytest.raises(TypeError, match="inputs must be a torch_mppi.PlanInputs"):
        planner.plan((0.5, 0.5, 0.75), (0, 0, 0), (0, 0, 0), (4.5, 2.5, 0.75), seed=0, inputs=[0.0] * 7)


def test_the_fused_form_and_the_batch_call_give_the_same_bound(world):
    """The cost's folded bound and the checks' batch call are one function (cost, check, loop)."""
    planner = MPPIPlanner(world, PlannerConfig.fast(N=16, n_iter=1))
    g = torch.Generator().manual_seed(1)
    R = torch.rand(16, 2, 3, generator=g) * torch.tensor([4.0, 2.0, 0.5]) + torch.tensor([0.5, 0.5, 0.5])
    start = torch.tensor([[0.5, 0.5, 0.75], [0.3, 0.1, 0.0], [0.0, 0.0, 0.0]])
    samples = planner.samples(R, start)
    inputs = PlanInputs((0.004, -0.002, 0.001), (0.02, 0.0, -0.01), 0.6)
    for name in ("crazyflie2_mlp", "crazyflie2_mlp_scalar", "crazyflie2_speed_tube", "crazyflie2_vmax_linear"):
        est = risk_models.load(ROOT / "checkpoints" / name)
        for e in (est, AdaptiveConformal(est, gamma=0.001)):
            ctx = planner.context(start, None, inputs)
            fused = fused_estimator(e, ctx)(samples)
            direct = call_estimator(e, samples.batch, inputs)
            direct = direct.t() if e.tube else direct
            assert fused.shape == direct.shape and torch.allclose(fused, direct, rtol=1e-4, atol=1e-6), name


def test_a_tube_needs_no_attribute_outside_the_contract():
    st = SpeedTube(0.002, 0.003, 0.001)
    assert st.tube and st.level == 0.95 and risk_models.tube.is_tube(Calibrated(st, 0.0))


# the modules the planner's contract is read in: no getattr / hasattr on an estimator
CONTRACT_MODULES = [
    "torch_mppi/planner.py",
    "torch_mppi/costs.py",
    "torch_mppi/estimator.py",
    "risk_models/conformal.py",
    "risk_models/adaptive.py",
    "risk_models/tube.py",
    "risk_models/checkpoint.py",
    "sim/loop/planners.py",
]


@pytest.mark.parametrize("path", CONTRACT_MODULES)
def test_no_duck_typing_on_estimators(path):
    tree = ast.parse((ROOT / path).read_text())
    bad = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("getattr", "hasattr"):
            target = ast.unparse(node.args[0]) if node.args else ""
            if any(w in target for w in ("risk", "estimator", "est", "model")):
                bad.append(f"{path}:{node.lineno}: {ast.unparse(node)}")
    assert not bad, bad
