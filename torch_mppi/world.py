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

**Memory is bounded.** Every coordinate is at most :data:`MAX_COORD` in magnitude and a world
holds at most :data:`MAX_OBSTACLES` obstacles (else ``ValueError`` at construction). The ESDF is
built tile by tile (:data:`ESDF_TILE_NODES` nodes) against the obstacles that can matter for the
tile only (a bounding-box lower bound culls the rest), in obstacle batches of at most
:data:`PAIR_BUDGET` point-obstacle pairs (~64 MB of temporaries); its grids are capped at
:data:`ESDF_MAX_NODES_2D` / :data:`ESDF_MAX_NODES_3D` nodes (see :class:`ESDF`).
:meth:`World.signed_distance` and :meth:`World.nearest_obstacle` are chunked the same way.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from . import validate

__all__ = [
    "Box",
    "Cylinder",
    "Sphere",
    "Obstacle",
    "World",
    "ESDF",
    "spans_height",
    "MAX_COORD",
    "MAX_OBSTACLES",
    "ESDF_MAX_NODES_2D",
    "ESDF_MAX_NODES_3D",
    "ESDF_COARSEN_3D",
]

#: largest magnitude [m] of any coordinate or size (bounds, obstacles): the planner works in
#: float32, whose spacing at 1e5 m is 7.8 mm -- beyond that a cm-level field is meaningless
MAX_COORD = 1e5
#: most obstacles in one :class:`World` (the exact torch / python-fcl paths scale with the count)
MAX_OBSTACLES = 100_000
#: node cap of the ESDF's 2-D layer (2**24 = 16.8 M nodes, 64 MB float32: 40 x 40 m at 1 cm)
ESDF_MAX_NODES_2D = 1 << 24
#: node cap of the ESDF's 3-D layer (2**25 = 33.6 M nodes, 128 MB float32)
ESDF_MAX_NODES_3D = 1 << 25
#: the 3-D layer may be coarsened automatically up to this factor times ``esdf_resolution``
ESDF_COARSEN_3D = 2.0
#: nodes per ESDF build tile (2-D: 64 x 64, 3-D: 16 x 16 x 16): small tiles cull tightly
ESDF_TILE_NODES = 1 << 12
#: most point-obstacle pairs evaluated at once (float64, ~256 B of temporaries each: ~64 MB)
PAIR_BUDGET = 1 << 18


def _vec3(x, name: str) -> tuple[float, float, float]:
    return validate.vec3(x, name, min=-MAX_COORD, max=MAX_COORD)


def _positive(x, name: str) -> float:
    return validate.number(x, name, positive=True, max=MAX_COORD)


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


# exact signed distance of points ``q (..., 1, 3)`` to n packed obstacles of one kind: (..., n)
def _box_distances(q: Tensor, c: Tensor, cs: Tensor, half: Tensor) -> Tensor:
    d = q - c
    co, s = cs[:, 0], cs[:, 1]
    local = torch.stack([co * d[..., 0] + s * d[..., 1], -s * d[..., 0] + co * d[..., 1], d[..., 2]], -1)
    return _box_sdf(local, half)


def _cylinder_distances(q: Tensor, c: Tensor, rh: Tensor) -> Tensor:
    d = q - c
    dd = torch.stack([d[..., :2].norm(dim=-1) - rh[:, 0], d[..., 2].abs() - rh[:, 1]], -1)
    return dd.clamp(min=0).norm(dim=-1) + dd.amax(dim=-1).clamp(max=0)


def _sphere_distances(q: Tensor, c: Tensor, r: Tensor) -> Tensor:
    return (q - c).norm(dim=-1) - r


_KERNELS = (_box_distances, _cylinder_distances, _sphere_distances)


class _Grid:
    """Values on a regular 2-D or 3-D node grid ``values ([D,] H, W)`` (layout ``([z,] y, x)``)
    spanning ``lo..hi``, looked up by (bi/tri)linear interpolation with one ``grid_sample``
    call; outside the grid the border value is used."""

    def __init__(self, values: Tensor, lo, hi):
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        self.lo, self.hi, self.shape = lo, hi, tuple(reversed(values.shape))
        self.grid = values.reshape(1, 1, *values.shape).to(torch.float32).contiguous()
        scale = 2.0 / (hi - lo)
        self._scale = torch.tensor(scale, dtype=torch.float32)
        self._offset = torch.tensor(-1.0 - lo * scale, dtype=torch.float32)

    def to(self, dtype=None, device=None) -> _Grid:
        g = object.__new__(_Grid)
        g.__dict__.update(self.__dict__)
        g.grid = self.grid.to(dtype=dtype, device=device)
        g._scale = self._scale.to(dtype=dtype, device=device)
        g._offset = self._offset.to(dtype=dtype, device=device)
        return g

    def at_coords(self, g: Tensor) -> Tensor:
        """Values ``(K, N)`` at normalised grid coordinates ``g (K, N, dim)`` (``offset + scale * p``)."""
        return grid_values(self.grid, g)

    def __call__(self, points: Tensor) -> Tensor:
        """``points (M, dim)`` -> values ``(M,)``."""
        dim = len(self.shape)
        g = torch.addcmul(self._offset, points.reshape((1,) * dim + (-1, dim)), self._scale)
        return F.grid_sample(self.grid, g, mode="bilinear", padding_mode="border", align_corners=True).reshape(-1)


def grid_values(grid: Tensor, g: Tensor) -> Tensor:
    """Bilinear / trilinear values ``(K, N)`` of a ``grid_sample`` table ``grid (1, 1, [D,] H, W)``
    at normalised coordinates ``g (K, N, dim)`` (border padding, corners aligned): the one lookup
    of the planner's time-major hot path (:mod:`torch_mppi.samples`)."""
    K, N, dim = g.shape
    g = g.view((1,) * (dim - 1) + (K, N, dim))
    return F.grid_sample(grid, g, mode="bilinear", padding_mode="border", align_corners=True).view(K, N)


def _lattice(lo: float, hi: float, res: float) -> tuple[float, float, int]:
    """Nodes ``lo + i * res`` covering ``[lo, hi]``: ``(lo, hi', n)`` (``n`` as a float: it may be
    huge before the caps are checked)."""
    n = math.ceil((hi - lo) / res) + 1
    return lo, lo + (n - 1) * res, n


def _tiled(axes: list[Tensor], fill, tile: tuple[int, ...]) -> Tensor:
    """Grid ``([z,] y, x)`` float32 of ``fill(points (M, d) float64, tile_lo (d,), tile_hi (d,))
    -> (M,)`` over the nodes ``axes`` (x, y[, z]), evaluated one tile of ``tile`` nodes at a time."""
    shape = tuple(len(a) for a in axes)
    grid = torch.empty(tuple(reversed(shape)), dtype=torch.float32)
    starts = [range(0, n, t) for n, t in zip(shape, tile)]
    for corner in np.array(np.meshgrid(*starts, indexing="ij")).reshape(len(shape), -1).T:
        sub = [a[s : s + t] for a, s, t in zip(axes, corner, tile)]
        mesh = torch.meshgrid(*reversed(sub), indexing="ij")  # ([z,] y, x)
        pts = torch.stack(list(reversed(mesh)), dim=-1).reshape(-1, len(shape))
        lo = np.array([float(s[0]) for s in sub])
        hi = np.array([float(s[-1]) for s in sub])
        vals = fill(pts, lo, hi)
        grid[tuple(slice(s, s + len(v)) for s, v in zip(reversed(corner), reversed(sub)))] = vals.reshape(
            mesh[0].shape
        ).to(torch.float32)
    return grid


def _choose_resolution(extent: np.ndarray, count, start: float, limit: float, cap: int) -> float:
    """The finest resolution in ``[start, limit]`` whose node ``count(res)`` is at most ``cap``
    (``start`` if it fits; ``inf`` if even ``limit`` does not)."""
    if count(start) <= cap:
        return start
    if count(limit) > cap:
        return math.inf
    r = max(start, float(np.prod(extent) / cap) ** (1.0 / len(extent)))
    while count(r) > cap and r < limit:
        r = min(limit, r * 1.002)
    digits = 10 ** (math.floor(math.log10(r)) - 2)  # rounded up to 3 significant digits
    nice = min(limit, round(math.ceil(r / digits - 1e-9) * digits, 12))
    return nice if count(nice) <= cap else r


def _fmt_size(extent) -> str:
    return " x ".join(f"{e:.6g}" for e in extent) + " m"


class ESDF:
    """Precomputed Euclidean signed distance field of a :class:`World` (the planner's hot path).

    The field is stored in layers, chosen at construction so that lookups stay cheap:

    * obstacles that span the whole flight height (vertical boxes and cylinders reaching from
      the floor to the ceiling -- most obstacle courses) and the x/y walls of the flight volume
      go into a **2-D** grid over (x, y): for points between floor and ceiling their distance
      does not depend on z, so the extruded field is exact there;
    * all other obstacles go into a **3-D** grid (only built if there are any) over their
      bounding box, padded by the truncation distance below and clipped to the flight volume;
    * floor and ceiling are analytic: ``min(z - z_min, z_max - z)``.

    The world's distance is the minimum of the layers.  Interpolation error of a 1-Lipschitz
    field is at most ``sqrt(d)/2 * resolution`` (d = 2 or 3); the 2-D layer uses
    ``min(resolution, 0.01)`` since it is cheap.  Outside obstacles the field is the exact
    signed distance up to that error; inside a full-height obstacle it reports the horizontal
    penetration depth (negative), not the distance to its top or bottom.

    **Truncation.** Each layer's node values are capped at ``T = (z_max - z_min) / 2 + 2 *
    layer resolution``: floor and ceiling are never farther than half the height, so a capped
    node (and every lookup that touches it) is above the analytic layer and the minimum is
    unchanged -- the combined field is exactly the untruncated one. Obstacles farther than ``T``
    from a tile are never evaluated, which is what keeps the build cost proportional to the
    nearby obstacles.

    **Memory caps.** The 2-D layer has at most :data:`ESDF_MAX_NODES_2D` nodes: when 1 cm does
    not fit (a volume larger than about 40 x 40 m), its resolution is coarsened automatically,
    at most up to ``resolution``, with a ``RuntimeWarning``; :attr:`resolution2d` is the one
    used. The 3-D layer has at most :data:`ESDF_MAX_NODES_3D` nodes and may be coarsened up to
    ``ESDF_COARSEN_3D * resolution`` (:attr:`resolution3d`; its error bound grows with it).
    Beyond that the constructor raises ``ValueError`` naming the volume and the node count,
    before allocating anything. Build temporaries stay within ~64 MB (:data:`PAIR_BUDGET`).

    Attributes:
        resolution: the requested grid spacing [m] (``World.esdf_resolution``).
        resolution2d, resolution3d: the spacing used by the 2-D / 3-D layer (``resolution3d``
            is ``None`` without a 3-D layer).
        n_extruded, n_volumetric: obstacles in the 2-D / 3-D layer.
    """

    def __init__(self, world: World, resolution: float, margin: float):
        self.resolution = _positive(resolution, "resolution")
        self.source = (tuple(world.obstacles), world.bounds)  # what it is the field of (see lower_bound)
        (x0, y0, z0), (x1, y1, z1) = world.bounds
        self.z_range = (z0, z1)
        half = (z1 - z0) / 2
        full, partial = [], []
        for i, o in enumerate(world.obstacles):
            (full if spans_height(o, (z0, z1)) else partial).append(i)
        full, partial = np.array(full, dtype=np.int64), np.array(partial, dtype=np.int64)
        self.n_extruded, self.n_volumetric = len(full), len(partial)
        volume = (x1 - x0, y1 - y0, z1 - z0)

        # ---- plan both layers first (resolutions, node counts): refuse before allocating
        lo2, hi2 = np.array([x0 - margin, y0 - margin]), np.array([x1 + margin, y1 + margin])
        count2 = lambda r: float(np.prod([_lattice(a, b, r)[2] for a, b in zip(lo2, hi2)]))
        fine2 = min(self.resolution, 0.01)
        res2 = _choose_resolution(hi2 - lo2, count2, fine2, self.resolution, ESDF_MAX_NODES_2D)
        if not math.isfinite(res2):
            need = _choose_resolution(hi2 - lo2, count2, fine2, MAX_COORD, ESDF_MAX_NODES_2D)
            raise ValueError(
                f"ESDF: the flight volume {_fmt_size(volume)} needs {int(count2(self.resolution)):,} nodes in its "
                f"2-D layer at esdf_resolution {self.resolution:g} m (cap ESDF_MAX_NODES_2D = "
                f"{ESDF_MAX_NODES_2D:,}); use esdf_resolution >= {need:.3g} m or a smaller volume"
            )
        if res2 > fine2:
            warnings.warn(
                f"ESDF: 2-D layer over {_fmt_size(hi2 - lo2)} coarsened from {fine2:g} m to "
                f"{res2:.4g} m to stay within ESDF_MAX_NODES_2D = {ESDF_MAX_NODES_2D} nodes",
                RuntimeWarning,
                stacklevel=3,
            )
        self.resolution2d = res2

        res3, box3 = None, None
        if len(partial):
            vlo = np.array([x0, y0, z0]) - margin
            vhi = np.array([x1, y1, z1]) + margin
            coarsest = ESDF_COARSEN_3D * self.resolution
            pad = half + 4 * coarsest  # >= truncation + one cell diagonal at any allowed resolution
            want_lo = np.maximum(vlo, world._aabb_lo[partial].min(0) - pad)
            want_hi = np.minimum(vhi, world._aabb_hi[partial].max(0) + pad)
            if (want_hi > want_lo).all():

                def span(r):  # node index range of the region on the volume's lattice at r
                    i0 = np.floor((want_lo - vlo) / r + 1e-9)
                    i1 = np.minimum(
                        np.ceil((want_hi - vlo) / r - 1e-9), [_lattice(a, b, r)[2] - 1 for a, b in zip(vlo, vhi)]
                    )
                    return i0, np.maximum(i1, i0 + 1)

                def count3(r):
                    i0, i1 = span(r)
                    return float(np.prod(i1 - i0 + 1))

                res3 = _choose_resolution(want_hi - want_lo, count3, self.resolution, coarsest, ESDF_MAX_NODES_3D)
                if not math.isfinite(res3):
                    need = (
                        _choose_resolution(want_hi - want_lo, count3, self.resolution, MAX_COORD, ESDF_MAX_NODES_3D)
                        / ESDF_COARSEN_3D
                    )
                    raise ValueError(
                        f"ESDF: the flight volume {_fmt_size(volume)} needs {int(count3(coarsest)):,} nodes in its "
                        f"3-D layer (over {_fmt_size(want_hi - want_lo)}) even at {coarsest:g} m (cap "
                        f"ESDF_MAX_NODES_3D = {ESDF_MAX_NODES_3D:,}); use esdf_resolution >= {need:.3g} m, "
                        f"a smaller volume or obstacles that span the flight height"
                    )
                if res3 > self.resolution:
                    warnings.warn(
                        f"ESDF: 3-D layer over {_fmt_size(want_hi - want_lo)} coarsened from "
                        f"{self.resolution:g} m to {res3:.4g} m to stay within ESDF_MAX_NODES_3D = "
                        f"{ESDF_MAX_NODES_3D} nodes",
                        RuntimeWarning,
                        stacklevel=3,
                    )
                box3 = (vlo, vhi, *span(res3))
        self.resolution3d = res3

        # ---- 2-D layer: walls and full-height obstacles at mid-height, truncated at t2
        zmid = (z0 + z1) / 2
        t2 = half + 2 * res2
        axes2 = [torch.linspace(*_lattice(a, b, res2), dtype=torch.float64) for a, b in zip(lo2, hi2)]
        bc, bh = world._bounds_c[:2], world._bounds_h[:2]
        anchors2 = world._anchor.copy()
        anchors2[:, 2] = zmid  # inside every full-height obstacle: an upper bound on its distance

        def fill2d(xy: Tensor, tlo: np.ndarray, thi: np.ndarray) -> Tensor:
            d = (-_box_sdf(xy - bc, bh)).clamp_(max=t2)
            if len(full):
                p = torch.cat([xy, torch.full_like(xy[:, :1], zmid)], dim=1)
                d = world._running_min(p, d, full, np.append(tlo, zmid), np.append(thi, zmid), anchors2)
            return d

        tile2 = (64, ESDF_TILE_NODES // 64)
        self.layer2d = _Grid(_tiled(axes2, fill2d, tile2), [float(a[0]) for a in axes2], [float(a[-1]) for a in axes2])

        # ---- 3-D layer: the other obstacles, truncated at t3, over their padded bounding box
        self.layer3d = None
        if box3 is not None:
            vlo, vhi, i0, i1 = box3
            t3 = half + 2 * res3
            axes3 = [
                torch.linspace(*_lattice(a, b, res3), dtype=torch.float64)[int(s) : int(e) + 1]
                for a, b, s, e in zip(vlo, vhi, i0, i1)
            ]

            def fill3d(p: Tensor, tlo: np.ndarray, thi: np.ndarray) -> Tensor:
                return world._running_min(p, torch.full_like(p[:, 0], t3), partial, tlo, thi, world._anchor)

            self.layer3d = _Grid(
                _tiled(axes3, fill3d, (16, 16, ESDF_TILE_NODES // 256)),
                [float(a[0]) for a in axes3],
                [float(a[-1]) for a in axes3],
            )

    @property
    def error_bound(self) -> float:
        """[m] a bound on ``|field - signed distance|`` outside obstacles: twice the documented
        interpolation bound of the coarsest layer (``sqrt(d) * resolution``), plus float32
        rounding of the stored values."""
        b = math.sqrt(2) * self.resolution2d
        if self.layer3d is not None:
            b = max(b, math.sqrt(3) * self.resolution3d)
        return b + 1e-5

    def lower_bound(self, points: Tensor) -> Tensor:
        """A lower bound on the signed distance at ``points (..., 3)`` (float32): the field
        minus :attr:`error_bound`. Where it is ``>= c`` the exact distance is ``>= c`` too."""
        return self(points.to(self.layer2d.grid.dtype)) - self.error_bound

    @property
    def nbytes(self) -> int:
        """Bytes held by the grids."""
        return sum(g.grid.numel() * g.grid.element_size() for g in (self.layer2d, self.layer3d) if g is not None)

    def to(self, dtype=None, device=None) -> ESDF:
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

    def time_major(self, samples) -> Tensor:
        """Planner hot path: the distance ``(K, N)`` at the positions of the planner's
        time-major :class:`~torch_mppi.samples.Samples`; one ``grid_sample`` for the 2-D layer."""
        d = self.layer2d.at_coords(samples.grid_coords(self.layer2d._scale, self.layer2d._offset))
        z0, z1 = self.z_range
        d = torch.minimum(d, torch.sub(samples.z, (z0 + z1) / 2).abs_().neg_().add_((z1 - z0) / 2))
        if self.layer3d is not None:  # one Python test per call, no tensor work
            d = torch.minimum(d, self.layer3d.at_coords(samples.grid_coords(self.layer3d._scale, self.layer3d._offset)))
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

    Coordinates and sizes are limited to :data:`MAX_COORD` in magnitude and the obstacle count
    to :data:`MAX_OBSTACLES` (``ValueError`` naming the value otherwise); the ESDF refuses a
    volume whose grid would exceed its node caps (see :class:`ESDF`) when it is first built.
    """

    def __init__(self, obstacles: Iterable[Obstacle], bounds, esdf_resolution: float = 0.02, esdf_margin: float = 0.1):
        self.obstacles: tuple[Obstacle, ...] = tuple(obstacles)
        if len(self.obstacles) > MAX_OBSTACLES:
            raise ValueError(
                f"obstacles must be at most MAX_OBSTACLES = {MAX_OBSTACLES} obstacles, got {len(self.obstacles)}"
            )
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
        self.esdf_margin = validate.number(esdf_margin, "esdf_margin", nonneg=True, max=MAX_COORD)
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
        order = (
            [i for i, o in enumerate(self.obstacles) if isinstance(o, Box)]
            + [i for i, o in enumerate(self.obstacles) if isinstance(o, Cylinder)]
            + [i for i, o in enumerate(self.obstacles) if isinstance(o, Sphere)]
        )
        self._order = torch.tensor(order, dtype=torch.long)
        lo, hi = torch.tensor(self.bounds[0], dtype=f64), torch.tensor(self.bounds[1], dtype=f64)
        self._bounds_c, self._bounds_h = (lo + hi) / 2, (hi - lo) / 2
        # per obstacle (order of self.obstacles): kind (0 box, 1 cylinder, 2 sphere), row in the
        # packed tensors of its kind, axis-aligned bounding box and an interior anchor point
        n = len(self.obstacles)
        kind = np.empty(n, dtype=np.int64)
        kind[np.asarray(order, dtype=np.int64)] = np.repeat([0, 1, 2], [len(boxes), len(cyls), len(sph)])
        slot = np.empty(n, dtype=np.int64)
        slot[np.asarray(order, dtype=np.int64)] = np.concatenate(
            [np.arange(len(boxes)), np.arange(len(cyls)), np.arange(len(sph))]
        ).astype(np.int64)
        self._kind, self._slot = kind, slot
        self._params = (
            (self._box_c, self._box_cs, self._box_h),
            (self._cyl_c, self._cyl_rh),
            (self._sph_c, self._sph_r),
        )
        self._anchor = np.array([o.center for o in self.obstacles], dtype=float).reshape(-1, 3)
        ext = np.empty((n, 3))
        for i, o in enumerate(self.obstacles):
            if isinstance(o, Box):
                c, s = abs(math.cos(o.yaw)), abs(math.sin(o.yaw))
                hx, hy, hz = (v / 2 for v in o.size)
                ext[i] = (c * hx + s * hy, s * hx + c * hy, hz)
            elif isinstance(o, Cylinder):
                ext[i] = (o.radius, o.radius, o.height / 2)
            else:
                ext[i] = o.radius
        self._aabb_lo, self._aabb_hi = self._anchor - ext, self._anchor + ext

    def _subset_distances(self, p: Tensor, index: np.ndarray) -> Tensor:
        """Exact signed distance of ``p (M, 3)`` to the obstacles ``self.obstacles[index]``:
        ``(M, len(index))``, columns in the order of ``index``."""
        dt, dev = p.dtype, p.device
        q = p.unsqueeze(-2)
        out = p.new_empty(p.shape[:-1] + (len(index),))
        kinds = self._kind[index]
        for k, kernel in enumerate(_KERNELS):
            mine = kinds == k
            if mine.any():
                rows = torch.from_numpy(self._slot[index[mine]])
                params = [t.index_select(0, rows).to(device=dev, dtype=dt) for t in self._params[k]]
                out[:, torch.from_numpy(np.nonzero(mine)[0]).to(dev)] = kernel(q, *params)
        return out

    def _min_over(self, p: Tensor, d: Tensor, index: np.ndarray) -> Tensor:
        """``min(d, distance of p (M, 3) to each obstacle in index)``, in obstacle batches of at
        most :data:`PAIR_BUDGET` point-obstacle pairs."""
        step = max(1, PAIR_BUDGET // max(1, len(p)))
        for j in range(0, len(index), step):
            d = torch.minimum(d, self._subset_distances(p, index[j : j + step]).amin(dim=-1))
        return d

    def _running_min(
        self, p: Tensor, d: Tensor, index: np.ndarray, tlo: np.ndarray, thi: np.ndarray, anchors: np.ndarray
    ) -> Tensor:
        """``min(d, distances of p (M, 3) to obstacles[index])`` for points inside the box
        ``tlo..thi``, evaluating only the obstacles that can lower it.

        Culling: an obstacle's distance from any point of the box is at least the gap ``L``
        between the box and the obstacle's bounding box, and at most the distance ``U`` from the
        farthest box corner to an ``anchor`` point inside the obstacle. Obstacles with ``L``
        above the current bound ``max(d)`` (tightened by ``min U``) cannot change the minimum.
        The nearest few (by ``U``) go first, then the bound is ``max(d)`` itself."""
        gap = np.maximum(0.0, np.maximum(self._aabb_lo[index] - thi, tlo - self._aabb_hi[index]))
        low = np.sqrt((gap * gap).sum(1))
        a = anchors[index]
        far = np.maximum(np.abs(a - tlo), np.abs(a - thi))
        up = np.sqrt((far * far).sum(1))
        bound = min(float(d.max()), float(up.min())) + 1e-9  # the slack absorbs rounding
        keep = low <= bound
        index, low, up = index[keep], low[keep], up[keep]
        if not len(index):
            return d
        order = np.argsort(up, kind="stable")
        first = order[:8]
        d = self._min_over(p, d, index[first])
        rest = order[8:]
        if len(rest):
            rest = rest[low[rest] <= float(d.max()) + 1e-9]
            d = self._min_over(p, d, index[np.sort(rest)])
        return d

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
        parts = [
            kernel(q, *(t.to(device=dev, dtype=dt) for t in params))
            for kernel, params in zip(_KERNELS, self._params)
            if len(params[0])
        ]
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
        return -_box_sdf(
            p - self._bounds_c.to(device=p.device, dtype=p.dtype), self._bounds_h.to(device=p.device, dtype=p.dtype)
        )

    def signed_distance(self, points, radius: float = 0.0) -> Tensor:
        """Exact signed distance of spheres of ``radius`` centred at ``points (..., 3)`` to the
        nearest obstacle or flight-volume boundary; negative when they overlap. Shape ``(...)``."""
        d = self.bounds_distance(points)
        n = len(self.obstacles)
        if n and d.numel() * n <= PAIR_BUDGET:
            d = torch.minimum(d, self.obstacle_distances(points).amin(dim=-1))
        elif n:  # chunked over points and obstacles: temporaries stay within PAIR_BUDGET pairs
            p, flat, every = self._flat(points), d.reshape(-1), np.arange(n)
            rows = max(1, min(4096, PAIR_BUDGET // n))
            d = torch.cat(
                [self._min_over(p[i : i + rows], flat[i : i + rows], every) for i in range(0, len(p), rows)]
            ).reshape(d.shape)
        return d - radius

    @staticmethod
    def _flat(points) -> Tensor:
        p = torch.as_tensor(points)
        if not torch.is_floating_point(p):
            p = p.to(torch.get_default_dtype())
        if p.ndim == 0 or p.shape[-1] != 3:
            raise ValueError(f"points must have shape (..., 3), got {tuple(p.shape)}")
        return p.reshape(-1, 3)

    def nearest_obstacle(self, points) -> tuple[Tensor, Tensor]:
        """``(index, distance)`` of the nearest obstacle to each point; index -1 is the flight
        volume boundary."""
        d_b = self.bounds_distance(points)
        if not self.obstacles:
            return torch.full_like(d_b, -1, dtype=torch.long), d_b
        n = len(self.obstacles)
        if d_b.numel() * n <= PAIR_BUDGET:
            d_min, idx = self.obstacle_distances(points).min(dim=-1)
        else:  # chunked over obstacles: the first minimum wins, as in one min()
            p = self._flat(points)
            step = max(1, PAIR_BUDGET // max(1, len(p)))
            d_min, idx = None, None
            for j in range(0, n, step):
                dj, ij = self._subset_distances(p, np.arange(j, min(n, j + step))).min(dim=-1)
                if d_min is None:
                    d_min, idx = dj, ij + j
                else:
                    better = dj < d_min
                    d_min, idx = torch.where(better, dj, d_min), torch.where(better, ij + j, idx)
            d_min, idx = d_min.reshape(d_b.shape), idx.reshape(d_b.shape)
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
                queries.append(
                    fcl.CollisionObject(fcl.Capsule(r, length), fcl.Transform(_rot_z_to(d / length), (p + q) / 2))
                )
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
