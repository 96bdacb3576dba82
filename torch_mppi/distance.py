"""Exact, batched signed distance to a set of obstacles inside a box-shaped flight volume.

:class:`ObstacleSet` packs the obstacles per kind into float64 tensors and evaluates the analytic
kernels of :mod:`torch_mppi.primitives` on any dtype. The flight volume ``bounds`` counts as an
obstacle: its complement is solid. It is the exact answer that :class:`~torch_mppi.world.World`
(which is an ``ObstacleSet``), the ESDF builder and the cost-to-go build on.

**Memory is bounded.** A set holds at most :data:`MAX_OBSTACLES` obstacles (else ``ValueError``
at construction); :meth:`ObstacleSet.signed_distance` and :meth:`ObstacleSet.nearest_obstacle`
evaluate at most :data:`PAIR_BUDGET` point-obstacle pairs at once (~64 MB of temporaries), and
:meth:`ObstacleSet._running_min` culls the obstacles that cannot matter for a box of points.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
import torch
from torch import Tensor

from .primitives import DISTANCE_KERNELS, Box, Cylinder, Obstacle, Sphere, box_sdf, coord3

__all__ = ["ObstacleSet", "MAX_OBSTACLES", "PAIR_BUDGET"]

#: most obstacles in one :class:`World` (the exact torch / python-fcl paths scale with the count)
MAX_OBSTACLES = 100_000
#: most point-obstacle pairs evaluated at once (float64, ~256 B of temporaries each: ~64 MB)
PAIR_BUDGET = 1 << 18


class ObstacleSet:
    """Static obstacles inside a box-shaped flight volume, with exact batched signed distances.

    Args:
        obstacles: boxes, vertical cylinders and spheres.
        bounds: ``((xmin, ymin, zmin), (xmax, ymax, zmax))`` of the flight volume [m]; leaving it
            counts as a collision.

    Coordinates and sizes are limited to :data:`~torch_mppi.primitives.MAX_COORD` in magnitude
    and the obstacle count to :data:`MAX_OBSTACLES` (``ValueError`` naming the value otherwise).
    """

    def __init__(self, obstacles: Iterable[Obstacle], bounds):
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
        lo, hi = coord3(lo, "bounds[0]"), coord3(hi, "bounds[1]")
        if not all(h > l for l, h in zip(lo, hi)):
            raise ValueError(f"bounds must satisfy min < max on every axis, got min={lo}, max={hi}")
        self.bounds = (lo, hi)
        self.names = tuple(o.name or f"{o.kind}{i}" for i, o in enumerate(self.obstacles))
        self._pack()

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
        # per kind, the packed parameters as contiguous (n_kind,) columns (the kernels' arguments)
        cols = lambda *ts: tuple(c.contiguous() for t in ts for c in t.unbind(1))  # noqa: E731  (ts: (n, m) each)
        self._params = (
            cols(self._box_c, self._box_cs, self._box_h),
            cols(self._cyl_c, self._cyl_rh),
            cols(self._sph_c, self._sph_r.unsqueeze(1)),
        )
        self._columns: dict = {}  # (dtype, device) -> the packed parameters, one column each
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
        for k, kernel in enumerate(DISTANCE_KERNELS):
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

    def _columns_for(self, dtype, device) -> tuple:
        """:attr:`_params` in ``dtype`` on ``device`` (converted once, not per call)."""
        key = (dtype, device)
        if key not in self._columns:
            self._columns[key] = tuple(tuple(c.to(device=device, dtype=dtype) for c in k) for k in self._params)
        return self._columns[key]

    def _nearest_distance(self, p: Tensor) -> Tensor:
        """``obstacle_distances(p).amin(-1)`` for ``p (M, 3)`` and at least one obstacle, without
        the per-obstacle columns (their reordering and concatenation cost more than the kernels)."""
        q, best = p.unsqueeze(-2), None
        for kernel, params in zip(DISTANCE_KERNELS, self._columns_for(p.dtype, p.device)):
            if len(params[0]):
                m = kernel(q, *params).amin(dim=-1)
                best = m if best is None else torch.minimum(best, m)
        return best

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
            kernel(q, *params) for kernel, params in zip(DISTANCE_KERNELS, self._columns_for(dt, dev)) if len(params[0])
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
        return -box_sdf(
            p - self._bounds_c.to(device=p.device, dtype=p.dtype), self._bounds_h.to(device=p.device, dtype=p.dtype)
        )

    def signed_distance(self, points, radius: float = 0.0) -> Tensor:
        """Exact signed distance of spheres of ``radius`` centred at ``points (..., 3)`` to the
        nearest obstacle or flight-volume boundary; negative when they overlap. Shape ``(...)``."""
        d = self.bounds_distance(points)
        n = len(self.obstacles)
        if n and d.numel() * n <= PAIR_BUDGET:
            d = torch.minimum(d, self._nearest_distance(self._flat(points)).reshape(d.shape))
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
