"""torch_mppi: waypoint-space MPPI planning with min-jerk splines, batched in torch.

Pure tensor code: it imports nothing else of this project (the simulator, the risk models and
the training code build on it, never the other way round). It changes no process-wide
setting on its own: :func:`tune_allocator` is an explicit opt-in for programs that plan a lot.
Its names load on first use (:mod:`torch_mppi.lazy`): importing the package costs no torch.
"""

from ._version import __version__
from .lazy import lazy_exports

_EXPORTS = {
    "tune_allocator": ".allocator",
    "ConstantRisk": ".costs",
    "DerivedBound": ".estimator",
    "PlanInputs": ".estimator",
    "RiskEstimator": ".estimator",
    "FieldOptions": ".fields",
    "MPPIPlanner": ".planner",
    "PlannerConfig": ".planner",
    "PlanResult": ".planner",
    "TrajectoryBatch": ".trajectory",
    "evaluate": ".trajectory",
    "min_jerk_coefficients": ".trajectory",
    "Box": ".world",
    "Cylinder": ".world",
    "Sphere": ".world",
    "World": ".world",
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)

__all__ = [
    "__version__",
    "Box",
    "ConstantRisk",
    "Cylinder",
    "DerivedBound",
    "FieldOptions",
    "MPPIPlanner",
    "PlanInputs",
    "PlanResult",
    "PlannerConfig",
    "RiskEstimator",
    "Sphere",
    "TrajectoryBatch",
    "World",
    "evaluate",
    "min_jerk_coefficients",
    "tune_allocator",
]
