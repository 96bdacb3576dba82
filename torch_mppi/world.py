"""Obstacle primitives, exact signed distance, a precomputed ESDF grid, and python-fcl checks.

Three ways to ask "how far is this point from anything":

* :meth:`World.signed_distance` -- exact, analytic, batched torch (any dtype). Negative inside an
  obstacle or outside the flight volume.
* :meth:`World.esdf` -- a precomputed Euclidean signed distance field on a regular grid, looked
  up by trilinear interpolation in one ``grid_sample`` call: the planner's hot path.  Its error
  is at most ``sqrt(3)/2 * resolution`` (the exact field is 1-Lipschitz).
* :meth:`World.distance` / :meth:`World.collides` -- python-fcl, independent of the above, for
  verification and for the simulator.

The flight volume ``bounds`` counts as an obstacle: its complement is solid.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from . import validate

__all__ = ["Box", "Cylinder", "Sphere", "Obstacle", "World", "ESDF", "spans_height"]


def _vec3(x, name: str) -> tuple[float, float, float]:
    return validate.vec3(x, name)


def _positive(x, name: str) -> float:
    return validate.number(x, name, positive=True)


@dataclass(frozen=True)
class Box:
    """Box with full side lengths ``size``, rotated by ``yaw`` [rad] about the world z axis."""

    center: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float = 0.0
    name: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "center", _vec3(self.center, "Box.center"))
        size = _vec3(self.size, "Box.size")
        for s in size:
            _positive(s, "Box.size")
        object.__setattr__(self, "size", size)
        yaw = float(self.yaw)
        if not math.isfinite(yaw):
            raise ValueError(f"Box.yaw must be finite, got {self.yaw!r}")
        object.__setattr__(self, "yaw", yaw)

    kind = "box"


@dataclass(frozen=True)
class Cylinder:
    """Vertical cylinder (axis along world z) centred at ``center``."""

    center: tuple[float, float, float]
    radius: float
    height: float
    name: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "center", _vec3(self.center, "Cylinder.center"))
        object.__setattr__(self, "radius", _positive(self.radius, "Cylinder.radius"))
        object.__setattr__(self, "height", _positive(self.height, "Cylinder.height"))

    kind = "cylinder"


@dataclass(frozen=True)
class Sphere:
    center: tuple[float, float, float]
    radius: float
    name: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "center", _vec3(self.center, "Sphere.center"))
        object.__setattr__(self, "radius", _positive(self.radius, "Sphere.radius"))

    kind = "sphere"


Obstacle = Union[Box, Cylinder, Sphere]


def _box_sdf(q: Tensor, half: Tensor) -> Tensor:
    """Signed distance of points ``q (..., 3)`` (box frame) to an axis-aligned box."""
    d = q.abs() - half
    outside = d.clamp(min=0).norm(dim=-1)
    inside = d.amax(dim=-1).clamp(max=0)
    return outside + inside


class _Grid:
    """Values of a function on a regular 2-D or 3-D node grid, looked up by (bi/tri)linear
    interpolation with one ``grid_sample`` call; outside the grid the border value is used."""

    def __init__(self, fn, lo, hi, resolution: float, chunk: int = 1 << 17):
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        n = np.ceil((hi - lo) / resolution).astype(int) + 1
        hi = lo + (n - 1) * resolution
        self.lo, self.hi, self.shape = lo, hi, tuple(int(v) for v in n)
        axes = [torch.linspace(lo[i], hi[i], int(n[i]), dtype=torch.float64) for i in range(len(n))]
        mesh = torch.meshgrid(*reversed(axes), indexing="ij")  # (z,) y, x
        pts = torch.stack(list(reversed(mesh)), dim=-1).reshape(-1, len(n))
        vals = torch.cat([fn(pts[i:i + chunk]) for i in range(0, len(pts), chunk)])
        # grid_sample layout: (1, 1, [D,] H, W) <-> ([z,] y, x)
        self.grid = vals.reshape(1, 1, *reversed(self.shape)).to(torch.float32).contiguous()
        scale = 2.0 / (hi - lo)
        self._scale = torch.tensor(scale, dtype=torch.float32)
        self._offset = torch.tensor(-1.0 - lo * scale, dtype=torch.float32)

    def to(self, dtype=None, device=None) -> "_Grid":
        g = object.__new__(_Grid)
        g.__dict__.update(self.__dict__)
        g.grid = self.grid.to(dtype=dtype, device=device)
        g._scale = self._scale.to(dtype=dtype, device=device)
        g._offset = self._offset.to(dtype=dtype, device=device)
        return g

    def __call__(self, points: Tensor) -> Tensor:
        """``points (M, dim)`` -> values ``(M,)``."""
        dim = len(self.shape)
        g = torch.addcmul(self._offset, points.reshape((1,) * dim + (-1, dim)), self._scale)
        return F.grid_sample(self.grid, g, mode="bilinear", padding_mode="border",
                             align_corners=True).reshape(-1)


class ESDF:
    """Precomputed Euclidean signed distance field of a :class:`World` (the planner's hot path).

    The field is stored in layers, chosen at construction so that lookups stay cheap:

    * obstacles that span the whole flight height (vertical boxes and cylinders reaching from
      the floor to the ceiling -- most obstacle courses) and the x/y walls of the flight volume
      go into a **2-D** grid over (x, y): for points between floor and ceiling their distance
      does not depend on z, so the extruded field is exact there;
    * all other obstacles go into a **3-D** grid (only built if there are any);
    * floor and ceiling are analytic: ``min(z - z_min, z_max - z)``.

    The world's distance is the minimum of the layers.  Interpolation error of a 1-Lipschitz
    field is at most ``sqrt(d)/2 * resolution`` (d = 2 or 3); the 2-D layer uses
    ``min(resolution, 0.01)`` since it is cheap.  Outside obstacles the field is the exact
    signed distance up to that error; inside a full-height obstacle it reports the horizontal
    penetration depth (negative), not the distance to its top or bottom.
    """

    def __init__(self, world: "World", resolution: float, margin: float):
        self.resolution = _positive(resolution, "resolution")
        (x0, y0, z0), (x1, y1, z1) = world.bounds
        self.z_range = (z0, z1)
        full, partial = [], []
        for o in world.obstacles:
            (full if spans_height(o, (z0, z1)) else partial).append(o)
        self.n_extruded, self.n_volumetric = len(full), len(partial)
        flat = World(full, ((x0, y0, z0), (x1, y1, z1)), esdf_resolution=resolution)
        zmid = (z0 + z1) / 2

        def field2d(xy: Tensor) -> Tensor:
            p = torch.cat([xy, torch.full_like(xy[:, :1], zmid)], dim=1)
            d = -_box_sdf(p[:, :2] - flat._bounds_c[:2], flat._bounds_h[:2])
            if full:
                d = torch.minimum(d, flat.obstacle_distances(p).amin(dim=-1))
            return d

        lo2, hi2 = (x0 - margin, y0 - margin), (x1 + margin, y1 + margin)
        self.layer2d = _Grid(field2d, lo2, hi2, min(self.resolution, 0.01))
        self.layer3d = None
        if partial:
            vol = World(partial, world.bounds, esdf_resolution=resolution)
            self.layer3d = _Grid(lambda p: vol.obstacle_distances(p).amin(dim=-1),
                                 (x0 - margin, y0 - margin, z0 - margin),
                                 (x1 + margin, y1 + margin, z1 + margin), self.resolution)

    def to(self, dtype=None, device=None) -> "ESDF":
        """A copy with the grids in ``dtype`` / on ``device``."""
        e = object.__new__(ESDF)
        e.__dict__.update(self.__dict__)
        e.layer2d = self.layer2d.to(dtype, device)
        e.layer3d = None if self.layer3d is None else self.layer3d.to(dtype, device)
        return e

    def _extruded(self, p: Tensor) -> Tensor:
        z = p[:, 2]
        z0, z1 = self.z_range
        return torch.minimum(self.layer2d(p[:, :2]), torch.minimum(z - z0, z1 - z))

    def component_major(self, pos: Tensor) -> Tensor:
        """Fast path for the planner: ``pos (N, 3, K)`` (x, y, z rows) -> distance ``(N, K)``."""
        N, _, K = pos.shape
        g = torch.addcmul(self.layer2d._offset[:, None], pos[:, :2], self.layer2d._scale[:, None])
        d = F.grid_sample(self.layer2d.grid, g.transpose(1, 2).reshape(1, N, K, 2), mode="bilinear",
                          padding_mode="border", align_corners=True).view(N, K)
        z0, z1 = self.z_range
        d = torch.minimum(d, torch.sub(pos[:, 2], (z0 + z1) / 2).abs_().neg_().add_((z1 - z0) / 2))
        if self.layer3d is not None:  # one Python test per call, no tensor work
            d = torch.minimum(d, self.layer3d(pos.transpose(1, 2)).view(N, K))
        return d

    def __call__(self, points: Tensor) -> Tensor:
        """Signed distance at ``points (..., 3)`` -> ``(...)``, in the grids' dtype."""
        p = points.reshape(-1, 3)
        d = self._extruded(p)
        if self.layer3d is not None:  # one Python test per call, no tensor work
            d = torch.minimum(d, self.layer3d(p))
        return d.reshape(points.shape[:-1])


def _height(o) -> float:
    return o.size[2] if isinstance(o, Box) else o.height


#: tolerance [m] of :func:`spans_height`: TOML values written to the mm still count as spanning
SPAN_TOL = 1e-6


def spans_height(o: Obstacle, z_range: tuple[float, float], tol: float = SPAN_TOL) -> bool:
    """Does ``o`` fill the whole height ``z_range = (z_min, z_max)`` of the flight volume?

    True for vertical boxes (any yaw) and cylinders reaching from at most ``z_min + tol`` to at
    least ``z_max - tol``; such an obstacle is an extruded 2-D shape for every point between floor
    and ceiling (the ESDF's 2-D layer, the 2-D cost-to-go, the top-down course plot). Spheres
    never span. This is the project's one answer to the question.
    """
    if not isinstance(o, (Box, Cylinder)):
        return False
    z0, z1 = z_range
    h = _height(o) / 2
    return o.center[2] - h <= z0 + tol and o.center[2] + h >= z1 - tol


class World:
    """Static obstacles inside a box-shaped flight volume.

    Args:
        obstacles: boxes, vertical cylinders and spheres.
        bounds: ``((xmin, ymin, zmin), (xmax, ymax, zmax))`` of the flight volume [m]; leaving it
            counts as a collision.
        esdf_resolution: grid spacing of the ESDF [m] (default 0.02 m: worst-case interpolation
            error 1.7 cm, typically a few mm).
        esdf_margin: how far the grid extends beyond the flight volume [m].
    """

    def __init__(self, obstacles: Iterable[Obstacle], bounds, esdf_resolution: float = 0.02,
                 esdf_margin: float = 0.1):
        self.obstacles: tuple[Obstacle, ...] = tuple(obstacles)
        for i, o in enumerate(self.obstacles):
            if not isinstance(o, (Box, Cylinder, Sphere)):
                raise TypeError(f"obstacles[{i}] must be a Box, Cylinder or Sphere, got {type(o).__name__}")
        try:
            lo, hi = bounds
        except (TypeError, ValueError):
            raise ValueError(f"bounds must be ((xmin, ymin, zmin), (xmax, ymax, zmax)), got {bounds!r}") from None
        lo, hi = _vec3(lo, "bounds[0]"), _vec3(hi, "bounds[1]")
        if not all(h > l for l, h in zip(lo, hi)):
            raise ValueError(f"bounds must satisfy min < max on every axis, got min={lo}, max={hi}")
        self.bounds = (lo, hi)
        self.esdf_resolution = _positive(esdf_resolution, "esdf_resolution")
        if esdf_margin < 0:
            raise ValueError(f"esdf_margin must be >= 0, got {esdf_margin}")
        self.esdf_margin = float(esdf_margin)
        self.names = tuple(o.name or f"{o.kind}{i}" for i, o in enumerate(self.obstacles))
        self._pack()
        self._esdf: ESDF | None = None
        self._fcl = None
        self._cost_to_go: dict = {}  # cost_to_go() cache, most recently used last

    # ---------------------------------------------------------------- exact, torch
    def _pack(self) -> None:
        boxes = [o for o in self.obstacles if isinstance(o, Box)]
        cyls = [o for o in self.obstacles if isinstance(o, Cylinder)]
        sph = [o for o in self.obstacles if isinstance(o, Sphere)]
        f64 = torch.float64
        self._box_c = torch.tensor([b.center for b in boxes], dtype=f64).reshape(-1, 3)
        self._box_h = torch.tensor([b.size for b in boxes], dtype=f64).reshape(-1, 3) / 2
        yaw = torch.tensor([b.yaw for b in boxes], dtype=f64)
        self._box_cs = torch.stack([yaw.cos(), yaw.sin()], -1).reshape(-1, 2)
        self._cyl_c = torch.tensor([c.center for c in cyls], dtype=f64).reshape(-1, 3)
        self._cyl_rh = torch.tensor([(c.radius, c.height / 2) for c in cyls], dtype=f64).reshape(-1, 2)
        self._sph_c = torch.tensor([s.center for s in sph], dtype=f64).reshape(-1, 3)
        self._sph_r = torch.tensor([s.radius for s in sph], dtype=f64)
        # position of each packed obstacle in self.obstacles (box, cylinder, sphere order)
        order = ([i for i, o in enumerate(self.obstacles) if isinstance(o, Box)]
                 + [i for i, o in enumerate(self.obstacles) if isinstance(o, Cylinder)]
                 + [i for i, o in enumerate(self.obstacles) if isinstance(o, Sphere)])
        self._order = torch.tensor(order, dtype=torch.long)
        lo, hi = torch.tensor(self.bounds[0], dtype=f64), torch.tensor(self.bounds[1], dtype=f64)
        self._bounds_c, self._bounds_h = (lo + hi) / 2, (hi - lo) / 2

    def obstacle_distances(self, points) -> Tensor:
        """Exact signed distance of ``points (..., 3)`` to every obstacle: ``(..., n_obstacles)``,
        columns in the order of ``self.obstacles``. The flight volume is not included."""
        p = torch.as_tensor(points)
        if not torch.is_floating_point(p):
            p = p.to(torch.get_default_dtype())
        if p.ndim == 0 or p.shape[-1] != 3:
            raise ValueError(f"points must have shape (..., 3), got {tuple(p.shape)}")
        dt, dev = p.dtype, p.device
        q = p.unsqueeze(-2)
        parts = []
        if len(self._box_c):
            d = q - self._box_c.to(device=dev, dtype=dt)
            c, s = self._box_cs[:, 0].to(device=dev, dtype=dt), self._box_cs[:, 1].to(device=dev, dtype=dt)
            local = torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2]], -1)
            parts.append(_box_sdf(local, self._box_h.to(device=dev, dtype=dt)))
        if len(self._cyl_c):
            d = q - self._cyl_c.to(device=dev, dtype=dt)
            rh = self._cyl_rh.to(device=dev, dtype=dt)
            dd = torch.stack([d[..., :2].norm(dim=-1) - rh[:, 0], d[..., 2].abs() - rh[:, 1]], -1)
            parts.append(dd.clamp(min=0).norm(dim=-1) + dd.amax(dim=-1).clamp(max=0))
        if len(self._sph_c):
            parts.append((q - self._sph_c.to(device=dev, dtype=dt)).norm(dim=-1) - self._sph_r.to(device=dev, dtype=dt))
        if not parts:
            return p.new_zeros(p.shape[:-1] + (0,))
        packed = torch.cat(parts, dim=-1)
        out = torch.empty_like(packed)
        out[..., self._order.to(dev)] = packed
        return out

    def bounds_distance(self, points) -> Tensor:
        """Signed distance to the flight-volume boundary: positive inside, negative outside."""
        p = torch.as_tensor(points)
        if not torch.is_floating_point(p):
            p = p.to(torch.get_default_dtype())
        return -_box_sdf(p - self._bounds_c.to(device=p.device, dtype=p.dtype), self._bounds_h.to(device=p.device, dtype=p.dtype))

    def signed_distance(self, points, radius: float = 0.0) -> Tensor:
        """Exact signed distance of spheres of ``radius`` centred at ``points (..., 3)`` to the
        nearest obstacle or flight-volume boundary; negative when they overlap. Shape ``(...)``."""
        d = self.bounds_distance(points)
        if self.obstacles:
            d = torch.minimum(d, self.obstacle_distances(points).amin(dim=-1))
        return d - radius

    def nearest_obstacle(self, points) -> tuple[Tensor, Tensor]:
        """``(index, distance)`` of the nearest obstacle to each point; index -1 is the flight
        volume boundary."""
        d_b = self.bounds_distance(points)
        if not self.obstacles:
            return torch.full_like(d_b, -1, dtype=torch.long), d_b
        d_o = self.obstacle_distances(points)
        d_min, idx = d_o.min(dim=-1)
        use_b = d_b < d_min
        return torch.where(use_b, torch.full_like(idx, -1), idx), torch.where(use_b, d_b, d_min)

    # ---------------------------------------------------------------- ESDF (hot path)
    @property
    def esdf(self) -> ESDF:
        """The precomputed ESDF (built on first use, then cached)."""
        if self._esdf is None:
            self._esdf = ESDF(self, self.esdf_resolution, self.esdf_margin)
        return self._esdf

    # ---------------------------------------------------------------- python-fcl
    def _fcl_objects(self):
        if self._fcl is None:
            import fcl

            objs = []
            for o in self.obstacles:
                if isinstance(o, Box):
                    geom = fcl.Box(*o.size)
                    c, s = math.cos(o.yaw), math.sin(o.yaw)
                    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
                elif isinstance(o, Cylinder):
                    geom, R = fcl.Cylinder(o.radius, o.height), np.eye(3)
                else:
                    geom, R = fcl.Sphere(o.radius), np.eye(3)
                objs.append(fcl.CollisionObject(geom, fcl.Transform(R, np.asarray(o.center, float))))
            manager = fcl.DynamicAABBTreeCollisionManager()
            if objs:
                manager.registerObjects(objs)
            manager.setup()
            self._fcl = (objs, manager)
        return self._fcl

    @staticmethod
    def _points_np(points, name="points") -> np.ndarray:
        p = np.asarray(points.detach().cpu() if isinstance(points, Tensor) else points, dtype=float)
        if p.ndim == 1:
            p = p[None]
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"{name} must have shape (M, 3) or (3,), got {p.shape}")
        if not np.isfinite(p).all():
            raise ValueError(f"{name} must be finite")
        return p

    def _outside_bounds(self, p: np.ndarray, radius: float) -> np.ndarray:
        lo, hi = np.asarray(self.bounds[0]), np.asarray(self.bounds[1])
        return ((p - radius < lo) | (p + radius > hi)).any(axis=-1)

    def collides(self, points, radius: float = 0.0, swept: bool = False) -> np.ndarray:
        """Exact collision check through python-fcl.

        Args:
            points: ``(M, 3)`` sphere centres (or one ``(3,)``).
            radius: sphere radius [m] (the vehicle's collision sphere). ``0`` checks points.
            swept: if True, ``points`` is a polyline and each consecutive pair is checked as the
                capsule swept by the sphere along that segment: returns ``(M-1,)``.

        Returns:
            Boolean array, True where the sphere (or capsule) touches an obstacle or leaves the
            flight volume.
        """
        p = self._points_np(points)
        if radius < 0:
            raise ValueError(f"radius must be >= 0, got {radius}")
        if swept:
            if len(p) < 2:
                raise ValueError("swept collision needs a polyline of at least 2 points")
            return self.collides_segments(p[:-1], p[1:], radius)
        import fcl

        r = max(float(radius), 1e-9)
        out = self._outside_bounds(p, radius)
        return self._fcl_hits([fcl.CollisionObject(fcl.Sphere(r), fcl.Transform(c)) for c in p], out)

    def collides_segments(self, starts, ends, radius: float = 0.0) -> np.ndarray:
        """Exact check of the capsules swept by a sphere of ``radius`` from ``starts (M, 3)`` to
        ``ends (M, 3)``: True where one touches an obstacle or leaves the flight volume."""
        import fcl

        a, b = self._points_np(starts, "starts"), self._points_np(ends, "ends")
        if a.shape != b.shape:
            raise ValueError(f"starts and ends must have the same shape, got {a.shape} and {b.shape}")
        if radius < 0:
            raise ValueError(f"radius must be >= 0, got {radius}")
        r = max(float(radius), 1e-9)
        out = self._outside_bounds(a, radius) | self._outside_bounds(b, radius)
        queries = []
        for p, q in zip(a, b):
            d = q - p
            length = float(np.linalg.norm(d))
            if length < 1e-12:
                queries.append(fcl.CollisionObject(fcl.Sphere(r), fcl.Transform(p)))
            else:
                queries.append(fcl.CollisionObject(fcl.Capsule(r, length), fcl.Transform(_rot_z_to(d / length), (p + q) / 2)))
        return self._fcl_hits(queries, out)

    def _fcl_hits(self, queries, out: np.ndarray) -> np.ndarray:
        import fcl

        objs, manager = self._fcl_objects()
        if objs:
            for i, q in enumerate(queries):
                if not out[i]:
                    data = fcl.CollisionData()
                    manager.collide(q, data, fcl.defaultCollisionCallback)
                    out[i] = data.result.is_collision
        return out

    def distance(self, points, radius: float = 0.0) -> np.ndarray:
        """Signed distance through python-fcl (GJK/EPA) from spheres at ``points (M, 3)`` to the
        nearest obstacle, combined with the exact distance to the flight-volume boundary."""
        import fcl

        p = self._points_np(points)
        r = max(float(radius), 1e-9)
        objs, _ = self._fcl_objects()
        lo, hi = np.asarray(self.bounds[0]), np.asarray(self.bounds[1])
        d_bounds = -_box_sdf(torch.as_tensor(p - (lo + hi) / 2), torch.as_tensor((hi - lo) / 2)).numpy() - radius
        out = d_bounds.copy()
        for i, c in enumerate(p):
            q = fcl.CollisionObject(fcl.Sphere(r), fcl.Transform(c))
            for o in objs:
                res = fcl.DistanceResult()
                d = fcl.distance(o, q, fcl.DistanceRequest(enable_signed_distance=True), res)
                out[i] = min(out[i], d - (radius - r))
        return out

    # ---------------------------------------------------------------- geodesic cost-to-go
    #: cost-to-go fields kept per World (least recently used dropped first)
    COST_TO_GO_CACHE = 8

    def cost_to_go(self, goal, resolution: float = 0.05, margin: float = 0.02, radius: float = 0.06):
        """Geodesic distance to ``goal (3,)`` through the free space inflated by ``radius +
        margin`` [m], on a grid of ``resolution`` [m]: a :class:`torch_mppi.geodesic.CostToGo`
        (2-D if every obstacle spans the flight height, else 3-D). Cached per
        ``(goal, resolution, margin, radius)``; at most :attr:`COST_TO_GO_CACHE` are kept."""
        from .geodesic import CostToGo, cost_to_go_key

        key = cost_to_go_key(goal, resolution, margin, radius)
        cache = self.__dict__.setdefault("_cost_to_go", {})
        hit = cache.pop(key, None)
        if hit is None:
            hit = CostToGo(self, *key)
        cache[key] = hit
        while len(cache) > self.COST_TO_GO_CACHE:
            cache.pop(next(iter(cache)))
        return hit

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_fcl"] = None  # python-fcl objects do not pickle; rebuilt on first use
        return state

    def __repr__(self) -> str:
        return f"World({len(self.obstacles)} obstacles, bounds={self.bounds})"


def _rot_z_to(u: np.ndarray) -> np.ndarray:
    """Rotation matrix taking the z axis onto unit vector ``u``."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, u)
    c = float(np.dot(z, u))
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)
