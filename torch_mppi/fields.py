"""Options of the geodesic cost-to-go field: the one place its defaults live.

:class:`FieldOptions` is frozen and hashable, so it is the key of the one cache of cost-to-go
fields (:meth:`torch_mppi.world.World.cost_to_go`).
"""

from __future__ import annotations

from dataclasses import dataclass

from . import validate

__all__ = ["FieldOptions"]


@dataclass(frozen=True)
class FieldOptions:
    """Grid and inflation of a cost-to-go field (:class:`torch_mppi.geodesic.CostToGo`).

    Attributes:
        resolution: grid spacing [m] (``> 0``).
        margin: extra clearance [m] beyond ``radius`` (``>= 0``).
        radius: the vehicle's collision-sphere radius [m] (``>= 0``); the free space is the
            world inflated by ``radius + margin``.

    Values are validated and stored as ``float`` (ValueError naming the field and the value).
    """

    resolution: float = 0.05
    margin: float = 0.02
    radius: float = 0.06

    def __post_init__(self):
        object.__setattr__(
            self, "resolution", validate.number(self.resolution, "FieldOptions.resolution", positive=True)
        )
        object.__setattr__(self, "margin", validate.number(self.margin, "FieldOptions.margin", nonneg=True))
        object.__setattr__(self, "radius", validate.number(self.radius, "FieldOptions.radius", nonneg=True))

    @classmethod
    def of(cls, options=None, *, resolution=None, margin=None, radius=None, name: str = "options") -> FieldOptions:
        """``options`` as given, or the options of the legacy keywords (``resolution``,
        ``margin``, ``radius`` [m]: those not None, the defaults for the rest); ValueError naming
        ``name`` for anything else, or for both at once."""
        given = {k: v for k, v in dict(resolution=resolution, margin=margin, radius=radius).items() if v is not None}
        if options is None:
            return cls(**given)
        if not isinstance(options, cls):
            validate.fail(name, "a FieldOptions or None", options)
        if given:
            names = ", ".join(f"{k}={v!r}" for k, v in given.items())
            raise ValueError(f"give either {name} or {', '.join(given)}, not both: got {name}={options!r} and {names}")
        return options
