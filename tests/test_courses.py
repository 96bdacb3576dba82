"""Course files: loading, validation errors, geometry of the shipped courses, plotting."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

import sim.courses as courses
from torch_mppi.world import Box

SHIPPED = ["city_block", "paper_sim", "rect_loop"]
VEHICLE_RADIUS = 0.06
MIN_GOAL_CLEARANCE = 0.15  # clearance of the vehicle sphere at the start and every goal [m]

# Intended widths of the narrow passages (the paper's Sec. V-VI, scaled as in issue 3):
# region name -> (min, max) clear width [m], measured from the obstacle geometry.
NARROW = {
    "rect_loop": {"gap": (0.30, 0.30)},
    "paper_sim": {"A": (0.25, 0.30), "B": (0.25, 0.30)},
    "city_block": {"channel": (0.20, 0.20), "slot": (0.20, 0.20)},
}


# --------------------------------------------------------------------------- geometry helpers
def _ray_hit(world, origin: np.ndarray, direction: np.ndarray, max_steps: int = 10_000) -> float:
    """Distance from ``origin`` along unit ``direction`` to the first obstacle or bounds surface,
    by sphere tracing on the exact signed distance (never overshoots, exact at flat faces)."""
    t = 0.0
    for _ in range(max_steps):
        d = float(world.signed_distance(torch.tensor(origin + t * direction, dtype=torch.float64)))
        if d < 1e-12:
            return t
        t += d
    raise AssertionError("sphere tracing did not converge")


def free_width(world, point, axis) -> tuple[float, np.ndarray, np.ndarray]:
    """Clear width of the free space along ``axis`` through ``point`` and the two end points."""
    p, u = np.asarray(point, float), np.asarray(axis, float) / np.linalg.norm(axis)
    assert float(world.signed_distance(torch.tensor(p))) > 0, f"{p} is not in free space"
    a, b = _ray_hit(world, p, u), _ray_hit(world, p, -u)
    return a + b, p + a * u, p - b * u


def _narrow_axis(region) -> np.ndarray:
    extent = np.asarray(region.max) - np.asarray(region.min)
    axis = np.zeros(3)
    axis[int(np.argmin(extent))] = 1.0
    return axis


def _route(course) -> np.ndarray:
    return np.vstack([course.start.position, course.goals])


def _crossing_segment(course, region, n: int = 400) -> int:
    """Index i of the first route segment (point i -> point i+1 of start+goals) through region."""
    route = _route(course)
    for i, (a, b) in enumerate(zip(route[:-1], route[1:])):
        s = np.linspace(0.0, 1.0, n)[:, None]
        if region.contains(a + s * (b - a)).any():
            return i
    raise AssertionError(f"the lap route never passes through region {region.name!r}")


def _turn_deg(a, b, c) -> float:
    u, v = (b - a)[:2], (c - b)[:2]
    cos = np.dot(u, v) / (np.linalg.norm(u) * np.linalg.norm(v))
    return math.degrees(math.acos(np.clip(cos, -1.0, 1.0)))


@pytest.fixture(scope="module", params=SHIPPED)
def course(request):
    return courses.load(request.param)


# --------------------------------------------------------------------------- shipped courses
def test_available_lists_the_shipped_courses():
    assert courses.available() == SHIPPED


def test_course_fields(course):
    assert course.name == course.path.stem
    assert course.description
    assert course.goals.shape[1] == 3 and len(course.goals) >= 3
    assert not course.goals.flags.writeable
    assert course.goal_radius > 0
    assert course.world.bounds == course.bounds
    assert course.world.obstacles == course.obstacles
    assert course.world.names == tuple(o.name for o in course.obstacles)
    assert len(set(course.world.names)) == len(course.obstacles)
    with pytest.raises(dataclasses.FrozenInstanceError):
        course.name = "other"  # type: ignore[misc]


def test_start_and_goals_are_clear(course):
    pts = np.vstack([course.start.position, course.goals])
    clearance = course.world.signed_distance(torch.tensor(pts), radius=VEHICLE_RADIUS)
    assert float(clearance.min()) >= MIN_GOAL_CLEARANCE - 1e-9
    # independent check through python-fcl
    r = VEHICLE_RADIUS + MIN_GOAL_CLEARANCE - 1e-6
    assert not course.world.collides(pts, radius=r).any()


def test_lap_closes_at_the_start(course):
    start = np.asarray(course.start.position)
    assert np.linalg.norm(course.goals[-1] - start) <= course.goal_radius
    assert np.linalg.norm(course.goals[0] - start) > 1.0  # the lap does go somewhere


def test_flight_volume_is_lab_sized(course):
    size = np.subtract(course.bounds[1], course.bounds[0])
    assert np.all(size <= [6.0, 4.0, 2.0]) and np.all(size >= [3.0, 3.0, 1.0])


def test_narrow_passage_widths(course):
    """Each narrow passage is measured from the geometry at five places along its length."""
    for region_name, (lo, hi) in NARROW[course.name].items():
        region = course.region(region_name)
        axis = _narrow_axis(region)
        extent = np.asarray(region.max) - np.asarray(region.min)
        along = np.argsort(extent)[1]  # the next-shortest axis: the passage's length
        for f in np.linspace(0.1, 0.9, 5):
            p = region.center.copy()
            p[along] = region.min[along] + f * extent[along]
            if axis[2] == 0:
                p[2] = course.goals[0][2]  # at flight height
            width, _, _ = free_width(course.world, p, axis)
            assert lo - 1e-9 <= width <= hi + 1e-9, (region_name, p, width)
        assert width > 2 * VEHICLE_RADIUS + 0.05  # passable, but not by much


def test_narrow_passages_are_on_the_route_right_after_a_turn(course):
    """The lap route passes every narrow passage, and a turn of >= 60 deg precedes it by
    at most 1.5 m of route (a straight gap would not make tracking error matter)."""
    route = _route(course)
    for region_name in NARROW[course.name]:
        region = course.region(region_name)
        i = _crossing_segment(course, region)
        best = None
        for j in range(i, 0, -1):  # corners at or before the start of the crossing segment
            if _turn_deg(route[j - 1], route[j], route[j + 1]) >= 60:
                legs = sum(np.linalg.norm(route[k + 1] - route[k]) for k in range(j, i))
                best = legs + _entry_distance(route[i], route[i + 1], region)
                break
        assert best is not None and best <= 1.5, (course.name, region_name, best)


def _entry_distance(a, b, region, n: int = 2000) -> float:
    """Distance along segment a -> b until it first enters ``region``."""
    s = np.linspace(0.0, 1.0, n)
    inside = region.contains(a + s[:, None] * (b - a))
    return float(s[np.argmax(inside)] * np.linalg.norm(b - a))


def test_obstacles_span_the_full_height_except_the_vertical_slot(course):
    z0, z1 = course.bounds[0][2], course.bounds[1][2]
    for o in course.obstacles:
        if course.name == "city_block" and o.name in ("slot_wall", "slot_beam"):
            continue
        half = o.size[2] / 2 if isinstance(o, Box) else o.height / 2
        assert o.center[2] - half <= z0 + 1e-9 and o.center[2] + half >= z1 - 1e-9, o.name


def test_paper_sim_gaps_are_named_and_corridor_c_is_wide_open():
    c = courses.load("paper_sim")
    for gap in ("A", "B"):
        region = c.region(gap)
        p = region.center.copy()
        p[2] = c.goals[0][2]
        _, end1, end2 = free_width(c.world, p, _narrow_axis(region))
        idx, _ = c.world.nearest_obstacle(torch.tensor(np.stack([end1, end2])))
        assert {c.world.names[i] for i in idx.tolist()} == {
            f"gap{gap}_{s}" for s in (("north", "south") if gap == "A" else ("west", "east"))
        }
    corridor = c.region("C")
    extent = np.asarray(corridor.max) - np.asarray(corridor.min)
    assert extent[0] >= 3.0  # long and straight
    z = c.goals[0][2]
    for x in np.linspace(corridor.min[0], corridor.max[0], 9):
        p = np.array([x, corridor.center[1], z])
        width, _, _ = free_width(c.world, p, [0.0, 1.0, 0.0])
        assert width >= 1.0
        # nothing within 0.5 m of the centre line (the floor, 0.5 m below, is the nearest)
        assert float(c.world.signed_distance(torch.tensor(p))) >= 0.5 - 1e-9
    # C is the last leg of the lap: the route between the last two goals runs along it
    assert _crossing_segment(c, corridor) == len(c.goals) - 1


def test_rect_loop_gap_is_between_square_and_north_wall():
    c = courses.load("rect_loop")
    region = c.region("gap")
    p = region.center.copy()
    p[2] = c.goals[0][2]
    _, end1, end2 = free_width(c.world, p, [0.0, 1.0, 0.0])
    idx, _ = c.world.nearest_obstacle(torch.tensor(np.stack([end1, end2])))
    names = {c.world.names[i] if i >= 0 else "bounds" for i in idx.tolist()}
    assert names == {"square", "bounds"}
    assert max(end1[1], end2[1]) == pytest.approx(c.bounds[1][1])  # the north wall
    # the square protrudes from the central block: no slit between them
    square, block = c.obstacle("square"), c.obstacle("central_block")
    seam_y = square.center[1] - square.size[1] / 2
    assert seam_y == pytest.approx(block.center[1] + block.size[1] / 2)
    xs = np.linspace(square.center[0] - 0.35, square.center[0] + 0.35, 8)
    q = torch.tensor([[x, seam_y, 0.5] for x in xs], dtype=torch.float64)
    assert float(c.world.signed_distance(q).max()) <= 1e-12


def test_city_block_slot_is_a_real_vertical_constraint():
    c = courses.load("city_block")
    slot = c.region("slot")
    y = slot.center[1]
    # at the slot's height the whole street is open...
    width, e1, e2 = free_width(c.world, [slot.center[0], y, slot.center[2]], [1.0, 0.0, 0.0])
    assert width == pytest.approx(slot.max[0] - slot.min[0])
    # ...and every goal sits at the slot's centre height (the planner holds z at goal height)
    assert np.allclose(c.goals[:, 2], slot.center[2]) and c.start.position[2] == slot.center[2]
    # above and below the slot the street is blocked across its whole width
    xs = np.linspace(c.bounds[0][0], slot.max[0], 41)
    for z in (slot.min[2] - 0.1, slot.max[2] + 0.1, 0.05, 1.45):
        pts = torch.tensor([[x, y, z] for x in xs], dtype=torch.float64)
        assert float(c.world.signed_distance(pts).max()) <= 1e-12, z
    # the slot spans the street from the west wall to block_sw: no way around it
    idx, _ = c.world.nearest_obstacle(torch.tensor(np.stack([e1, e2])))
    assert {c.world.names[i] if i >= 0 else "bounds" for i in idx.tolist()} == {"block_sw", "bounds"}


def test_city_block_uturn_around_the_narrow_block():
    c = courses.load("city_block")
    nw = c.obstacle("block_nw")
    assert min(nw.size[:2]) <= 0.4 < max(nw.size[:2])  # a narrow block
    route = _route(c)
    # the route passes the narrow block on both sides: heading north east of it, south west of it
    north = [k for k in range(len(route) - 1) if route[k + 1][1] - route[k][1] > 0.5 and route[k][0] > nw.center[0]]
    south = [
        k
        for k in range(len(route) - 1)
        if route[k + 1][1] - route[k][1] < -0.5
        and route[k][0] < nw.center[0]
        and route[k][1] > nw.center[1] - nw.size[1] / 2
    ]
    assert north and south and min(south) > min(north)


# --------------------------------------------------------------------------- custom files
BASE = """\
name = "custom"
description = "a small test course"
[bounds]
min = [0.0, 0.0, 0.0]
max = [3.0, 2.0, 1.5]
[start]
position = [0.5, 0.5, 0.5]
yaw = 0.0
[[obstacles]]
kind = "box"
center = [1.5, 1.0, 0.75]
size = [0.4, 0.4, 1.5]
yaw = 0.5
[[obstacles]]
kind = "cylinder"
center = [2.5, 1.5, 0.75]
radius = 0.1
height = 1.5
[[obstacles]]
kind = "sphere"
name = "ball"
center = [0.5, 1.5, 1.2]
radius = 0.1
[laps]
goals = [[2.5, 0.5, 0.5], [0.5, 0.5, 0.5]]
goal_radius = 0.2
"""


def _write(tmp_path, text: str, name: str = "custom.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _edit(old: str, new: str) -> str:
    assert old in BASE, old
    return BASE.replace(old, new, 1)


def test_custom_course_file(tmp_path):
    path = _write(tmp_path, BASE)
    c = courses.load(path)
    assert c.name == "custom" and c.path == path
    assert c.world.names == ("box0", "cylinder1", "ball")
    assert c.obstacle("box0").yaw == 0.5
    assert c.start == courses.Start((0.5, 0.5, 0.5), 0.0)
    np.testing.assert_array_equal(c.goals, [[2.5, 0.5, 0.5], [0.5, 0.5, 0.5]])
    assert c.regions == ()
    assert courses.load(str(path)).world.names == c.world.names  # str paths work too


def test_regions_parse_and_contain(tmp_path):
    text = BASE + '[[regions]]\nname = "R"\nmin = [0.0, 0.0, 0.0]\nmax = [1.0, 1.0, 1.5]\n'
    region = courses.load(_write(tmp_path, text)).region("R")
    assert region.contains([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5]]).tolist() == [True, False]
    with pytest.raises(ValueError, match="no region 'S'"):
        courses.load(_write(tmp_path, text)).region("S")


def test_vehicle_radius_is_used_for_the_start_check(tmp_path):
    # start 0.03 m from the box's face (box yawed: measure along its local x axis)
    c, s = math.cos(0.5), math.sin(0.5)
    p = np.array([1.5, 1.0]) - (0.2 + 0.03) * np.array([c, s])
    text = _edit("position = [0.5, 0.5, 0.5]", f"position = [{float(p[0])!r}, {float(p[1])!r}, 0.5]")
    path = _write(tmp_path, text)
    assert courses.load(path, vehicle_radius=0.0).start.position[0] == pytest.approx(p[0])
    with pytest.raises(ValueError, match="box0"):
        courses.load(path)  # default radius 0.06 m > 0.03 m clearance
    with pytest.raises(ValueError, match="vehicle_radius"):
        courses.load(path, vehicle_radius=-0.1)


ERRORS = [
    ("unknown top-level key", _edit('name = "custom"', 'name = "custom"\ncolour = "red"'), "colour"),
    ("unknown nested key", _edit("yaw = 0.5", "yaw = 0.5\ncolour = 1"), "obstacles[0].colour"),
    ("unknown key in a table", _edit("goal_radius = 0.2", "goal_radius = 0.2\nlaps = 3"), "laps.laps"),
    ("missing key", _edit("goal_radius = 0.2\n", ""), "laps.goal_radius"),
    ("missing table", _edit("[start]\nposition = [0.5, 0.5, 0.5]\nyaw = 0.0\n", ""), "start"),
    ("wrong type", _edit("goal_radius = 0.2", 'goal_radius = "big"'), "laps.goal_radius"),
    ("wrong type bool", _edit("yaw = 0.0", "yaw = true"), "start.yaw"),
    ("wrong length", _edit("goals = [[2.5, 0.5, 0.5]", "goals = [[2.5, 0.5]"), "laps.goals[0]"),
    ("negative size", _edit("size = [0.4, 0.4, 1.5]", "size = [0.4, -0.4, 1.5]"), "obstacles[0].size"),
    ("zero radius", _edit("radius = 0.1\nheight", "radius = 0.0\nheight"), "obstacles[1].radius"),
    ("negative height", _edit("height = 1.5", "height = -1.5"), "obstacles[1].height"),
    ("bounds min >= max", _edit("max = [3.0, 2.0, 1.5]", "max = [3.0, 0.0, 1.5]"), "bounds.min"),
    ("start inside obstacle", _edit("position = [0.5, 0.5, 0.5]", "position = [1.5, 1.0, 0.5]"), "start.position"),
    ("start outside bounds", _edit("position = [0.5, 0.5, 0.5]", "position = [0.5, 0.5, 1.6]"), "start.position"),
    ("goal inside obstacle", _edit("[2.5, 0.5, 0.5]", "[2.5, 1.45, 0.5]"), "laps.goals[0]"),
    ("goal outside bounds", _edit("[0.5, 0.5, 0.5]]", "[0.5, -0.5, 0.5]]"), "laps.goals[1]"),
    ("goal within vehicle radius of bounds", _edit("[0.5, 0.5, 0.5]]", "[0.5, 0.04, 0.5]]"), "laps.goals[1]"),
    ("goal_radius zero", _edit("goal_radius = 0.2", "goal_radius = 0.0"), "laps.goal_radius"),
    ("goal_radius negative", _edit("goal_radius = 0.2", "goal_radius = -1"), "laps.goal_radius"),
    ("no goals", _edit("goals = [[2.5, 0.5, 0.5], [0.5, 0.5, 0.5]]", "goals = []"), "laps.goals"),
    ("unknown kind", _edit('kind = "sphere"', 'kind = "cone"'), "obstacles[2].kind"),
    ("missing kind", _edit('kind = "sphere"\n', ""), "obstacles[2].kind"),
    (
        "key of another kind",
        _edit("radius = 0.1\nheight", "size = [1.0, 1.0, 1.0]\nradius = 0.1\nheight"),
        "obstacles[1].size",
    ),
    ("duplicate name", _edit('name = "ball"', 'name = "box0"'), "obstacles[2].name"),
    ("reserved name", _edit('name = "ball"', 'name = "bounds_xmin"'), "obstacles[2].name"),
    (
        "region min >= max",
        BASE + '[[regions]]\nname = "R"\nmin = [1.0, 0.0, 0.0]\nmax = [1.0, 1.0, 1.0]\n',
        "regions[0].min",
    ),
    (
        "region unknown key",
        BASE + '[[regions]]\nname = "R"\nmin = [0, 0, 0]\nmax = [1, 1, 1]\nwidth = 1\n',
        "regions[0].width",
    ),
    (
        "obstacles not an array",
        "obstacles = 3\n" + BASE[: BASE.index("[[obstacles]]")] + BASE[BASE.index("[laps]") :],
        "obstacles",
    ),
]


@pytest.mark.parametrize("text,key", [e[1:] for e in ERRORS], ids=[e[0] for e in ERRORS])
def test_validation_errors_name_the_file_and_key(tmp_path, text, key):
    path = _write(tmp_path, text, "bad_course.toml")
    with pytest.raises(ValueError) as info:
        courses.load(path)
    msg = str(info.value)
    assert str(path) in msg and f"'{key}'" in msg, msg


def test_goal_inside_obstacle_names_the_obstacle(tmp_path):
    path = _write(tmp_path, _edit("[2.5, 0.5, 0.5]", "[2.5, 1.45, 0.5]"))
    with pytest.raises(ValueError, match="inside obstacle 'cylinder1'"):
        courses.load(path)


def test_malformed_toml_names_the_file(tmp_path):
    path = _write(tmp_path, BASE + "[laps\n", "broken.toml")
    with pytest.raises(ValueError, match="malformed TOML") as info:
        courses.load(path)
    assert str(path) in str(info.value)


def test_unknown_course_name_lists_the_available_ones():
    with pytest.raises(ValueError) as info:
        courses.load("no_such_course")
    msg = str(info.value)
    assert "no_such_course" in msg and all(name in msg for name in SHIPPED)


def test_missing_course_file(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        courses.load(tmp_path / "nowhere.toml")


# --------------------------------------------------------------------------- plotting
def test_plot_course_draws_everything(tmp_path):
    from matplotlib.patches import Circle, Polygon

    c = courses.load(_write(tmp_path, BASE))
    ax = courses.plot_course(c)
    polys = [p for p in ax.patches if isinstance(p, Polygon) and len(p.get_xy()) >= 4]
    circles = [p for p in ax.patches if isinstance(p, Circle)]
    assert len(circles) == 2 + len(c.goals)  # cylinder, sphere, goal circles
    # the yawed box is drawn where the world has it: its corners lie on the box's surface
    corners = np.asarray(polys[0].get_xy())[:4]
    pts = torch.tensor(np.column_stack([corners, np.full(4, 0.75)]))
    assert torch.allclose(c.world.obstacle_distances(pts)[:, 0], torch.zeros(4, dtype=torch.float64), atol=1e-9)
    out = tmp_path / "course.png"
    ax.figure.savefig(out)
    assert out.stat().st_size > 1000


def test_plot_shipped_course_on_given_axes():
    from matplotlib.figure import Figure

    ax = Figure().add_subplot()
    c = courses.load("city_block")
    assert courses.plot_course(c, ax=ax) is ax
    texts = " ".join(t.get_text() for t in ax.texts)
    assert "slot_wall" in texts and "slot_beam" in texts  # partial-height obstacles labelled
    assert "block_sw" not in texts
