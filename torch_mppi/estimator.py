"""The risk-estimator contract: everything the planner asks of a bound on the tracking error.

A bound estimator subclasses :class:`RiskEstimator` and implements ``__call__``; every other
member has a default, so the planner reads each one directly (no ``getattr`` / ``hasattr``):

* ``__call__(batch, inputs=None) -> Tensor`` -- ``d_hat`` [m] of a
  :class:`~torch_mppi.trajectory.TrajectoryBatch`: one bound per trajectory,
  ``batch.pos.shape[:-2]``, or for a tube (``tube = True``) one per sample time,
  ``batch.pos.shape[:-1]``. A scalar bound is the constant tube.
* ``tube`` -- whether the bound varies along the horizon (default False).
* ``takes_plan_inputs`` -- whether ``__call__`` reads the plan-time ``inputs``
  (:class:`PlanInputs`; default False: it is then called as ``estimator(batch)``).
* ``fused(context)`` -- the same function folded for one plan, on the planner's time-major
  :class:`~torch_mppi.samples.Samples`: ``(N,)``, or ``(K, N)`` for a tube; ``None`` (the
  default) lets the planner call the estimator on the samples' batch.
* ``check_horizon(horizon_s)`` -- ValueError when the planner's horizon does not fit the model
  (default: any horizon fits).
* ``state_key`` -- a value that changes whenever the bounds may change in flight (an online
  recalibration's offset); the planner recomputes what it derives from the estimator (the hover
  bound) only then. Default None: the bounds never change.
* ``kind`` -- a short name for records and checkpoints; ``needs`` -- the dataset arrays its
  training reads (None: those of its kind).

:class:`DerivedBound` is the base of a bound derived from another (a calibration, an online
recalibration): it forwards every member but ``__call__`` and ``fused`` to the estimator it
wraps. :func:`as_estimator` turns a plain callable ``batch -> (N,)`` into a scalar estimator,
the one place where something that is not a :class:`RiskEstimator` is accepted.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from dataclasses import dataclass

import torch
from torch import Tensor

from . import validate

__all__ = [
    "RiskEstimator",
    "DerivedBound",
    "CallableEstimator",
    "PlanInputs",
    "as_estimator",
    "call_estimator",
    "fused_estimator",
    "time_major",
]


class RiskEstimator:
    """Base class of every bound estimator the planner reads (module doc)."""

    #: a short name for records and checkpoints
    kind: str = "custom"
    #: the bound varies along the horizon: ``__call__`` returns one value per sample time
    tube: bool = False
    #: ``__call__`` reads the plan-time inputs
    takes_plan_inputs: bool = False
    #: the dataset arrays training it needs (None: those of its ``kind``, ``train.logs.NEEDS``)
    needs: tuple[str, ...] | None = None

    def __call__(self, batch, inputs=None) -> Tensor:
        raise NotImplementedError(f"{type(self).__name__} must implement __call__(batch, inputs=None)")

    def fused(self, context) -> Callable | None:
        """The bound folded for one plan (``samples -> (N,)`` or ``(K, N)``), or None."""
        return None

    def check_horizon(self, horizon_s: float) -> None:
        """ValueError when the planner's horizon ``horizon_s`` [s] does not fit the model."""

    @property
    def state_key(self) -> Hashable | None:
        """Changes whenever the bounds may change in flight (None: they never do)."""
        return None


class DerivedBound(RiskEstimator):
    """A bound derived from another estimator (``self.estimator``): its kind, tube-ness,
    plan-time inputs, horizon check and state key are the wrapped estimator's unless a subclass
    says otherwise. Subclasses implement ``__call__`` and ``fused``."""

    def __init__(self, estimator):
        self.estimator = as_estimator(estimator, "estimator")

    @property
    def kind(self) -> str:
        return self.estimator.kind

    @property
    def tube(self) -> bool:
        return self.estimator.tube

    @property
    def takes_plan_inputs(self) -> bool:
        return self.estimator.takes_plan_inputs

    def check_horizon(self, horizon_s: float) -> None:
        self.estimator.check_horizon(horizon_s)

    @property
    def state_key(self) -> Hashable | None:
        return self.estimator.state_key


class CallableEstimator(RiskEstimator):
    """A plain callable ``batch -> d_hat`` with one bound per trajectory, as a
    :class:`RiskEstimator` (:func:`as_estimator`). A tube, or a bound that reads plan-time
    inputs, subclasses :class:`RiskEstimator` instead."""

    def __init__(self, fn: Callable):
        if not callable(fn):
            validate.fail("fn", "a callable batch -> d_hat (N,)", fn, TypeError)
        self.fn = fn
        self.kind = type(fn).__name__

    def __call__(self, batch, inputs=None) -> Tensor:
        d = self.fn(batch)
        want = tuple(batch.pos.shape[:-2])
        if not torch.is_tensor(d) or tuple(d.shape) != want:
            got = tuple(d.shape) if torch.is_tensor(d) else type(d).__name__
            raise ValueError(
                f"risk estimator {self.fn!r} returned {got} for a batch of {want} trajectories: a plain "
                f"callable gives one bound per trajectory; a tube subclasses torch_mppi.RiskEstimator with tube = True"
            )
        return d

    def __repr__(self) -> str:
        return f"CallableEstimator({self.fn!r})"


def as_estimator(x, name: str = "risk") -> RiskEstimator:
    """``x`` as a :class:`RiskEstimator`: itself, or a plain callable wrapped as a scalar bound
    (:class:`CallableEstimator`); TypeError naming ``name`` otherwise."""
    if isinstance(x, RiskEstimator):
        return x
    if callable(x):
        return CallableEstimator(x)
    validate.fail(name, "a torch_mppi.RiskEstimator (or a callable batch -> d_hat (N,))", x, TypeError)


@dataclass(frozen=True)
class PlanInputs:
    """What the planner knows at plan time besides the trajectory (a bound's inputs when it
    ``takes_plan_inputs``): the estimated tracking error at takeover and the window.

    Attributes:
        position_error: ``(3,)`` [m] state estimate minus commanded position, world frame.
        velocity_error: ``(3,)`` [m/s] likewise for the velocity.
        window: [s] how long the plan will be flown before the next one takes over from it (the
            replan period plus the latency).
    """

    position_error: tuple = (0.0, 0.0, 0.0)
    velocity_error: tuple = (0.0, 0.0, 0.0)
    window: float = 1.0

    def __post_init__(self):
        put = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731
        put("position_error", tuple(validate.vector(self.position_error, "PlanInputs.position_error", 3)))
        put("velocity_error", tuple(validate.vector(self.velocity_error, "PlanInputs.velocity_error", 3)))
        put("window", validate.number(self.window, "PlanInputs.window [s]", positive=True))

    def vector(self, dtype=torch.float64) -> Tensor:
        """``(7,)``: position error, velocity error (world frame), window."""
        return torch.tensor([*self.position_error, *self.velocity_error, self.window], dtype=dtype)


def time_major(d: Tensor) -> Tensor:
    """A bound on a batch as the integrands read it: ``(N,)`` as is, a tube ``(N, K)`` as ``(K, N)``."""
    return d.t() if d.dim() == 2 else d


def call_estimator(estimator: RiskEstimator, batch, inputs=None) -> Tensor:
    """The one way to ask an estimator for its bound of a batch: ``estimator(batch, inputs=)``
    when it reads plan-time inputs (``PlanInputs`` or a tensor ``(7,)`` / ``(N, 7)``) and some
    are given, else ``estimator(batch)``. Batch layout: ``(N,)``, or ``(N, K)`` for a tube. A
    plain callable (not a :class:`RiskEstimator`) is called on the batch alone."""
    if inputs is not None and isinstance(estimator, RiskEstimator) and estimator.takes_plan_inputs:
        return estimator(batch, inputs=inputs)
    return estimator(batch)


def fused_estimator(estimator: RiskEstimator, context) -> Callable:
    """``estimator`` as a function of the planner's time-major samples -> ``(N,)`` or ``(K, N)``,
    valid for samples from ``context.start``: its :meth:`~RiskEstimator.fused` form, or (None)
    :func:`call_estimator` on the samples' batch. Both give the same values."""
    f = estimator.fused(context) if isinstance(estimator, RiskEstimator) else None
    if f is not None:
        return f
    inputs = context.inputs
    return lambda samples: time_major(call_estimator(estimator, samples.batch, inputs))
