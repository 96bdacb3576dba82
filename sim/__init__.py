"""MuJoCo quadrotor simulator: vehicles, Lee SE(3) controller, odometry noise, batched flight.

Modules: :mod:`sim.vehicle` (parameters, MJCF), :mod:`sim.controller` (Lee controller, mixing),
:mod:`sim.sensors` (odometry noise), :mod:`sim.fly` (``QuadrotorBatch``, ``fly``: ``sim.fly`` is
that module, ``sim.fly.fly`` the function). Names load on first use (:mod:`torch_mppi.lazy`).
``symmetric_hausdorff`` is re-exported from :mod:`risk_models.hausdorff` (its one home).
Parameters live in ``sim/params/*.toml``.
"""

from torch_mppi.lazy import lazy_exports

_EXPORTS = {
    "LeeGains": ".controller",
    "load_gains": ".controller",
    "CollisionEvent": ".fly",
    "FlightResult": ".fly",
    "QuadrotorBatch": ".fly",
    "Recording": ".fly",
    "ReferenceState": ".fly",
    "VehicleState": ".fly",
    "symmetric_hausdorff": ".fly",
    "OdometryNoise": ".sensors",
    "VehicleParams": ".vehicle",
    "load_vehicle": ".vehicle",
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)

__all__ = [
    "VehicleParams",
    "load_vehicle",
    "LeeGains",
    "load_gains",
    "OdometryNoise",
    "QuadrotorBatch",
    "VehicleState",
    "ReferenceState",
    "CollisionEvent",
    "Recording",
    "FlightResult",
    "symmetric_hausdorff",
]
