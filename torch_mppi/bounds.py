"""The bound of a plan: one function, :meth:`PlanBounds.of`, gives the risk estimator's ``d_hat``
of a waypoint set from a start with the plan's inputs. The exact check's bound rule, the stop's
hover clearance, :meth:`MPPIPlanner.bound <torch_mppi.planner.MPPIPlanner.bound>` (what the loop
records) and :meth:`~torch_mppi.planner.MPPIPlanner.tube` all read it; the cost reads its folded
form (:func:`torch_mppi.estimator.fused_estimator`, the same values, ``tests/test_estimator.py``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from .cost_model import build_samples
from .estimator import RiskEstimator, call_estimator
from .trajectory import TrajectoryBatch

__all__ = ["PlanBounds"]

_UNSET = object()  # no hover bound computed yet


class PlanBounds:
    """The bounds one planner reads of its estimator ``risk`` (None: none), on its sample map
    ``A (4K, P+3)``, ESDF, sample times ``t (K,)`` and weights, in its ``dtype``.

    ``stop_rule``: None (no stop-clearance rule), ``"zero"`` (the stop keeps clear of obstacles)
    or ``"hover"`` (it keeps the estimator's hover bound). The hover bound is the one cache: it
    is computed again only when the estimator's ``state_key`` changes (an online recalibration).
    """

    def __init__(self, risk: RiskEstimator | None, A: Tensor, esdf, t: Tensor, weights: Tensor, dtype, stop_rule):
        self.risk, self._A, self._esdf, self._t, self._wq, self.dtype = risk, A, esdf, t, weights, dtype
        #: the estimator's bound is time-varying (a tube): ``(K,)`` per plan
        self.is_tube = risk is not None and risk.tube
        self.stop_rule = stop_rule
        self._hover: tuple = (_UNSET, None)  # (the estimator's state_key, its hover bound)

    def of(self, waypoints: Tensor, start: Tensor, inputs) -> Tensor:
        """The bound of one waypoint set ``(1, P, 3)`` from ``start (3, 3)``, flattened: ``(1,)``,
        or a tube's ``(K,)`` values at the sample times. Its samples carry the ESDF at the sample
        times (a bound reads the trajectory, not the clearance bound)."""
        batch = build_samples(self._A, self._esdf, start, waypoints, self._t, self._wq).batch
        return call_estimator(self.risk, batch, inputs).reshape(-1)

    def candidate(self, start: Tensor, inputs):
        """``R (P, 3) -> d_hat`` of a candidate from ``start`` (the exact check's bound rule): a
        float, or a tube's ``(K,)`` float64 values."""

        def bound_of(R: Tensor):
            d = self.of(R.to(self.dtype).unsqueeze(0), start, inputs)
            return d.double() if self.is_tube else float(d[0])

        return bound_of

    def of_result(self, result) -> Tensor:
        """The bound of a :class:`~torch_mppi.planner.PlanResult` (its trajectory and inputs)."""
        start = torch.stack([result.p0, result.v0, result.a0])
        with torch.inference_mode():
            return self.of(result.waypoints.unsqueeze(0), start, result.inputs)

    def hover(self) -> float:
        """The bound [m] of a hovering trajectory (zero velocity, acceleration and jerk over the
        horizon; a tube: its largest value); 0 without an estimator."""
        if self.risk is None:
            return 0.0
        zeros = torch.zeros(1, self._t.shape[0], 3, dtype=self.dtype)
        batch = TrajectoryBatch(pos=zeros, vel=zeros, acc=zeros, jerk=zeros, t=self._t, weights=self._wq)
        with torch.inference_mode():
            return float(call_estimator(self.risk, batch).reshape(-1).max())

    def stop_bound(self) -> float | None:
        """The clearance [m] the stop must keep now (None: no stop-clearance rule)."""
        if self.stop_rule is None:
            return None
        if self.stop_rule == "zero":
            return 0.0
        key = self.risk.state_key
        if self._hover[0] is _UNSET or self._hover[0] != key:
            self._hover = (key, self.hover())
        return self._hover[1]
