"""The label that keeps the vehicle out of obstacles (issue #19 §1): if every flown point lies
within ``d`` of the commanded path and the path keeps a signed distance ``>= d + radius`` from
the world, no flown point's collision sphere touches anything -- in the exact python-fcl check."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from risk_models.hausdorff import directed_polyline_distance, polyline_hausdorff
from torch_mppi.world import Box, Cylinder, World

RADIUS = 0.06
WORLD = World(
    [
        Box(center=(1.5, 1.0, 0.75), size=(0.4, 0.8, 1.5), yaw=0.4),
        Cylinder(center=(3.0, 2.2, 0.75), radius=0.2, height=1.5),
        Box(center=(2.4, 0.3, 0.3), size=(0.3, 0.3, 0.6)),
    ],
    ((0.0, 0.0, 0.0), (4.0, 3.0, 1.5)),
)


def _dense(path: np.ndarray, h: float) -> np.ndarray:
    """The polyline through ``path (L, 3)`` subdivided to spacing <= ``h`` (vertices kept)."""
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / h)))
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(out)


@settings(max_examples=40, deadline=None)
@given(
    vertices=st.lists(st.tuples(st.floats(0.2, 3.8), st.floats(0.2, 2.8), st.floats(0.2, 1.3)), min_size=2, max_size=5),
    seed=st.integers(0, 2**31 - 1),
    share=st.floats(0.0, 0.999),
)
def test_a_window_within_the_bound_of_a_path_with_that_clearance_never_collides(vertices, seed, share):
    path = np.asarray(vertices, dtype=float)
    h = 0.01
    dense = _dense(path, h)
    # a lower bound of the polyline's clearance: the signed distance is 1-Lipschitz
    clearance = float(WORLD.signed_distance(dense).min()) - h / 2
    assume(clearance > RADIUS + 1e-3)  # else the planner would not keep this path
    d_hat = share * (clearance - RADIUS)  # the bound the planner kept d_obs >= d_hat + radius for
    rng = np.random.default_rng(seed)
    # flown points: anywhere on the path's segments, displaced by less than d_hat
    k = rng.integers(0, len(path) - 1, 64)
    t = rng.random(64)[:, None]
    on_path = path[k] + t * (path[k + 1] - path[k])
    u = rng.normal(size=(64, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    flown = on_path + u * (d_hat * rng.random((64, 1)))
    assert directed_polyline_distance(flown[None], path[None])[0] <= d_hat + 1e-12
    assert not WORLD.collides(flown, radius=RADIUS).any()


def test_directed_distance_is_one_sided_and_below_the_symmetric_one():
    path = np.array([[[0.0, 0.0, 0.5], [2.0, 0.0, 0.5]]])
    window = np.array([[[0.5, 0.1, 0.5], [1.0, -0.05, 0.5]]])  # near the path's first half
    assert directed_polyline_distance(window, path)[0] == pytest.approx(0.1)
    # the symmetric distance also counts the path's far end, 1 m beyond the window
    assert polyline_hausdorff(window, path)[0] == pytest.approx(np.hypot(1.0, 0.05))
    assert directed_polyline_distance(path, window)[0] == pytest.approx(np.hypot(1.0, 0.05))
    with pytest.raises(ValueError, match="shapes"):
        directed_polyline_distance(window[0], path)


def test_in_flight_coverage_counts_a_plan_cut_by_a_lap_boundary_once():
    from sim.loop.laps import coverage, coverage_interval

    def seg(plan, d_window, d_flown, d_hat=0.1):
        return {"plan": plan, "d_hat": d_hat, "d_window_directed": d_window, "d_flown": d_flown}

    # plan 0 flies on into the next lap: two pieces, the second outside its bound
    segs = [seg(0, 0.05, 0.05), seg(0, 0.15, 0.15), seg(1, 0.02, 0.2), seg(2, None, 0.3, d_hat=None)]
    assert coverage(segs) == pytest.approx(1 / 2)  # plans 0 (missed) and 1 (covered); 2 has no bound
    assert coverage(segs, "d_flown", once_per_plan=False) == pytest.approx(1 / 3)  # v0.3: per piece
    lo, hi = coverage_interval(segs)
    assert 0.0 < lo < 0.5 < hi < 1.0
    assert coverage([seg(3, None, 0.1, d_hat=None)]) is None and coverage_interval([]) is None


def test_the_shipped_v03_checkpoints_load_and_give_their_old_outputs():
    """The bounds of the shipped checkpoints on 16 fixed trajectories, as v0.3 (77659f7) gave them
    (``tests/data/v03_checkpoint_outputs.json``): new labels and datasets leave the old models
    alone, and they read as trained on the paper's label."""
    import json
    from pathlib import Path

    import torch

    import risk_models
    from risk_models.hausdorff import checkpoint_label
    from torch_mppi.trajectory import TrajectoryBatch, min_jerk_coefficients

    root = Path(__file__).resolve().parents[1]
    ref = json.loads((root / "tests" / "data" / "v03_checkpoint_outputs.json").read_text())
    g = torch.Generator().manual_seed(ref["trajectories"]["seed"])
    M, f64 = ref["trajectories"]["M"], torch.float64
    v0 = torch.randn(M, 3, generator=g, dtype=f64) * torch.tensor([0.8, 0.8, 0.1], dtype=f64)
    steps = torch.randn(M, 2, 3, generator=g, dtype=f64) * torch.tensor([1.2, 1.2, 0.2], dtype=f64)
    zero = torch.zeros(M, 3, dtype=f64)
    c = min_jerk_coefficients(zero, v0, zero, torch.cumsum(steps, dim=1), ref["trajectories"]["T"])
    b = TrajectoryBatch.from_coefficients(c.float(), ref["trajectories"]["T"], torch.linspace(0, 5, 51))
    for name in ("crazyflie2_mlp", "crazyflie2_vmax_linear"):
        est = risk_models.load(root / "checkpoints" / f"{name}_paper")  # v0.3's models, kept by name
        with torch.inference_mode():
            got = [float(x) for x in est(b)]
        # the same float32 ops: equal here; a tolerance for other CPUs' kernels
        assert got == pytest.approx(ref[name], rel=1e-6, abs=1e-9), name
        assert checkpoint_label(risk_models.read_metadata(root / "checkpoints" / f"{name}_paper")) == "paper_symmetric"
        # the shipped models under the plain names are this wave's: the window label
        assert checkpoint_label(risk_models.read_metadata(root / "checkpoints" / name)) == "window_directed"
