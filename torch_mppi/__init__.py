"""torch_mppi: waypoint-space MPPI planning with min-jerk splines, batched in torch.

Pure tensor code: it imports nothing else of this project (the simulator, the risk models and
the training code build on it, never the other way round). It changes no process-wide
setting on its own: :func:`tune_allocator` is an explicit opt-in for programs that plan a lot.
"""

from ._version import __version__
from .allocator import tune_allocator
from .costs import ConstantRisk
from .estimator import DerivedBound, PlanInputs, RiskEstimator
from .fields import FieldOptions
from .planner import MPPIPlanner, PlannerConfig, PlanResult
from .trajectory import TrajectoryBatch, evaluate, min_jerk_coefficients
from .world import Box, Cylinder, Sphere, World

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
