"""Geodesic cost-to-go: the shortest collision-free distance to a goal, on a grid.

The Euclidean goal distance has local minima behind obstacles (a planner pulled straight at the
goal stops in front of a trunk). :class:`CostToGo` replaces it by the length of the shortest path
to the goal through the free space of the world inflated by ``radius + margin`` -- the
*cost-to-go* -- tabulated on a regular grid and looked up by (bi/tri)linear interpolation in one
``grid_sample`` call, like the ESDF. Build one with :meth:`World.cost_to_go` (cached there).

**Dimension.** If every obstacle spans the flight height (:func:`torch_mppi.world.spans_height`,
the same answer as the ESDF's 2-D layer) the free space is an extruded 2-D set and the field is
**2-D** over (x, y): clearance is the world's exact signed distance at mid-height (for such
obstacles that is the horizontal clearance; floor and ceiling are the planner's business).
Otherwise the field is **3-D** over (x, y, z) and the exact signed distance includes floor and
ceiling.

**Search.** ``scipy.sparse.csgraph.dijkstra`` from the goal over the 8-connected (2-D) /
26-connected (3-D) graph of the free grid nodes, edges weighted by their Euclidean length; the
goal is a node of its own, joined to the free corners of its grid cell. Why Dijkstra on the grid
graph rather than fast marching (an eikonal solver): it gives the *exact* shortest path on that
graph together with the predecessor tree (:meth:`CostToGo.route` reads the path from it, no
gradient descent on the field), it is a well-kept library routine, and it needs no extra
dependency. Its bias: a path on the 8-connected grid is at most ``1/cos(22.5 deg) - 1 ~ 8.2 %``
longer than the straight segment it approximates (26-connected: ~12.8 % worst case; a few %
typically), never shorter than the Euclidean distance -- the field over-estimates the geodesic distance by at most that
factor, which is harmless for a cost-to-go (it is smooth in the goal direction and monotone along
routes). :meth:`CostToGo.route` shortcuts the grid path, so routes are not biased that way.

**Finite everywhere.** Nodes that are blocked (inside the inflated obstacles or outside the
flight volume) or not connected to the goal get a graded continuation:
``value = D(n*) + blocked_cost * |node - n*|`` where ``n*`` is the nearest node that is connected
to the goal (Euclidean distance transform) and ``D`` its geodesic distance. It is 0 at ``n*``,
grows into the obstacle at slope ``blocked_cost`` (default 10) and is continuous at the border up
to one grid cell. So MPPI weights never see inf/NaN. One cell around the inflated obstacles the
interpolated value is raised by up to ``blocked_cost * resolution`` (a mild push away from
them). If no node is connected to the goal at all the field is
``blocked_cost * |p - goal|``. Points outside the grid (which covers the flight volume) take
the value of the nearest border point (clamped, ``padding_mode="border"``, as the ESDF); they are
outside the flight volume anyway.

**Routes** (:mod:`torch_mppi.routes`). :meth:`CostToGo.route` follows the predecessor tree from
the start's grid cell to the goal and shortcuts it greedily (the farthest next vertex whose
segment passes the check below).
A segment is accepted if points spaced at most ``h = 2 sqrt(rho^2 - radius^2)`` apart along it
(``rho = radius + margin``) all have exact clearance ``>= rho``. Since every obstacle is convex
(and the flight volume's inside is convex), a chord of length ``<= h`` between two points of
clearance ``>= rho`` keeps clearance ``>= sqrt(rho^2 - h^2/4) = radius`` everywhere, so an
accepted segment is *certified* collision-free for the vehicle sphere of ``radius``. Grid edges
(length ``resolution * sqrt(dims)``) are certified the same way when that is ``<= h`` (true for
the defaults: 0.087 m <= 0.106 m); with a coarser grid or a thinner margin the shortcut may have
to keep an uncertified grid edge. A route costs one exact signed-distance evaluation of a few
thousand points per route vertex.
"""

from __future__ import annotations

import math
import time
import weakref
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F
from scipy.ndimage import distance_transform_edt
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from torch import Tensor

from . import validate
from .distance import ObstacleSet
from .fields import FieldOptions
from .grid import grid_values
from .primitives import spans_height
from .routes import CertifiedRoutes

__all__ = ["CostToGo", "SearchGrid", "BLOCKED_COST", "MAX_NODES_2D", "MAX_NODES_3D", "cost_to_go_key", "goal_key"]

#: slope [m/m] of the graded continuation inside inflated obstacles and unreachable free space
BLOCKED_COST = 10.0
#: largest grids built (3-D: 13 undirected edges per node): the caps bound the build's memory and time
MAX_NODES_2D = 4_000_000
MAX_NODES_3D = 1_500_000
_CHUNK = 1 << 16  # nodes per exact signed-distance evaluation (bounds memory: chunk x obstacles)


def goal_key(goal) -> tuple[float, float, float]:
    """Validated, canonical goal ``(x, y, z)`` (floats) of a sequence or tensor ``goal (3,)``."""
    if hasattr(goal, "detach"):
        goal = goal.detach().cpu().tolist()
    return validate.vec3(goal, "goal")


def cost_to_go_key(
    goal,
    resolution: float = FieldOptions.resolution,
    margin: float = FieldOptions.margin,
    radius: float = FieldOptions.radius,
) -> tuple:
    """Validated, canonical ``(goal, resolution, margin, radius)`` of a :class:`CostToGo`."""
    return (
        goal_key(goal),
        validate.number(resolution, "resolution", positive=True),
        validate.number(margin, "margin", nonneg=True),
        validate.number(radius, "radius", nonneg=True),
    )


class SearchGrid:
    """The goal-independent part of a :class:`CostToGo`: the free nodes of a world at one
    ``(resolution, margin, radius)`` and the edges between them (the search graph's node rows in
    CSR form). Every field of one world and options has the same: :meth:`World.cost_to_go
    <torch_mppi.world.World.cost_to_go>` keeps the one its first goal built (per options) for its
    next goals, so only a goal's own edges and the search are built per goal. Read-only; it fits
    only the world object it was built for (:meth:`fits`). A field keeps none (about 12 bytes per
    edge, 13 edges per node in 3-D)."""

    def __init__(
        self,
        key: tuple,
        free: np.ndarray,
        indptr: np.ndarray,
        indices: np.ndarray,
        weights: np.ndarray,
        world: ObstacleSet,
    ):
        self.key, self.free, self.indptr, self.indices, self.weights = key, free, indptr, indices, weights
        self._world = weakref.ref(world)
        for a in (free, indptr, indices, weights):
            a.flags.writeable = False

    def fits(self, world: ObstacleSet, key: tuple) -> bool:
        """Whether this is the grid of ``world`` (the same object) at ``key``."""
        return self._world() is world and self.key == key

    def graph(self, corners: np.ndarray, to_goal: np.ndarray) -> csr_matrix:
        """The search graph ``(N + 1, N + 1)``: these edges plus the goal node ``N`` joined to the
        free ``corners`` of its cell at distances ``to_goal`` (one direction stored)."""
        N = len(self.indptr) - 1
        indptr = np.append(self.indptr, self.indptr[-1] + len(corners)).astype(self.indptr.dtype, copy=False)
        indices = np.concatenate([self.indices, corners.astype(self.indices.dtype)])
        weights = np.concatenate([self.weights, np.maximum(to_goal, 1e-12)])
        return csr_matrix((weights, indices, indptr), shape=(N + 1, N + 1))


class CostToGo(CertifiedRoutes):
    """Geodesic distance to ``goal`` over the free space of ``world`` inflated by
    ``radius + margin`` (see the module docstring). Immutable after construction; picklable.

    This class builds the grid (free nodes, Dijkstra from the goal, the graded continuation) and
    looks it up; reachability and certified routes come from
    :class:`~torch_mppi.routes.CertifiedRoutes`. ``world`` is a
    :class:`~torch_mppi.world.World` (any :class:`~torch_mppi.distance.ObstacleSet`); the
    defaults of ``resolution``, ``margin`` and ``radius`` are :class:`FieldOptions`'.

    Attributes: ``goal`` (3-tuple), ``resolution``, ``margin``, ``radius`` [m], ``dims`` (2 or
    3), ``shape`` (nodes per axis, x first), ``lo`` (first node), ``blocked_cost``,
    ``build_seconds``; ``grid`` is the ``(1, 1, [D,] H, W)`` table in the lookup dtype.

    ``grid``: the :class:`SearchGrid` of this world object and options from an earlier field
    (else it is built); ``on_grid``: called with the one built here (the field keeps none).

    Raises:
        ValueError: the goal lies inside an inflated obstacle (or outside the flight volume), or
            the grid would exceed :data:`MAX_NODES_2D` / :data:`MAX_NODES_3D` nodes.
    """

    def __init__(
        self,
        world: ObstacleSet,
        goal,
        resolution: float = FieldOptions.resolution,
        margin: float = FieldOptions.margin,
        radius: float = FieldOptions.radius,
        blocked_cost: float = BLOCKED_COST,
        grid: SearchGrid | None = None,
        on_grid: Callable[[SearchGrid], None] | None = None,
    ):
        t0 = time.perf_counter()
        if not isinstance(world, ObstacleSet):
            validate.fail("world", "a World", world)
        goal, resolution, margin, radius = cost_to_go_key(goal, resolution, margin, radius)
        self.goal, self.resolution, self.margin, self.radius = goal, resolution, margin, radius
        self.blocked_cost = validate.number(blocked_cost, "blocked_cost", positive=True)
        (x0, y0, z0), (x1, y1, z1) = world.bounds
        self.dims = 2 if all(spans_height(o, (z0, z1)) for o in world.obstacles) else 3
        # the exact distances only: no ESDF / cost-to-go caches travel with a pickled CostToGo
        self._world = ObstacleSet(world.obstacles, world.bounds)
        self._zmid = (z0 + z1) / 2
        self._esdf = None  # see use_esdf
        self._rho = rho = radius + margin
        g = np.asarray(goal, float)
        self._check_goal(g)
        self.lo, n = np.asarray(world.bounds[0][: self.dims], float), _node_counts(world, resolution, self.dims)
        self.shape = tuple(int(v) for v in n)
        self._gshape = gshape = tuple(reversed(self.shape))  # ([z,] y, x): grid_sample layout
        self._hmax = 2.0 * math.sqrt(max(rho * rho - radius * radius, 0.0)) * (1 - 1e-9)

        key = (resolution, margin, radius, self.dims, self.shape)
        if grid is not None and not (isinstance(grid, SearchGrid) and grid.fits(world, key)):
            validate.fail("grid", f"None or the SearchGrid of this world object at {key}", getattr(grid, "key", grid))
        if on_grid is not None and not callable(on_grid):
            validate.fail("on_grid", "callable or None", on_grid)
        if grid is None:
            grid = _search_grid(key, self._free_nodes(world).reshape(gshape), resolution, world)
            if on_grid is not None:  # e.g. the world keeping it for its next goal
                on_grid(grid)
        free = grid.free
        N = int(np.prod(n))
        corners = self._cell_corners(g)
        corners = corners[free.reshape(-1)[corners]]
        to_goal = np.linalg.norm(self._coords(corners) - self._node_space(g), axis=1)
        graph = grid.graph(corners, to_goal)
        dist, pred = dijkstra(graph, directed=False, indices=N, return_predecessors=True)
        del graph
        D = dist[:N]
        reach = np.isfinite(D)
        values, near = self._continuation(D, reach, g)
        self._values = values.reshape(gshape)  # float64 master copy
        self._reach = reach  # (N,) flat
        self._near = near.astype(np.int32)
        self._pred = pred.astype(np.int32)
        self.n_free, self.n_reachable = int(free.sum()), int(reach.sum())

        hi_nodes = self.lo + (n - 1) * resolution
        self._scale_np = 2.0 / (hi_nodes - self.lo)
        self._offset_np = -1.0 - self.lo * self._scale_np
        self._set_grid(torch.float32, None)
        self.build_seconds = time.perf_counter() - t0

    # ------------------------------------------------------------------ construction steps
    def _check_goal(self, g: np.ndarray) -> None:
        """ValueError naming the goal if its clearance is below ``radius + margin``."""
        clear = float(self._clearance(g[None])[0])
        if not clear >= self._rho:
            where = " at mid-height (2-D world)" if self.dims == 2 else ""
            raise ValueError(
                f"goal {self.goal} lies inside an obstacle (or outside the flight volume) inflated by "
                f"radius + margin = {self._rho:g} m: its clearance{where} is {clear:.4g} m"
            )

    def _continuation(self, D: np.ndarray, reach: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(values (N,), near (N,))``: the geodesic distances ``D`` where ``reach``, the graded
        continuation ``D(n*) + blocked_cost * |node - n*|`` elsewhere (``near``: the flat index
        of ``n*``; -1 and ``blocked_cost * |node - goal|`` if no node is reachable)."""
        gshape, N = self._gshape, len(D)
        if reach.any():
            depth, near = distance_transform_edt(~reach.reshape(gshape), sampling=self.resolution, return_indices=True)
            near = np.ravel_multi_index(tuple(near), gshape).reshape(-1)
            values = D[near] + self.blocked_cost * depth.reshape(-1)
        else:
            near = np.full(N, -1, dtype=np.int64)
            values = self.blocked_cost * np.linalg.norm(self._coords(np.arange(N)) - self._node_space(g), axis=1)
        return values, near

    def _free_nodes(self, world: ObstacleSet) -> np.ndarray:
        """Flat ``(N,)``: node clearance (exact signed distance, chunked) ``>= radius + margin``.

        3-D: obstacles spanning the height are evaluated once on the (x, y) nodes at mid-height
        and broadcast over z -- exact, since for a point between floor and ceiling (inside such
        an obstacle's z extent) the distance to it is horizontal; the rest per 3-D node."""
        N, rho = int(np.prod(self.shape)), self._rho
        if self.dims == 2:
            out = np.empty(N, bool)
            for s in range(0, N, _CHUNK):
                idx = np.arange(s, min(s + _CHUNK, N))
                out[s : s + len(idx)] = self._clearance(self._coords(idx)) >= rho
            return out
        z_range = (world.bounds[0][2], world.bounds[1][2])
        span = [o for o in world.obstacles if spans_height(o, z_range)]
        vol = ObstacleSet([o for o in world.obstacles if not spans_height(o, z_range)], world.bounds)
        nx, ny, nz = self.shape
        xy = np.stack(
            np.meshgrid(
                self.lo[0] + np.arange(nx) * self.resolution,
                self.lo[1] + np.arange(ny) * self.resolution,
                indexing="xy",
            ),
            -1,
        ).reshape(-1, 2)
        flat = ObstacleSet(span, world.bounds)
        c2 = np.concatenate(
            [
                flat.signed_distance(
                    torch.from_numpy(
                        np.concatenate([xy[s : s + _CHUNK], np.full((len(xy[s : s + _CHUNK]), 1), self._zmid)], 1)
                    )
                ).numpy()
                for s in range(0, len(xy), _CHUNK)
            ]
        )  # (ny * nx,), y-major like the nodes
        out = np.empty(N, bool)
        for s in range(0, N, _CHUNK):
            idx = np.arange(s, min(s + _CHUNK, N))
            c3 = vol.signed_distance(torch.from_numpy(self._coords(idx))).numpy()
            out[s : s + len(idx)] = np.minimum(c3, c2[idx % (nx * ny)]) >= rho
        return out

    def _node_space(self, p: np.ndarray) -> np.ndarray:
        """Points ``(..., 3)`` -> the field's coordinates ``(..., dims)``."""
        return np.asarray(p, float)[..., : self.dims]

    def _coords(self, flat: np.ndarray) -> np.ndarray:
        """Flat node indices ``(M,)`` -> node coordinates ``(M, dims)`` (x first)."""
        ijk = np.unravel_index(flat, self._gshape)  # ([z,] y, x)
        return self.lo + np.stack(ijk[::-1], axis=-1) * self.resolution

    def _cell_corners(self, p: np.ndarray) -> np.ndarray:
        """Flat indices of the ``2**dims`` nodes of the grid cell containing ``p`` (clamped)."""
        q = (self._node_space(p) - self.lo) / self.resolution
        n = np.asarray(self.shape)
        base = np.clip(np.floor(q).astype(int), 0, n - 2)
        offs = np.array(np.meshgrid(*[[0, 1]] * self.dims, indexing="ij")).reshape(self.dims, -1).T
        ijk = base + offs  # (2**d, d), x first
        return np.ravel_multi_index(tuple(ijk[:, ::-1].T), self._gshape)

    # ------------------------------------------------------------------ lookup
    def _set_grid(self, dtype, device) -> None:
        self.grid = torch.as_tensor(self._values[None, None], dtype=dtype, device=device).contiguous()
        self._scale = torch.as_tensor(self._scale_np, dtype=dtype, device=device)
        self._offset = torch.as_tensor(self._offset_np, dtype=dtype, device=device)
        self._cast: dict = {}

    def to(self, dtype=None, device=None) -> CostToGo:
        """A copy whose lookup table is in ``dtype`` / on ``device`` (the master copy stays float64)."""
        c = object.__new__(CostToGo)
        c.__dict__.update(self.__dict__)
        c._set_grid(dtype or self.grid.dtype, device or self.grid.device)
        return c

    def _table(self, dtype, device):
        if dtype == self.grid.dtype and device == self.grid.device:
            return self.grid, self._scale, self._offset
        key = (dtype, device)
        if key not in self._cast:
            self._cast[key] = (
                torch.as_tensor(self._values[None, None], dtype=dtype, device=device).contiguous(),
                torch.as_tensor(self._scale_np, dtype=dtype, device=device),
                torch.as_tensor(self._offset_np, dtype=dtype, device=device),
            )
        return self._cast[key]

    def distance(self, points) -> Tensor:
        """Cost-to-go at ``points (..., 3)`` -> ``(...)`` in the points' dtype (float64 for
        integer input); 2-D fields ignore z."""
        p = torch.as_tensor(points)
        if not torch.is_floating_point(p):
            p = p.to(torch.float64)
        if p.ndim == 0 or p.shape[-1] != 3:
            raise ValueError(f"points must have shape (..., 3), got {tuple(p.shape)}")
        grid, scale, offset = self._table(p.dtype, p.device)
        d = self.dims
        q = p.reshape(-1, 3)[:, :d]
        gcoord = torch.addcmul(offset, q, scale).reshape((1,) * d + (-1, d))
        out = F.grid_sample(grid, gcoord, mode="bilinear", padding_mode="border", align_corners=True)
        return out.reshape(p.shape[:-1])

    def time_major(self, samples) -> Tensor:
        """Planner hot path: the cost-to-go ``(K, N)`` at the positions of the planner's
        time-major :class:`~torch_mppi.samples.Samples` (the table's dtype), one ``grid_sample``
        call (2-D fields ignore z)."""
        return grid_values(self.grid, samples.grid_coords(self._scale, self._offset))

    # ------------------------------------------------------------------ misc
    def __getstate__(self):
        state = self.__dict__.copy()
        state["_cast"] = {}
        state["_esdf"] = None  # a hint, not state: no grid travels with a pickled field
        return state

    def __repr__(self) -> str:
        return (
            f"CostToGo(goal={self.goal}, dims={self.dims}, shape={self.shape}, resolution={self.resolution:g}, "
            f"radius={self.radius:g}, margin={self.margin:g}, "
            f"reachable nodes={self.n_reachable}/{len(self._reach)})"
        )


def _half_offsets(d: int) -> list[tuple[int, ...]]:
    """One of each pair of opposite neighbour offsets (4 of 8 in 2-D, 13 of 26 in 3-D)."""
    offs = np.array(np.meshgrid(*[[-1, 0, 1]] * d, indexing="ij")).reshape(d, -1).T
    return [tuple(int(v) for v in o) for o in offs if tuple(o) > (0,) * d]


def _node_counts(world: ObstacleSet, resolution: float, d: int) -> np.ndarray:
    """Nodes per axis ``(d,)`` (x first) of the grid over the flight volume at ``resolution``;
    ValueError if their product exceeds :data:`MAX_NODES_2D` / :data:`MAX_NODES_3D`."""
    lo = np.asarray(world.bounds[0][:d], float)
    hi = np.asarray(world.bounds[1][:d], float)
    counts = lambda r: np.ceil((hi - lo) / r - 1e-9).astype(int) + 1  # noqa: E731
    n = counts(resolution)
    N = int(np.prod(n))
    limit = MAX_NODES_2D if d == 2 else MAX_NODES_3D
    if N > limit:
        suggest = resolution * (N / limit) ** (1.0 / d)
        while np.prod(counts(suggest).astype(float)) > limit:  # the +1 node per axis: a little coarser
            suggest *= 1.002
        suggest = validate.round_up(suggest)  # enough when followed literally
        where = getattr(world, "settings_source", None)
        raise ValueError(
            f"cost-to-go grid of {' x '.join(str(int(v)) for v in n)} = {N:,} nodes at resolution "
            f"{resolution:g} m exceeds the limit of {limit:,} nodes for a {d}-D field; "
            f"use resolution >= {suggest:g} m"
            + (f" (set `geodesic_resolution = {suggest:g}` in {where})" if where else "")
        )
    return n


def _search_grid(key: tuple, free: np.ndarray, resolution: float, world: ObstacleSet) -> SearchGrid:
    """The :class:`SearchGrid` of the free nodes ``free ([D,] H, W)``: undirected edges between
    free neighbours (one direction stored), weighted by their length, built row by row straight
    into CSR form (a COO -> CSR conversion would dominate the build)."""
    gshape, d = free.shape, free.ndim
    N = int(np.prod(gshape))
    itype = np.int32  # N <= MAX_NODES_*
    index = np.arange(N, dtype=itype).reshape(gshape)
    offsets = _half_offsets(d)
    nbr = np.full((N, len(offsets)), -1, dtype=itype)
    for k, off in enumerate(offsets):
        src = tuple(slice(max(0, -o), m - max(0, o)) for o, m in zip(off, gshape))
        dst = tuple(slice(max(0, o), m - max(0, -o)) for o, m in zip(off, gshape))
        mask = free[src] & free[dst]
        nbr[index[src][mask], k] = index[dst][mask]
    del index
    valid = nbr >= 0
    lengths = resolution * np.sqrt([sum(o * o for o in off) for off in offsets])
    indptr = np.zeros(N + 1, dtype=itype)
    np.cumsum(valid.sum(axis=1), out=indptr[1:])
    return SearchGrid(key, free, indptr, nbr[valid], np.broadcast_to(lengths, nbr.shape)[valid], world)
