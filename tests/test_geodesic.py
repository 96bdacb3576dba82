"""Geodesic cost-to-go (torch_mppi.geodesic): values, routes, reachability, 3-D, lookups."""

import functools
import math
import pickle

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torch_mppi import FieldOptions
from torch_mppi.geodesic import MAX_NODES_2D, CostToGo
from torch_mppi.world import Box, Cylinder, World

F64 = torch.float64
ROOM = ((0.0, 0.0, 0.0), (8.0, 5.0, 1.5))
RHO = FieldOptions().radius + FieldOptions().margin  # default radius + margin (0.08 m)
BIAS = 1.0 / math.cos(math.pi / 8)  # 8-connected grid metric: worst-case length factor (~1.082)
SLOW = settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@functools.cache
def forest_world() -> World:
    rng = np.random.default_rng(3)
    obs = []
    while len(obs) < 28:
        c = (rng.uniform(1.0, 7.0), rng.uniform(0.4, 4.6))
        if all(math.hypot(c[0] - o.center[0], c[1] - o.center[1]) > 0.6 for o in obs):
            obs.append(Cylinder(center=(c[0], c[1], 0.75), radius=rng.uniform(0.08, 0.15), height=1.5))
    return World(obs, ROOM)


@functools.cache
def wall_world() -> World:
    # wall x in [3.9, 4.1], y in [1, 4]: between (2, 2.5) and (6, 2.5)
    return World([Box(center=(4.0, 2.5, 0.75), size=(0.2, 3.0, 1.5))], ROOM)


@functools.cache
def slab_world() -> World:
    # horizontal slab at z in [1.4, 1.6] over the whole 4 x 4 room, with a 0.6 x 0.6 hole at (3, 3)
    z, t = 1.5, 0.2
    parts = [
        Box(center=(1.35, 2.0, z), size=(2.7, 4.0, t)),  # x < 2.7
        Box(center=(3.65, 2.0, z), size=(0.7, 4.0, t)),  # x > 3.3
        Box(center=(3.0, 1.35, z), size=(0.6, 2.7, t)),  # hole column, y < 2.7
        Box(center=(3.0, 3.65, z), size=(0.6, 0.7, t)),
    ]  # hole column, y > 3.3
    return World(parts, ((0.0, 0.0, 0.0), (4.0, 4.0, 3.0)))


def detour_around_end(s, g, corner_l, corner_r, rho):
    """Analytic shortest path from s to g (same y) around the end of a wall whose far corners
    are corner_l, corner_r (same y), inflated by rho: tangent + arc + flat top + arc + tangent."""

    def half(p, c):
        d = math.dist(p, c)
        theta = math.atan2(abs(c[1] - p[1]), abs(c[0] - p[0])) + math.asin(rho / d)
        return math.sqrt(d * d - rho * rho) + rho * theta

    return half(s, corner_l) + half(g, corner_r) + abs(corner_r[0] - corner_l[0])


def clearance(world, pts):
    return world.signed_distance(torch.as_tensor(np.asarray(pts), dtype=F64)).numpy()


# ---------------------------------------------------------------------------------- values
@SLOW
@given(st.floats(0.3, 7.7), st.floats(0.3, 4.7), st.floats(0.3, 7.7), st.floats(0.3, 4.7))
def test_empty_room_equals_euclidean_within_grid_bias(gx, gy, px, py):
    w = World([], ROOM)
    c = w.cost_to_go((gx, gy, 1.0))
    assert c.dims == 2
    e = math.hypot(px - gx, py - gy)
    d = float(c.distance(torch.tensor([px, py, 0.3], dtype=F64)))
    # grid path lengths are >= Euclidean and bilinear interpolation of a convex function is >= it
    assert d >= e - 1e-9
    assert d <= BIAS * e + 2 * c.resolution


def test_wall_detour_matches_analytic_length():
    w = wall_world()
    s, g = (2.0, 2.5), (6.0, 2.5)
    c = w.cost_to_go((g[0], g[1], 0.75))
    exact = detour_around_end(s, g, (3.9, 4.0), (4.1, 4.0), RHO)
    d = float(c.distance(torch.tensor([s[0], s[1], 0.75], dtype=F64)))
    assert exact > 4.0 + 1.0  # the detour is substantial: the Euclidean distance is 4
    assert exact - 0.01 <= d <= exact * BIAS
    # 1.7 m straight towards the wall: the Euclidean distance drops by 1.7 m, the geodesic by
    # much less (the way round the end of the wall gets only a little shorter)
    near = float(c.distance(torch.tensor([3.7, 2.5, 0.75], dtype=F64)))
    assert 0.0 < d - near < 0.6 * 1.7
    # the shortcut route is close to the true shortest path (not biased like the grid metric)
    r = c.route((s[0], s[1], 0.75))
    length = np.linalg.norm(np.diff(r, axis=0), axis=1).sum()
    assert exact - 0.02 <= length <= exact + 0.05


def test_finite_everywhere_and_graded_inside_obstacles():
    w = forest_world()
    c = w.cost_to_go((7.5, 2.5, 1.0))
    assert np.isfinite(c._values).all()
    lo, hi = np.array(ROOM[0]) - 1.0, np.array(ROOM[1]) + 1.0  # also outside the grid
    pts = torch.rand(20000, 3, dtype=F64) * torch.tensor(hi - lo) + torch.tensor(lo)
    assert torch.isfinite(c.distance(pts)).all()
    assert torch.isfinite(c.to(torch.float32).distance(pts.float())).all()
    # into a trunk: values increase monotonically from the free side to the centre
    o = w.obstacles[0]
    toward = np.array([7.5, 2.5]) - np.array(o.center[:2])
    u = toward / np.linalg.norm(toward)
    ts = np.linspace(o.radius + RHO + 0.1, 0.0, 40)
    line = np.column_stack([o.center[0] + u[0] * ts, o.center[1] + u[1] * ts, np.full(40, 1.0)])
    vals = c.distance(torch.tensor(line)).numpy()
    inside = ts < o.radius + RHO - c.resolution
    assert (np.diff(vals[inside]) > 0).all()
    assert vals[-1] > vals[0] + c.blocked_cost * (o.radius + RHO) / 2


# ---------------------------------------------------------------------------------- routes
@functools.cache
def forest_field():
    return forest_world().cost_to_go((7.5, 2.5, 1.0))


@SLOW
@given(st.floats(0.2, 7.8), st.floats(0.2, 4.8), st.floats(0.3, 1.2))
def test_route_monotone_and_collision_free(x, y, z):
    w, c = forest_world(), forest_field()
    start = (x, y, z)
    if not c.reachable(start):  # only near obstacles / walls (or in a pocket cut off from the goal)
        corners = c._cell_corners(np.array(start))
        assert clearance(w, [(x, y, 0.75)])[0] < RHO + c.resolution or not c._reach[corners].all()
        return
    r = c.route(start)
    np.testing.assert_allclose(r[0], start)
    np.testing.assert_allclose(r[-1], (7.5, 2.5, z))
    assert (r[:, 2] == z).all()  # 2-D field: at the start's height
    vals = c.distance(torch.tensor(r)).numpy()
    assert (np.diff(vals) < 0).all()
    # vertices keep the inflated clearance; segments are collision-free for the vehicle sphere
    assert (clearance(w, np.column_stack([r[:, :2], np.full(len(r), 0.75)])) >= RHO - 1e-9).all()
    assert not w.collides(r, radius=c.radius, swept=True).any()
    fine = c.route(start, step=0.02)
    assert (clearance(w, fine) >= c.radius - 1e-9).all()
    assert np.linalg.norm(np.diff(fine, axis=0), axis=1).max() <= 0.02 + 1e-9


def test_route_from_inside_the_margin_band():
    w, c = forest_world(), forest_field()
    o = w.obstacles[0]
    # vehicle sphere clear of the trunk (clearance 0.07 m > radius) but inside radius + margin
    start = (o.center[0] - o.radius - 0.07, o.center[1], 1.0)
    assert not c.reachable(start)
    r = c.route(start)
    np.testing.assert_allclose(r[0], start)
    np.testing.assert_allclose(r[-1], (7.5, 2.5, 1.0))
    assert np.linalg.norm(r[1] - r[0]) <= RHO + c.resolution * math.sqrt(2)
    assert not w.collides(r, radius=c.radius, swept=True).any()
    with pytest.raises(ValueError, match="not connected"):
        c.route((o.center[0], o.center[1], 1.0))  # inside the trunk


def test_route_point_is_on_the_route_at_arc_length():
    c = forest_field()
    start = (0.5, 2.5, 1.0)
    r = c.route(start)
    p = c.route_point(start, 0.7)
    assert np.linalg.norm(p - r[0]) <= 0.7 + 1e-9
    fine = c.route(start, step=0.001)
    assert np.min(np.linalg.norm(fine - p, axis=1)) < 1e-3
    np.testing.assert_allclose(c.route_point(start, 1e6), r[-1])
    np.testing.assert_allclose(c.route_point(start, 0.0), r[0])
    with pytest.raises(ValueError, match="lookahead"):
        c.route_point(start, -1.0)


def test_unreachable_goal_enclosed_by_walls():
    walls = [
        Box(center=(6.0, 1.5, 0.75), size=(1.2, 0.1, 1.5)),
        Box(center=(6.0, 3.5, 0.75), size=(1.2, 0.1, 1.5)),
        Box(center=(5.45, 2.5, 0.75), size=(0.1, 2.0, 1.5)),
        Box(center=(6.55, 2.5, 0.75), size=(0.1, 2.0, 1.5)),
    ]
    w = World(walls, ROOM)
    c = w.cost_to_go((6.0, 2.5, 0.75))
    assert c.reachable((6.2, 2.7, 0.75))
    assert not c.reachable((2.0, 2.5, 0.75))
    with pytest.raises(ValueError, match="not connected to the goal"):
        c.route((2.0, 2.5, 0.75))
    assert np.isfinite(c._values).all()
    # outside the enclosure the field still grows away from it (graded, finite)
    d = c.distance(torch.tensor([[4.0, 2.5, 0.75], [1.0, 2.5, 0.75]], dtype=F64))
    assert d[1] > d[0] > 0


def test_goal_inside_inflated_obstacle_raises():
    w = forest_world()
    o = w.obstacles[0]
    with pytest.raises(ValueError, match=r"goal .* inflated by radius \+ margin = 0.08 m: its clearance"):
        w.cost_to_go((o.center[0] + o.radius + 0.05, o.center[1], 1.0))
    with pytest.raises(ValueError, match="goal"):
        w.cost_to_go((9.0, 2.5, 1.0))  # outside the flight volume
    with pytest.raises(ValueError, match="resolution"):
        w.cost_to_go((7.5, 2.5, 1.0), resolution=-0.1)


def test_grid_size_is_bounded():
    w = World([], ((0.0, 0.0, 0.0), (300.0, 300.0, 2.0)))
    with pytest.raises(ValueError, match=r"nodes at resolution 0.05 m exceeds the limit of 4,000,000 nodes.*use resol"):
        w.cost_to_go((1.0, 1.0, 1.0))
    assert 6001 * 6001 > MAX_NODES_2D


# ---------------------------------------------------------------------------------- 3-D
def test_3d_slab_route_takes_the_hole():
    w = slab_world()
    c = w.cost_to_go((1.0, 1.0, 2.3), resolution=0.1, margin=0.05)
    assert c.dims == 3
    start = (1.0, 1.0, 0.7)
    assert c.reachable(start)
    hole = (3.0, 3.0, 1.5)
    via_hole = math.dist(start, hole) + math.dist(hole, c.goal)
    d = float(c.distance(torch.tensor(start, dtype=F64)))
    assert d > 1.6 + 2.0  # far more than the straight 1.6 m through the slab
    assert via_hole - 0.5 <= d <= 1.14 * via_hole  # 26-connected bias; hole 0.6 wide
    r = c.route(start)
    fine = c.route(start, step=0.01)
    crossing = fine[np.abs(fine[:, 2] - 1.5) < 0.1]
    assert len(crossing) and (np.abs(crossing[:, :2] - 3.0) < 0.3).all()
    assert not w.collides(r, radius=c.radius, swept=True).any()
    assert (np.diff(c.distance(torch.tensor(r)).numpy()) < 0).all()


def reference_dijkstra(world, goal, res, rho, dims):
    """Plain heapq Dijkstra on the same grid graph, free nodes from the full exact signed distance
    (no 2-D broadcast): the reference for the vectorised CSR build."""
    import heapq
    import itertools

    lo = np.array(world.bounds[0][:dims])
    n = np.ceil((np.array(world.bounds[1][:dims]) - lo) / res - 1e-9).astype(int) + 1
    nodes = list(itertools.product(*[range(k) for k in n]))  # (ix, iy[, iz])
    xyz = lo + np.array(nodes) * res
    pts = xyz if dims == 3 else np.column_stack([xyz, np.full(len(xyz), sum(b[2] for b in world.bounds) / 2)])
    free = dict(zip(nodes, clearance(world, pts) >= rho))
    g = np.array(goal[:dims])
    base = np.clip(np.floor((g - lo) / res).astype(int), 0, n - 2)
    dist = {}
    heap = [
        (float(np.linalg.norm(lo + (base + np.array(o)) * res - g)), tuple(base + np.array(o)))
        for o in itertools.product([0, 1], repeat=dims)
        if free[tuple(base + np.array(o))]
    ]
    heapq.heapify(heap)
    steps = [o for o in itertools.product([-1, 0, 1], repeat=dims) if any(o)]
    while heap:
        d, u = heapq.heappop(heap)
        if u in dist:
            continue
        dist[u] = d
        for o in steps:
            v = tuple(a + b for a, b in zip(u, o))
            if v in free and free[v] and v not in dist:
                heapq.heappush(heap, (d + res * math.sqrt(sum(c * c for c in o)), v))
    return dist


@pytest.mark.parametrize("dims", [2, 3])
def test_vectorised_graph_matches_reference_dijkstra(dims):
    obs = [
        Cylinder(center=(1.0, 1.0, 0.5), radius=0.2, height=1.0),
        Box(center=(0.5, 1.5, 0.5), size=(0.6, 0.1, 1.0), yaw=0.4),
    ]
    if dims == 3:
        obs.append(Box(center=(1.5, 0.6, 0.3), size=(0.4, 0.5, 0.3)))
    w = World(obs, ((0.0, 0.0, 0.0), (2.0, 2.0, 1.0)))
    goal = (1.73, 1.61, 0.52)
    c = w.cost_to_go(goal, resolution=0.1)
    assert c.dims == dims
    ref = reference_dijkstra(w, goal, 0.1, RHO, dims)
    values = c._values.reshape(-1)
    got = {
        tuple(int(v) for v in np.unravel_index(i, c._values.shape)[::-1]): values[i] for i in np.flatnonzero(c._reach)
    }
    assert set(got) == set(ref) and len(ref) > 100
    np.testing.assert_allclose([got[k] for k in ref], [ref[k] for k in ref], rtol=0, atol=1e-9)


# ---------------------------------------------------------------------------------- lookups
@pytest.mark.parametrize("which", ["forest", "slab"])
@pytest.mark.slow
def test_float32_time_major_matches_distance(which):
    """The planner's time-major lookup (grid coordinates from the sample map) equals the
    generic lookup at the same positions, in float32 and float64, 2-D and 3-D fields."""
    from torch_mppi.planner import MPPIPlanner, PlannerConfig

    if which == "forest":
        world, c = forest_world(), forest_field()
        hi = torch.tensor(ROOM[1], dtype=F64)
    else:
        world = slab_world()
        c = world.cost_to_go((1.0, 1.0, 2.3), resolution=0.1, margin=0.05)
        hi = torch.tensor((4.0, 4.0, 3.0), dtype=F64)
    assert c.dims == (2 if which == "forest" else 3)
    g = torch.Generator().manual_seed(0)
    R = (torch.rand(64, 2, 3, generator=g, dtype=F64) * 1.2 - 0.1) * hi
    start = torch.stack([hi * 0.5, torch.tensor([0.7, -0.3, 0.1], dtype=F64), torch.zeros(3, dtype=F64)])
    s32 = MPPIPlanner(world, PlannerConfig.paper()).samples(R.float(), start.float())
    s64 = MPPIPlanner(world, PlannerConfig.paper(), dtype=F64).samples(R, start)
    assert c.grid.dtype == torch.float32
    fast = c.time_major(s32)
    assert fast.shape == (s32.K, 64) and fast.dtype == torch.float32
    ref32 = c.distance(s32.batch.pos).t()
    ref64 = c.distance(s64.batch.pos).t()
    assert ref64.dtype == F64
    torch.testing.assert_close(fast, ref32, rtol=0, atol=2e-5)
    torch.testing.assert_close(fast.double(), ref64, rtol=1e-5, atol=1e-4)
    c64 = c.to(F64)
    assert c64.grid.dtype == F64 and c.grid.dtype == torch.float32
    torch.testing.assert_close(c64.time_major(s64), ref64, rtol=0, atol=1e-9)


def test_cache_and_pickle():
    w = forest_world()
    a = w.cost_to_go((7.5, 2.5, 1.0))
    assert w.cost_to_go([7.5, 2.5, 1.0]) is a
    assert w.cost_to_go(torch.tensor([7.5, 2.5, 1.0])) is a
    assert w.cost_to_go((7.5, 2.5, 1.0), margin=0.03) is not a
    b = pickle.loads(pickle.dumps(a))
    pts = torch.rand(100, 3, dtype=F64) * 5
    torch.testing.assert_close(b.distance(pts), a.distance(pts))
    np.testing.assert_array_equal(b.route((0.5, 2.5, 1.0)), a.route((0.5, 2.5, 1.0)))
    for k in range(World.COST_TO_GO_CACHE + 2):
        w.cost_to_go((7.5, 0.5 + 0.1 * k, 1.0), resolution=0.1)
    assert len(w._cost_to_go[FieldOptions(resolution=0.1)]) == World.COST_TO_GO_CACHE


def test_field_options_are_validated_frozen_and_hashable():
    o = FieldOptions()
    assert (o.resolution, o.margin, o.radius) == (0.05, 0.02, 0.06)
    assert FieldOptions(resolution=1, margin=0, radius=np.float32(0.5)) == FieldOptions(1.0, 0.0, 0.5)
    assert type(FieldOptions(resolution=1).resolution) is float
    assert hash(FieldOptions()) == hash(FieldOptions(0.05, 0.02, 0.06))
    with pytest.raises(AttributeError):
        o.radius = 0.1
    for kw, match in (
        (dict(resolution=0.0), r"FieldOptions.resolution must be > 0, got 0.0"),
        (dict(resolution=-1), r"FieldOptions.resolution must be > 0, got -1"),
        (dict(margin=-0.01), r"FieldOptions.margin must be >= 0, got -0.01"),
        (dict(radius=float("nan")), r"FieldOptions.radius must be finite, got nan"),
        (dict(radius="0.06"), r"FieldOptions.radius must be a number, got '0.06'"),
        (dict(margin=True), r"FieldOptions.margin must be a number, got True"),
    ):
        with pytest.raises(ValueError, match=match):
            FieldOptions(**kw)


def test_one_cache_keyed_by_goal_options_and_dtype():
    w = wall_world()
    goal, opts = (6.0, 2.5, 0.75), FieldOptions(resolution=0.1)
    base = w.cost_to_go(goal, opts)
    assert w.cost_to_go(goal, resolution=0.1) is base  # legacy keywords build the same options
    assert w.cost_to_go(list(goal), FieldOptions(0.1, 0.02, 0.06)) is base
    assert base._esdf is None and base.grid.dtype == torch.float32  # dtype=None: the field as built
    f32 = w.cost_to_go(goal, opts, dtype=torch.float32)
    assert f32 is not base and w.cost_to_go(goal, resolution=0.1, dtype=torch.float32) is f32
    f64 = w.cost_to_go(goal, opts, dtype=F64)
    assert f64 is not f32 and f64.grid.dtype == F64 and w.cost_to_go(goal, opts, dtype=F64) is f64
    # the planner's field: the base converted with .to(dtype) and use_esdf(world.esdf) applied
    ref = base.to(dtype=torch.float32)
    ref.use_esdf(w.esdf)
    assert f32._esdf is w.esdf and f64._esdf is w.esdf
    assert torch.equal(f32.grid, ref.grid) and torch.equal(f64.grid, base.to(dtype=F64).grid)
    pts = torch.rand(500, 3, dtype=F64) * torch.tensor([8.0, 5.0, 1.5], dtype=F64)
    assert torch.equal(f32.distance(pts.float()), ref.distance(pts.float()))
    for s in ((1.0, 1.0, 0.75), (2.0, 4.5, 0.75)):
        np.testing.assert_array_equal(f32.route(s), ref.route(s))
        np.testing.assert_array_equal(f32.route(s), base.route(s))
    # dropping a goal drops its converted fields; options beyond COST_TO_GO_OPTIONS are dropped
    cache = w._cost_to_go[opts]
    assert set(cache[goal]) == {None, torch.float32, F64}
    for k in range(World.COST_TO_GO_OPTIONS + 1):
        w.cost_to_go(goal, FieldOptions(resolution=0.2, margin=0.01 * k))
    assert len(w._cost_to_go) == World.COST_TO_GO_OPTIONS and opts not in w._cost_to_go
    assert w.cost_to_go(goal, opts) is not base  # rebuilt ...
    assert torch.equal(w.cost_to_go(goal, opts).grid, base.grid)  # ... to the same field


def test_cost_to_go_arguments_are_checked():
    w = wall_world()
    with pytest.raises(ValueError, match=r"options or resolution, not both.*resolution=0.1"):
        w.cost_to_go((6.0, 2.5, 0.75), FieldOptions(), resolution=0.1)
    with pytest.raises(ValueError, match=r"options or margin, radius, not both"):
        w.cost_to_go((6.0, 2.5, 0.75), FieldOptions(), margin=0.0, radius=0.1)
    with pytest.raises(ValueError, match="options must be a FieldOptions or None, got 0.05"):
        w.cost_to_go((6.0, 2.5, 0.75), 0.05)
    with pytest.raises(ValueError, match="dtype must be None or a floating-point torch.dtype"):
        w.cost_to_go((6.0, 2.5, 0.75), dtype=torch.int64)
    with pytest.raises(ValueError, match="FieldOptions.margin must be >= 0"):
        w.cost_to_go((6.0, 2.5, 0.75), margin=-1.0)
    for dtype in (None, torch.float32):  # a goal in the inflated wall: the error names the goal
        with pytest.raises(ValueError, match=r"goal \(4.0, 2.5, 0.75\) lies inside an obstacle"):
            w.cost_to_go((4.0, 2.5, 0.75), dtype=dtype)


def test_direct_construction_blocked_cost_and_validation():
    w = wall_world()
    soft = CostToGo(w, (6.0, 2.5, 0.75), blocked_cost=2.0)
    hard = w.cost_to_go((6.0, 2.5, 0.75))
    inside = torch.tensor([4.0, 2.5, 0.75], dtype=F64)  # centre of the wall
    free = torch.tensor([6.5, 2.5, 0.75], dtype=F64)
    assert float(hard.distance(free)) == pytest.approx(float(soft.distance(free)))
    assert float(hard.distance(inside)) > float(soft.distance(inside)) + 0.5
    with pytest.raises(ValueError, match="world must be a World"):
        CostToGo("room", (1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="blocked_cost"):
        CostToGo(w, (6.0, 2.5, 0.75), blocked_cost=0.0)
    with pytest.raises(ValueError, match="goal"):
        CostToGo(w, (6.0, 2.5), blocked_cost=1.0)


def test_goal_free_but_no_free_grid_node_in_its_cell():
    # coarse grid: thin trunks on the four nodes around the goal block them, the goal itself is clear
    trunks = [Cylinder(center=(x, y, 0.5), radius=0.05, height=1.0) for x in (0.5, 1.0) for y in (0.5, 1.0)]
    w = World(trunks, ((0.0, 0.0, 0.0), (2.0, 2.0, 1.0)))
    c = w.cost_to_go((0.75, 0.75, 0.5), resolution=0.5)
    assert c.n_reachable == 0 and not c.reachable((1.5, 1.5, 0.5))
    pts = torch.tensor([[1.5, 1.5, 0.5], [0.75, 0.75, 0.5]], dtype=F64)
    d = c.distance(pts)
    assert torch.isfinite(d).all() and d[0] > d[1]
    with pytest.raises(ValueError, match="not connected"):
        c.route((1.5, 1.5, 0.5))


def test_esdf_prefilter_gives_the_same_routes_and_refuses_another_world():
    """``use_esdf``: the certified checks decided by the ESDF's lower bound where it is
    conclusive give exactly the exact-distance routes; an ESDF of another world is refused."""
    w, c = forest_world(), forest_field()
    rng = np.random.default_rng(5)
    starts = [rng.uniform((0.2, 0.2, 0.5), (7.8, 4.8, 1.0)) for _ in range(25)]

    def routes():
        out = []
        for s in starts:
            try:
                out.append(c.route(s))
            except ValueError as e:
                out.append(str(e))
        return out

    c.use_esdf(None)
    exact = routes()
    try:
        c.use_esdf(w.esdf)
        fast = routes()
        assert sum(isinstance(r, np.ndarray) for r in exact) >= 15
        for a, b in zip(exact, fast):
            assert (isinstance(a, str) and a == b) or np.array_equal(a, b)
        # the bound holds: the lower bound never exceeds the exact distance
        pts = torch.tensor(rng.uniform((0, 0, 0.1), (8, 5, 1.4), size=(4000, 3)))
        assert bool((w.esdf.lower_bound(pts).double() <= w.signed_distance(pts)).all())
        with pytest.raises(ValueError, match="esdf"):
            c.use_esdf(slab_world().esdf)
    finally:
        c.use_esdf(None)
    assert pickle.loads(pickle.dumps(c))._esdf is None


def test_a_route_has_no_repeated_point_when_the_goal_is_a_grid_node():
    """The goal (7.5, 2.5) lies on a node of the 5 cm grid: the chain ends on it and the goal is
    appended again; the route keeps one of them (found by hypothesis at start (1.125, 2.5, 1.0))."""
    c = forest_field()
    r = c.route((1.125, 2.5, 1.0))
    assert (np.linalg.norm(np.diff(r, axis=0), axis=1) > 0).all()
    vals = c.distance(torch.tensor(r)).numpy()
    assert (np.diff(vals) < 0).all()
    np.testing.assert_allclose(r[-1], (7.5, 2.5, 1.0))


@pytest.mark.parametrize("make", [forest_world, slab_world])
def test_goals_of_one_world_share_the_search_grid_and_equal_fresh_fields(make):
    """The world keeps the first goal's free nodes and edges (2-D and 3-D) for its next goal, whose
    field is, bit for bit, the field built from scratch; a field keeps no grid, a pickled world
    none either; a grid of other options or of another world object is refused by name."""
    new = lambda: World(make().obstacles, make().bounds)  # noqa: E731 - not the cached test world
    w = new()
    lo, hi = np.asarray(w.bounds[0], float), np.asarray(w.bounds[1], float)
    goals = [tuple(lo + f * (hi - lo)) for f in (0.08, 0.9)]
    first = w.cost_to_go(goals[0])
    (grid,) = w._search_grids.values()
    second = w.cost_to_go(goals[1])
    assert list(w._search_grids.values()) == [grid]  # reused, not rebuilt
    built = []
    fresh = CostToGo(new(), goals[1], on_grid=built.append)
    assert len(built) == 1 and built[0] is not grid
    for name in ("_values", "_reach", "_near", "_pred"):
        np.testing.assert_array_equal(getattr(second, name), getattr(fresh, name), err_msg=name)
    assert not any(isinstance(v, type(grid)) for v in vars(second).values())  # the field keeps none
    again = pickle.loads(pickle.dumps(w))
    assert again._search_grids == {} and again.cost_to_go(goals[1]).n_reachable == second.n_reachable
    with pytest.raises(ValueError, match="grid"):
        CostToGo(w, goals[1], resolution=first.resolution * 2, grid=grid)
    with pytest.raises(ValueError, match="this world object"):
        CostToGo(again, goals[1], grid=grid)  # equal obstacles, but another world
