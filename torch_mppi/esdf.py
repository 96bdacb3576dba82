"""The precomputed Euclidean signed distance field (ESDF) of an obstacle set: the planner's hot
path, and its tiled, culled builder.

:class:`ESDF` is looked up by trilinear interpolation in one ``grid_sample`` call; its error is at
most ``sqrt(3)/2 * resolution`` (the exact field is 1-Lipschitz). It is built tile by tile
(:data:`ESDF_TILE_NODES` nodes) against the obstacles that can matter for the tile only (a
bounding-box lower bound culls the rest), in obstacle batches of at most
:data:`~torch_mppi.distance.PAIR_BUDGET` point-obstacle pairs (~64 MB of temporaries); its grids
are capped at :data:`ESDF_MAX_NODES_2D` / :data:`ESDF_MAX_NODES_3D` nodes.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch
from torch import Tensor

from .distance import ObstacleSet
from .grid import LookupGrid
from .primitives import MAX_COORD, box_sdf, positive_number, spans_height
from .validate import round_up

__all__ = ["ESDF", "ESDF_MAX_NODES_2D", "ESDF_MAX_NODES_3D", "ESDF_COARSEN_3D", "ESDF_TILE_NODES"]

#: node cap of the ESDF's 2-D layer (2**24 = 16.8 M nodes, 64 MB float32: 40 x 40 m at 1 cm)
ESDF_MAX_NODES_2D = 1 << 24
#: node cap of the ESDF's 3-D layer (2**25 = 33.6 M nodes, 128 MB float32)
ESDF_MAX_NODES_3D = 1 << 25
#: the 3-D layer may be coarsened automatically up to this factor times ``esdf_resolution``
ESDF_COARSEN_3D = 2.0
#: nodes per ESDF build tile (2-D: 64 x 64, 3-D: 16 x 16 x 16): small tiles cull tightly
ESDF_TILE_NODES = 1 << 12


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
    """Precomputed Euclidean signed distance field of an :class:`~torch_mppi.distance.ObstacleSet`
    (a :class:`~torch_mppi.world.World`): the planner's hot path.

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

    def __init__(self, world: ObstacleSet, resolution: float, margin: float):
        self.resolution = positive_number(resolution, "resolution")
        self.source = (tuple(world.obstacles), world.bounds)  # what it is the field of (see lower_bound)
        (x0, y0, z0), (x1, y1, z1) = world.bounds
        self.z_range = (z0, z1)
        full, partial = [], []
        for i, o in enumerate(world.obstacles):
            (full if spans_height(o, (z0, z1)) else partial).append(i)
        full, partial = np.array(full, dtype=np.int64), np.array(partial, dtype=np.int64)
        self.n_extruded, self.n_volumetric = len(full), len(partial)
        volume = (x1 - x0, y1 - y0, z1 - z0)

        # plan both layers first (resolutions, node counts): refuse before allocating
        lo2, hi2 = np.array([x0 - margin, y0 - margin]), np.array([x1 + margin, y1 + margin])
        where = getattr(world, "settings_source", None)  # where the resolution is set, for the advice
        self.resolution2d = _plan_2d(lo2, hi2, self.resolution, volume, where)
        self.resolution3d, box3 = None, None
        if len(partial):
            self.resolution3d, box3 = _plan_3d(world, partial, self.resolution, margin, volume, where)
        self.layer2d = _layer_2d(world, full, lo2, hi2, self.resolution2d)
        self.layer3d = None if box3 is None else _layer_3d(world, partial, self.resolution3d, box3)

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


def _advice(need: float, where: str | None) -> str:
    """``use esdf_resolution >= NEED m`` (``need`` rounded up: enough when followed literally)
    and where to set it (``World.settings_source``, e.g. a course file's ``[world]`` table)."""
    need = round_up(need)
    return f"use esdf_resolution >= {need:g} m" + (f" (set `esdf_resolution = {need:g}` in {where})" if where else "")


def _plan_2d(lo2: np.ndarray, hi2: np.ndarray, resolution: float, volume, where: str | None = None) -> float:
    """Resolution of the 2-D layer over ``lo2..hi2``: ``min(resolution, 0.01)``, coarsened (with a
    ``RuntimeWarning``) up to ``resolution`` to fit :data:`ESDF_MAX_NODES_2D`; ValueError if even
    ``resolution`` does not fit."""
    count2 = lambda r: float(np.prod([_lattice(a, b, r)[2] for a, b in zip(lo2, hi2)]))  # noqa: E731
    fine2 = min(resolution, 0.01)
    res2 = _choose_resolution(hi2 - lo2, count2, fine2, resolution, ESDF_MAX_NODES_2D)
    if not math.isfinite(res2):
        need = _choose_resolution(hi2 - lo2, count2, fine2, MAX_COORD, ESDF_MAX_NODES_2D)
        raise ValueError(
            f"ESDF: the flight volume {_fmt_size(volume)} needs {int(count2(resolution)):,} nodes in its "
            f"2-D layer at esdf_resolution {resolution:g} m (cap ESDF_MAX_NODES_2D = "
            f"{ESDF_MAX_NODES_2D:,}); {_advice(need, where)} or a smaller volume"
        )
    if res2 > fine2:
        warnings.warn(
            f"ESDF: 2-D layer over {_fmt_size(hi2 - lo2)} coarsened from {fine2:g} m to "
            f"{res2:.4g} m to stay within ESDF_MAX_NODES_2D = {ESDF_MAX_NODES_2D} nodes",
            RuntimeWarning,
            stacklevel=4,  # the caller of World.esdf
        )
    return res2


def _plan_3d(world: ObstacleSet, partial: np.ndarray, resolution: float, margin: float, volume, where=None):
    """``(resolution3d, (vlo, vhi, i0, i1))`` of the 3-D layer over the padded bounding box of the
    obstacles ``partial`` (node index range ``i0..i1`` on the lattice of the volume ``vlo..vhi``),
    coarsened (with a ``RuntimeWarning``) up to ``ESDF_COARSEN_3D * resolution`` to fit
    :data:`ESDF_MAX_NODES_3D`; ``(None, None)`` if that box is empty; ValueError if nothing fits."""
    (x0, y0, z0), (x1, y1, z1) = world.bounds
    half = (z1 - z0) / 2
    vlo = np.array([x0, y0, z0]) - margin
    vhi = np.array([x1, y1, z1]) + margin
    coarsest = ESDF_COARSEN_3D * resolution
    pad = half + 4 * coarsest  # >= truncation + one cell diagonal at any allowed resolution
    want_lo = np.maximum(vlo, world._aabb_lo[partial].min(0) - pad)
    want_hi = np.minimum(vhi, world._aabb_hi[partial].max(0) + pad)
    if not (want_hi > want_lo).all():
        return None, None

    def span(r):  # node index range of the region on the volume's lattice at r
        i0 = np.floor((want_lo - vlo) / r + 1e-9)
        i1 = np.minimum(np.ceil((want_hi - vlo) / r - 1e-9), [_lattice(a, b, r)[2] - 1 for a, b in zip(vlo, vhi)])
        return i0, np.maximum(i1, i0 + 1)

    def count3(r):
        i0, i1 = span(r)
        return float(np.prod(i1 - i0 + 1))

    res3 = _choose_resolution(want_hi - want_lo, count3, resolution, coarsest, ESDF_MAX_NODES_3D)
    if not math.isfinite(res3):
        need = _choose_resolution(want_hi - want_lo, count3, resolution, MAX_COORD, ESDF_MAX_NODES_3D) / ESDF_COARSEN_3D
        raise ValueError(
            f"ESDF: the flight volume {_fmt_size(volume)} needs {int(count3(coarsest)):,} nodes in its "
            f"3-D layer (over {_fmt_size(want_hi - want_lo)}) even at {coarsest:g} m (cap "
            f"ESDF_MAX_NODES_3D = {ESDF_MAX_NODES_3D:,}); {_advice(need, where)}, "
            f"a smaller volume or obstacles that span the flight height"
        )
    if res3 > resolution:
        warnings.warn(
            f"ESDF: 3-D layer over {_fmt_size(want_hi - want_lo)} coarsened from "
            f"{resolution:g} m to {res3:.4g} m to stay within ESDF_MAX_NODES_3D = "
            f"{ESDF_MAX_NODES_3D} nodes",
            RuntimeWarning,
            stacklevel=4,  # the caller of World.esdf
        )
    return res3, (vlo, vhi, *span(res3))


def _layer_2d(world: ObstacleSet, full: np.ndarray, lo2: np.ndarray, hi2: np.ndarray, res2: float) -> LookupGrid:
    """The 2-D layer: the x/y walls and the full-height obstacles ``full`` at mid-height,
    truncated at ``t2``, on the lattice of ``lo2..hi2`` at ``res2``."""
    (_, _, z0), (_, _, z1) = world.bounds
    half = (z1 - z0) / 2
    zmid = (z0 + z1) / 2
    t2 = half + 2 * res2
    axes2 = [torch.linspace(*_lattice(a, b, res2), dtype=torch.float64) for a, b in zip(lo2, hi2)]
    bc, bh = world._bounds_c[:2], world._bounds_h[:2]
    anchors2 = world._anchor.copy()
    anchors2[:, 2] = zmid  # inside every full-height obstacle: an upper bound on its distance

    def fill2d(xy: Tensor, tlo: np.ndarray, thi: np.ndarray) -> Tensor:
        d = (-box_sdf(xy - bc, bh)).clamp_(max=t2)
        if len(full):
            p = torch.cat([xy, torch.full_like(xy[:, :1], zmid)], dim=1)
            d = world._running_min(p, d, full, np.append(tlo, zmid), np.append(thi, zmid), anchors2)
        return d

    tile2 = (64, ESDF_TILE_NODES // 64)
    return LookupGrid(_tiled(axes2, fill2d, tile2), [float(a[0]) for a in axes2], [float(a[-1]) for a in axes2])


def _layer_3d(world: ObstacleSet, partial: np.ndarray, res3: float, box3) -> LookupGrid:
    """The 3-D layer: the obstacles ``partial``, truncated at ``t3``, over their padded bounding
    box ``box3`` (from :func:`_plan_3d`)."""
    (_, _, z0), (_, _, z1) = world.bounds
    half = (z1 - z0) / 2
    vlo, vhi, i0, i1 = box3
    t3 = half + 2 * res3
    axes3 = [
        torch.linspace(*_lattice(a, b, res3), dtype=torch.float64)[int(s) : int(e) + 1]
        for a, b, s, e in zip(vlo, vhi, i0, i1)
    ]

    def fill3d(p: Tensor, tlo: np.ndarray, thi: np.ndarray) -> Tensor:
        return world._running_min(p, torch.full_like(p[:, 0], t3), partial, tlo, thi, world._anchor)

    return LookupGrid(
        _tiled(axes3, fill3d, (16, 16, ESDF_TILE_NODES // 256)),
        [float(a[0]) for a in axes3],
        [float(a[-1]) for a in axes3],
    )
