"""Obstacle primitives (boxes, vertical cylinders, spheres), their exact signed-distance kernels
and :func:`spans_height`, the one test of "does this obstacle fill the flight height".

Every coordinate and size is at most :data:`MAX_COORD` in magnitude (``ValueError`` naming the
field otherwise).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Union

import torch
from torch import Tensor

from . import validate

__all__ = [
    "Box",
    "Cylinder",
    "Sphere",
    "Obstacle",
    "spans_height",
    "SPAN_TOL",
    "MAX_COORD",
    "box_sdf",
    "coord3",
    "positive_number",
    "DISTANCE_KERNELS",
]

#: largest magnitude [m] of any coordinate or size (bounds, obstacles): the planner works in
#: float32, whose spacing at 1e5 m is 7.8 mm -- beyond that a cm-level field is meaningless
MAX_COORD = 1e5


def coord3(x, name: str) -> tuple[float, float, float]:
    return validate.vec3(x, name, min=-MAX_COORD, max=MAX_COORD)


def positive_number(x, name: str) -> float:
    return validate.number(x, name, positive=True, max=MAX_COORD)


@dataclass(frozen=True)
class Box:
    """Box with full side lengths ``size``, rotated by ``yaw`` [rad] about the world z axis."""

    center: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float = 0.0
    name: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "center", coord3(self.center, "Box.center"))
        size = coord3(self.size, "Box.size")
        for s in size:
            positive_number(s, "Box.size")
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
        object.__setattr__(self, "center", coord3(self.center, "Cylinder.center"))
        object.__setattr__(self, "radius", positive_number(self.radius, "Cylinder.radius"))
        object.__setattr__(self, "height", positive_number(self.height, "Cylinder.height"))

    kind = "cylinder"


@dataclass(frozen=True)
class Sphere:
    """Sphere of ``radius`` centred at ``center``."""

    center: tuple[float, float, float]
    radius: float
    name: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "center", coord3(self.center, "Sphere.center"))
        object.__setattr__(self, "radius", positive_number(self.radius, "Sphere.radius"))

    kind = "sphere"


Obstacle = Union[Box, Cylinder, Sphere]


def box_sdf(q: Tensor, half: Tensor) -> Tensor:
    """Signed distance of points ``q (..., 3)`` (box frame) to an axis-aligned box."""
    d = q.abs() - half
    outside = d.clamp(min=0).norm(dim=-1)
    inside = d.amax(dim=-1).clamp(max=0)
    return outside + inside


# exact signed distance of points ``q (..., 1, 3)`` to n packed obstacles of one kind: (..., n).
# The parameters are (n,) columns (distance.ObstacleSet packs them); the kernels work axis by axis
# on (..., n) arrays, with no (..., n, 3) temporaries: a few hundred points cost ~25 small ops
# (out of place: the signed distance is differentiated through, e.g. by the penetration term).
def _box_distances(q: Tensor, cx, cy, cz, co, si, hx, hy, hz) -> Tensor:
    dx, dy = q[..., 0] - cx, q[..., 1] - cy
    lx = torch.addcmul(dx * co, dy, si).abs() - hx  # |R(-yaw) (q - c)| - half, per axis
    ly = torch.addcmul(dy * co, dx, si, value=-1.0).abs() - hy
    lz = (q[..., 2] - cz).abs() - hz
    inside = torch.maximum(torch.maximum(lx, ly), lz).clamp(max=0.0)
    lx, ly, lz = lx.clamp(min=0.0), ly.clamp(min=0.0), lz.clamp(min=0.0)
    return torch.addcmul(torch.addcmul(lx * lx, ly, ly), lz, lz).sqrt() + inside


def _cylinder_distances(q: Tensor, cx, cy, cz, r, h) -> Tensor:
    dx, dy = q[..., 0] - cx, q[..., 1] - cy
    a = torch.addcmul(dx * dx, dy, dy).sqrt() - r  # radial and vertical excess
    b = (q[..., 2] - cz).abs() - h
    inside = torch.maximum(a, b).clamp(max=0.0)
    a, b = a.clamp(min=0.0), b.clamp(min=0.0)
    return torch.addcmul(a * a, b, b).sqrt() + inside


def _sphere_distances(q: Tensor, cx, cy, cz, r) -> Tensor:
    dx, dy, dz = q[..., 0] - cx, q[..., 1] - cy, q[..., 2] - cz
    return torch.addcmul(torch.addcmul(dx * dx, dy, dy), dz, dz).sqrt() - r


DISTANCE_KERNELS = (_box_distances, _cylinder_distances, _sphere_distances)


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
