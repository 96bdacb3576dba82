"""One-sided split-conformal calibration of a tracking-error bound (finite-sample coverage).

With scores ``s_i = d_H,i - bound_i`` on ``n`` calibration trajectories (exchangeable with the
test ones), the offset ``q = s_(k)``, the ``k``-th smallest score with ``k = ceil((n+1)(1-alpha))``,
gives ``P(d_H <= bound + q) >= 1 - alpha`` for a new trajectory (marginally, over the draw of
the calibration set).  :class:`Calibrated` applies it: ``max(0, bound + q)`` (``d_H >= 0``, so
the clamp never reduces coverage).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from torch_mppi import validate
from torch_mppi.costs import call_estimator, fused_estimator
from torch_mppi.trajectory import TrajectoryBatch

__all__ = ["conformal_rank", "conformal_offset", "Calibrated"]


def _vec(x, name: str) -> np.ndarray:
    return validate.array(x, name, (None,))


def _alpha(alpha, name: str = "alpha") -> float:
    a = validate.number(alpha, name)
    if not 0.0 < a < 1.0:
        validate.fail(name, "in (0, 1)", alpha)
    return a


def conformal_rank(n: int, alpha: float = 0.05) -> int:
    """``k = ceil((n + 1)(1 - alpha))``; raises ValueError when ``k > n`` (set too small)."""
    alpha = _alpha(alpha)
    k = math.ceil((n + 1) * (1.0 - alpha) - 1e-9)  # tolerance: (n+1)(1-alpha) integral in exact arithmetic
    if k > n:
        need = math.ceil((1.0 - alpha) / alpha - 1e-9)
        raise ValueError(
            f"calibration set too small: n = {n} scores, alpha = {alpha} needs the k = {k}-th "
            f"smallest score; use at least n = {need} calibration trajectories"
        )
    return max(k, 1)


def conformal_offset(d_h, bound, alpha: float = 0.05) -> float:
    """Offset ``q`` [m] = ``k``-th smallest of ``d_h - bound`` (both ``(n,)``), see module doc."""
    d, b = _vec(d_h, "d_h"), _vec(bound, "bound")
    if d.shape != b.shape:
        raise ValueError(f"d_h and bound must have the same shape, got {d.shape} and {b.shape}")
    k = conformal_rank(d.shape[0], alpha)
    return float(np.partition(d - b, k - 1)[k - 1])


class Calibrated:
    """``RiskEstimator``: ``max(0, scale * estimator(batch) + offset)`` [m].

    Args:
        estimator: any ``RiskEstimator`` (``VmaxLinear``, ``MLPRisk``, ...).
        offset: conformal offset [m] (may be negative when the raw bound over-covers).
        alpha: the miscoverage level it was calibrated at (``None``: not calibrated).
        n_calibration: size of the calibration set (for the record).
        scale: a constant factor on the estimator (default 1: the conformal offset alone); the
            ``risk-rescaled`` baseline is a v0.3 model times one factor (:meth:`fit_scale`).
    """

    def __init__(
        self,
        estimator,
        offset: float,
        alpha: float | None = 0.05,
        n_calibration: int | None = None,
        scale: float = 1.0,
    ):
        if not callable(estimator):
            validate.fail("estimator", "a RiskEstimator (callable on a TrajectoryBatch)", estimator, TypeError)
        self.estimator, self.offset = estimator, validate.number(offset, "offset")
        self.scale = validate.number(scale, "scale", positive=True)
        self.alpha = None if alpha is None else _alpha(alpha)
        self.n_calibration = n_calibration

    @classmethod
    def fit(cls, estimator, bound, d_h, alpha: float = 0.05) -> Calibrated:
        """Calibrate ``estimator`` from its raw bounds ``(n,)`` on the calibration split."""
        return cls(estimator, conformal_offset(d_h, bound, alpha), alpha, int(np.asarray(_vec(d_h, "d_h")).shape[0]))

    @classmethod
    def fit_scale(cls, estimator, bound, d_h, alpha: float = 0.05) -> Calibrated:
        """``estimator`` times the one factor ``c`` that covers the calibration scores at level
        ``1 - alpha``: ``c`` = the conformal quantile of ``d_h / bound`` (offset 0)."""
        d, b = _vec(d_h, "d_h"), _vec(bound, "bound")
        if (b <= 0).any():
            raise ValueError("fit_scale needs positive raw bounds")
        c = conformal_offset(d / b, np.zeros_like(b), alpha)
        return cls(estimator, 0.0, alpha, int(d.shape[0]), scale=max(c, 1e-6))

    def apply(self, bound: Tensor) -> Tensor:
        """Calibrated bound from raw bounds (any shape)."""
        return (torch.as_tensor(bound) * self.scale + self.offset).clamp_min(0.0)

    @property
    def takes_plan_inputs(self) -> bool:
        """Whether the wrapped estimator reads plan-time inputs (``__call__(batch, inputs=)``)."""
        return bool(getattr(self.estimator, "takes_plan_inputs", False))

    def __call__(self, batch: TrajectoryBatch, inputs=None) -> Tensor:
        """``d_hat_H`` of shape ``batch.pos.shape[:-2]`` [m], in the batch's dtype."""
        with torch.no_grad():
            return (call_estimator(self.estimator, batch, inputs) * self.scale + self.offset).clamp_min_(0.0)

    def fused(self, context):
        """The planner's per-plan form (:func:`torch_mppi.costs.fused_estimator`)."""
        inner = fused_estimator(self.estimator, context)
        return lambda samples: (inner(samples) * self.scale + self.offset).clamp_min_(0.0)

    def check_horizon(self, horizon_s: float) -> None:
        """The wrapped estimator's ``check_horizon`` (ValueError when the planner's horizon
        ``horizon_s`` [s] does not fit the model); a no-op for estimators without one."""
        check = getattr(self.estimator, "check_horizon", None)
        if check is not None:
            check(horizon_s)

    @property
    def kind(self) -> str:
        return getattr(self.estimator, "kind", type(self.estimator).__name__)

    def __repr__(self) -> str:
        return f"Calibrated({self.estimator!r}, offset={self.offset:.4g}, alpha={self.alpha})"
