"""Obstacles, exact signed distance, ESDF accuracy, python-fcl checks."""
import math

import numpy as np
import pytest
import torch

from torch_mppi.world import Box, Cylinder, Sphere, World

F64 = torch.float64
BOUNDS = ((-1.0, -2.0, 0.0), (6.0, 3.0, 1.5))


def course_world(**kw):
    return World([Box(center=(2.0, 0.0, 0.75), size=(0.2, 1.0, 1.5), yaw=0.3),
                  Cylinder(center=(3.0, 1.0, 0.75), radius=0.15, height=1.5),
                  Box(center=(4.0, -1.0, 0.3), size=(0.5, 0.4, 0.6), yaw=-0.7),  # not full height
                  Sphere(center=(1.0, 2.0, 1.0), radius=0.2)], bounds=BOUNDS, **kw)


def test_signed_distance_known_values():
    w = World([Box(center=(0, 0, 0.75), size=(2.0, 1.0, 1.5), yaw=math.pi / 2)], bounds=((-5, -5, 0), (5, 5, 3)))
    # yaw 90 deg: the 2 m side lies along y
    d = w.obstacle_distances(torch.tensor([[0.0, 1.5, 0.75], [1.0, 0.0, 0.75], [0.0, 0.0, 0.75]], dtype=F64))
    np.testing.assert_allclose(d[:, 0].numpy(), [0.5, 0.5, -0.5], atol=1e-12)
    c = World([Cylinder(center=(0, 0, 1), radius=0.5, height=2)], bounds=((-5, -5, 0), (5, 5, 3)))
    d = c.obstacle_distances(torch.tensor([[1.0, 0, 1], [0, 0, 2.5], [0.9, 0, 2.3], [0.1, 0, 1]], dtype=F64))[:, 0]
    np.testing.assert_allclose(d.numpy(), [0.5, 0.5, 0.5, -0.4], atol=1e-12)
    s = World([Sphere(center=(1, 1, 1), radius=0.25)], bounds=((-5, -5, 0), (5, 5, 3)))
    assert float(s.obstacle_distances(torch.tensor([1.0, 1, 2], dtype=F64))[0]) == pytest.approx(0.75)


def test_bounds_count_as_obstacle_and_radius_inflates():
    w = World([], bounds=((0, 0, 0), (4, 4, 2)))
    d = w.signed_distance(torch.tensor([[2.0, 2, 1], [0.1, 2, 1], [-0.3, 2, 1], [2, 2, 2.5]], dtype=F64))
    np.testing.assert_allclose(d.numpy(), [1.0, 0.1, -0.3, -0.5], atol=1e-12)
    d_r = w.signed_distance(torch.tensor([[0.1, 2, 1]], dtype=F64), radius=0.06)
    assert float(d_r[0]) == pytest.approx(0.04)


def test_exact_distance_agrees_with_python_fcl():
    w = course_world()
    rng = np.random.default_rng(0)
    pts = rng.uniform(BOUNDS[0], BOUNDS[1], size=(300, 3))
    exact = w.signed_distance(torch.tensor(pts), radius=0.05).numpy()
    fcl_d = w.distance(pts, radius=0.05)
    outside = exact > 0
    np.testing.assert_allclose(fcl_d[outside], exact[outside], atol=1e-4)  # GJK tolerance
    # inside, fcl's EPA penetration depth is approximate but has the right sign
    assert (fcl_d[~outside] <= 1e-6).all()


@pytest.mark.parametrize("res", [0.02, 0.05])
def test_esdf_error_is_below_resolution(res):
    w = course_world(esdf_resolution=res)
    esdf = w.esdf
    assert esdf.n_extruded == 2 and esdf.n_volumetric == 2  # the layered field was chosen
    rng = np.random.default_rng(1)
    pts = torch.tensor(rng.uniform(BOUNDS[0], BOUNDS[1], size=(20000, 3)), dtype=torch.float32)
    exact = w.signed_distance(pts.double()).float()
    approx = esdf(pts)
    outside = exact > 0
    err = (approx - exact).abs()[outside]
    assert float(err.max()) <= res
    # inside obstacles the field is negative too (penetration depth, see ESDF docstring)
    assert bool((approx[exact < -res] < 0).all())
    assert esdf(pts.reshape(100, 200, 3)).shape == (100, 200)


def test_esdf_is_exact_on_planar_faces():
    """Trilinear interpolation reproduces a linear field: away from edges the error is ~0."""
    w = World([Box(center=(2.0, 0.0, 0.75), size=(0.4, 1.0, 1.5))], bounds=BOUNDS, esdf_resolution=0.05)
    x = torch.linspace(1.1, 1.75, 50)
    pts = torch.stack([x, torch.zeros_like(x), torch.full_like(x, 0.75)], -1)
    np.testing.assert_allclose(w.esdf(pts).numpy(), (1.8 - x).numpy(), atol=1e-5)


def test_collides_points_and_swept_segments():
    w = World([Box(center=(2.0, 0.0, 0.75), size=(0.1, 2.0, 1.5))], bounds=BOUNDS)
    hit = w.collides(np.array([[2.0, 0.0, 0.75], [1.0, 0.0, 0.75], [1.9, 0.0, 0.75], [5.99, 0, 0.75]]), radius=0.06)
    assert hit.tolist() == [True, False, True, True]  # last: sphere pokes out of the volume
    # both ends are clear, the segment between them passes through the thin wall
    seg = np.array([[1.0, 0.0, 0.75], [3.0, 0.0, 0.75]])
    assert not w.collides(seg, radius=0.06).any()
    assert w.collides(seg, radius=0.06, swept=True).tolist() == [True]
    around = np.array([[1.0, 0.0, 0.75], [1.0, 1.5, 0.75], [3.0, 1.5, 0.75]])
    assert w.collides(around, radius=0.06, swept=True).tolist() == [False, False]


def test_nearest_obstacle_names():
    w = World([Box(center=(2.0, 0.0, 0.75), size=(0.1, 2.0, 1.5), name="wall"),
               Sphere(center=(0.0, 2.0, 0.75), radius=0.1)], bounds=BOUNDS)
    assert w.names == ("wall", "sphere1")
    idx, d = w.nearest_obstacle(torch.tensor([[1.8, 0, 0.75], [0, 1.7, 0.75], [-0.95, -1.0, 0.75]], dtype=F64))
    assert idx.tolist() == [0, 1, -1]
    np.testing.assert_allclose(d.numpy(), [0.15, 0.2, 0.05], atol=1e-12)


@pytest.mark.parametrize("make, match", [
    (lambda: Box(center=(0, 0, 0), size=(1, -1, 1)), "Box.size"),
    (lambda: Box(center=(0, 0), size=(1, 1, 1)), "Box.center"),
    (lambda: Cylinder(center=(0, 0, 0), radius=0.0, height=1), "Cylinder.radius"),
    (lambda: Sphere(center=(0, 0, float("nan")), radius=1), "Sphere.center"),
    (lambda: World([], bounds=((0, 0, 0), (1, -1, 1))), "bounds"),
    (lambda: World(["box"], bounds=BOUNDS), r"obstacles\[0\]"),
])
def test_bad_obstacles_raise(make, match):
    with pytest.raises((ValueError, TypeError), match=match):
        make()


def test_component_major_fast_path_equals_generic_lookup():
    """The planner's (N, 3, K) lookup gives the generic (..., 3) lookup, 3-D layer included."""
    w = course_world(esdf_resolution=0.05)
    rng = np.random.default_rng(2)
    pts = torch.tensor(rng.uniform(BOUNDS[0], BOUNDS[1], size=(7, 13, 3)), dtype=torch.float32)
    fast = w.esdf.component_major(pts.transpose(1, 2).contiguous())
    torch.testing.assert_close(fast, w.esdf(pts), atol=1e-6, rtol=0)
