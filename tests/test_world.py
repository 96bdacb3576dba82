"""Obstacles, exact signed distance, ESDF accuracy, python-fcl checks."""

import math

import numpy as np
import pytest
import torch

from torch_mppi.world import Box, Cylinder, Sphere, World, spans_height

F64 = torch.float64
BOUNDS = ((-1.0, -2.0, 0.0), (6.0, 3.0, 1.5))


def course_world(**kw):
    return World(
        [
            Box(center=(2.0, 0.0, 0.75), size=(0.2, 1.0, 1.5), yaw=0.3),
            Cylinder(center=(3.0, 1.0, 0.75), radius=0.15, height=1.5),
            Box(center=(4.0, -1.0, 0.3), size=(0.5, 0.4, 0.6), yaw=-0.7),  # not full height
            Sphere(center=(1.0, 2.0, 1.0), radius=0.2),
        ],
        bounds=BOUNDS,
        **kw,
    )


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
    w = World(
        [Box(center=(2.0, 0.0, 0.75), size=(0.1, 2.0, 1.5), name="wall"), Sphere(center=(0.0, 2.0, 0.75), radius=0.1)],
        bounds=BOUNDS,
    )
    assert w.names == ("wall", "sphere1")
    idx, d = w.nearest_obstacle(torch.tensor([[1.8, 0, 0.75], [0, 1.7, 0.75], [-0.95, -1.0, 0.75]], dtype=F64))
    assert idx.tolist() == [0, 1, -1]
    np.testing.assert_allclose(d.numpy(), [0.15, 0.2, 0.05], atol=1e-12)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: Box(center=(0, 0, 0), size=(1, -1, 1)), "Box.size"),
        (lambda: Box(center=(0, 0), size=(1, 1, 1)), "Box.center"),
        (lambda: Cylinder(center=(0, 0, 0), radius=0.0, height=1), "Cylinder.radius"),
        (lambda: Sphere(center=(0, 0, float("nan")), radius=1), "Sphere.center"),
        (lambda: World([], bounds=((0, 0, 0), (1, -1, 1))), "bounds"),
        (lambda: World(["box"], bounds=BOUNDS), r"obstacles\[0\]"),
    ],
)
def test_bad_obstacles_raise(make, match):
    with pytest.raises((ValueError, TypeError), match=match):
        make()


def planner_samples(world, lo, hi, N=37, seed=2, dtype=torch.float32):
    """The planner's time-major samples of random waypoints in ``lo..hi``, from a random start."""
    from torch_mppi.planner import MPPIPlanner, PlannerConfig

    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(lo, dtype=dtype), torch.tensor(hi, dtype=dtype)
    R = lo + (hi - lo) * torch.rand(N, 2, 3, generator=g, dtype=dtype)
    start = torch.stack(
        [
            lo + (hi - lo) * torch.rand(3, generator=g, dtype=dtype),
            torch.randn(2, 3, generator=g, dtype=dtype)[0],
            torch.zeros(3, dtype=dtype),
        ]
    )
    planner = MPPIPlanner(world, PlannerConfig.paper(), dtype=dtype)
    return planner.samples(R, start)


def test_time_major_fast_path_equals_generic_lookup():
    """The planner's time-major (K, N) lookup gives the generic (..., 3) lookup at the same
    positions, 3-D layer included."""
    w = course_world(esdf_resolution=0.05)
    assert w.esdf.layer3d is not None
    s = planner_samples(w, BOUNDS[0], BOUNDS[1])
    ref = w.esdf.to(dtype=torch.float32)(s.batch.pos)  # (N, K)
    assert s.distance.shape == (s.K, s.N)
    torch.testing.assert_close(s.distance, ref.t(), atol=2e-6, rtol=0)


# ---------------------------------------------------------------- bounded memory (issue #12, fault 8)
def scattered_world(n, size, seed=0, partial=0.2, h=1.5, **kw):
    """``n`` random boxes, cylinders (full height) and spheres (``partial`` of them) in a
    ``size`` x ``size`` x ``h`` m volume (overlaps allowed)."""
    rng = np.random.default_rng(seed)
    obs = []
    for _ in range(n):
        x, y = rng.uniform(0, size, 2)
        u = rng.random()
        if u < partial:
            obs.append(Sphere(center=(x, y, rng.uniform(0.2, h - 0.2)), radius=rng.uniform(0.05, 0.2)))
        elif u < (1 + partial) / 2:
            obs.append(Cylinder(center=(x, y, h / 2), radius=rng.uniform(0.03, 0.15), height=h))
        else:
            obs.append(Box(center=(x, y, h / 2), size=(*rng.uniform(0.05, 0.3, 2), h), yaw=rng.uniform(0, 3)))
    return World(obs, ((0.0, 0.0, 0.0), (size, size, h)), **kw)


def brute_force_layers(w):
    """The ESDF's node values without tiles, culling or truncation: (2-D, 3-D) grids."""
    from torch_mppi.primitives import box_sdf

    e = w.esdf
    (x0, y0, z0), (x1, y1, z1) = w.bounds

    def nodes(g):
        axes = [torch.linspace(g.lo[i], g.hi[i], g.shape[i], dtype=F64) for i in range(len(g.shape))]
        mesh = torch.meshgrid(*reversed(axes), indexing="ij")
        return torch.stack(list(reversed(mesh)), -1).reshape(-1, len(g.shape))

    full = [i for i, o in enumerate(w.obstacles) if spans_height(o, (z0, z1))]
    xy = nodes(e.layer2d)
    p = torch.cat([xy, torch.full_like(xy[:, :1], (z0 + z1) / 2)], 1)
    c = torch.tensor([(x0 + x1) / 2, (y0 + y1) / 2], dtype=F64)
    h = torch.tensor([(x1 - x0) / 2, (y1 - y0) / 2], dtype=F64)
    d2 = torch.minimum(-box_sdf(xy - c, h), w.obstacle_distances(p)[:, full].amin(-1))  # x/y walls only
    part = [i for i in range(len(w.obstacles)) if i not in full]
    p3 = nodes(e.layer3d)
    d3 = w.obstacle_distances(p3)[:, part].amin(-1)
    return d2.reshape(e.layer2d.grid.shape[2:]), d3.reshape(e.layer3d.grid.shape[2:])


@pytest.mark.slow
def test_tiled_culled_esdf_equals_brute_force(monkeypatch):
    """Tiles, bounding-box culling and obstacle batches change no node value: below the
    truncation distance every node equals the brute-force minimum over all obstacles, above it
    the node is capped (and so is the brute-force value)."""
    import torch_mppi.distance as distance_mod

    monkeypatch.setattr(distance_mod, "PAIR_BUDGET", 3000)  # several obstacle batches per tile
    w = scattered_world(24, 5.0, seed=3, partial=0.3, esdf_resolution=0.04)
    e = w.esdf
    assert e.n_volumetric >= 4 and e.n_extruded >= 12
    ref2, ref3 = brute_force_layers(w)
    for layer, ref, res in ((e.layer2d, ref2, e.resolution2d), (e.layer3d, ref3, e.resolution3d)):
        t = (1.5 / 2) + 2 * res
        got = layer.grid[0, 0].double()
        torch.testing.assert_close(got, ref.clamp(max=t).float().double(), atol=0, rtol=0)
        assert bool((ref > t).any()) and bool((ref < t).any())  # truncation and culling were exercised


def test_truncated_layers_give_the_untruncated_field():
    """The combined field with truncated layers equals the field from untruncated grids."""
    from torch_mppi.grid import LookupGrid

    w = scattered_world(40, 2.0, seed=4, partial=0.3, esdf_resolution=0.05)
    e = w.esdf
    ref2, ref3 = brute_force_layers(w)
    g2, g3 = LookupGrid(ref2, e.layer2d.lo, e.layer2d.hi), LookupGrid(ref3, e.layer3d.lo, e.layer3d.hi)
    rng = np.random.default_rng(5)
    pts = torch.tensor(rng.uniform((-0.1, -0.1, -0.1), (2.1, 2.1, 1.6), size=(20000, 3)), dtype=torch.float32)
    z = pts[:, 2]
    ref = torch.minimum(torch.minimum(g2(pts[:, :2]), torch.minimum(z, 1.5 - z)), g3(pts))
    torch.testing.assert_close(e(pts), ref, atol=1e-6, rtol=0)


def test_3d_layer_covers_only_the_partial_obstacles():
    w = World(
        [Cylinder(center=(1.0, 1.0, 0.75), radius=0.1, height=1.5), Sphere(center=(8.0, 8.0, 0.7), radius=0.2)],
        bounds=((0, 0, 0), (10, 10, 1.5)),
        esdf_resolution=0.05,
    )
    e = w.esdf
    assert e.resolution3d == 0.05 and e.resolution2d == 0.01
    ext = e.layer3d.hi - e.layer3d.lo
    assert (ext[:2] < 4.0).all()  # padded box around the sphere, not the 10 x 10 m volume
    # far from the sphere the 3-D layer does not lower the field: floor/ceiling/2-D decide
    p = torch.tensor([[2.0, 2.0, 0.75], [8.0, 8.0, 1.2]])
    np.testing.assert_allclose(e(p).numpy(), w.signed_distance(p.double()).numpy(), atol=0.05)


def test_large_volume_coarsens_2d_layer_with_a_warning():
    w = World([], bounds=((0, 0, 0), (60, 60, 1.5)), esdf_resolution=0.05)
    with pytest.warns(RuntimeWarning, match="2-D layer .* coarsened"):
        e = w.esdf
    assert 0.01 < e.resolution2d <= 0.05
    from torch_mppi.world import ESDF_MAX_NODES_2D

    assert e.layer2d.grid.numel() <= ESDF_MAX_NODES_2D
    p = torch.tensor([[30.0, 30.0, 0.75], [0.5, 20.0, 0.75]])
    np.testing.assert_allclose(e(p).numpy(), [0.75, 0.5], atol=1e-5)


@pytest.mark.parametrize(
    "bounds, res, match",
    [
        (((0, 0, 0), (150, 150, 1.5)), 0.02, r"150 x 150 x 1.5 m needs 56,\d{3},\d{3} nodes .*esdf_resolution >= 0.0"),
        (((0, 0, 0), (1e4, 1e4, 3)), 0.05, r"10000 x 10000 x 3 m needs 40,\d{3},\d{3},\d{3} nodes"),
    ],
)
def test_esdf_refuses_oversized_grids_up_front(bounds, res, match):
    w = World([], bounds=bounds, esdf_resolution=res)  # the World itself is fine (fcl, exact checks)
    with pytest.raises(ValueError, match=match):
        _ = w.esdf


@pytest.mark.filterwarnings("ignore:ESDF")
def test_3d_layer_beyond_its_cap_refuses():
    spheres = [Sphere(center=(x, y, 1.0), radius=0.1) for x in (1.0, 149.0) for y in (1.0, 149.0)]
    w = World(spheres, bounds=((0, 0, 0), (150, 150, 2)), esdf_resolution=0.05)
    with pytest.raises(ValueError, match=r"3-D layer .* ESDF_MAX_NODES_3D"):
        _ = w.esdf


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: World([], bounds=((0, 0, 0), (1e30, 1, 1))), r"bounds\[1\]\[0\] must be <= 100000"),
        (lambda: World([], bounds=((-1e30, 0, 0), (1, 1, 1))), r"bounds\[0\]\[0\] must be >= -100000"),
        (lambda: Box(center=(0, 0, 0), size=(1e30, 1, 1)), r"Box.size\[0\]"),
        (lambda: Sphere(center=(0, 0, 0), radius=1e300), "Sphere.radius"),
        (lambda: World([], bounds=BOUNDS, esdf_margin=1e30), "esdf_margin"),
        (lambda: World([Sphere(center=(0, 0, 0), radius=0.1)] * 1_000_000, bounds=BOUNDS), "at most MAX_OBSTACLES"),
    ],
)
def test_extreme_but_finite_inputs_raise_value_error(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_chunked_exact_queries_equal_unchunked(monkeypatch):
    """signed_distance / nearest_obstacle chunk over points and obstacles past PAIR_BUDGET."""
    import torch_mppi.distance as distance_mod

    w = scattered_world(50, 2.0, seed=6, partial=0.3)
    pts = torch.tensor(np.random.default_rng(7).uniform((0, 0, 0), (2, 2, 1.5), size=(300, 3)))
    sd, (idx, dist) = w.signed_distance(pts, radius=0.05), w.nearest_obstacle(pts)
    monkeypatch.setattr(distance_mod, "PAIR_BUDGET", 500)
    torch.testing.assert_close(w.signed_distance(pts, radius=0.05), sd, atol=0, rtol=0)
    idx2, dist2 = w.nearest_obstacle(pts.reshape(30, 10, 3))
    assert torch.equal(idx2.reshape(-1), idx) and torch.equal(dist2.reshape(-1), dist)


def _package_imports() -> dict[str, set[str]]:
    """``module -> torch_mppi modules it imports`` over every import statement of the package's
    modules, function-local ones included (the package ``__init__`` itself left out)."""
    import ast
    from pathlib import Path

    import torch_mppi

    root = Path(torch_mppi.__file__).parent
    mods = {p.stem for p in root.glob("*.py") if p.stem != "__init__"}
    graph: dict[str, set[str]] = {}
    for m in mods:
        deps = set()
        for node in ast.walk(ast.parse((root / f"{m}.py").read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level == 1:
                    base = node.module
                elif node.level == 0 and (node.module or "").startswith("torch_mppi."):
                    base = node.module.split(".", 1)[1]
                else:
                    continue
                deps |= {base.split(".")[0]} if base else {a.name for a in node.names}
            elif isinstance(node, ast.Import):
                deps |= {a.name.split(".")[1] for a in node.names if a.name.startswith("torch_mppi.")}
        graph[m] = deps & mods
    return graph


def test_no_import_cycle_in_the_package():
    """No torch_mppi module imports another in a cycle (function-local imports count)."""
    graph = _package_imports()
    assert "geodesic" in graph["world"] and "world" not in graph["geodesic"]
    state: dict[str, int] = {}

    def visit(m, path):
        state[m] = 1
        for d in sorted(graph[m]):
            assert state.get(d) != 1, "import cycle: " + " -> ".join(path + [m, d])
            if d not in state:
                visit(d, path + [m])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [])


@pytest.mark.slow
def test_geodesic_imports_before_world_in_a_fresh_interpreter():
    import subprocess
    import sys

    code = (
        "import torch_mppi.geodesic as g, torch_mppi.world as w\n"
        "assert w.World.cost_to_go.__annotations__ and g.CostToGo.__mro__[1].__name__ == 'CertifiedRoutes'\n"
        "from torch_mppi.world import ESDF, FieldOptions, grid_values, spans_height, World, Box, MAX_COORD\n"
        "print(g.CostToGo(w.World([], ((0, 0, 0), (1, 1, 1))), (0.5, 0.5, 0.5)).dims)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "2"
