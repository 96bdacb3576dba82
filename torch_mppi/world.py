"""The planner's world: obstacles in a flight volume, with every way to ask "how far is this
point from anything", and the cache of its geodesic cost-to-go fields.

:class:`World` composes parts that each live in their own module:

* :mod:`torch_mppi.primitives` -- the obstacle primitives :class:`Box`, :class:`Cylinder`,
  :class:`Sphere` and :func:`spans_height`;
* :mod:`torch_mppi.distance` -- :meth:`World.signed_distance`: exact, analytic, batched torch
  (any dtype); negative inside an obstacle or outside the flight volume (``World`` is an
  :class:`~torch_mppi.distance.ObstacleSet`);
* :mod:`torch_mppi.esdf` -- :attr:`World.esdf`: a precomputed Euclidean signed distance field
  on a regular grid, looked up by trilinear interpolation in one ``grid_sample`` call: the
  planner's hot path. Its error is at most ``sqrt(3)/2 * resolution`` (the exact field is
  1-Lipschitz);
* :mod:`torch_mppi.collision` -- :meth:`World.distance` / :meth:`World.collides`: python-fcl,
  independent of the above, for verification and for the simulator;
* :mod:`torch_mppi.geodesic` -- :meth:`World.cost_to_go`: the geodesic distance to a goal,
  cached here per goal, :class:`~torch_mppi.fields.FieldOptions` and dtype.

The flight volume ``bounds`` counts as an obstacle: its complement is solid.

**Memory is bounded.** Every coordinate is at most :data:`MAX_COORD` in magnitude and a world
holds at most :data:`MAX_OBSTACLES` obstacles (else ``ValueError`` at construction). The ESDF is
built tile by tile against the obstacles that can matter for the tile only, in obstacle batches
of at most :data:`PAIR_BUDGET` point-obstacle pairs (~64 MB of temporaries); its grids are capped
at :data:`ESDF_MAX_NODES_2D` / :data:`ESDF_MAX_NODES_3D` nodes (see :class:`ESDF`).
:meth:`World.signed_distance` and :meth:`World.nearest_obstacle` are chunked the same way. At most
:attr:`World.COST_TO_GO_CACHE` cost-to-go fields are kept per options, for at most
:attr:`World.COST_TO_GO_OPTIONS` options.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import torch

from . import validate
from .collision import FclChecker
from .distance import MAX_OBSTACLES, PAIR_BUDGET, ObstacleSet
from .esdf import ESDF, ESDF_COARSEN_3D, ESDF_MAX_NODES_2D, ESDF_MAX_NODES_3D, ESDF_TILE_NODES
from .fields import FieldOptions
from .geodesic import CostToGo, goal_key
from .grid import grid_values
from .primitives import MAX_COORD, SPAN_TOL, Box, Cylinder, Obstacle, Sphere, positive_number, spans_height

__all__ = [
    "Box",
    "Cylinder",
    "Sphere",
    "Obstacle",
    "World",
    "ESDF",
    "FieldOptions",
    "spans_height",
    "grid_values",
    "SPAN_TOL",
    "MAX_COORD",
    "MAX_OBSTACLES",
    "PAIR_BUDGET",
    "ESDF_MAX_NODES_2D",
    "ESDF_MAX_NODES_3D",
    "ESDF_COARSEN_3D",
    "ESDF_TILE_NODES",
]


class World(ObstacleSet):
    """Static obstacles inside a box-shaped flight volume.

    Args:
        obstacles: boxes, vertical cylinders and spheres.
        bounds: ``((xmin, ymin, zmin), (xmax, ymax, zmax))`` of the flight volume [m]; leaving it
            counts as a collision.
        esdf_resolution: grid spacing of the ESDF [m] (default 0.02 m: worst-case interpolation
            error 1.7 cm, typically a few mm).
        esdf_margin: how far the grid extends beyond the flight volume [m].
        settings_source: where the grid settings of this world are set (``"the [world] table
            of course.toml"``, say): the errors of the ESDF and of the cost-to-go grids for a
            volume too large at their resolution say to set it there.

    Coordinates and sizes are limited to :data:`MAX_COORD` in magnitude and the obstacle count
    to :data:`MAX_OBSTACLES` (``ValueError`` naming the value otherwise); the ESDF refuses a
    volume whose grid would exceed its node caps (see :class:`ESDF`) when it is first built.
    The exact torch distances (``signed_distance``, ``obstacle_distances``, ``bounds_distance``,
    ``nearest_obstacle``) are inherited from :class:`~torch_mppi.distance.ObstacleSet`.
    """

    #: cost-to-go fields kept per :class:`FieldOptions` (least recently used dropped first)
    COST_TO_GO_CACHE = 16
    #: :class:`FieldOptions` whose fields are kept (least recently used dropped first)
    COST_TO_GO_OPTIONS = 4

    def __init__(
        self,
        obstacles: Iterable[Obstacle],
        bounds,
        esdf_resolution: float = 0.02,
        esdf_margin: float = 0.1,
        settings_source: str | None = None,
    ):
        super().__init__(obstacles, bounds)
        self.esdf_resolution = positive_number(esdf_resolution, "esdf_resolution")
        self.esdf_margin = validate.number(esdf_margin, "esdf_margin", nonneg=True, max=MAX_COORD)
        if settings_source is not None and not isinstance(settings_source, str):
            validate.fail("settings_source", "a string or None", settings_source)
        self.settings_source = settings_source
        self._esdf: ESDF | None = None
        self._fcl = FclChecker(self.obstacles, self.bounds)
        # cost_to_go() cache: options -> goal -> dtype (None: as built) -> field, most recently used last
        self._cost_to_go: dict = {}
        # options -> the SearchGrid their fields share (dropped with the options; not pickled)
        self._search_grids: dict = {}

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_search_grids"] = {}  # tens of MB each, rebuilt on the next goal
        return state

    # ---------------------------------------------------------------- ESDF (hot path)
    @property
    def esdf(self) -> ESDF:
        """The precomputed ESDF (built on first use, then cached)."""
        if self._esdf is None:
            self._esdf = ESDF(self, self.esdf_resolution, self.esdf_margin)
        return self._esdf

    # ---------------------------------------------------------------- python-fcl
    def collides(self, points, radius: float = 0.0, swept: bool = False) -> np.ndarray:
        """Exact collision check through python-fcl of spheres of ``radius`` at ``points (M, 3)``
        (or, ``swept``, of the capsules along the polyline): :meth:`FclChecker.collides
        <torch_mppi.collision.FclChecker.collides>`."""
        return self._fcl.collides(points, radius, swept)

    def collides_segments(self, starts, ends, radius: float = 0.0) -> np.ndarray:
        """Exact check of the capsules swept by a sphere of ``radius`` from ``starts (M, 3)`` to
        ``ends (M, 3)``: True where one touches an obstacle or leaves the flight volume."""
        return self._fcl.collides_segments(starts, ends, radius)

    def distance(self, points, radius: float = 0.0) -> np.ndarray:
        """Signed distance through python-fcl (GJK/EPA) from spheres at ``points (M, 3)`` to the
        nearest obstacle, combined with the exact distance to the flight-volume boundary."""
        return self._fcl.distance(points, radius)

    # ---------------------------------------------------------------- geodesic cost-to-go
    def cost_to_go(
        self,
        goal,
        options: FieldOptions | None = None,
        *,
        dtype: torch.dtype | None = None,
        resolution: float | None = None,
        margin: float | None = None,
        radius: float | None = None,
    ) -> CostToGo:
        """Geodesic distance to ``goal (3,)`` through the free space inflated by ``radius +
        margin`` [m], on a grid of ``resolution`` [m]: a :class:`torch_mppi.geodesic.CostToGo`
        (2-D if every obstacle spans the flight height, else 3-D).

        Args:
            goal: ``(3,)`` sequence or tensor.
            options: the field's :class:`FieldOptions` (default ``FieldOptions()``).
            dtype: ``None``: the field as built (float32 lookup table, exact certified checks).
                A floating torch dtype: that field converted with ``.to(dtype=dtype)``, with
                :meth:`~torch_mppi.geodesic.CostToGo.use_esdf` of :attr:`esdf` applied (the
                planner's field: same values and verdicts, faster route certification).
            resolution, margin, radius: the legacy way to give ``options`` (not together with it).

        The one cache of these fields: keyed by ``(goal, options, dtype)``, the same object for
        the same key. At most :attr:`COST_TO_GO_CACHE` goals are kept per options (dropping a
        goal drops its converted fields too) and at most :attr:`COST_TO_GO_OPTIONS` options,
        least recently used dropped first. The free nodes and their edges are built once per
        options and kept for its goals' fields (:class:`~torch_mppi.geodesic.SearchGrid`; not pickled).

        Raises:
            ValueError: a bad argument (naming it), both ``options`` and a legacy keyword, or a
                goal inside an inflated obstacle (naming the goal).
        """
        goal = goal_key(goal)
        options = FieldOptions.of(options, resolution=resolution, margin=margin, radius=radius)
        if dtype is not None and not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            validate.fail("dtype", "None or a floating-point torch.dtype", dtype)
        fields = self._cost_to_go.get(options, {})
        variants = fields.pop(goal, None)
        if variants is None:
            # the free nodes and their edges are the same for every goal: built once per options

            def keep(grid):
                self._search_grids[options] = grid

            field = CostToGo(
                self,
                goal,
                options.resolution,
                options.margin,
                options.radius,
                grid=self._search_grids.get(options),
                on_grid=keep,
            )
            variants = {None: field}
        fields[goal] = variants
        while len(fields) > self.COST_TO_GO_CACHE:
            fields.pop(next(iter(fields)))
        self._cost_to_go.pop(options, None)
        self._cost_to_go[options] = fields
        while len(self._cost_to_go) > self.COST_TO_GO_OPTIONS:
            dropped = next(iter(self._cost_to_go))
            del self._cost_to_go[dropped]
            self._search_grids.pop(dropped, None)
        field = variants.get(dtype)
        if field is None:
            field = variants[None].to(dtype=dtype)
            field.use_esdf(self.esdf)  # routes certified mostly by ESDF lookups (same verdicts)
            variants[dtype] = field
        return field

    def __repr__(self) -> str:
        return f"World({len(self.obstacles)} obstacles, bounds={self.bounds})"
