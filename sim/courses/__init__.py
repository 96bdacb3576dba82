"""Obstacle courses: TOML files -> validated :class:`Course` objects, and a top-down plot.

A course is a flight volume, static obstacles, a start pose and an ordered list of lap goals.
``load("rect_loop")`` reads ``sim/courses/rect_loop.toml``; ``load("/any/path.toml")`` reads any
file in the schema below. ``available()`` lists the shipped course names.

Schema (SI units: m, rad; every key not marked optional is required; unknown keys are errors)::

    name = "rect_loop"                  # str
    description = "..."                 # str, optional (default "")
    [bounds]                            # flight volume; outside it counts as an obstacle
    min = [0.0, 0.0, 0.0]               # 3 numbers, min < max on every axis
    max = [5.0, 4.0, 1.5]
    [start]
    position = [0.6, 0.6, 0.5]          # 3 numbers; must be clear of obstacles and bounds
    yaw = 0.0                           # rad, optional (default 0)
    [[obstacles]]                       # optional array; kinds: box, cylinder, sphere
    kind = "box"                        #   full side lengths, yaw about z [rad]
    name = "square"                     #   optional, unique (default "<kind><index>": box0, ...)
    center = [3.4, 3.3, 0.75]
    size = [0.8, 0.8, 1.5]
    yaw = 0.0                           #   optional (default 0)
    [[obstacles]]
    kind = "cylinder"                   #   vertical, stands on z = center[2] - height/2
    center = [3.0, 0.5, 0.75]
    radius = 0.15
    height = 1.5
    [[obstacles]]
    kind = "sphere"
    center = [1.0, 1.0, 1.0]
    radius = 0.2
    [laps]
    goals = [[4.4, 0.6, 0.5], ...]      # >= 1 goal, each 3 numbers, clear of obstacles and bounds
    goal_radius = 0.25                  # > 0: a goal counts as reached within this distance
    [generator]                         # optional: provenance of a generated course
    family = "forest"                   #   sim.courses.generate family, seed, difficulty in [0, 1],
    seed = 3                            #   and generator version (re-create it with
    difficulty = 0.5                    #   `risk-mppi courses generate`)
    version = 1
    [world]                             # optional: how the planner represents the course
    esdf_resolution = 0.02              #   grid spacing [m] of its distance field (ESDF), in
                                        #   (0, 10]; default 0.02
    geodesic_resolution = 0.05          #   grid spacing [m] of its cost-to-go fields, in (0, 10];
                                        #   default: the planner preset's. A large volume needs
                                        #   coarser grids (their errors name the values to use)
    [[regions]]                         # optional (schema extension): named boxes for metrics
    name = "gap"                        #   unique str
    min = [3.0, 3.7, 0.0]               #   axis-aligned extent, min < max
    max = [3.8, 4.0, 1.5]
    description = "..."                 #   optional

Obstacle and region names must match ``[A-Za-z_][A-Za-z0-9_.-]*`` (they become MuJoCo geom
names) and must not start with ``bounds`` (reserved for the flight-volume planes).

Regions are pure annotations: they never block flight. They mark the parts of a course that
metrics report on separately, e.g. the narrow gaps ``A`` and ``B`` and the fast corridor ``C``
of ``paper_sim``; :meth:`Region.contains` tests points against them.

Validation raises :class:`ValueError` whose message starts with the file path and names the
offending key, e.g. ``".../rect_loop.toml: 'obstacles[1].size': every entry must be > 0"``.
The start and every goal are checked with the vehicle's collision radius (``vehicle_radius``,
default 0.06 m for a Crazyflie 2 with propellers): the sphere around them must be clear of every
obstacle and inside the flight volume.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from torch_mppi import validate
from torch_mppi.world import Box, Cylinder, Obstacle, Sphere, World, spans_height

from ..tomlio import check_keys, read_toml
from ..vehicle import load_vehicle

__all__ = [
    "Course",
    "Region",
    "Start",
    "available",
    "load",
    "from_dict",
    "plot_course",
    "COURSE_DIR",
    "DEFAULT_VEHICLE_RADIUS",
    "MAX_GRID_RESOLUTION",
]

COURSE_DIR = Path(__file__).resolve().parent
#: [m] the default vehicle's collision sphere (Crazyflie 2 with propellers), read from its TOML
DEFAULT_VEHICLE_RADIUS = load_vehicle("crazyflie2").collision_radius

Vec3 = tuple[float, float, float]

_TOP_KEYS = {
    "name": True,
    "description": False,
    "bounds": True,
    "start": True,
    "obstacles": False,
    "laps": True,
    "regions": False,
    "generator": False,
    "world": False,
}
_WORLD_KEYS = {"esdf_resolution": False, "geodesic_resolution": False}
#: [m] the largest ``[world]`` grid resolution a course may set (the grids' errors grow with it)
MAX_GRID_RESOLUTION = 10.0
_GENERATOR_KEYS = {"family": True, "seed": True, "difficulty": True, "version": True}
_BOUNDS_KEYS = {"min": True, "max": True}
_START_KEYS = {"position": True, "yaw": False}
_LAPS_KEYS = {"goals": True, "goal_radius": True}
_REGION_KEYS = {"name": True, "min": True, "max": True, "description": False}
_OBSTACLE_KEYS = {
    "box": {"kind": True, "name": False, "center": True, "size": True, "yaw": False},
    "cylinder": {"kind": True, "name": False, "center": True, "radius": True, "height": True},
    "sphere": {"kind": True, "name": False, "center": True, "radius": True},
}


# --------------------------------------------------------------------------- data types
@dataclass(frozen=True)
class Start:
    """Initial pose: ``position`` (3,) [m] and ``yaw`` [rad]."""

    position: Vec3
    yaw: float = 0.0


@dataclass(frozen=True)
class Region:
    """A named axis-aligned box ``[min, max]`` [m] marking part of a course for metrics."""

    name: str
    min: Vec3
    max: Vec3
    description: str = ""

    def contains(self, points) -> np.ndarray:
        """Boolean mask: which of ``points (..., 3)`` lie inside the region (closed box)."""
        p = np.asarray(points, dtype=float)
        return np.all((p >= np.asarray(self.min)) & (p <= np.asarray(self.max)), axis=-1)

    @property
    def center(self) -> np.ndarray:
        """Centre of the region (3,) [m]."""
        return (np.asarray(self.min) + np.asarray(self.max)) / 2


@dataclass(frozen=True, eq=False)
class Course:
    """A validated obstacle course.

    Attributes:
        name, description: from the file.
        path: the file it was read from (``None`` if built in code).
        bounds: ``((xmin, ymin, zmin), (xmax, ymax, zmax))`` of the flight volume [m].
        start: initial :class:`Start` pose.
        goals: ``(G, 3)`` lap goals [m] in flying order (read-only array); the last one closes
            the lap near the start.
        goal_radius: a goal is reached within this distance [m].
        obstacles: the primitives (:class:`~torch_mppi.world.Box`, ``Cylinder``, ``Sphere``),
            each with its ``name`` filled in.
        regions: named annotation boxes (:class:`Region`), possibly empty.
        vehicle_radius: the collision radius [m] the start and goals were validated with.
        world: the planner's :class:`~torch_mppi.world.World` (same obstacles and bounds); the
            MJCF builder turns it into MuJoCo geoms named ``world.names``.
        generator: provenance of a generated course (``family``, ``seed``, ``difficulty``,
            ``version`` of :mod:`sim.courses.generate`), ``None`` for hand-made courses.
        esdf_resolution: the ``[world] esdf_resolution`` of the file [m] (the grid spacing of
            ``world``'s distance field), ``None`` where it sets none (the World's default).
        geodesic_resolution: the ``[world] geodesic_resolution`` of the file [m] (the grid
            spacing of the planners' cost-to-go fields,
            :func:`sim.loop.planners.make_planner`), ``None``: the planner config's.
    """

    name: str
    description: str
    path: Path | None
    bounds: tuple[Vec3, Vec3]
    start: Start
    goals: np.ndarray
    goal_radius: float
    obstacles: tuple[Obstacle, ...]
    regions: tuple[Region, ...]
    vehicle_radius: float
    world: World
    generator: dict | None = None
    esdf_resolution: float | None = None
    geodesic_resolution: float | None = None

    def region(self, name: str) -> Region:
        """The region called ``name`` (ValueError listing the names if there is none)."""
        for r in self.regions:
            if r.name == name:
                return r
        raise ValueError(f"course {self.name!r} has no region {name!r}; regions: {[r.name for r in self.regions]}")

    def obstacle(self, name: str) -> Obstacle:
        """The obstacle called ``name`` (ValueError listing the names if there is none)."""
        for o in self.obstacles:
            if o.name == name:
                return o
        raise ValueError(
            f"course {self.name!r} has no obstacle {name!r}; obstacles: {[o.name for o in self.obstacles]}"
        )


# --------------------------------------------------------------------------- public API
def available() -> list[str]:
    """Names of the shipped courses (file stems in ``sim/courses/``), sorted."""
    return sorted(p.stem for p in COURSE_DIR.glob("*.toml"))


def load(name_or_path: str | os.PathLike, vehicle_radius: float = DEFAULT_VEHICLE_RADIUS) -> Course:
    """Read and validate a course.

    Args:
        name_or_path: a shipped course name (see :func:`available`), or a path to a TOML file
            in the schema of this module's docstring. A string is taken as a path when it ends
            in ``.toml`` or contains a path separator.
        vehicle_radius: collision radius [m] with which the start and the goals must be clear of
            obstacles and inside the flight volume.

    Raises:
        ValueError: unknown course name (the message lists the available ones), missing file,
            malformed TOML, or any schema violation (the message names the file and the key).
    """
    vehicle_radius = _check_vehicle_radius(vehicle_radius)
    path = _resolve(name_or_path)
    return _build(read_toml(path), path, vehicle_radius)


def from_dict(
    data: dict, path: str | os.PathLike = "<course>", vehicle_radius: float = DEFAULT_VEHICLE_RADIUS
) -> Course:
    """A :class:`Course` from an already parsed document (the schema above), validated exactly
    like :func:`load`; ``path`` only labels the error messages (and ``Course.path``)."""
    return _build(data, Path(os.fspath(path)), _check_vehicle_radius(vehicle_radius))


# --------------------------------------------------------------------------- resolution
def _check_vehicle_radius(r) -> float:
    return validate.number(r, "vehicle_radius", nonneg=True)


def _resolve(name_or_path) -> Path:
    s = os.fspath(name_or_path)
    looks_like_path = (
        isinstance(name_or_path, os.PathLike)
        or s.endswith(".toml")
        or os.sep in s
        or (os.altsep is not None and os.altsep in s)
    )
    if looks_like_path:
        path = Path(s).expanduser()
        if not path.is_file():
            what = "is not a regular file" if path.exists() else "course file not found"
            raise ValueError(f"{path}: {what}" + (" (a course is a .toml file)" if path.exists() else ""))
        return path
    path = COURSE_DIR / f"{s}.toml"
    if not path.is_file():
        raise ValueError(
            f"unknown course {s!r}; available courses: {', '.join(available())} (or pass a path to a .toml file)"
        )
    return path


# --------------------------------------------------------------------------- validation
class _Checker:
    """Type and value checks that raise ValueError naming the file and the key."""

    def __init__(self, path: Path):
        self.path = path

    def fail(self, key: str, msg: str):
        raise ValueError(f"{self.path}: '{key}': {msg}")

    def table(self, value, key: str, spec: Mapping[str, bool]) -> dict:
        """``value`` must be a table whose keys are in ``spec`` (key -> required)."""
        if not isinstance(value, dict):
            self.fail(key, f"must be a table, got {_tname(value)}")
        check_keys(value, self.path, key or "top level", spec, [k for k, req in spec.items() if req])
        return value

    def string(self, value, key: str) -> str:
        if not isinstance(value, str):
            self.fail(key, f"must be a string, got {_tname(value)}")
        return value

    def ident(self, value, key: str) -> str:
        s = self.string(value, key)
        if not validate.NAME_RE.match(s) or s.lower().startswith("bounds"):
            self.fail(
                key,
                f"invalid name {s!r}: use letters, digits, '_', '.', '-', not starting with a digit or with 'bounds'",
            )
        return s

    def _checked(self, check, value, key: str, **kw):
        try:
            return check(value, f"'{key}'", **kw)
        except ValueError as e:
            raise ValueError(f"{self.path}: {e}") from None

    def number(self, value, key: str) -> float:
        return self._checked(validate.number, value, key)

    def positive(self, value, key: str) -> float:
        return self._checked(validate.number, value, key, positive=True)

    def vec3(self, value, key: str) -> Vec3:
        if not isinstance(value, list):
            self.fail(key, f"must be an array of 3 numbers, got {value!r}")
        return self._checked(validate.vec3, value, key)

    def positive_vec3(self, value, key: str) -> Vec3:
        if not isinstance(value, list):
            self.fail(key, f"must be an array of 3 numbers, got {value!r}")
        return self._checked(validate.vec3, value, key, positive=True)

    def min_max(self, table: dict, key: str) -> tuple[Vec3, Vec3]:
        lo, hi = self.vec3(table["min"], f"{key}.min"), self.vec3(table["max"], f"{key}.max")
        if not all(l < h for l, h in zip(lo, hi)):
            self.fail(f"{key}.min", f"must be < {key}.max on every axis, got min={list(lo)}, max={list(hi)}")
        return lo, hi

    def array_of_tables(self, value, key: str) -> list:
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            self.fail(key, f"must be an array of tables ([[{key}]]), got {_tname(value)}")
        return value


def _tname(v) -> str:
    return {dict: "a table", list: "an array", str: "a string", bool: "a boolean"}.get(type(v), type(v).__name__)


def _join(key: str, sub: str) -> str:
    return f"{key}.{sub}" if key else sub


def _build(data: dict, path: Path, vehicle_radius: float) -> Course:
    c = _Checker(path)
    c.table(data, "", _TOP_KEYS)
    name = c.string(data["name"], "name")
    description = c.string(data.get("description", ""), "description")
    bounds = c.min_max(c.table(data["bounds"], "bounds", _BOUNDS_KEYS), "bounds")
    start = _parse_start(c, data["start"])
    goals, goal_radius = _parse_laps(c, data["laps"])
    obstacles = _parse_obstacles(c, data.get("obstacles", []))
    regions = _parse_regions(c, data.get("regions", []))
    generator = _parse_generator(c, data["generator"]) if "generator" in data else None
    esdf_resolution, geodesic_resolution = _parse_world(c, data.get("world", {}))
    diagonal = float(np.linalg.norm(np.subtract(bounds[1], bounds[0])))
    if goal_radius > diagonal:
        c.fail("laps.goal_radius", f"must be <= the flight volume's diagonal {diagonal:.3f} m, got {goal_radius!r}")
    where = f"the [world] table of {path}"  # named in the grids' advice on their resolution
    esdf = {} if esdf_resolution is None else {"esdf_resolution": esdf_resolution}
    try:
        world = World(obstacles, bounds, settings_source=where, **esdf)
    except ValueError as e:  # the world's own range checks: named with the file
        c.fail("bounds", str(e))
    _check_clear(c, world, np.asarray([start.position]), ["start.position"], vehicle_radius)
    _check_clear(c, world, goals, [f"laps.goals[{i}]" for i in range(len(goals))], vehicle_radius)
    goals.setflags(write=False)
    return Course(
        name=name,
        description=description,
        path=path,
        bounds=bounds,
        start=start,
        goals=goals,
        goal_radius=goal_radius,
        obstacles=obstacles,
        regions=regions,
        vehicle_radius=vehicle_radius,
        world=world,
        generator=generator,
        esdf_resolution=esdf_resolution,
        geodesic_resolution=geodesic_resolution,
    )


def _parse_world(c: _Checker, value) -> tuple[float | None, float | None]:
    """``(esdf_resolution, geodesic_resolution)`` of the ``[world]`` table (``None``: not set)."""
    t = c.table(value, "world", _WORLD_KEYS)
    return tuple(
        c._checked(validate.number, t[k], f"world.{k}", positive=True, max=MAX_GRID_RESOLUTION) if k in t else None
        for k in ("esdf_resolution", "geodesic_resolution")
    )


def _parse_generator(c: _Checker, value) -> dict:
    t = c.table(value, "generator", _GENERATOR_KEYS)
    family = c.string(t["family"], "generator.family")
    for k in ("seed", "version"):
        if isinstance(t[k], bool) or not isinstance(t[k], int):
            c.fail(f"generator.{k}", f"must be an integer, got {t[k]!r}")
    difficulty = c._checked(validate.number, t["difficulty"], "generator.difficulty", min=0.0, max=1.0)
    return {"family": family, "seed": int(t["seed"]), "difficulty": difficulty, "version": int(t["version"])}


def _parse_start(c: _Checker, value) -> Start:
    t = c.table(value, "start", _START_KEYS)
    return Start(position=c.vec3(t["position"], "start.position"), yaw=c.number(t.get("yaw", 0.0), "start.yaw"))


def _parse_laps(c: _Checker, value) -> tuple[np.ndarray, float]:
    t = c.table(value, "laps", _LAPS_KEYS)
    goals = t["goals"]
    if not isinstance(goals, list):
        c.fail("laps.goals", f"must be an array of [x, y, z] goals, got {_tname(goals)}")
    if len(goals) < 1:
        c.fail("laps.goals", "needs at least 1 goal")
    arr = np.array([c.vec3(g, f"laps.goals[{i}]") for i, g in enumerate(goals)], dtype=float)
    return arr, c.positive(t["goal_radius"], "laps.goal_radius")


def _parse_obstacles(c: _Checker, value) -> tuple[Obstacle, ...]:
    out: list[Obstacle] = []
    seen: dict[str, str] = {}
    for i, raw in enumerate(c.array_of_tables(value, "obstacles")):
        key = f"obstacles[{i}]"
        kind = raw.get("kind")
        if kind is None:
            c.fail(f"{key}.kind", "missing required key")
        if not isinstance(kind, str) or kind not in _OBSTACLE_KEYS:
            c.fail(f"{key}.kind", f"unknown obstacle kind {kind!r}; known kinds: {', '.join(_OBSTACLE_KEYS)}")
        c.table(raw, key, _OBSTACLE_KEYS[kind])
        name = c.ident(raw["name"], f"{key}.name") if "name" in raw else f"{kind}{i}"
        if name in seen:
            c.fail(f"{key}.name", f"duplicate obstacle name {name!r} (also {seen[name]})")
        seen[name] = key
        out.append(_make_obstacle(c, kind, raw, key, name))
    return tuple(out)


def _make_obstacle(c: _Checker, kind: str, raw: dict, key: str, name: str) -> Obstacle:
    """The obstacle ``key``; the primitive's own range checks (``Box.size[0] must be <= ...``)
    are reported with the file and the key (``FILE: 'obstacles[0].size[0]': must be ...``)."""
    try:
        return _obstacle(c, kind, raw, key, name)
    except ValueError as e:
        msg = str(e)
        if msg.startswith(f"{c.path}:"):
            raise
        field, _, rest = msg.partition(" ")
        if "." in field and rest:  # "Box.size[0] must be ..." -> 'obstacles[0].size[0]': must be ...
            c.fail(f"{key}.{field.split('.', 1)[1]}", rest)
        c.fail(key, msg)


def _obstacle(c: _Checker, kind: str, raw: dict, key: str, name: str) -> Obstacle:
    center = c.vec3(raw["center"], f"{key}.center")
    if kind == "box":
        return Box(
            center,
            c.positive_vec3(raw["size"], f"{key}.size"),
            yaw=c.number(raw.get("yaw", 0.0), f"{key}.yaw"),
            name=name,
        )
    radius = c.positive(raw["radius"], f"{key}.radius")
    if kind == "cylinder":
        return Cylinder(center, radius, c.positive(raw["height"], f"{key}.height"), name=name)
    return Sphere(center, radius, name=name)


def _parse_regions(c: _Checker, value) -> tuple[Region, ...]:
    out: list[Region] = []
    for i, raw in enumerate(c.array_of_tables(value, "regions")):
        key = f"regions[{i}]"
        c.table(raw, key, _REGION_KEYS)
        name = c.ident(raw["name"], f"{key}.name")
        if any(r.name == name for r in out):
            c.fail(f"{key}.name", f"duplicate region name {name!r}")
        lo, hi = c.min_max(raw, key)
        out.append(Region(name, lo, hi, c.string(raw.get("description", ""), f"{key}.description")))
    return tuple(out)


def _check_clear(c: _Checker, world: World, points: np.ndarray, keys: Sequence[str], radius: float) -> None:
    """Each point's sphere of ``radius`` must be clear of obstacles and inside the bounds."""
    p = torch.as_tensor(points, dtype=torch.float64)
    idx, dist = world.nearest_obstacle(p)
    for k, i, d, q in zip(keys, idx.tolist(), dist.tolist(), points.tolist()):
        if d - radius > 0:
            continue
        where = "outside the flight volume 'bounds'" if i < 0 else f"inside obstacle {world.names[i]!r}"
        c.fail(k, f"{q} is {where} (clearance {d - radius:+.3f} m with vehicle radius {radius:.3f} m)")


# --------------------------------------------------------------------------- plotting
def plot_course(course: Course, ax=None, *, show_regions: bool = True, show_route: bool = True, annotate: bool = True):
    """Draw ``course`` top-down (x right, y up) and return the matplotlib ``Axes``.

    Bounds are a black frame; full-height obstacles are solid grey; obstacles that do not span
    the flight volume's height (e.g. the walls of a vertical slot) are hatched and labelled with
    their z range; regions are dashed outlines; goals are circles of ``goal_radius`` numbered in
    flying order (the route between them dotted); the start is a triangle pointing along its
    yaw. Without ``ax`` a new figure is made through :class:`matplotlib.figure.Figure` (no
    pyplot, so it works headless); save it with ``ax.figure.savefig(path)``.
    """
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle, Polygon, Rectangle

    (x0, y0, z0), (x1, y1, z1) = course.bounds
    if ax is None:
        w, h = x1 - x0, y1 - y0
        ax = Figure(figsize=(7.0, 7.0 * h / w + 0.6), layout="constrained").add_subplot()
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=2.0, ec="black"))
    if show_regions:
        for r in course.regions:
            _draw_region(ax, r, Rectangle)
    labels_at: dict[tuple[float, float], int] = {}  # stack labels of stacked obstacles
    for o in course.obstacles:
        key = (round(o.center[0], 3), round(o.center[1], 3))
        _draw_obstacle(ax, o, (z0, z1), Polygon, Circle, annotate, labels_at.get(key, 0))
        labels_at[key] = labels_at.get(key, 0) + 1
    if show_route:
        route = np.vstack([course.start.position, course.goals])
        ax.plot(route[:, 0], route[:, 1], ls=":", lw=1.0, color="tab:blue")
    for i, g in enumerate(course.goals):
        ax.add_patch(Circle(g[:2], course.goal_radius, fc="tab:green", alpha=0.25, ec="tab:green"))
        if annotate:
            ax.text(g[0], g[1], str(i + 1), ha="center", va="center", fontsize=8, color="darkgreen")
    _draw_start(ax, course.start, course.goal_radius)
    pad = 0.05 * max(x1 - x0, y1 - y0)
    ax.set_xlim(x0 - pad, x1 + pad)
    ax.set_ylim(y0 - pad, y1 + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(course.name)
    return ax


def _draw_obstacle(ax, o: Obstacle, z_range, Polygon, Circle, annotate: bool, stack: int) -> None:
    full = spans_height(o, z_range)
    style = dict(fc="0.45", ec="0.2", lw=0.8) if full else dict(fc="0.8", ec="0.3", lw=0.8, hatch="//")
    if isinstance(o, Box):
        c, s = math.cos(o.yaw), math.sin(o.yaw)
        hx, hy = o.size[0] / 2, o.size[1] / 2
        corners = [
            (o.center[0] + c * u - s * v, o.center[1] + s * u + c * v)
            for u, v in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy))
        ]
        ax.add_patch(Polygon(corners, closed=True, alpha=0.6 if not full else 1.0, **style))
        lo, hi = o.center[2] - o.size[2] / 2, o.center[2] + o.size[2] / 2
    else:
        ax.add_patch(Circle(o.center[:2], o.radius, **style))
        half = o.height / 2 if isinstance(o, Cylinder) else o.radius
        lo, hi = o.center[2] - half, o.center[2] + half
    if annotate and not full:
        ax.annotate(
            f"{o.name} z {lo:.2f}-{hi:.2f}",
            o.center[:2],
            xytext=(0, -9 * stack),
            textcoords="offset points",
            ha="center",
            va="center",
            fontsize=6,
        )


def _draw_region(ax, r: Region, Rectangle) -> None:
    ax.add_patch(
        Rectangle(r.min[:2], r.max[0] - r.min[0], r.max[1] - r.min[1], fill=False, ls="--", lw=1.0, ec="tab:orange")
    )
    ax.text(r.max[0], r.max[1], r.name, ha="left", va="bottom", fontsize=8, color="tab:orange")


def _draw_start(ax, start: Start, size: float) -> None:
    x, y, _ = start.position
    c, s = math.cos(start.yaw), math.sin(start.yaw)
    tip = (x + size * c, y + size * s)
    left = (x - 0.5 * size * c - 0.5 * size * s, y - 0.5 * size * s + 0.5 * size * c)
    right = (x - 0.5 * size * c + 0.5 * size * s, y - 0.5 * size * s - 0.5 * size * c)
    ax.fill(*zip(tip, left, right), color="tab:red", zorder=5)
