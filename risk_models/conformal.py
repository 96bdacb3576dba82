"""One-sided split-conformal calibration of a tracking-error bound (finite-sample coverage).

With scores ``s_i = d_H,i - bound_i`` on ``n`` calibration trajectories (exchangeable with the
test ones), the offset ``q = s_(k)``, the ``k``-th smallest score with ``k = ceil((n+1)(1-alpha))``,
gives ``P(d_H <= bound + q) >= 1 - alpha`` for a new trajectory (marginally, over the draw of
the calibration set).  :class:`Calibrated` applies it: ``max(0, bound + q)`` (``d_H >= 0``, so
the clamp never reduces coverage).

**By window length** (Mondrian split conformal, issue 28): the calibration windows are split by
their length (the plan-time input ``window``, replan period plus latency) into bins and each bin
gets its own offset from its own scores, so the coverage holds *per bin* -- for the 1 s windows a
1 s loop flies, not only on average over a collection that is mostly short windows (a window of
1 s has five times the points of one of 0.2 s, and more chances to leave its bound). The bin is
chosen per plan from its inputs (``Calibrated(..., window_edges=, window_offsets=)``); without
inputs, from the default 1 s window.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from torch_mppi import validate
from torch_mppi.estimator import DerivedBound, PlanInputs, call_estimator, fused_estimator
from torch_mppi.trajectory import TrajectoryBatch

__all__ = ["conformal_rank", "conformal_offset", "Calibrated", "WINDOW_EDGES"]

#: [s] the window-length bin edges of the per-window calibration (below 0.35 s, 0.35-0.7 s, above)
WINDOW_EDGES = (0.35, 0.7)
DEFAULT_WINDOW = 1.0  # [s] the window of a plan whose inputs are not given (FeatureSpec.default_window)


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


class Calibrated(DerivedBound):
    """``RiskEstimator``: ``max(0, scale * estimator(batch) + offset)`` [m].

    Args:
        estimator: any ``RiskEstimator`` (``VmaxLinear``, ``MLPRisk``, ...).
        offset: conformal offset [m] (may be negative when the raw bound over-covers).
        alpha: the miscoverage level it was calibrated at (``None``: not calibrated).
        n_calibration: size of the calibration set (for the record).
        scale: a constant factor on the estimator (default 1: the conformal offset alone); the
            ``risk-rescaled`` baseline is a v0.3 model times one factor (:meth:`fit_scale`).
        window_edges, window_offsets: (optional) per-window-length offsets [m] (module doc):
            ``len(window_edges) + 1`` offsets for the bins between the increasing edges [s];
            ``offset`` is then the marginal one, kept for the record.
    """

    def __init__(
        self,
        estimator,
        offset: float,
        alpha: float | None = 0.05,
        n_calibration: int | None = None,
        scale: float = 1.0,
        window_edges=None,
        window_offsets=None,
    ):
        super().__init__(estimator)
        self.offset = validate.number(offset, "offset")
        if (window_edges is None) != (window_offsets is None):
            validate.fail("window_edges and window_offsets", "both given or both None", (window_edges, window_offsets))
        self.window_edges = self.window_offsets = None
        if window_edges is not None:
            edges = tuple(validate.number(e, "window_edges", positive=True) for e in window_edges)
            offs = tuple(validate.number(o, "window_offsets") for o in window_offsets)
            if any(b <= a for a, b in zip(edges, edges[1:])) or len(offs) != len(edges) + 1:
                validate.fail("window_edges / window_offsets", "increasing edges and one more offset", (edges, offs))
            self.window_edges, self.window_offsets = edges, offs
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

    def apply(self, bound: Tensor, window: float | None = None) -> Tensor:
        """Calibrated bound from raw bounds (any shape) of plans of window length ``window`` [s]
        (``None``: the default 1 s; only read with per-window offsets)."""
        return (torch.as_tensor(bound) * self.scale + self.offset_for(window)).clamp_min(0.0)

    def offset_for(self, window: float | None) -> float:
        """The offset [m] of a plan of window length ``window`` [s] (``None``: the default 1 s)."""
        if self.window_offsets is None:
            return self.offset
        w = DEFAULT_WINDOW if window is None else float(window)
        return self.window_offsets[int(np.searchsorted(self.window_edges, w, side="right"))]

    def _offsets(self, inputs):
        """The offset of each plan: a float, or ``(n,)`` for per-trajectory inputs ``(n, 7)``."""
        if self.window_offsets is None:
            return self.offset
        if inputs is None:
            return self.offset_for(None)
        if isinstance(inputs, PlanInputs):
            return self.offset_for(inputs.window)
        x = torch.as_tensor(inputs)
        if x.dim() == 1:
            return self.offset_for(float(x[-1]))
        idx = torch.searchsorted(torch.tensor(self.window_edges, dtype=x.dtype), x[:, -1].contiguous(), right=True)
        return torch.tensor(self.window_offsets, dtype=x.dtype)[idx]

    @property
    def takes_plan_inputs(self) -> bool:
        """Whether the bound reads plan-time inputs (``__call__(batch, inputs=)``): the wrapped
        estimator's, or the window length of per-window offsets."""
        return self.window_offsets is not None or self.estimator.takes_plan_inputs

    def __call__(self, batch: TrajectoryBatch, inputs=None) -> Tensor:
        """``d_hat_H`` of shape ``batch.pos.shape[:-2]`` [m] (a tube: ``batch.pos.shape[:-1]``), in
        the batch's dtype."""
        with torch.no_grad():
            d = call_estimator(self.estimator, batch, inputs)
            off = self._offsets(inputs)
            if torch.is_tensor(off):
                off = off.to(d.dtype).reshape(off.shape + (1,) * (d.dim() - 1))
            return (d * self.scale + off).clamp_min_(0.0)

    def fused(self, context):
        """The planner's per-plan form (:func:`torch_mppi.estimator.fused_estimator`); the offset of
        the plan's window is chosen once per plan."""
        inner = fused_estimator(self.estimator, context)
        offset, scale = self._offsets(context.inputs), self.scale
        return lambda samples: (inner(samples) * scale + offset).clamp_min_(0.0)

    def __repr__(self) -> str:
        by = "" if self.window_offsets is None else f", window_offsets={self.window_offsets}"
        return f"Calibrated({self.estimator!r}, offset={self.offset:.4g}, alpha={self.alpha}{by})"
