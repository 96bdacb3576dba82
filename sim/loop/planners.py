"""The planners of the experiments by name: the registry, the presets, the checkpoints.

Planners (:data:`PLANNERS`):

* ``risk`` -- the shipped MLP risk checkpoint in the cost (the paper's full approach, with our
  learned, calibrated bound);
* ``no-risk`` -- the same planner with ``w_rho = 0`` (the paper's baseline);
* ``vmax-linear`` -- the paper's own risk model: a 95th-percentile line in ``v_max``;
* ``inflate`` -- risk-agnostic, obstacles inflated by a constant margin equal to the tracking
  error bound at top speed (the conservative baseline);
* ``risk-rescaled`` -- the simplest fix of v0.3's bound: the v0.3 MLP (paper label) times one
  constant factor chosen on closed-loop ``dev`` data for the same coverage
  (``checkpoints/crazyflie2_mlp_rescaled``, :meth:`risk_models.Calibrated.fit_scale`), the
  baseline the retrained closed-loop MLP must beat;
* ``speed-tube`` -- the simple time-varying bound: ``d_hat(t) = a + b |v(t)| + c |a(t)|`` fitted
  and calibrated on the same data, score and level as the MLP's tube
  (``checkpoints/crazyflie2_speed_tube``, :class:`risk_models.tube.SpeedTube`).

The ``risk`` checkpoint may hold a scalar MLP (kind ``mlp``) or the learned tube (``mlp_tube``,
the shipped one since issue 28); v0.3 and issue 19's scalar MLPs are ``crazyflie2_mlp_paper`` and
``crazyflie2_mlp_scalar_issue19``.

:func:`make_planner` builds one of them from a :class:`PlannerConfig` taken as given: the
vehicle's facts (radius, thrust limit) are put in by whoever knows the vehicle, once, with
:meth:`PlannerConfig.for_vehicle` (:class:`sim.experiments.spec.RunSpec` does it for a run).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import torch

from torch_mppi import validate
from torch_mppi.planner import THRUST_AUTHORITY, MPPIPlanner, PlannerConfig
from torch_mppi.trajectory import TrajectoryBatch

from ..courses import Course
from ..vehicle import load_vehicle

__all__ = [
    "PLANNERS",
    "DEFAULT_CHECKPOINTS",
    "THRUST_AUTHORITY",
    "PLANNER_PRESETS",
    "DEFAULT_PRESET",
    "planner_preset",
    "planner_names",
    "checkpoints_with_defaults",
    "make_planner",
    "vehicle_planner_config",
    "top_speed_bound",
]

PLANNERS = ("risk", "no-risk", "vmax-linear", "inflate", "risk-rescaled", "speed-tube")
_ROOT = Path(__file__).resolve().parents[2]
#: the shipped risk checkpoints by kind: ``mlp`` (for ``risk``), ``vmax_linear`` (``vmax-linear``, ``inflate``)
DEFAULT_CHECKPOINTS = {
    "mlp": _ROOT / "checkpoints" / "crazyflie2_mlp",
    "vmax_linear": _ROOT / "checkpoints" / "crazyflie2_vmax_linear",
    "mlp_rescaled": _ROOT / "checkpoints" / "crazyflie2_mlp_rescaled",
    "speed_tube": _ROOT / "checkpoints" / "crazyflie2_speed_tube",
}

#: the planner presets by name (``--planner-config``); the closed-loop tools default to ``fast``
#: (the time-to-quality preset of ``benchmarks/planner_quality.py``)
PLANNER_PRESETS = {
    "fast": PlannerConfig.fast,
    "default": PlannerConfig,
    "paper": PlannerConfig.paper,
    "fast-anytime": PlannerConfig.fast_anytime,  # issue 22's closed-loop candidate (not the default)
}
DEFAULT_PRESET = "fast"


def planner_preset(name: str) -> PlannerConfig:
    """The :class:`PlannerConfig` of a preset name (:data:`PLANNER_PRESETS`)."""
    return PLANNER_PRESETS[validate.one_of(name, "planner config", tuple(PLANNER_PRESETS))]()


def planner_names(planners: Sequence[str] | str) -> list[str]:
    """``planners`` (names, or one comma-separated string) as a list without repeats, in order;
    ``ValueError`` for a name not in :data:`PLANNERS` (``unknown planner 'x'; choose from
    risk,no-risk,...``) or for no name at all."""
    if isinstance(planners, str):
        planners = [p.strip() for p in planners.split(",") if p.strip()]
    names = list(dict.fromkeys(planners))
    for n in names:
        if n not in PLANNERS:
            raise ValueError(f"unknown planner {n!r}; choose from {','.join(PLANNERS)}")
    if not names:
        raise ValueError("planners must name at least one planner")
    return names


def checkpoints_with_defaults(checkpoints: dict | None) -> dict:
    """``checkpoints`` (kind -> path) over :data:`DEFAULT_CHECKPOINTS`: the given kinds replace
    the shipped ones, the others stay."""
    return {**DEFAULT_CHECKPOINTS, **(checkpoints or {})}


def vehicle_planner_config(config: PlannerConfig, vehicle="crazyflie2") -> PlannerConfig:
    """``config.for_vehicle(load_vehicle(vehicle))``: an alias kept for older callers (use
    :meth:`PlannerConfig.for_vehicle` with a :class:`sim.vehicle.VehicleParams`)."""
    return config.for_vehicle(load_vehicle(vehicle))


def top_speed_bound(estimator, config: PlannerConfig) -> float:
    """The estimator's bound [m] for a straight, level flight at the planner's speed limit
    ``config.v_max`` (constant velocity over the whole horizon): the margin of ``inflate``."""
    K = config.K
    t = torch.linspace(0.0, config.horizon, K)
    v = torch.tensor([config.v_max, 0.0, 0.0])
    pos = (t[:, None] * v)[None]
    vel = v.expand(1, K, 3).clone()
    zeros = torch.zeros(1, K, 3)
    with torch.inference_mode():
        return float(estimator(TrajectoryBatch(pos=pos, vel=vel, acc=zeros, jerk=zeros, t=t))[0])


#: the CLI flag that gives each checkpoint kind (named in the kind-mismatch error)
CHECKPOINT_FLAGS = {
    "mlp": "--checkpoint-mlp",
    "vmax_linear": "--checkpoint-linear",
    "mlp_rescaled": "--checkpoint-rescaled",
    "speed_tube": "--checkpoint-speed-tube",
}


#: the model kinds each checkpoint kind may hold (``mlp``: a scalar MLP or the learned tube;
#: ``mlp_rescaled``: an MLP with a scale)
_MODEL_KIND = {"mlp": ("mlp", "mlp_tube"), "mlp_rescaled": ("mlp",)}


def _load_checkpoint(kind: str, checkpoints: dict):
    """The checkpoint of ``kind`` in ``checkpoints``; ``ValueError`` naming the file when it
    holds another kind of model (a v_max-linear checkpoint given for the MLP, or the reverse)."""
    import risk_models  # sim -> risk_models is an allowed dependency

    path = Path(checkpoints[kind])
    model = risk_models.load(path)
    got = model.kind
    want = _MODEL_KIND.get(kind, (kind,))
    if got not in want:
        raise ValueError(
            f"{CHECKPOINT_FLAGS.get(kind, kind)} {str(path)!r}: a {got} checkpoint, expected a {' or '.join(want)} one"
        )
    return model


def make_planner(
    name: str,
    course: Course,
    config: PlannerConfig | None = None,
    checkpoints: dict | None = None,
    *,
    vehicle=None,
) -> MPPIPlanner:
    """Build planner ``name`` (one of :data:`PLANNERS`) for ``course`` with ``config`` exactly as
    given (its weights, and its ``vehicle_radius`` and ``thrust_max``), or, with ``vehicle`` (a
    name, path or :class:`~sim.vehicle.VehicleParams`), ``config.for_vehicle(vehicle)``: one
    explicit place where the vehicle's facts enter. ``config=None``: ``PlannerConfig()`` for
    ``vehicle`` (default: the default vehicle): the geodesic goal distance, warm-start
    candidates, the graded obstacle term, recovery and the stop-clearance rule
    (:meth:`PlannerConfig.paper` is the paper's planner). ``checkpoints``: kind -> path over
    :data:`DEFAULT_CHECKPOINTS`. ``no-risk`` and ``inflate`` set ``w_risk = 0``; ``inflate``
    sets ``obstacle_margin`` to :func:`top_speed_bound` of the ``vmax_linear`` checkpoint. A
    course that sets ``[world] geodesic_resolution`` (``course.geodesic_resolution``) has its
    cost-to-go grids at that spacing."""
    validate.one_of(name, "planner", PLANNERS)
    if config is None:
        config = PlannerConfig().for_vehicle(load_vehicle() if vehicle is None else load_vehicle(vehicle))
    elif not isinstance(config, PlannerConfig):
        validate.fail("config", "a PlannerConfig or None", type(config).__name__)
    elif vehicle is not None:
        config = config.for_vehicle(load_vehicle(vehicle))
    if getattr(course, "geodesic_resolution", None) is not None:  # the course file's [world] setting
        config = replace(config, geodesic_resolution=course.geodesic_resolution)
    checkpoints = checkpoints_with_defaults(checkpoints)
    if name == "no-risk":
        return MPPIPlanner(course.world, replace(config, w_risk=0.0))
    if name == "risk":
        return MPPIPlanner(course.world, config, risk=_load_checkpoint("mlp", checkpoints))
    if name == "risk-rescaled":
        return MPPIPlanner(course.world, config, risk=_load_checkpoint("mlp_rescaled", checkpoints))
    if name == "speed-tube":
        return MPPIPlanner(course.world, config, risk=_load_checkpoint("speed_tube", checkpoints))
    linear = _load_checkpoint("vmax_linear", checkpoints)
    if name == "vmax-linear":
        return MPPIPlanner(course.world, config, risk=linear)
    margin = top_speed_bound(linear, config)
    return MPPIPlanner(course.world, replace(config, w_risk=0.0, obstacle_margin=margin))
