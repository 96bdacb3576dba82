"""Time-varying bounds ("tubes"): ``d_hat(t)`` at the cost's sample times instead of one number.

The flown error is not uniform along a window: it grows with speed, acceleration and the time
since takeover. A single bound must cover the worst moment everywhere, so it is too wide where
the vehicle is slow or close to its takeover -- often where clearance is tight. A *tube* is an
estimator whose bound is a function of the time along the plan:

* ``estimator(batch)`` returns ``(..., K)``, one value per sample time of ``batch.t`` (a scalar
  estimator returns ``(...)``); its planner form (:func:`torch_mppi.costs.fused_estimator`)
  returns ``(K, N)``, time-major (a scalar one ``(N,)``, which broadcasts as a constant tube);
* it sets ``tube = True`` (:func:`is_tube`), which the wrappers (:class:`~risk_models.Calibrated`,
  :class:`~risk_models.AdaptiveConformal`) forward.

Two tubes ship:

* :class:`SpeedTube` -- the simple fix a learned tube must beat: ``d_hat(t) = max(0, a + b |v(t)|
  + c |a(t)|)``, three numbers fitted on the same data, score and level as the MLP
  (:func:`risk_models.fit.fit_speed_tube`);
* :class:`TubeMLP` -- :class:`~risk_models.MLPRisk`'s network (the same features and plan-time
  inputs, the same fused first layer) with one output per *knot* time, interpolated linearly to
  the sample times (held beyond the last knot): the interpolation is folded into the output
  layer's use, one ``(K, knots) @ (knots, N)`` product per iteration.

Calibration is joint over the window (split conformal on the window score ``max_t d(t) -
d_hat(t)``, :func:`risk_models.hausdorff.window_excess`): with probability ``>= 1 - alpha`` the
*whole* flown window lies inside the calibrated tube (``Calibrated(tube, offset)``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from torch_mppi import validate
from torch_mppi.estimator import RiskEstimator
from torch_mppi.safety import interpolation_matrix
from torch_mppi.samples import PlanContext
from torch_mppi.trajectory import TrajectoryBatch

from .features import FeatureSpec
from .mlp import MLPRisk

__all__ = ["SpeedTube", "TubeMLP", "TubeNet", "interp_matrix", "is_tube", "DEFAULT_KNOTS", "tube_values"]

#: [s after takeover] default knot times of :class:`TubeMLP`: dense near takeover, where the
#: error changes fastest, up to the longest executed window (1 s replanning + 0.1 s latency);
#: the tube is held at the last knot's value beyond it. Chosen on dev (docs/results/README.md, "A tube, not a number").
DEFAULT_KNOTS = (0.0, 0.1, 0.2, 0.4, 0.7, 1.1)


def is_tube(estimator) -> bool:
    """Whether ``estimator``'s bound is time-varying (module doc)."""
    return isinstance(estimator, RiskEstimator) and estimator.tube


def _knots(knots) -> tuple[float, ...]:
    try:
        k = tuple(validate.number(x, "knots", nonneg=True) for x in knots)
    except (TypeError, ValueError):
        validate.fail("knots", "a sequence of increasing times >= 0 [s]", knots)
    if len(k) < 2 or k[0] != 0.0 or any(b <= a for a, b in zip(k, k[1:])):
        validate.fail("knots", "at least two strictly increasing times starting at 0 [s]", knots)
    return k


def interp_matrix(knots, t, dtype=torch.float64) -> Tensor:
    """``(len(t), len(knots))`` weights of linear interpolation between the ``knots`` [s] at the
    times ``t`` [s], held constant beyond the ends (rows sum to 1)."""
    k = torch.as_tensor(np.asarray(knots, dtype=np.float64))
    return interpolation_matrix(k, torch.as_tensor(np.asarray(t, dtype=np.float64))).to(dtype)


def tube_values(estimator, batch: TrajectoryBatch, inputs=None) -> Tensor:
    """``estimator``'s bound of every trajectory of ``batch`` at every sample time, ``(..., K)``
    (a scalar bound repeated): the one form for code that reads scalars and tubes alike."""
    from torch_mppi.costs import call_estimator

    d = call_estimator(estimator, batch, inputs)
    K = batch.pos.shape[-2]
    if d.shape == batch.pos.shape[:-2]:
        return d.unsqueeze(-1).expand(*d.shape, K)
    return d


class SpeedTube(RiskEstimator):
    """``d_hat(t) = max(0, a + b |v(t)| + c |a(t)|)`` [m] at every sample time: a tube from the
    commanded speed and acceleration only (module doc).

    Args:
        a: [m]; b: [m per m/s]; c: [m per m/s^2]; quantile: the pointwise level it was fitted at.
    """

    kind = "speed_tube"
    tube = True

    def __init__(self, a: float, b: float, c: float, quantile: float = 0.95):
        self.a = validate.number(a, "SpeedTube.a")
        self.b = validate.number(b, "SpeedTube.b", nonneg=True)
        self.c = validate.number(c, "SpeedTube.c", nonneg=True)
        self.quantile = validate.number(quantile, "SpeedTube.quantile")
        if not 0.0 < self.quantile < 1.0:
            validate.fail("SpeedTube.quantile", "in (0, 1)", quantile)

    @property
    def level(self) -> float:
        """The level the bound was fitted at (the checkpoint's ``quantile``)."""
        return self.quantile

    def check_horizon(self, horizon_s: float) -> None:
        """Any positive planner horizon works (the tube reads each sample alone)."""
        validate.number(horizon_s, "horizon_s", positive=True)

    def from_kinematics(self, speed, acc) -> Tensor:
        """The tube from ``|v|`` and ``|a|`` of any shape (training, plotting)."""
        v, a = torch.as_tensor(speed), torch.as_tensor(acc)
        return (v * self.b + a * self.c + self.a).clamp_min(0.0)

    def __call__(self, batch: TrajectoryBatch, inputs=None) -> Tensor:
        """``(..., K)`` [m], in the batch's dtype."""
        with torch.no_grad():
            return self.from_kinematics(batch.vel.norm(dim=-1), batch.acc.norm(dim=-1))

    def fused(self, context: PlanContext):
        """The planner's form: ``(K, N)`` from the samples' speed and acceleration norms (the
        speeds are the flatness term's, computed once per iteration)."""
        a, b, c = self.a, self.b, self.c

        def tube(s) -> Tensor:
            K = s.K
            acc = s.sq[K : 2 * K].sqrt()
            return torch.add(acc.mul_(c).add_(a), s.kinematics[0], alpha=b).clamp_min_(0.0)

        return tube

    # ---------------------------------------------------------------- checkpoint interface
    def tensors(self) -> dict[str, Tensor]:
        return {"coef": torch.tensor([self.a, self.b, self.c], dtype=torch.float64)}

    def config(self) -> dict:
        return {"quantile": self.quantile}

    @classmethod
    def from_tensors(cls, tensors: dict[str, Tensor], config: dict) -> SpeedTube:
        coef = tensors["coef"]
        return cls(float(coef[0]), float(coef[1]), float(coef[2]), validate.number(config["quantile"], "quantile"))

    @staticmethod
    def expected_shapes(config: dict) -> dict[str, tuple]:
        return {"coef": (3,)}

    def __repr__(self) -> str:
        return f"SpeedTube(a={self.a:.4g}, b={self.b:.4g}, c={self.c:.4g}, quantile={self.quantile})"


class TubeNet(nn.Module):
    """Training form of :class:`TubeMLP`: ``(M, F) -> (M, knots)`` non-negative values [m]
    (``scale * softplus(z)``), input normalisation inside, hidden ReLU layers."""

    def __init__(
        self,
        n_features: int,
        knots: Sequence[float] = DEFAULT_KNOTS,
        hidden: Sequence[int] = (64, 64),
        mean: Tensor | None = None,
        std: Tensor | None = None,
        scale: float = 1.0,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        from .mlp import QuantileNet

        self.knots = _knots(knots)
        # the same layers and initialisation as the quantile net with one output per knot
        base = QuantileNet(
            n_features,
            hidden,
            tuple((i + 1) / (len(self.knots) + 1) for i in range(len(self.knots))),
            mean,
            std,
            scale,
            generator,
        )
        self.hidden, self.layers = base.hidden, base.layers
        self.register_buffer("mean", base.mean)
        self.register_buffer("std", base.std)
        self.register_buffer("scale", base.scale)
        with torch.no_grad():  # every knot starts at scale
            self.layers[-1].bias.fill_(float(np.log(np.expm1(1.0))))

    def forward(self, x: Tensor) -> Tensor:
        h = (x - self.mean) / self.std
        for lin in self.layers[:-1]:
            h = torch.relu(lin(h))
        return self.scale * nn.functional.softplus(self.layers[-1](h))


class TubeMLP(MLPRisk):
    """``RiskEstimator`` tube: :class:`~risk_models.MLPRisk`'s network with one output per knot
    time (``knots`` [s after takeover]), linear between knots, held beyond the last.

    Args as :class:`~risk_models.MLPRisk`, plus ``knots``; ``level``: the pointwise quantile level
    the net was trained at (one output level).
    """

    kind = "mlp_tube"
    tube = True

    def __init__(
        self, spec: FeatureSpec, weights, biases, mean, std, scale: float, knots=DEFAULT_KNOTS, level: float = 0.95
    ):
        self.knots = _knots(knots)
        self._interp: dict = {}
        super().__init__(spec, weights, biases, mean, std, scale, taus=(level,), level=level)

    def _fold_output(self, W: Tensor, B: Tensor) -> tuple[Tensor, Tensor]:
        return W * self.scale, B * self.scale

    def _head(self, out: Tensor) -> Tensor:
        return out  # (M, knots)

    def _matrix(self, t: Tensor) -> Tensor:
        """``(K, knots)`` interpolation weights at ``t``, in its dtype (cached per ``t``)."""
        key = (t.dtype, t.device, tuple(t.tolist()))
        W = self._interp.get(key)
        if W is None:
            if len(self._interp) > 8:
                self._interp.clear()
            with torch.inference_mode(False):
                W = self._interp[key] = interp_matrix(self.knots, t.double().cpu()).to(dtype=t.dtype, device=t.device)
        return W

    def _fused_head(self, context: PlanContext):
        W = self._matrix(context.t)  # (K, knots), once per plan
        return lambda out: torch.mm(W, out.t())  # (K, N) time-major

    def knot_values(self, batch: TrajectoryBatch, inputs=None) -> Tensor:
        """The tube's values at its knots, ``(..., knots)`` [m]."""
        with torch.no_grad():
            return self.predict_features(self.features(batch, inputs))

    def __call__(self, batch: TrajectoryBatch, inputs=None) -> Tensor:
        """``(..., K)`` [m] at the batch's sample times, in the batch's dtype."""
        v = self.knot_values(batch, inputs)
        return v @ self._matrix(batch.t).t()

    @classmethod
    def from_net(cls, net: TubeNet, spec: FeatureSpec, level: float = 0.95) -> TubeMLP:
        return cls(
            spec,
            [l.weight for l in net.layers],
            [l.bias for l in net.layers],
            net.mean,
            net.std,
            float(net.scale),
            net.knots,
            level,
        )

    def to_net(self) -> TubeNet:
        net = TubeNet(self.spec.n_features, self.knots, self.hidden, self.mean, self.std, self.scale)
        with torch.no_grad():
            for lin, w, b in zip(net.layers, self.weights, self.biases):
                lin.weight.copy_(w)
                lin.bias.copy_(b)
        return net

    def config(self) -> dict:
        return {**super().config(), "knots": list(self.knots)}

    @classmethod
    def _n_outputs(cls, config: dict) -> int:
        return len(_knots(config["knots"]))

    @classmethod
    def from_tensors(cls, tensors: dict[str, Tensor], config: dict) -> TubeMLP:
        spec = FeatureSpec.from_dict(config["feature_spec"])
        n = len(config["hidden"]) + 1
        norm = config["normalisation"]
        if not isinstance(norm, dict):
            validate.fail("normalisation", "a JSON object", norm)
        F = spec.n_features
        return cls(
            spec,
            [tensors[f"layers.{i}.weight"] for i in range(n)],
            [tensors[f"layers.{i}.bias"] for i in range(n)],
            torch.tensor(validate.vector(norm["mean"], "normalisation.mean", F), dtype=torch.float32),
            torch.tensor(validate.vector(norm["std"], "normalisation.std", F, positive=True), dtype=torch.float32),
            validate.number(norm["output_scale"], "normalisation.output_scale", positive=True),
            config["knots"],
            config["level"],
        )

    def __repr__(self) -> str:
        return f"TubeMLP(F={self.spec.n_features}, hidden={self.hidden}, knots={self.knots}, level={self.level})"
