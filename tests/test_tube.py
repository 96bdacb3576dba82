"""Time-varying bounds (issue #28): tubes plug into the cost, the check and the record exactly as
they are defined, and a scalar bound is the constant tube it always was."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

import risk_models
from risk_models import Calibrated, FeatureSpec
from risk_models.hausdorff import LAG_S, point_polyline_distances, window_excess
from risk_models.tube import SpeedTube, TubeMLP, TubeNet, interp_matrix, is_tube, tube_values
from torch_mppi.costs import ConstantRisk
from torch_mppi.estimator import RiskEstimator
from torch_mppi.planner import MPPIPlanner, PlannerConfig
from torch_mppi.world import Box, Cylinder, World

ROOT = Path(__file__).resolve().parents[1]
Z = 0.75


@pytest.fixture(scope="module")
def world():
    return World(
        [
            Box(center=(2.5, 1.5, 0.75), size=(0.4, 0.6, 1.5), yaw=0.3),
            Cylinder(center=(4.0, 2.8, 0.75), radius=0.15, height=1.5),
        ],
        ((0.0, 0.0, 0.0), (6.0, 4.0, 1.5)),
    )


def _tube_mlp(seed=0, knots=(0.0, 0.1, 0.2, 0.4, 0.7, 1.1)):
    spec = FeatureSpec(plan_inputs=True)
    g = torch.Generator().manual_seed(seed)
    net = TubeNet(spec.n_features, knots, scale=0.01, generator=g)
    with torch.no_grad():  # a tube that really varies with time and with the trajectory
        for lin in net.layers:
            lin.weight.normal_(0.0, 0.3, generator=g)
            lin.bias.normal_(0.0, 0.3, generator=g)
    return TubeMLP.from_net(net, spec)


def _samples(N, seed):
    g = torch.Generator().manual_seed(seed)
    R = torch.tensor([[2.0, 2.0, Z], [5.0, 3.0, Z]]) + torch.randn(N, 2, 3, generator=g) * torch.tensor([1, 1, 0.3])
    start = torch.tensor([[0.5, 0.5, Z], [0.8, 0.3, 0.1], [0.5, -1.0, 0.4]])
    return R, start


def _close(a, b, rel=2e-5):
    scale = max(1e-3, float(b.abs().max()))
    assert float((a - b).abs().max()) <= rel * scale, (float((a - b).abs().max()), scale)


def test_interpolation_is_linear_between_knots_and_held_beyond():
    W = interp_matrix([0.0, 0.1, 0.2, 0.4], [0.0, 0.05, 0.3, 0.4, 1.0])
    v = torch.tensor([1.0, 3.0, 2.0, 6.0], dtype=torch.float64)
    assert torch.allclose(W @ v, torch.tensor([1.0, 2.0, 4.0, 6.0, 6.0], dtype=torch.float64))
    assert torch.allclose(W.sum(1), torch.ones(5, dtype=torch.float64))


@pytest.mark.parametrize("kind", ["mlp", "speed"])
def test_fused_tube_equals_the_batch_tube(world, kind):
    """The planner's (K, N) form equals the estimator on the batch, transposed, through the
    calibrated wrapper; the tube really varies along the horizon."""
    est = _tube_mlp() if kind == "mlp" else SpeedTube(0.002, 0.004, 0.001)
    cal = Calibrated(est, offset=0.001)
    assert is_tube(est) and is_tube(cal)
    planner = MPPIPlanner(world, PlannerConfig.fast(N=64), risk=cal)
    R, start = _samples(64, 1)
    with torch.inference_mode():
        ctx = planner.context(start)
        s = planner.samples(R, start)
        ref = cal(s.batch)  # (N, K)
        assert ref.shape == (64, planner.config.K)
        assert float(ref.std(1).min()) > 0  # not a constant in time
        _close(cal.fused(ctx)(s), ref.t())
        # the generic path (no common start) transposes the batch's tube in the same way
        from torch_mppi.costs import d_hat_fold

        _close(d_hat_fold(cal, planner.context(None))(s), ref.t())


def test_a_scalar_estimator_is_the_constant_tube(world):
    """Cost, check and bound of a scalar estimator equal those of the same value as a tube."""

    class Flat(RiskEstimator):
        tube = True

        def __init__(self, d):
            self.d = d

        def __call__(self, batch):
            return batch.pos.new_full(batch.pos.shape[:-1], self.d)

    scalar, flat = ConstantRisk(0.02), Flat(0.02)
    a = MPPIPlanner(world, PlannerConfig.fast(N=64), risk=scalar)
    b = MPPIPlanner(world, PlannerConfig.fast(N=64), risk=flat)
    R, start = _samples(64, 2)
    goal = torch.tensor([5.0, 3.0, Z])
    with torch.inference_mode():
        _close(a.plan_cost(a.context(start, goal))(R), b.plan_cost(b.context(start, goal))(R), rel=1e-5)
    ra = a.plan(*start, goal, seed=0)
    rb = b.plan(*start, goal, seed=0)
    assert torch.equal(ra.waypoints, rb.waypoints) and ra.feasible == rb.feasible
    assert a.bound(ra) == pytest.approx(b.bound(rb)) and a.tube(ra) is None
    t, d = b.tube(rb)
    assert t.shape == d.shape == (b.config.K,) and np.allclose(d, 0.02)


def test_the_check_reads_the_tube_at_every_time(world):
    """A plan that keeps the tube everywhere passes the bound rule; the same plan against a tube
    raised above its clearance only where it passes the obstacle fails it, while its scalar
    rule (the tube's value at the start) would pass."""
    planner = MPPIPlanner(world, PlannerConfig.fast(N=64), risk=ConstantRisk(0.0))
    start = torch.tensor([[1.0, 1.5, Z], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    R = torch.tensor([[2.0, 0.85, Z], [3.5, 0.5, Z]])
    safety = planner._safety
    from torch_mppi.trajectory import min_jerk_coefficients

    coeffs = min_jerk_coefficients(start[0], start[1], start[2], R, planner.config.T)
    d, clearance, free = safety.exact(coeffs)
    assert free and clearance > 0.01
    K = planner.config.K
    dist = lambda pts: torch.zeros(len(pts), dtype=torch.float64)  # noqa: E731  (progress is not tested)
    low = torch.full((K,), clearance - 0.005, dtype=torch.float64)
    assert safety.check("t", R, start, dist, None, lambda _: low).bound_ok
    k_min = int(d.argmin()) * (K - 1) // (len(d) - 1)  # the sample time nearest the closest approach
    high = low.clone()
    high[max(k_min - 1, 0) : k_min + 2] = clearance + 0.01
    assert float(high[0]) < clearance
    assert not safety.check("t", R, start, dist, None, lambda _: high).bound_ok
    assert safety.check("t", R, start, dist, None, lambda _: float(high[0])).bound_ok


def test_the_window_excess_scores_points_against_the_lagged_tube():
    t = np.array([0.0, 0.1, 0.2, 0.3])
    d = np.array([0.001, 0.002, 0.004, 0.003])
    flat = window_excess(t, d, [0.0, 1.0], [0.004, 0.004])
    assert flat[0] == pytest.approx(0.0) and flat[1] == pytest.approx(0.004)
    # a tube that rises: each point is held to the smallest value over the lag before it
    rising = window_excess(t, d, [0.0, 0.1, 0.2], [0.001, 0.002, 0.004], lag=LAG_S)
    assert rising[0] == pytest.approx(0.004 - 0.002)
    # a knot inside the lag window below both ends counts
    dip = window_excess(np.array([0.2]), np.array([0.002]), [0.0, 0.15, 0.2], [0.01, 0.001, 0.01], lag=0.1)
    assert dip[0] == pytest.approx(0.001)


def test_point_distances_max_is_the_window_label():
    from risk_models.hausdorff import directed_polyline_distance

    g = np.random.default_rng(0)
    path = np.cumsum(g.normal(size=(40, 3)) * 0.05, axis=0)
    pts = path[::3] + g.normal(size=(14, 3)) * 0.01
    d = point_polyline_distances(pts, path)
    assert d.shape == (14,) and (d >= 0).all()
    assert d.max() == pytest.approx(float(directed_polyline_distance(pts[None], path[None])[0]))


@pytest.mark.parametrize("kind", ["mlp", "speed"])
def test_tube_checkpoints_round_trip(tmp_path, kind):
    est = _tube_mlp(3) if kind == "mlp" else SpeedTube(0.002, 0.004, 0.001)
    model = Calibrated(est, offset=0.0005, alpha=0.05, n_calibration=100)
    risk_models.save(tmp_path / "m", model, {"label": "window_directed"})
    back = risk_models.load(tmp_path / "m")
    assert is_tube(back) and back.offset == model.offset
    from torch_mppi.trajectory import TrajectoryBatch

    g = torch.Generator().manual_seed(0)
    pos = torch.randn(5, 51, 3, generator=g)
    t = torch.linspace(0, 5, 51)
    b = TrajectoryBatch(
        pos=pos,
        vel=torch.randn(5, 51, 3, generator=g),
        acc=torch.randn(5, 51, 3, generator=g),
        jerk=torch.randn(5, 51, 3, generator=g),
        t=t,
        weights=torch.full((51,), 0.1),
    )
    assert torch.allclose(back(b), model(b)) and back(b).shape == (5, 51)
    assert torch.equal(tube_values(ConstantRisk(0.01), b), torch.full((5, 51), 0.01))


def test_the_loop_records_each_window_against_its_own_tube():
    """In the closed loop a tube's plans are recorded with the window's excess over the tube they
    were made with (between the excess over the tube's largest and smallest values), coverage
    counts windows inside their tube, and a flat tube reads exactly as a scalar bound."""
    from sim.courses import load
    from sim.loop.closed_loop import ClosedLoopConfig, run_closed_loop
    from sim.sensors import OdometryNoise

    course = load(Path(__file__).parent / "data" / "small_loop.toml")
    config = ClosedLoopConfig(laps=1, lap_timeout=4.0, noise=OdometryNoise(), keep_windows=True)
    for est, flat in ((SpeedTube(0.001, 0.002, 0.0005), False), (SpeedTube(0.003, 0.0, 0.0), True)):
        planner = MPPIPlanner(course.world, PlannerConfig.paper(n_iter=10), risk=est)
        r = run_closed_loop(course, planner, config, seed=0)
        segs = [s for s in r.segments if s["d_hat"] is not None]
        assert len(segs) >= 3
        for s in segs:
            t, pos, d = s["window_points"]
            assert t[0] == pytest.approx(s["t_start"] - s["t_takeover"], abs=1e-9) and d.max() == pytest.approx(
                s["d_window_directed"]
            )
            if flat:
                assert s["tube_excess"] == pytest.approx(s["d_window_directed"] - 0.003, abs=1e-7)
            else:  # d_hat is the tube's largest value; the excess is at least the flat one's
                assert s["tube_excess"] >= s["d_window_directed"] - s["d_hat"] - 1e-9
        inside = [s["tube_excess"] <= 0 for s in segs]
        assert r.coverage_in_flight == pytest.approx(sum(inside) / len(inside))
