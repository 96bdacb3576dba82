"""Exact collision and distance checks through python-fcl, independent of the torch distances:
for verification and for the simulator.

:class:`FclChecker` holds the obstacles as python-fcl collision objects in one broad-phase
manager (built on first use; not pickled, rebuilt after unpickling). The flight volume counts as
an obstacle: a sphere or capsule that leaves it collides.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from .primitives import Box, Cylinder, Obstacle, box_sdf

__all__ = ["FclChecker"]


class FclChecker:
    """python-fcl checks against ``obstacles`` inside the flight volume ``bounds``
    (``((xmin, ymin, zmin), (xmax, ymax, zmax))``, already validated)."""

    def __init__(self, obstacles: tuple[Obstacle, ...], bounds):
        self.obstacles, self.bounds = tuple(obstacles), bounds
        self._fcl = None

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
        d_bounds = -box_sdf(torch.as_tensor(p - (lo + hi) / 2), torch.as_tensor((hi - lo) / 2)).numpy() - radius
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

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_fcl"] = None  # python-fcl objects do not pickle; rebuilt on first use
        return state


def _rot_z_to(u: np.ndarray) -> np.ndarray:
    """Rotation matrix taking the z axis onto unit vector ``u``."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, u)
    c = float(np.dot(z, u))
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)
