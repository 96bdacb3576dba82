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

**Routes.** :meth:`CostToGo.route` follows the predecessor tree from the start's grid cell to the
goal and shortcuts it greedily (the farthest next vertex whose segment passes the check below).
A segment is accepted if points spaced at most ``h = 2 sqrt(rho^2 - radius^2)`` apart along it
(``rho = radius + margin``) all have exact clearance ``>= rho``. Since every obstacle is convex
(and the flight volume's inside is convex), a chord of length ``<= h`` between two points of
clearance ``>= rho`` keeps clearance ``>= sqrt(rho^2 - h^2/4) = radius`` everywhere, so an
accepted segment is *certified* collision-free for the vehicle sphere of ``radius``. Grid edges
(length ``resolution * sqrt(dims)``) are certified the same way when that is ``<= h`` (true for
the defaults: 0.087 m <= 0.106 m); with a coarser grid or a thinner margin the shortcut may have
to keep an uncertified grid edge. A route costs one exact signed-distance evaluation of a few
thousand points per route vertex (~10-40 ms for an 8 m forest route on one CPU thread).
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch
import torch.nn.functional as F
from scipy.ndimage import distance_transform_edt
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from torch import Tensor

from . import validate
from .world import World, grid_values, spans_height

__all__ = ["CostToGo", "BLOCKED_COST", "MAX_NODES_2D", "MAX_NODES_3D", "cost_to_go_key"]

#: slope [m/m] of the graded continuation inside inflated obstacles and unreachable free space
BLOCKED_COST = 10.0
#: largest grids built (3-D: 13 undirected edges per node; measured ~0.4 GB peak, 5 s at 1.46e6 nodes)
MAX_NODES_2D = 4_000_000
MAX_NODES_3D = 1_500_000
_CHUNK = 1 << 16  # nodes per exact signed-distance evaluation (bounds memory: chunk x obstacles)
_WINDOW = 128  # route shortcut: candidates tested per vertex (6.4 m of grid path at 5 cm)


def cost_to_go_key(goal, resolution=0.05, margin=0.02, radius=0.06) -> tuple:
    """Validated, canonical ``(goal, resolution, margin, radius)``: the cache key of
    :meth:`World.cost_to_go`."""
    if hasattr(goal, "detach"):
        goal = goal.detach().cpu().tolist()
    return (
        validate.vec3(goal, "goal"),
        validate.number(resolution, "resolution", positive=True),
        validate.number(margin, "margin", nonneg=True),
        validate.number(radius, "radius", nonneg=True),
    )


class CostToGo:
    """Geodesic distance to ``goal`` over the free space of ``world`` inflated by
    ``radius + margin`` (see the module docstring). Immutable after construction; picklable.

    Attributes: ``goal`` (3-tuple), ``resolution``, ``margin``, ``radius`` [m], ``dims`` (2 or
    3), ``shape`` (nodes per axis, x first), ``lo`` (first node), ``blocked_cost``,
    ``build_seconds``; ``grid`` is the ``(1, 1, [D,] H, W)`` table in the lookup dtype.

    Raises:
        ValueError: the goal lies inside an inflated obstacle (or outside the flight volume), or
            the grid would exceed :data:`MAX_NODES_2D` / :data:`MAX_NODES_3D` nodes.
    """

    def __init__(
        self,
        world: World,
        goal,
        resolution: float = 0.05,
        margin: float = 0.02,
        radius: float = 0.06,
        blocked_cost: float = BLOCKED_COST,
    ):
        t0 = time.perf_counter()
        if not isinstance(world, World):
            validate.fail("world", "a World", world)
        goal, resolution, margin, radius = cost_to_go_key(goal, resolution, margin, radius)
        self.goal, self.resolution, self.margin, self.radius = goal, resolution, margin, radius
        self.blocked_cost = validate.number(blocked_cost, "blocked_cost", positive=True)
        (x0, y0, z0), (x1, y1, z1) = world.bounds
        self.dims = 2 if all(spans_height(o, (z0, z1)) for o in world.obstacles) else 3
        # a bare copy: no ESDF / cost-to-go caches travel with a pickled CostToGo
        self._world = World(
            world.obstacles, world.bounds, esdf_resolution=world.esdf_resolution, esdf_margin=world.esdf_margin
        )
        self._zmid = (z0 + z1) / 2
        self._esdf = None  # see use_esdf
        self._rho = rho = radius + margin
        d = self.dims
        g = np.asarray(goal, float)
        clear = float(self._clearance(g[None])[0])
        if not clear >= rho:
            where = " at mid-height (2-D world)" if d == 2 else ""
            raise ValueError(
                f"goal {goal} lies inside an obstacle (or outside the flight volume) inflated by "
                f"radius + margin = {rho:g} m: its clearance{where} is {clear:.4g} m"
            )
        lo = np.asarray(world.bounds[0][:d], float)
        hi = np.asarray(world.bounds[1][:d], float)
        n = np.ceil((hi - lo) / resolution - 1e-9).astype(int) + 1
        N = int(np.prod(n))
        limit = MAX_NODES_2D if d == 2 else MAX_NODES_3D
        if N > limit:
            suggest = resolution * (N / limit) ** (1.0 / d)
            raise ValueError(
                f"cost-to-go grid of {' x '.join(str(int(v)) for v in n)} = {N:,} nodes at resolution "
                f"{resolution:g} m exceeds the limit of {limit:,} nodes for a {d}-D field; "
                f"use resolution >= {suggest:.3g} m"
            )
        self.lo, self.shape = lo, tuple(int(v) for v in n)
        self._gshape = gshape = tuple(reversed(self.shape))  # ([z,] y, x): grid_sample layout
        self._hmax = 2.0 * math.sqrt(max(rho * rho - radius * radius, 0.0)) * (1 - 1e-9)

        free = self._free_nodes(world).reshape(gshape)

        # graph: undirected edges between free neighbours (one direction stored), built row by
        # row straight into CSR form (a COO -> CSR conversion would dominate the build), plus the
        # goal node N joined to the free corners of its cell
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
        corners = self._cell_corners(g)
        corners = corners[free.reshape(-1)[corners]]
        indptr = np.zeros(N + 2, dtype=itype)
        np.cumsum(valid.sum(axis=1), out=indptr[1 : N + 1])
        indptr[N + 1] = indptr[N] + len(corners)
        indices = np.concatenate([nbr[valid], corners.astype(itype)])
        to_goal = np.linalg.norm(self._coords(corners) - self._node_space(g), axis=1)
        weights = np.concatenate([np.broadcast_to(lengths, nbr.shape)[valid], np.maximum(to_goal, 1e-12)])
        del nbr, valid
        graph = csr_matrix((weights, indices, indptr), shape=(N + 1, N + 1))
        del weights, indices
        dist, pred = dijkstra(graph, directed=False, indices=N, return_predecessors=True)
        del graph
        D = dist[:N]
        reach = np.isfinite(D)
        if reach.any():
            depth, near = distance_transform_edt(~reach.reshape(gshape), sampling=resolution, return_indices=True)
            near = np.ravel_multi_index(tuple(near), gshape).reshape(-1)
            values = D[near] + self.blocked_cost * depth.reshape(-1)
        else:
            near = np.full(N, -1, dtype=np.int64)
            values = self.blocked_cost * np.linalg.norm(self._coords(np.arange(N)) - self._node_space(g), axis=1)
        self._values = values.reshape(gshape)  # float64 master copy
        self._reach = reach  # (N,) flat
        self._near = near.astype(np.int32)
        self._pred = pred.astype(np.int32)
        self.n_free, self.n_reachable = int(free.sum()), int(reach.sum())

        hi_nodes = lo + (n - 1) * resolution
        self._scale_np = 2.0 / (hi_nodes - lo)
        self._offset_np = -1.0 - lo * self._scale_np
        self._set_grid(torch.float32, None)
        self.build_seconds = time.perf_counter() - t0

    # ------------------------------------------------------------------ geometry helpers
    def _free_nodes(self, world: World) -> np.ndarray:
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
        vol = World([o for o in world.obstacles if not spans_height(o, z_range)], world.bounds)
        nx, ny, nz = self.shape
        xy = np.stack(
            np.meshgrid(
                self.lo[0] + np.arange(nx) * self.resolution,
                self.lo[1] + np.arange(ny) * self.resolution,
                indexing="xy",
            ),
            -1,
        ).reshape(-1, 2)
        flat = World(span, world.bounds)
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

    def _lift(self, c: np.ndarray, z: float) -> np.ndarray:
        """Field coordinates ``(M, dims)`` -> points ``(M, 3)`` (2-D: at height ``z``)."""
        if self.dims == 3:
            return c
        return np.concatenate([c, np.full((len(c), 1), z)], axis=1)

    def _probe(self, p: np.ndarray) -> np.ndarray:
        """Points ``(M, dims or 3)`` as the 3-D points their clearance is taken at (2-D fields:
        at mid-height)."""
        return self._lift(np.asarray(p, float)[:, : self.dims], self._zmid)

    def _clearance(self, p: np.ndarray) -> np.ndarray:
        """Exact clearance (signed distance, radius 0) at points ``(M, dims or 3)``; 2-D fields
        evaluate it at mid-height."""
        return self._world.signed_distance(torch.from_numpy(np.ascontiguousarray(self._probe(p)))).numpy()

    def _clear(self, p: np.ndarray) -> np.ndarray:
        """``clearance >= radius + margin`` at points ``(M, dims or 3)``, exactly. With an ESDF
        of this world (:meth:`use_esdf`) most points are decided by one lookup of its lower
        bound; the exact distance is computed only where that bound is below the threshold."""
        if self._esdf is None:
            return self._clearance(p) >= self._rho
        q = self._probe(p)
        ok = self._esdf.lower_bound(torch.from_numpy(q)).numpy() >= self._rho
        todo = ~ok
        if todo.any():
            ok[todo] = self._clearance(q[todo]) >= self._rho
        return ok

    def use_esdf(self, esdf) -> None:
        """Let the certified segment checks (:meth:`route`, :meth:`reachable`) skip the exact
        distance where ``esdf`` -- an :class:`~torch_mppi.world.ESDF` of the same world, e.g.
        ``world.esdf`` -- already proves the clearance (``ESDF.lower_bound``): the same verdicts,
        several times faster. ``None`` switches it off. ValueError for an ESDF of another world."""
        if esdf is not None and esdf.source != (tuple(self._world.obstacles), self._world.bounds):
            validate.fail("esdf", "an ESDF of the world this cost-to-go was built on", esdf)
        self._esdf = esdf

    def _cell_corners(self, p: np.ndarray) -> np.ndarray:
        """Flat indices of the ``2**dims`` nodes of the grid cell containing ``p`` (clamped)."""
        q = (self._node_space(p) - self.lo) / self.resolution
        n = np.asarray(self.shape)
        base = np.clip(np.floor(q).astype(int), 0, n - 2)
        offs = np.array(np.meshgrid(*[[0, 1]] * self.dims, indexing="ij")).reshape(self.dims, -1).T
        ijk = base + offs  # (2**d, d), x first
        return np.ravel_multi_index(tuple(ijk[:, ::-1].T), self._gshape)

    def _segments_ok(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Certified check of segments ``a (S, dims) -> b (S, dims)`` (module docstring):
        True where points at most ``h`` apart all have clearance ``>= radius + margin``."""
        L = np.linalg.norm(b - a, axis=1)
        h = self._hmax if self._hmax > 0 else self.resolution / 4
        k = np.maximum(1, np.ceil(L / h).astype(int))
        seg = np.repeat(np.arange(len(a)), k + 1)
        start = np.concatenate([[0], np.cumsum(k + 1)[:-1]])
        t = (np.arange(len(seg)) - start[seg]) / k[seg]
        pts = a[seg] + (b - a)[seg] * t[:, None]
        ok = self._clear(pts)
        return np.logical_and.reduceat(ok, start)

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

    # ------------------------------------------------------------------ reachability and routes
    def _access(self, p: np.ndarray) -> int | None:
        """The reachable corner of ``p``'s cell joined to ``p`` by a certified segment that
        minimises ``|p - n| + D(n)``; None if there is none."""
        c = self._cell_corners(p)
        c = c[self._reach[c]]
        if not len(c):
            return None
        cn = self._coords(c)
        q = self._node_space(p)
        ok = self._segments_ok(np.broadcast_to(q, cn.shape), cn)
        if not ok.any():
            return None
        c, cn = c[ok], cn[ok]
        score = np.linalg.norm(cn - q, axis=1) + self._values.reshape(-1)[c]
        return int(c[np.argmin(score)])

    def reachable(self, point) -> bool:
        """True if ``point (3,)`` has clearance ``>= radius + margin`` and a certified segment
        joins it to a grid node connected to the goal through the inflated free space (2-D
        fields: clearance at mid-height, ``point``'s z is ignored)."""
        p = np.asarray(validate.vec3(point.detach().cpu().tolist() if hasattr(point, "detach") else point, "point"))
        return self._access(p) is not None

    def route(self, start, step: float | None = None) -> np.ndarray:
        """Shortest route ``(M, 3)`` from ``start`` to the goal (float64; first row ``start``,
        last the goal; 2-D fields: every point at the start's z).

        The grid path from Dijkstra's predecessor tree, shortcut greedily so that consecutive
        points are joined by certified collision-free segments (module docstring). ``step``:
        resample the route at this arc-length spacing (end point kept).

        A start that is not :meth:`reachable` but lies in the inflation band of an obstacle
        (its nearest connected node within ``radius + margin + resolution * sqrt(dims)``, the
        straight line to it not entering an obstacle) is joined to that node; that first leg is
        not certified. Otherwise raises ValueError.
        """
        s = np.asarray(validate.vec3(start.detach().cpu().tolist() if hasattr(start, "detach") else start, "start"))
        if step is not None:
            step = validate.number(step, "step", positive=True)
        node = self._access(s)
        if node is None:
            node = self._fallback(s)
        N = len(self._reach)
        chain = [node]
        while True:
            nxt = int(self._pred[chain[-1]])
            if nxt == N or nxt < 0:
                break
            chain.append(nxt)
        q = self._node_space(s)
        pts = np.concatenate([q[None], self._coords(np.asarray(chain)), self._node_space(np.asarray(self.goal))[None]])
        pts = self._shortcut(pts)
        out = self._lift(pts, float(s[2]))
        if step is not None:
            out = _resample(out, step)
        return out

    def _fallback(self, s: np.ndarray) -> int:
        q = (self._node_space(s) - self.lo) / self.resolution
        ijk = np.clip(np.rint(q).astype(int), 0, np.asarray(self.shape) - 1)
        nearest = int(self._near[np.ravel_multi_index(tuple(ijk[::-1]), self._gshape)])
        if nearest >= 0:
            c = self._coords(np.asarray([nearest]))[0]
            qn = self._node_space(s)
            L = float(np.linalg.norm(c - qn))
            if L <= self._rho + self.resolution * math.sqrt(self.dims):
                k = max(1, int(math.ceil(L / (self.resolution / 4))))
                line = qn + (c - qn) * np.linspace(0, 1, k + 1)[:, None]
                if (self._clearance(line) >= 0).all():
                    return nearest
        raise ValueError(
            f"start {tuple(float(v) for v in s)} is not connected to the goal {self.goal} in the free "
            f"space inflated by radius + margin = {self._rho:g} m"
        )

    def _shortcut(self, pts: np.ndarray) -> np.ndarray:
        """Greedy shortcut of a polyline ``(M, dims)``: from each kept vertex jump to the farthest
        of the next :data:`_WINDOW` vertices reachable by a certified segment (the next one if
        none is)."""
        keep, i, M = [0], 0, len(pts)
        while i < M - 1:
            j = np.arange(i + 1, min(M, i + 1 + _WINDOW))
            ok = self._segments_ok(np.broadcast_to(pts[i], (len(j), pts.shape[1])), pts[j])
            i = int(j[ok][-1]) if ok.any() else i + 1
            keep.append(i)
        return pts[keep]

    def route_point(self, start, lookahead: float) -> np.ndarray:
        """The point ``(3,)`` at arc length ``lookahead`` along :meth:`route` from ``start``,
        clamped to the route's end (the goal)."""
        lookahead = validate.number(lookahead, "lookahead", nonneg=True)
        r = self.route(start)
        seg = np.linalg.norm(np.diff(r, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        if lookahead >= cum[-1]:
            return r[-1].copy()
        k = int(np.searchsorted(cum, lookahead, side="right")) - 1
        t = (lookahead - cum[k]) / seg[k] if seg[k] > 0 else 0.0
        return r[k] + (r[k + 1] - r[k]) * t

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


def _resample(r: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(r, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if cum[-1] == 0:
        return r[:1].copy()
    s = np.arange(0.0, cum[-1], step)
    if cum[-1] - s[-1] > 1e-9 * step:
        s = np.concatenate([s, [cum[-1]]])
    else:
        s[-1] = cum[-1]
    return np.stack([np.interp(s, cum, r[:, i]) for i in range(3)], axis=1)
