"""The paper's baseline risk model: a 95th-percentile line of d_H against v_max (Sec. V).

``d_hat_H = max(0, intercept + slope * v_max)``, with ``v_max`` the largest commanded speed over
the batch's samples.  Fitted by exact linear-programming quantile regression
(:func:`risk_models.fit.fit_vmax_linear`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from torch_mppi import validate
from torch_mppi.estimator import RiskEstimator
from torch_mppi.trajectory import TrajectoryBatch

__all__ = ["VmaxLinear"]


class VmaxLinear(RiskEstimator):
    """``d_hat_H (N,) = max(0, intercept + slope * v_max)`` [m]; a ``RiskEstimator``.

    Args:
        intercept: [m]; slope: [m per m/s]; quantile: the pinball-loss level it was fitted at.
    """

    kind = "vmax_linear"

    def __init__(self, intercept: float, slope: float, quantile: float = 0.95):
        self.intercept = validate.number(intercept, "VmaxLinear.intercept")
        self.slope = validate.number(slope, "VmaxLinear.slope")
        self.quantile = validate.number(quantile, "VmaxLinear.quantile")
        if not 0.0 < self.quantile < 1.0:
            validate.fail("VmaxLinear.quantile", "in (0, 1)", quantile)

    @property
    def level(self) -> float:
        """The level the bound was fitted at (the checkpoint's ``quantile``)."""
        return self.quantile

    def check_horizon(self, horizon_s: float) -> None:
        """Any positive planner horizon works (``v_max`` is a max over the batch's samples)."""
        validate.number(horizon_s, "horizon_s", positive=True)

    def bound_from_vmax(self, v_max: Tensor) -> Tensor:
        """Bound ``(...)`` [m] from max speeds ``v_max (...)`` [m/s] (training / plotting)."""
        v = torch.as_tensor(v_max)
        return (v * self.slope + self.intercept).clamp_min(0.0)

    def __call__(self, batch: TrajectoryBatch, inputs=None) -> Tensor:
        """``d_hat_H`` of shape ``batch.pos.shape[:-2]``, in the batch's dtype."""
        with torch.no_grad():
            v = batch.vel
            v2 = torch.addcmul(torch.addcmul(v[..., 0] * v[..., 0], v[..., 1], v[..., 1]), v[..., 2], v[..., 2])
            return (v2.amax(-1).sqrt_() * self.slope + self.intercept).clamp_min_(0.0)

    def fused(self, context):
        """The planner's per-plan form (:func:`torch_mppi.costs.fused_estimator`)."""
        return lambda s: (s.sq[: s.K].amax(0).sqrt_() * self.slope + self.intercept).clamp_min_(0.0)

    # ---------------------------------------------------------------- checkpoint interface
    def tensors(self) -> dict[str, Tensor]:
        return {"coef": torch.tensor([self.intercept, self.slope], dtype=torch.float64)}

    def config(self) -> dict:
        return {"quantile": self.quantile}

    @classmethod
    def from_tensors(cls, tensors: dict[str, Tensor], config: dict) -> VmaxLinear:
        coef = tensors["coef"]
        return cls(float(coef[0]), float(coef[1]), validate.number(config["quantile"], "config.quantile"))

    @staticmethod
    def expected_shapes(config: dict) -> dict[str, tuple]:
        return {"coef": (2,)}

    def __repr__(self) -> str:
        return f"VmaxLinear(intercept={self.intercept:.4g}, slope={self.slope:.4g}, quantile={self.quantile})"
