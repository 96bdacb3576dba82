"""MuJoCo quadrotor simulator: vehicles, Lee SE(3) controller, odometry noise, batched flight.

Modules: :mod:`sim.vehicle` (parameters, MJCF), :mod:`sim.controller` (Lee controller, mixing),
:mod:`sim.sensors` (odometry noise), :mod:`sim.fly` (``QuadrotorBatch``, ``fly``).
``symmetric_hausdorff`` is re-exported from :mod:`risk_models.hausdorff` (its one home).
Parameters live in ``sim/params/*.toml``.
"""

from .controller import LeeGains, load_gains
from .fly import (
    CollisionEvent,
    FlightResult,
    QuadrotorBatch,
    Recording,
    ReferenceState,
    VehicleState,
    fly,
    symmetric_hausdorff,
)
from .sensors import OdometryNoise
from .vehicle import VehicleParams, load_vehicle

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
    "fly",
    "symmetric_hausdorff",
]
