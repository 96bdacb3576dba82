"""Procedural obstacle courses: four families, seeded, verified, in the course TOML schema.

``generate(family, seed, difficulty)`` returns the TOML document (a dict) of one course,
``write_course(doc, path)`` writes it (atomically, floats rounded to mm), ``generate_course``
returns it as a validated :class:`sim.courses.Course` (through the real loader). The CLI is
``risk-mppi courses generate --family F --seed S [--difficulty D] --out PATH.toml``,
``risk-mppi courses list`` and ``risk-mppi courses plot PATH --out PNG``.

Families (flight volume height 1.5 m, every obstacle full height except window walls; start and
goals at z = 0.5 m; ``difficulty`` d in [0, 1]; "U(a, b)" is a draw from the seeded rng):

* ``forest``: an 8 x 5 m room of cylinders (r 0.08-0.22 m) and yawed boxes (sides 0.15-0.40 m).
  Trees: ``round(20 + 20 d) + U{-5..5}`` (d = 0.5: 25-35); minimum gap between any two trees and
  between a tree and a wall ``0.32 - 0.16 d`` m (d = 0.5: 0.24 m), measured between bounding
  circles, so the true gap is at least that. Goals: the ``corners`` rule -- the four corners of
  the room 0.5 m in from the walls (kept free of trees), start at the south-west one, a lap
  visits the other three and returns.
* ``corridor``: a closed 0.9 m wide tube of 0.1 m walls along a zig-zag of 3 turns (outer
  corners of turns sharper than 90 deg bevelled). Turn angle
  ``45 + 90 d`` deg + U(-10, 10), clipped to [45, 135]; just after each turn (0.1-0.4 m after the
  inner corner) a passage of width ``0.40 - 0.20 d`` m + U(-0.02, 0.02), clipped to
  [0.20, 0.40], offset sideways at random. The lap flies to the far end and back.
* ``gates``: a 3 m wide room crossed by 4 walls (5 with probability d), 1.2-1.8 m apart, each
  with one opening: a full-height slot or a square window at z = 0.5 m (probability 1/2 each)
  of width ``0.40 - 0.18 d`` m + U(-0.02, 0.02), clipped to [0.22, 0.40]. Openings alternate
  sides; sideways offset from the centre line ``(0.25 + 0.75 d) * U(0.7, 1) * (1.5 - w/2 - 0.25)``
  m. The lap flies to the far end and back.
* ``city``: 3 x (2 or 3) blocks (0.8-1.3 m) on a grid; streets 0.6-0.8 m wide; of the interior
  streets ``1 + round(2 d)`` are channels of width ``0.40 - 0.20 d`` m + U(-0.02, 0.02), clipped
  to [0.20, 0.40]. The lap is a tour: south-west corner -> the middle of a channel -> the
  north-east corner -> the middle of another channel (or the first) -> back.

Every narrow passage is a ``[[regions]]`` entry (``passage<i>``, its centre is the passage's
centre, its description gives the width).

Goals come from one rule, never from a planner's outcome: for ``corridor``, ``gates`` and
``city`` the lap is a list of legs (start -> far end -> start, or the city tour); each leg's
route is the grid search :func:`route_search` -- :meth:`torch_mppi.world.World.cost_to_go` at
resolution 0.02 m on the map inflated by ``vehicle_radius + margin``, on the course's section at
the flight height z = 0.5 m when some obstacles (window walls) do not span the height (see
:func:`_planar`); along each leg, goals are route points at arc-length spacings of 1-3 m drawn
from the rng (the nearest route point clear by ``vehicle_radius + margin``), and each leg ends at
a goal.

Verification: a course is valid when it passes the real loader (``sim.courses.from_dict``), the
start and every goal lie in one connected component of the inflated map (the grid graph is
undirected, so start -> goals -> start is then flyable, leg by leg), every goal is clear by
``vehicle_radius + margin``, and the routes pass the exact python-fcl swept-sphere check at
``vehicle_radius`` in the real (3-D) world. Otherwise the course is re-drawn with the next
attempt's rng, at most ``max_redraws`` times; then ``ValueError`` naming family, seed and budget.

Determinism: attempt ``a`` of ``(family, seed)`` draws from
``numpy.random.default_rng([GENERATOR_VERSION, FAMILIES.index(family), seed, a])``; difficulty
only scales the drawn parameters (the same seed at two difficulties gives related layouts).
Same arguments -> byte-identical TOML.

Suites: :data:`SUITES` -- ``dev`` seeds 0..999 (look at them, tune on them) and ``test`` seeds
100000..100999 (disjoint and fixed; never used to choose a parameter). :func:`suite_courses`
takes the first K seeds of a split per family.
"""

from __future__ import annotations

import io
import json
import math
import os
import tempfile
import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from risk_models.files import write_text_atomic
from torch_mppi import validate
from torch_mppi.fields import FieldOptions

__all__ = [
    "GENERATOR_VERSION",
    "FAMILIES",
    "FAMILY_DESCRIPTIONS",
    "SUITES",
    "DIFFICULTY_LEVELS",
    "BUILDERS",
    "InvalidDraw",
    "check_request",
    "generate",
    "write_course",
    "to_toml",
    "generate_course",
    "suite_courses",
    "route_search",
]

GENERATOR_VERSION = 1
FAMILIES = ("forest", "corridor", "gates", "city")
FAMILY_DESCRIPTIONS = {
    "forest": "8 x 5 m room of cylinders and boxes at a density; goals at the room's corners",
    "corridor": "closed zig-zag corridor; turns of 45-135 deg, 0.20-0.40 m passages just after them",
    "gates": "walls across the route with 0.22-0.40 m slots and windows, offset sideways",
    "city": "blocks on a grid, 0.20-0.40 m channels among 0.6-0.8 m streets",
}
SUITES = {"dev": range(0, 1000), "test": range(100000, 101000)}
DIFFICULTY_LEVELS = (0.25, 0.5, 0.75)

HEIGHT = 1.5  # flight volume height [m]
Z_FLY = 0.5  # start and goal height [m]
GOAL_RADIUS = 0.25  # [m]
ROUTE_RESOLUTION = 0.02  # grid of the route search [m]
WALL = 0.1  # wall thickness [m]


# ============================================================================ public API
class InvalidDraw(Exception):
    """One draw did not give a valid course: raised by a family's builder (:data:`BUILDERS`),
    and the course is re-drawn with the next attempt's rng (:func:`generate`)."""


def check_request(family: str, seed: int, difficulty: float) -> tuple[int, float]:
    """``(seed, difficulty)`` of a valid request for course ``(family, seed, difficulty)``;
    ``ValueError`` naming the field otherwise (what :func:`generate` checks first, at no cost)."""
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {', '.join(FAMILIES)}, got {family!r}")
    return validate.integer(seed, "seed", min=0), validate.number(difficulty, "difficulty", min=0.0, max=1.0)


def generate(
    family: str,
    seed: int,
    difficulty: float = 0.5,
    vehicle_radius: float = FieldOptions.radius,
    margin: float = FieldOptions.margin,
    max_redraws: int = 20,
) -> dict:
    """The TOML document (a dict in the course schema) of course ``(family, seed, difficulty)``.

    ``max_redraws``: how many times a course that fails verification is re-drawn (so at most
    ``max_redraws + 1`` draws). ``vehicle_radius`` and ``margin`` [m] set the inflation of the
    route search and the goals' clearance.

    Raises:
        ValueError: unknown family, difficulty outside [0, 1], negative seed, or no valid
            course within ``max_redraws`` re-draws (the message names family, seed and budget).
    """
    seed, difficulty = check_request(family, seed, difficulty)
    vehicle_radius = validate.number(vehicle_radius, "vehicle_radius", nonneg=True)
    margin = validate.number(margin, "margin", nonneg=True)
    max_redraws = validate.integer(max_redraws, "max_redraws", min=0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # many small tensor ops: one thread is fastest (restored below)
    try:
        return _generate(family, seed, difficulty, vehicle_radius, margin, max_redraws)
    finally:
        torch.set_num_threads(threads)


def _generate(family, seed, difficulty, vehicle_radius, margin, max_redraws) -> dict:
    build = BUILDERS[family]
    fam = FAMILIES.index(family)
    why = ""
    for attempt in range(max_redraws + 1):
        rng = np.random.default_rng([GENERATOR_VERSION, fam, seed, attempt])
        try:
            doc = build(rng, difficulty, vehicle_radius, margin)
        except InvalidDraw as e:
            why = str(e)
            continue
        doc["name"] = f"{family}_{seed}_d{round(difficulty * 100):03d}"
        doc["generator"] = {
            "family": family,
            "seed": seed,
            "difficulty": difficulty,
            "version": GENERATOR_VERSION,
            "attempt": attempt,
        }
        return doc
    raise ValueError(
        f"no valid {family} course for seed {seed} at difficulty {difficulty:g} within "
        f"{max_redraws} re-draws (vehicle_radius {vehicle_radius:g} m, margin {margin:g} m; "
        f"last failure: {why})"
    )


def to_toml(doc: dict) -> str:
    """``doc`` (as from :func:`generate`) as TOML text, floats rounded to mm."""
    out = io.StringIO()
    w = out.write
    g = doc.get("generator")
    if g:
        w(
            f"# generated by sim.courses.generate v{g['version']}: family {g['family']}, seed {g['seed']}, "
            f"difficulty {float(g['difficulty'])!r} (attempt {g['attempt']})\n"
        )
        w(
            f"# re-create: risk-mppi courses generate --family {g['family']} --seed {g['seed']} "
            f"--difficulty {float(g['difficulty'])!r} --out PATH.toml\n\n"
        )
    w(f"name = {_str(doc['name'])}\n")
    if doc.get("description"):
        w(f"description = {_str(doc['description'])}\n")
    w(f"\n[bounds]\nmin = {_vec(doc['bounds']['min'])}\nmax = {_vec(doc['bounds']['max'])}\n")
    w(f"\n[start]\nposition = {_vec(doc['start']['position'])}\nyaw = {_num(doc['start'].get('yaw', 0.0))}\n")
    w("\n[laps]\ngoals = [\n")
    for gl in doc["laps"]["goals"]:
        w(f"  {_vec(gl)},\n")
    w(f"]\ngoal_radius = {_num(doc['laps']['goal_radius'])}\n")
    for o in doc.get("obstacles", []):
        w("\n[[obstacles]]\n")
        for k, v in o.items():
            w(f"{k} = {_value(v)}\n")
    for r in doc.get("regions", []):
        w("\n[[regions]]\n")
        for k, v in r.items():
            w(f"{k} = {_value(v)}\n")
    if g:
        w("\n[generator]\n")
        w(
            f"family = {_str(g['family'])}\nseed = {int(g['seed'])}\n"
            f"difficulty = {float(g['difficulty'])!r}\nversion = {int(g['version'])}\n"
        )
    return out.getvalue()


def write_course(doc: dict, path) -> Path:
    """Write ``doc`` to ``path`` as TOML (atomically); returns the path. ``path`` must end in
    ``.toml`` (``ValueError`` otherwise: a course under another name is not found as one)."""
    if Path(os.fspath(path)).suffix != ".toml":
        raise ValueError(f"out must end in .toml (a course file), got {os.fspath(path)!r}")
    return write_text_atomic(path, to_toml(doc))


def generate_course(
    family: str,
    seed: int,
    difficulty: float = 0.5,
    vehicle_radius: float = FieldOptions.radius,
    margin: float = FieldOptions.margin,
    max_redraws: int = 20,
):
    """:func:`generate`, serialised to TOML and read back through the course loader."""
    doc = generate(family, seed, difficulty, vehicle_radius, margin, max_redraws)
    return _load_text(to_toml(doc), doc["name"], vehicle_radius)


def suite_courses(
    split: str, courses_per_family: int, difficulty: float | None = None, families: Sequence[str] = FAMILIES
) -> list[tuple[str, int, float]]:
    """``(family, seed, difficulty)`` of a suite: the first ``courses_per_family`` seeds of
    ``SUITES[split]`` for each family (family-major order). ``difficulty=None`` cycles through
    :data:`DIFFICULTY_LEVELS` (seed i of the split gets level ``i % 3``); a number fixes it."""
    validate.one_of(split, "split", tuple(SUITES))
    seeds = SUITES[split]
    k = validate.integer(courses_per_family, "courses_per_family", min=1, max=len(seeds))
    if difficulty is not None:
        difficulty = validate.number(difficulty, "difficulty", min=0.0, max=1.0)
    for f in families:
        validate.one_of(f, "family", FAMILIES)
    return [
        (f, seeds[i], DIFFICULTY_LEVELS[i % len(DIFFICULTY_LEVELS)] if difficulty is None else difficulty)
        for f in families
        for i in range(k)
    ]


# ============================================================================ internals
def _load_text(text: str, label, vehicle_radius: float):
    """Validate TOML ``text`` through the real course loader."""
    import sim.courses as courses
    from sim.tomlio import tomllib

    if hasattr(courses, "from_dict"):
        return courses.from_dict(tomllib.loads(text), path=str(label), vehicle_radius=vehicle_radius)
    with tempfile.TemporaryDirectory() as d:  # pragma: no cover - older loader
        p = Path(d) / "course.toml"
        p.write_text(text)
        return courses.load(p, vehicle_radius=vehicle_radius)


def _num(x) -> str:
    if isinstance(x, (bool, np.bool_)):
        return "true" if x else "false"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    v = round(float(x), 3)
    return repr(0.0 if v == 0 else v)


def _str(s: str) -> str:
    return json.dumps(s, ensure_ascii=True)


def _vec(v) -> str:
    return "[" + ", ".join(_num(c) for c in v) + "]"


def _value(v) -> str:
    if isinstance(v, str):
        return _str(v)
    if isinstance(v, (list, tuple, np.ndarray)):
        return _vec(v)
    return _num(v)


def _r(x) -> float:
    v = round(float(x), 3)
    return 0.0 if v == 0 else v


def _rv(v) -> list[float]:
    return [_r(c) for c in v]


def _box(name, center_xy, size_xy, yaw=0.0, z=(0.0, HEIGHT)) -> dict:
    return {
        "kind": "box",
        "name": name,
        "center": _rv((center_xy[0], center_xy[1], (z[0] + z[1]) / 2)),
        "size": _rv((size_xy[0], size_xy[1], z[1] - z[0])),
        "yaw": _r(_wrap(yaw)),
    }


def _cyl(name, center_xy, radius) -> dict:
    return {
        "kind": "cylinder",
        "name": name,
        "center": _rv((center_xy[0], center_xy[1], HEIGHT / 2)),
        "radius": _r(radius),
        "height": HEIGHT,
    }


def _region(name, lo, hi, description) -> dict:
    return {"name": name, "min": _rv(lo), "max": _rv(hi), "description": description}


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _doc(description, bounds_hi, start, obstacles, regions, goals=None) -> dict:
    start = _rv(start)
    return {
        "name": "",
        "description": description,
        "bounds": {"min": [0.0, 0.0, 0.0], "max": _rv(bounds_hi)},
        "start": {"position": start, "yaw": 0.0},
        "obstacles": obstacles,
        "regions": regions,
        "laps": {"goals": [start] if goals is None else goals, "goal_radius": GOAL_RADIUS},
    }


def _world(doc: dict, vehicle_radius: float):
    """The World of ``doc`` (validated by the real loader: names, sizes, start clearance)."""
    try:
        return _load_text(to_toml(doc), "<generated>", vehicle_radius).world
    except ValueError as e:
        raise InvalidDraw(str(e)) from None


# ---------------------------------------------------------------------------- routes
#: the planar sections of worlds (:func:`_planar`), per world and inflation, kept while the world lives
_PLANAR: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _planar(world, radius: float, margin: float):
    """The world the route search runs on: ``world`` itself if every obstacle spans the flight
    height (a 2-D field); otherwise its section at the flight height ``Z_FLY`` (every course's
    start and goals are at that height): obstacles reaching within ``radius + margin`` of that
    plane, extruded to full height -- conservative, since the others are at least that far above
    or below a route flown at ``Z_FLY``. Keeps the search 2-D (a 3-D field of a gates course is
    ~1.3 M nodes and ~10x slower); the routes are then checked exactly in the real 3-D world."""
    from torch_mppi.world import Box, Cylinder, World, spans_height

    (x0, y0, z0), (x1, y1, z1) = world.bounds
    if all(spans_height(o, (z0, z1)) for o in world.obstacles):
        return world
    rho, zc, h = radius + margin, (z0 + z1) / 2, z1 - z0
    cached = _PLANAR.get(world, {}).get(rho)
    if cached is not None:
        return cached
    keep = []
    for o in world.obstacles:
        half = o.size[2] / 2 if isinstance(o, Box) else (o.height / 2 if isinstance(o, Cylinder) else o.radius)
        if o.center[2] - half < Z_FLY + rho and o.center[2] + half > Z_FLY - rho:
            keep.append(
                Box((*o.center[:2], zc), (*o.size[:2], h), o.yaw, o.name)
                if isinstance(o, Box)
                else Cylinder((*o.center[:2], zc), o.radius, h, o.name)
            )
    flat = World(keep, world.bounds)
    _PLANAR.setdefault(world, {})[rho] = flat
    return flat


def route_search(world, goal, vehicle_radius: float = FieldOptions.radius, margin: float = FieldOptions.margin):
    """The grid search the generator verifies courses with: :meth:`World.cost_to_go
    <torch_mppi.world.World.cost_to_go>` to ``goal`` (resolution :data:`ROUTE_RESOLUTION`,
    inflation ``vehicle_radius + margin``) on the planar section :func:`_planar` of ``world``.
    ValueError if the goal is inside an inflated obstacle."""
    goal = tuple(float(c) for c in goal)
    return _planar(world, vehicle_radius, margin).cost_to_go(
        goal, resolution=ROUTE_RESOLUTION, margin=margin, radius=vehicle_radius
    )


def _cost_to_go(world, goal, radius: float, margin: float):
    try:
        return route_search(world, goal, radius, margin)
    except ValueError as e:  # goal inside an inflated obstacle
        raise InvalidDraw(str(e)) from None


def _route(world, a, b, radius: float, margin: float):
    """``(route (M, 3) from a to b, resampled every 0.02 m and rounded to mm, its CostToGo)``."""
    ctg = _cost_to_go(world, b, radius, margin)
    if not ctg.reachable(a):
        raise InvalidDraw(f"no route from {_rv(a)} to {_rv(b)}")
    route = np.round(np.asarray(ctg.route(np.asarray(a, float), step=0.02), float), 3)  # as written
    return route, ctg


def _arc(route: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(route, axis=0), axis=1))])


def _spacings(rng, length: float) -> np.ndarray:
    """Arc lengths (ascending, last = ``length``) of goals 1-3 m apart along a leg."""
    if length < 1.0:
        return np.array([length])
    lo, hi = math.ceil(length / 2.5), math.floor(length)
    n = int(rng.integers(lo, max(lo, hi) + 1))
    for _ in range(50):
        piece = 1.0 + (length - n) * rng.dirichlet(np.ones(n))
        if piece.max() <= 3.0:
            break
    else:
        piece = np.full(n, length / n)
    return np.cumsum(piece)


def _goals_along(rng, world, legs: list[tuple[np.ndarray, object]], radius: float, margin: float) -> list[list[float]]:
    """Goals 1-3 m apart (arc-length spacings from ``rng``) along every leg ``(route, its
    CostToGo)``, each at the route point nearest to its arc length that is clear by ``radius +
    margin`` and :meth:`reachable <torch_mppi.geodesic.CostToGo.reachable>` in the search; each
    leg ends at a goal (its end point)."""
    goals = []
    for route, ctg in legs:
        s = _arc(route)
        ok = world.signed_distance(torch.as_tensor(route), radius + margin).numpy() >= 0
        if not ok[-1]:
            raise InvalidDraw(f"leg end {route[-1].tolist()} is not clear by {radius + margin:g} m")
        cand = np.flatnonzero(ok)
        for t in _spacings(rng, float(s[-1]))[:-1]:
            for i in cand[np.argsort(np.abs(s[cand] - t), kind="stable")][:50]:
                if ctg.reachable(route[i]):
                    goals.append(route[i])
                    break
            else:
                raise InvalidDraw(f"no reachable route point near arc length {t:.2f} m")
        goals.append(route[-1])
    return [_rv(p) for p in goals]


def _check_routes(world, legs, radius: float) -> None:
    """Independent exact check (python-fcl swept sphere of ``radius``) of every route."""
    for route, _ in legs:
        if len(route) >= 2 and world.collides(route, radius=radius, swept=True).any():
            raise InvalidDraw("a route fails the exact swept-sphere check")


def _verify(doc: dict, radius: float, margin: float, world=None) -> dict:
    """The final check: the real loader's validation, then the start and every goal in one
    connected component of the inflated map and clear by ``radius + margin``."""
    loaded = _world(doc, radius)
    world = loaded if world is None else world
    start = doc["start"]["position"]
    ctg = _cost_to_go(world, start, radius, margin)
    for g in doc["laps"]["goals"]:
        if not ctg.reachable(g):
            raise InvalidDraw(f"goal {g} not reachable from the start {start}")
    clear = world.signed_distance(torch.as_tensor(doc["laps"]["goals"], dtype=torch.float64), radius + margin)
    if (clear < -1e-9).any():
        raise InvalidDraw("a goal is not clear by vehicle_radius + margin")
    return doc


def _finish(rng, doc, legs_ends, radius, margin) -> dict:
    """Goals by the route rule along the legs ``legs_ends`` [(a, b), ...], then verification."""
    world = _world(doc, radius)
    legs = [_route(world, a, b, radius, margin) for a, b in legs_ends]
    _check_routes(world, legs, radius)
    doc["laps"]["goals"] = _goals_along(rng, world, legs, radius, margin)
    g0 = np.asarray(doc["laps"]["goals"][0]) - np.asarray(doc["start"]["position"])
    doc["start"]["yaw"] = _r(math.atan2(g0[1], g0[0]))
    return _verify(doc, radius, margin, world)


# ---------------------------------------------------------------------------- forest
def _forest(rng, d, radius, margin) -> dict:
    X, Y, inset = 8.0, 5.0, 0.5
    n = int(np.clip(round(20 + 20 * d) + rng.integers(-5, 6), 1, 80))
    gap = 0.32 - 0.16 * d
    corners = np.array([(inset, inset), (X - inset, inset), (X - inset, Y - inset), (inset, Y - inset)])
    keep = 0.45  # around each corner goal
    trees: list[tuple[np.ndarray, float]] = []
    obstacles = []
    for k in range(n):
        for _ in range(300):
            if rng.random() < 0.6:
                kind, r = "cylinder", rng.uniform(0.08, 0.22)
                R = r
            else:
                kind, sx, sy, yaw = "box", rng.uniform(0.15, 0.40), rng.uniform(0.15, 0.40), rng.uniform(0, math.pi)
                R = 0.5 * math.hypot(sx, sy)
            c = np.array([rng.uniform(R + gap, X - R - gap), rng.uniform(R + gap, Y - R - gap)])
            if (np.linalg.norm(corners - c, axis=1) < keep + R).any():
                continue
            if any(np.linalg.norm(c - c2) - R - R2 < gap for c2, R2 in trees):
                continue
            break
        else:
            raise InvalidDraw(f"could not place tree {k} of {n} with gaps >= {gap:.3f} m")
        trees.append((c, R + 0.001))  # + rounding slack
        obstacles.append(_cyl(f"tree{k}", c, r) if kind == "cylinder" else _box(f"tree{k}", c, (sx, sy), yaw))
    goals = [_rv((x, y, Z_FLY)) for x, y in corners[[1, 2, 3, 0]]]
    doc = _doc(
        f"forest: {n} trees, gaps >= {gap:.2f} m, goals at the room's corners",
        (X, Y, HEIGHT),
        (inset, inset, Z_FLY),
        obstacles,
        [],
        goals,
    )
    return _verify(doc, radius, margin)


# ---------------------------------------------------------------------------- corridor
CORRIDOR_WIDTH = 0.9  # inside width of the corridor tube [m]
CORRIDOR_TURNS = 3
PINCH_DEPTH = 0.12  # length along the corridor of the walls that narrow a passage [m]


@dataclass(frozen=True)
class _Tube:
    """A corridor's centreline in its own (unshifted) frame.

    Per turn k (``CORRIDOR_TURNS``): ``angles`` [rad], ``signs`` (+1: a left turn), passage
    ``widths`` [m], and ``after`` [m]: from the turn's vertex along the next segment to the
    passage centre. Per segment: ``heading`` [rad], unit ``dirs`` and left ``normals (n + 1, 2)``.
    ``P (n + 2, 2)``: the vertices, from the start cap to the end cap.
    """

    angles: np.ndarray
    widths: np.ndarray
    signs: np.ndarray
    after: np.ndarray
    heading: list
    P: np.ndarray
    dirs: np.ndarray
    normals: np.ndarray


def _corridor(rng, d, radius, margin) -> dict:
    tube = _centreline(rng, d)
    _check_no_self_overlap(tube)
    walls = _tube_walls(tube)
    pinches, passages = _pinches(rng, tube)
    obstacles, regions, lo, size = _shift_to_origin(walls + pinches, passages)
    start = tube.P[0] - lo + 0.35 * tube.dirs[0]
    far = tube.P[-1] - lo - 0.35 * tube.dirs[-1]
    doc = _doc(
        f"corridor: {CORRIDOR_TURNS} turns of {', '.join(f'{math.degrees(a):.0f}' for a in tube.angles)} deg, "
        f"passages of {', '.join(f'{w:.2f}' for w in tube.widths)} m",
        (*size, HEIGHT),
        (*start, Z_FLY),
        obstacles,
        regions,
    )
    a, b = np.array(doc["start"]["position"]), np.array([*_rv(far), Z_FLY])
    return _finish(rng, doc, [(a, b), (b, a)], radius, margin)


def _centreline(rng, d) -> _Tube:
    """Draw the turns (angle, direction, passage width and place) and the segment lengths; the
    first segment's heading is U(-0.3, 0.3) rad."""
    W, t, n_turns, depth = CORRIDOR_WIDTH, WALL, CORRIDOR_TURNS, PINCH_DEPTH
    o = W / 2 + t / 2
    angles = np.radians(np.clip(45 + 90 * d + rng.uniform(-10, 10, n_turns), 45, 135))
    widths = np.clip(0.40 - 0.20 * d + rng.uniform(-0.02, 0.02, n_turns), 0.20, 0.40)
    sign = rng.choice([-1.0, 1.0])
    signs = np.array([sign * (-1) ** k for k in range(n_turns)])
    # passage centre after each turn, measured along the next segment from the vertex
    after = (W / 2) * np.tan(angles / 2) + depth / 2 + rng.uniform(0.1, 0.4, n_turns)
    tan_half = np.concatenate([[0.0], np.tan(angles / 2), [0.0]])  # per vertex, 0 at the ends
    lengths = []
    for k in range(n_turns + 1):
        lead = rng.uniform(1.0, 1.5) if k == 0 else after[k - 1] + depth / 2 + rng.uniform(0.6, 1.2)
        lengths.append(lead + o * tan_half[k + 1] + (0.6 if k == n_turns else 0.0))
    heading = [rng.uniform(-0.3, 0.3)]
    for k in range(n_turns):
        heading.append(heading[-1] + signs[k] * angles[k])
    P = [np.zeros(2)]
    for k, L in enumerate(lengths):
        P.append(P[-1] + L * np.array([math.cos(heading[k]), math.sin(heading[k])]))
    dirs = np.array([[math.cos(h), math.sin(h)] for h in heading])
    normals = np.stack([-dirs[:, 1], dirs[:, 0]], -1)
    return _Tube(angles, widths, signs, after, heading, np.array(P), dirs, normals)


def _check_no_self_overlap(tube: _Tube) -> None:
    """Tubes must not overlap: non-adjacent segments at least ``W + 2t + 0.1`` m apart."""
    P, n = tube.P, len(tube.P) - 1
    for i in range(n):
        for j in range(i + 2, n):
            if _seg_dist(P[i], P[i + 1], P[j], P[j + 1]) < CORRIDOR_WIDTH + 2 * WALL + 0.1:
                raise InvalidDraw("corridor overlaps itself")


def _tube_walls(tube: _Tube) -> list:
    """The tube's wall shapes ``(kind, name, centre, size_or_radius[, yaw])``: per side a polyline
    of boxes (mitred joints, bevelled outer corners of turns > 90 deg) with a cylinder at each
    joint, and a cap box at each end."""
    W, t, n_turns = CORRIDOR_WIDTH, WALL, CORRIDOR_TURNS
    o = W / 2 + t / 2
    P, dirs, normals, angles, signs = tube.P, tube.dirs, tube.normals, tube.angles, tube.signs
    shapes = []
    for s, side in ((1.0, "l"), (-1.0, "r")):
        J = [P[0] + s * o * normals[0] - t * dirs[0]]
        for k in range(1, n_turns + 1):
            na, nb = normals[k - 1], normals[k]
            if angles[k - 1] > math.pi / 2 and s == -signs[k - 1]:  # outer side of a sharp turn
                J += [P[k] + o * (s * na + dirs[k - 1]), P[k] + o * (s * nb - dirs[k])]
            else:
                J.append(P[k] + s * o * (na + nb) / (1 + na @ nb))
        J.append(P[-1] + s * o * normals[-1] + t * dirs[-1])
        for k in range(len(J) - 1):
            a, b = J[k], J[k + 1]
            shapes.append(
                ("box", f"wall_{side}{k}", (a + b) / 2, (np.linalg.norm(b - a), t), math.atan2(*(b - a)[::-1]))
            )
        for k in range(1, len(J) - 1):
            shapes.append(("cyl", f"joint_{side}{k}", J[k], t / 2))
    for end, k, sgn in (("start", 0, -1.0), ("end", n_turns, 1.0)):
        c = (P[0] if end == "start" else P[-1]) + sgn * (t / 2) * dirs[k]
        shapes.append(("box", f"cap_{end}", c, (t, W + 2 * t), tube.heading[k]))
    return shapes


def _pinches(rng, tube: _Tube) -> tuple[list, list]:
    """The passage after each turn: two boxes narrowing the tube to the passage width, the gap
    offset sideways by a U(-cmax, cmax) draw. Returns the shapes and per passage ``(centre,
    half extent (2,), width, turn angle [deg])``."""
    W, t, depth = CORRIDOR_WIDTH, WALL, PINCH_DEPTH
    P, dirs, normals = tube.P, tube.dirs, tube.normals
    shapes, passages = [], []
    for k in range(CORRIDOR_TURNS):
        seg, w = k + 1, tube.widths[k]
        cmax = W / 2 - w / 2 - 0.12
        cgap = rng.uniform(-cmax, cmax)
        base = P[seg] + tube.after[k] * dirs[seg]
        for side, (a, b) in (("l", (cgap + w / 2, W / 2 + t / 2)), ("r", (-W / 2 - t / 2, cgap - w / 2))):
            shapes.append(
                ("box", f"pinch{k}_{side}", base + (a + b) / 2 * normals[seg], (depth, b - a), tube.heading[seg])
            )
        centre = base + cgap * normals[seg]
        ext = np.abs(dirs[seg]) * depth / 2 + np.abs(normals[seg]) * w / 2
        passages.append((centre, ext, w, math.degrees(tube.angles[k])))
    return shapes, passages


def _shift_to_origin(shapes: list, passages: list) -> tuple[list, list, np.ndarray, np.ndarray]:
    """Shapes and passages moved so that their bounding box plus 0.3 m starts at the origin:
    ``(obstacles, regions, lo, size)`` with ``lo (2,)`` the shift subtracted and ``size (2,)``
    the flight volume's extent."""
    pts = np.array([q for sh in shapes for q in _extent(sh)])
    lo = pts.min(0) - 0.3
    hi = pts.max(0) + 0.3
    obstacles = []
    for kind, name, c, *rest in shapes:
        c = c - lo
        obstacles.append(_box(name, c, rest[0], rest[1]) if kind == "box" else _cyl(name, c, rest[0]))
    regions = [
        _region(
            f"passage{i}",
            (*(c - lo - e), 0.0),
            (*(c - lo + e), HEIGHT),
            f"passage of width {w:.3f} m just after a {deg:.0f} deg turn",
        )
        for i, (c, e, w, deg) in enumerate(passages)
    ]
    return obstacles, regions, lo, hi - lo


def _extent(shape) -> list[np.ndarray]:
    """Corner points (x, y) of a corridor shape ``(kind, name, centre, size_or_radius[, yaw])``."""
    kind, _, c, size, *yaw = shape
    if kind == "cyl":
        return [c - size, c + size]
    u = np.array([math.cos(yaw[0]), math.sin(yaw[0])])
    v = np.array([-u[1], u[0]])
    return [c + a * size[0] / 2 * u + b * size[1] / 2 * v for a in (-1, 1) for b in (-1, 1)]


def _seg_dist(a, b, c, e) -> float:
    def pt(p, q, r):
        d = r - q
        u = np.clip((p - q) @ d / max(d @ d, 1e-12), 0, 1)
        return np.linalg.norm(p - q - u * d)

    return min(pt(a, c, e), pt(b, c, e), pt(c, a, b), pt(e, a, b))  # (segments do not cross here)


# ---------------------------------------------------------------------------- gates
def _gates(rng, d, radius, margin) -> dict:
    Wy, t, end = 3.0, WALL, 0.9
    n = 4 + int(rng.random() < d)
    gaps = rng.uniform(1.2, 1.8, n - 1)
    xs = end + np.concatenate([[0.0], np.cumsum(gaps)])
    X = xs[-1] + end
    widths = np.clip(0.40 - 0.18 * d + rng.uniform(-0.02, 0.02, n), 0.22, 0.40)
    kinds = np.where(rng.random(n) < 0.5, "slot", "window")
    side = rng.choice([-1.0, 1.0])
    obstacles, regions = [], []
    for i, (x, w, kind) in enumerate(zip(xs, widths, kinds)):
        mag = (0.25 + 0.75 * d) * rng.uniform(0.7, 1.0) * (Wy / 2 - w / 2 - 0.25)
        yc = Wy / 2 + side * (-1) ** i * mag
        y_lo, y_hi = yc - w / 2, yc + w / 2
        obstacles.append(_box(f"gate{i}_s", (x, y_lo / 2), (t, y_lo)))
        obstacles.append(_box(f"gate{i}_n", (x, (y_hi + Wy) / 2), (t, Wy - y_hi)))
        if kind == "window":
            obstacles.append(_box(f"gate{i}_low", (x, yc), (t, w), z=(0.0, Z_FLY - w / 2)))
            obstacles.append(_box(f"gate{i}_high", (x, yc), (t, w), z=(Z_FLY + w / 2, HEIGHT)))
            z = (Z_FLY - w / 2, Z_FLY + w / 2)
        else:
            z = (0.0, HEIGHT)
        regions.append(
            _region(f"passage{i}", (x - t / 2, y_lo, z[0]), (x + t / 2, y_hi, z[1]), f"{kind} of width {w:.3f} m")
        )
    doc = _doc(
        f"gates: {n} walls with {', '.join(f'{k} {w:.2f}' for k, w in zip(kinds, widths))} m openings",
        (X, Wy, HEIGHT),
        (0.5, Wy / 2, Z_FLY),
        obstacles,
        regions,
    )
    a, b = np.array(doc["start"]["position"]), np.array(_rv((X - 0.5, Wy / 2, Z_FLY)))
    return _finish(rng, doc, [(a, b), (b, a)], radius, margin)


# ---------------------------------------------------------------------------- city
def _city(rng, d, radius, margin) -> dict:
    nx, ny = 3, 2 + int(rng.random() < 0.5)
    bx, by = rng.uniform(0.8, 1.3, nx), rng.uniform(0.8, 1.3, ny)
    sx, sy = rng.uniform(0.6, 0.8, nx + 1), rng.uniform(0.6, 0.8, ny + 1)  # street widths
    interior = [("x", i) for i in range(1, nx)] + [("y", j) for j in range(1, ny)]
    n_narrow = min(len(interior), 1 + round(2 * d))
    chosen = [interior[k] for k in sorted(rng.choice(len(interior), n_narrow, replace=False))]
    widths = np.clip(0.40 - 0.20 * d + rng.uniform(-0.02, 0.02, n_narrow), 0.20, 0.40)
    for (axis, i), w in zip(chosen, widths):
        (sx if axis == "x" else sy)[i] = w
    X0 = np.cumsum(sx)[:nx] + np.concatenate([[0.0], np.cumsum(bx)])[:nx]  # block left edges
    Y0 = np.cumsum(sy)[:ny] + np.concatenate([[0.0], np.cumsum(by)])[:ny]  # block bottom edges
    Xmax, Ymax = X0[-1] + bx[-1] + sx[-1], Y0[-1] + by[-1] + sy[-1]
    obstacles = [
        _box(f"block{i}{j}", (X0[i] + bx[i] / 2, Y0[j] + by[j] / 2), (bx[i], by[j]))
        for j in range(ny)
        for i in range(nx)
    ]
    regions, mids = [], []
    for (axis, i), w in zip(chosen, widths):
        for j in range(ny if axis == "x" else nx):
            if axis == "x":  # vertical channel between block columns i-1 and i, at row j
                c = (X0[i] - w / 2, Y0[j] + by[j] / 2)
                lo, hi = (X0[i] - w, Y0[j]), (X0[i], Y0[j] + by[j])
            else:
                c = (X0[j] + bx[j] / 2, Y0[i] - w / 2)
                lo, hi = (X0[j], Y0[i] - w), (X0[j] + bx[j], Y0[i])
            regions.append(_region(f"passage{len(regions)}", (*lo, 0.0), (*hi, HEIGHT), f"channel of width {w:.3f} m"))
            mids.append((*c, Z_FLY))
    picks = rng.choice(len(mids), min(2, len(mids)), replace=False)
    m1, m2 = mids[picks[0]], mids[picks[-1]]
    start = (sx[0] / 2, sy[0] / 2, Z_FLY)
    ne = (Xmax - sx[-1] / 2, Ymax - sy[-1] / 2, Z_FLY)
    doc = _doc(
        f"city: {nx} x {ny} blocks, channels of {', '.join(f'{w:.2f}' for w in widths)} m",
        (Xmax, Ymax, HEIGHT),
        start,
        obstacles,
        regions,
    )
    tour = [np.array(doc["start"]["position"])] + [np.array(_rv(p)) for p in (m1, ne, m2)]
    tour.append(tour[0])
    return _finish(rng, doc, list(zip(tour[:-1], tour[1:])), radius, margin)


# ============================================================================ family registry (public)
# each family's builder: (rng, difficulty, vehicle_radius, margin) -> the course's TOML document,
# or InvalidDraw when the draw gives no valid course; generate() names the course and re-draws
BUILDERS = {"forest": _forest, "corridor": _corridor, "gates": _gates, "city": _city}
