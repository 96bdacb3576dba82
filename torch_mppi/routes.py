"""Route extraction and route certification of a cost-to-go field.

:class:`CertifiedRoutes` is the half of :class:`torch_mppi.geodesic.CostToGo` that reads routes
out of the Dijkstra predecessor tree and certifies their segments collision-free (the
**Routes** section of :mod:`torch_mppi.geodesic` states the guarantee). It works on the grid the
other half built and reads these attributes of it: ``goal``, ``resolution``, ``dims``, ``shape``,
``lo``, ``_gshape``, ``_zmid``, ``_rho`` (``radius + margin``), ``_hmax`` (the certified chord
length), ``_values``, ``_reach``, ``_near``, ``_pred``, ``_world`` (the exact
:class:`~torch_mppi.distance.ObstacleSet`), ``_esdf`` (see :meth:`CertifiedRoutes.use_esdf`) and
the grid geometry ``_node_space``, ``_coords`` and ``_cell_corners``.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from . import validate

__all__ = ["CertifiedRoutes"]

_WINDOW = 128  # route shortcut: candidates tested per vertex (6.4 m of grid path at 5 cm)


class CertifiedRoutes:
    """Certified clearance checks, reachability and routes of a cost-to-go grid (module
    docstring); a base of :class:`torch_mppi.geodesic.CostToGo`."""

    # ------------------------------------------------------------------ certified checks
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
        # a goal exactly on a grid node is in the chain and appended again: one point, not two
        pts = pts[np.r_[True, (np.diff(pts, axis=0) != 0).any(axis=1)]]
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


def _resample(r: np.ndarray, step: float) -> np.ndarray:
    """The polyline ``r (M, 3)`` resampled at arc-length spacing ``step`` (end point kept)."""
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
