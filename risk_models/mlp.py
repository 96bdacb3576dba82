"""Neural quantile model of the tracking error on full trajectory features.

* :class:`QuantileNet` (``nn.Module``, training): ``features (M, F) -> quantiles (M, Q)``.
  Input normalisation ``(x - mean) / std`` inside, hidden ReLU layers (default 2 x 64), and
  non-crossing, non-negative outputs ``q = scale * cumsum(softplus(z))`` for ascending quantile
  levels ``taus`` (so ``q_1 <= q_2 <= ...`` and ``q >= 0``).
* :class:`MLPRisk` (``RiskEstimator``, inference): the same function at one level (the largest,
  by default 0.95), with normalisation and output scale folded into the weights at construction
  so a planner call is ``features -> 3 matmuls``.  float32 weights, with a cached copy per
  other dtype.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from torch_mppi import validate
from torch_mppi.estimator import RiskEstimator
from torch_mppi.samples import PlanContext
from torch_mppi.trajectory import TrajectoryBatch

from .features import FeatureExtractor, FeatureSpec, PlanFeatures

__all__ = ["QuantileNet", "MLPRisk"]


def _check_taus(taus) -> tuple[float, ...]:
    try:
        levels = tuple(validate.number(t, "quantiles") for t in taus)
    except (TypeError, ValueError):
        validate.fail("quantiles", "a sequence of levels in (0, 1)", taus)
    if not levels or any(not 0.0 < t < 1.0 for t in levels) or any(b <= a for a, b in zip(levels, levels[1:])):
        validate.fail("quantiles", "strictly increasing levels in (0, 1)", taus)
    return levels


class QuantileNet(nn.Module):
    """``(M, F) -> (M, Q)`` non-crossing non-negative quantiles [m].

    Args:
        n_features: ``F``; hidden: hidden layer widths; taus: ascending quantile levels.
        mean, std: input normalisation ``(F,)``; scale: output scale [m] (e.g. the training
            targets' tau-quantile, so the network works with O(1) numbers).
        generator: seeds the initialisation (Kaiming-uniform weights, zero biases; the output
            bias starts at ``softplus^-1(1 / Q)`` so the initial top quantile equals ``scale``).
    """

    def __init__(
        self,
        n_features: int,
        hidden: Sequence[int] = (64, 64),
        taus: Sequence[float] = (0.95,),
        mean: Tensor | None = None,
        std: Tensor | None = None,
        scale: float = 1.0,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        n_features = validate.integer(n_features, "n_features", min=1)
        hidden = tuple(int(h) for h in hidden)
        if not hidden or any(h < 1 for h in hidden):
            validate.fail("hidden", "a non-empty sequence of positive widths", hidden)
        self.taus = _check_taus(taus)
        scale = validate.number(scale, "scale", positive=True)
        self.hidden = hidden
        self.register_buffer(
            "mean", torch.zeros(n_features) if mean is None else torch.as_tensor(mean, dtype=torch.float32).clone()
        )
        self.register_buffer(
            "std", torch.ones(n_features) if std is None else torch.as_tensor(std, dtype=torch.float32).clone()
        )
        self.register_buffer("scale", torch.tensor(float(scale)))
        if self.mean.shape != (n_features,) or self.std.shape != (n_features,):
            raise ValueError(f"mean and std must have shape ({n_features},)")
        if not bool((self.std > 0).all()):
            raise ValueError("std must be > 0 everywhere")
        dims = (n_features,) + hidden + (len(self.taus),)
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        with torch.no_grad():
            for lin in self.layers:
                nn.init.kaiming_uniform_(lin.weight, a=math.sqrt(5), generator=generator)
                lin.bias.zero_()
            last = self.layers[-1]
            last.weight.mul_(0.1)
            q = len(self.taus)
            last.bias.fill_(math.log(math.expm1(1.0 / q)))

    def forward(self, x: Tensor) -> Tensor:
        h = (x - self.mean) / self.std
        for lin in self.layers[:-1]:
            h = torch.relu(lin(h))
        return self.scale * torch.cumsum(nn.functional.softplus(self.layers[-1](h)), dim=-1)


def _first_layer_blocks(first: tuple[Tensor, Tensor], plan: PlanFeatures, plan_inputs: bool) -> tuple[Tensor, Tensor]:
    """An :class:`MLPRisk`'s first layer ``first = (W1^T, b1)`` (normalisation folded in)
    composed with the plan's feature map, float64: ``C (3, 3P + 4, H)`` and ``bias (3, H)`` (the
    plan-time inputs folded in when ``plan_inputs``), so that the first layer's pre-activation is
    ``cos (x C[0] + bias[0]) + sin (x C[1] + bias[1]) + x C[2] + bias[2]`` for the
    :meth:`~risk_models.features.PlanFeatures.inputs` ``x`` of a sample and its heading
    ``(cos, sin)``: the x and y feature columns rotated, z and the summaries in block 2."""
    P, R = plan.P, plan.R
    W1T, b1 = first
    W1 = W1T.t()  # (H, F), normalisation folded in
    Wx, Wy, Wz, Ws = W1[:, :R], W1[:, R : 2 * R], W1[:, 2 * R : 3 * R], W1[:, 3 * R :]
    u, v, zz = Wx @ plan.weights, Wy @ plan.weights, Wz @ plan.weights  # (H, P)
    C = torch.zeros(3, plan.n_inputs, W1.shape[0], dtype=torch.float64)  # blocks: cos part, sin part, the rest
    for p in range(P):
        C[0, 3 * p], C[0, 3 * p + 1] = u[:, p], v[:, p]
        C[1, 3 * p], C[1, 3 * p + 1] = -v[:, p], u[:, p]
        C[2, 3 * p + 2] = zz[:, p]
    C[2, 3 * P :] = Ws[:, :4].t()  # the sample-dependent summaries
    Z0 = plan.offset  # (R, 3)
    speed0, acc0 = plan.start_norms
    bias = torch.stack(
        [
            Wx @ Z0[:, 0] + Wy @ Z0[:, 1],
            Wx @ Z0[:, 1] - Wy @ Z0[:, 0],
            b1 + Wz @ Z0[:, 2] + Ws[:, 4] * speed0 + Ws[:, 5] * acc0,
        ]
    )  # (3, H)
    if plan_inputs:  # x' = c x + s y, y' = c y - s x of the errors, as the features
        x = plan.inputs_raw  # (7,) world frame
        Wi = W1[:, 3 * R + 6 :]  # (H, 7)
        for i in (0, 3):
            bias[0] += Wi[:, i] * x[i] + Wi[:, i + 1] * x[i + 1]
            bias[1] += Wi[:, i] * x[i + 1] - Wi[:, i + 1] * x[i]
            bias[2] += Wi[:, i + 2] * x[i + 2]
        bias[2] += Wi[:, 6] * x[6]
    return C, bias


class MLPRisk(RiskEstimator):
    """``RiskEstimator``: the tau-quantile of ``d_H`` [m] from the trajectory features
    (:class:`~risk_models.features.FeatureExtractor`, held in ``self.features``).

    Build with :meth:`from_net` (after training) or :meth:`from_tensors` (checkpoint).

    Args:
        spec: the feature spec the net was trained on.
        weights, biases: the net's layers (``(out, in)``, ``(out,)``), un-normalised.
        mean, std: input normalisation ``(F,)``; scale: output scale [m].
        taus: the net's quantile levels; level: the one this estimator returns (default: the
            largest).
    """

    kind = "mlp"
    #: ``__call__`` takes ``inputs=`` (:func:`torch_mppi.costs.call_estimator`); they are used
    #: when the spec has ``plan_inputs``
    takes_plan_inputs = True

    def __init__(
        self,
        spec: FeatureSpec,
        weights: Sequence[Tensor],
        biases: Sequence[Tensor],
        mean: Tensor,
        std: Tensor,
        scale: float,
        taus: Sequence[float] = (0.95,),
        level: float | None = None,
    ):
        self.spec = spec
        self.features = FeatureExtractor(spec)  # keeps the t constants of the planner's sample times
        self.taus = _check_taus(taus)
        self.level = self.taus[-1] if level is None else validate.number(level, "level")
        if self.level not in self.taus:
            validate.fail("level", f"one of the net's quantiles {self.taus}", self.level)
        self._j = self.taus.index(self.level)
        f32 = torch.float32
        self.weights = [torch.as_tensor(w, dtype=f32).detach().clone() for w in weights]
        self.biases = [torch.as_tensor(b, dtype=f32).detach().clone() for b in biases]
        self.mean = torch.as_tensor(mean, dtype=f32).detach().clone()
        self.std = torch.as_tensor(std, dtype=f32).detach().clone()
        self.scale = validate.number(scale, "output_scale", positive=True)
        F = spec.n_features
        shapes = self.expected_shapes(self.config())
        for name, t in self.tensors().items():
            if tuple(t.shape) != shapes[name]:
                raise ValueError(
                    f"MLPRisk tensor {name} has shape {tuple(t.shape)}, expected {shapes[name]} "
                    f"(F = {F} features, hidden {self.hidden}, {len(self.taus)} quantiles)"
                )
        for name, t in [*self.tensors().items(), ("normalisation mean", self.mean), ("normalisation std", self.std)]:
            if not bool(torch.isfinite(t).all()):
                raise ValueError(
                    f"MLPRisk {name} must be finite, got {int((~torch.isfinite(t)).sum())} non-finite entries"
                )
        if not bool((self.std > 0).all()):
            raise ValueError(f"MLPRisk normalisation std must be > 0 everywhere, got min {float(self.std.min())!r}")
        # fold normalisation into the first layer and the output scale into the last one, in
        # float64: h1 = W1 ((x - m) / s) + b1 = (W1 / s) x + (b1 - (W1 / s) m);
        # scale * softplus(z) = softplus(scale * z, beta = 1 / scale)
        W = [w.double() for w in self.weights]
        B = [b.double() for b in self.biases]
        W0 = W[0] / self.std.double()
        B[0] = B[0] - W0 @ self.mean.double()
        W[0] = W0
        W[-1], B[-1] = self._fold_output(W[-1], B[-1])
        self._folded64 = [(w.t().contiguous(), b) for w, b in zip(W, B)]
        self._by_dtype: dict = {}

    def _fold_output(self, W: Tensor, B: Tensor) -> tuple[Tensor, Tensor]:
        """The output layer's rows the estimator reads (the levels up to its own: their softplus
        sum is its quantile), with the output scale folded in."""
        j = self._j
        return W[: j + 1] * self.scale, B[: j + 1] * self.scale

    def _head(self, out: Tensor) -> Tensor:
        """``(M, rows)`` softplus outputs -> the bound ``(M,)``."""
        return out[:, 0] if self._j == 0 else out.sum(-1)

    def _fused_head(self, context: PlanContext):
        """The planner's form of :meth:`_head`: ``(N, rows) -> (N,)``."""
        return self._head

    def check_horizon(self, horizon_s: float) -> None:
        """Raise ValueError unless ``horizon_s`` (the planner's ``P * T``) is the horizon the
        features were trained on (``spec.horizon``): the grid and the horizon means would differ."""
        h = validate.number(horizon_s, "horizon_s", positive=True)
        if abs(h - self.spec.horizon) > 1e-6 * max(1.0, self.spec.horizon):
            raise ValueError(
                f"the risk model was trained on a {self.spec.horizon:g} s feature horizon "
                f"(FeatureSpec.horizon), the planner's horizon is {h:g} s; plan with P * T = "
                f"{self.spec.horizon:g} s or train a model for this horizon"
            )

    @property
    def hidden(self) -> tuple[int, ...]:
        return tuple(w.shape[0] for w in self.weights[:-1])

    # ---------------------------------------------------------------- construction
    @classmethod
    def from_net(cls, net: QuantileNet, spec: FeatureSpec, level: float | None = None) -> MLPRisk:
        return cls(
            spec,
            [l.weight for l in net.layers],
            [l.bias for l in net.layers],
            net.mean,
            net.std,
            float(net.scale),
            net.taus,
            level,
        )

    def to_net(self) -> QuantileNet:
        """A trainable :class:`QuantileNet` with these weights (e.g. for fine-tuning)."""
        net = QuantileNet(self.spec.n_features, self.hidden, self.taus, self.mean, self.std, self.scale)
        with torch.no_grad():
            for lin, w, b in zip(net.layers, self.weights, self.biases):
                lin.weight.copy_(w)
                lin.bias.copy_(b)
        return net

    # ---------------------------------------------------------------- inference
    def _params(self, dtype, device):
        key = (dtype, device)
        p = self._by_dtype.get(key)
        if p is None:
            with torch.inference_mode(False):
                p = [(w.to(dtype=dtype, device=device), b.to(dtype=dtype, device=device)) for w, b in self._folded64]
            self._by_dtype[key] = p
        return p

    def predict_features(self, x: Tensor) -> Tensor:
        """Bound ``(...)`` [m] from features ``(..., F)`` (same dtype out)."""
        with torch.no_grad():
            lead = x.shape[:-1]
            h = x.reshape(-1, x.shape[-1])
            p = self._params(h.dtype, h.device)
            for w, b in p[:-1]:
                h = torch.addmm(b, h, w).relu_()
            w, b = p[-1]
            out = self._head(torch.nn.functional.softplus(torch.addmm(b, h, w), beta=1.0 / self.scale))
            return out.reshape(lead + out.shape[1:])

    def __call__(self, batch: TrajectoryBatch, inputs=None) -> Tensor:
        """``d_hat_H`` of shape ``batch.pos.shape[:-2]`` [m], in the batch's dtype. ``inputs``:
        the plan-time inputs (:class:`~risk_models.features.PlanInputs` or ``(7,)`` / ``(N, 7)``),
        read when the spec has ``plan_inputs`` (``None``: zero error, the default window)."""
        with torch.no_grad():
            return self.predict_features(self.features(batch, inputs))

    def fused(self, context: PlanContext):
        """The planner's per-plan form (:func:`torch_mppi.costs.fused_estimator`): the same
        function of the samples as ``self(samples.batch)``, to float32 rounding, with the
        features' linear part folded into the first layer.

        The feature extractor gives the plan's features as a linear map of the waypoints plus
        per-sample summaries (:meth:`~risk_models.features.FeatureExtractor.for_plan`); the first
        layer is folded onto that map once per plan, in float64 (:func:`_first_layer_blocks`).
        Per iteration the first layer is then one ``(N, 3P + 4) @ (3P + 4, H)`` product of the
        relative waypoints and the 4 sample-dependent summaries, plus the heading blend when the
        start is slower than twice ``heading_speed`` (else the heading is ``v(0)``'s, constant,
        and folded as well). The plan-time inputs (``context.inputs``, when the spec has
        ``plan_inputs``) are constants of the plan: folded into the first layer's bias, no cost
        per sample."""
        plan = self.features.for_plan(context)  # validates the horizon
        n_in = plan.n_inputs
        C, bias = _first_layer_blocks(self._folded64[0], plan, self.spec.plan_inputs)  # (3, n_in, H), (3, H)
        H = C.shape[-1]
        dtype, dev = context.t.dtype, context.t.device
        layers = self._params(dtype, dev)[1:]
        last_w, last_b = layers[-1]
        beta, head = 1.0 / self.scale, self._fused_head(context)
        if plan.heading is not None:  # the heading is v(0)'s for every sample: fold the rotation too
            h = plan.heading
            first_w = h[0] * C[0] + h[1] * C[1] + C[2]  # (3P + 4, H)
            first_b = h[0] * bias[0] + h[1] * bias[1] + bias[2]
        else:
            first_w = C.permute(1, 0, 2).reshape(n_in, 3 * H)  # cos, sin and rest blocks side by side
            first_b = bias.reshape(3 * H)
        # the first layer's bias as one more input row of ones (no broadcast copy of the bias)
        first = torch.cat([first_w, first_b.unsqueeze(0)]).to(dtype=dtype, device=dev)  # (n_in + 1, H or 3H)

        def first_layer_folded(inp: Tensor) -> Tensor:
            return torch.mm(inp.t(), first)

        def first_layer_blended(inp: Tensor) -> Tensor:
            """The heading blended per sample, applied to the cos / sin blocks."""
            g = torch.mm(inp.t(), first)  # (N, 3H)
            hd = plan.heading_of(inp)
            return torch.addcmul(g[:, 2 * H :], hd[:, :1], g[:, :H]).addcmul_(hd[:, 1:], g[:, H : 2 * H])

        first_layer = first_layer_folded if plan.heading is not None else first_layer_blended  # once per plan

        def bound(s) -> Tensor:
            # the inputs transposed, (n_in + 1, N): contiguous rows, written without strided copies
            inp = plan.inputs(s, s.buffer("mlp_inputs", (n_in + 1, s.N)))
            inp[n_in].fill_(1.0)
            h = first_layer(inp).relu_()
            for wl, bl in layers[:-1]:
                h = torch.addmm(bl, h, wl).relu_()
            return head(torch.nn.functional.softplus(torch.addmm(last_b, h, last_w), beta=beta))

        return bound

    # ---------------------------------------------------------------- checkpoint interface
    def tensors(self) -> dict[str, Tensor]:
        out = {}
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            out[f"layers.{i}.weight"] = w
            out[f"layers.{i}.bias"] = b
        return out

    def config(self) -> dict:
        return {
            "hidden": list(self.hidden),
            "quantiles": list(self.taus),
            "level": self.level,
            "n_features": self.spec.n_features,
            "feature_spec": self.spec.to_dict(),
            "normalisation": {
                "mean": [float(v) for v in self.mean.tolist()],
                "std": [float(v) for v in self.std.tolist()],
                "output_scale": self.scale,
            },
        }

    @classmethod
    def _n_outputs(cls, config: dict) -> int:
        return len(config["quantiles"])

    @classmethod
    def expected_shapes(cls, config: dict) -> dict[str, tuple]:
        hidden = config["hidden"]
        if not isinstance(hidden, (list, tuple)) or not isinstance(config["quantiles"], (list, tuple)):
            validate.fail("hidden and quantiles", "lists", (hidden, config["quantiles"]))
        dims = (
            [validate.integer(config["n_features"], "n_features", min=1)]
            + [validate.integer(h, f"hidden[{i}]", min=1) for i, h in enumerate(hidden)]
            + [cls._n_outputs(config)]
        )
        out = {}
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
            out[f"layers.{i}.weight"] = (b, a)
            out[f"layers.{i}.bias"] = (b,)
        return out

    @classmethod
    def from_tensors(cls, tensors: dict[str, Tensor], config: dict) -> MLPRisk:
        spec = FeatureSpec.from_dict(config["feature_spec"])
        if spec.n_features != int(config["n_features"]):
            raise ValueError(f"n_features {config['n_features']} does not match the feature spec ({spec.n_features})")
        n = len(config["hidden"]) + 1
        norm = config["normalisation"]
        if not isinstance(norm, dict):
            validate.fail("normalisation", "a JSON object", norm)
        F = spec.n_features
        mean = torch.tensor(validate.vector(norm["mean"], "normalisation.mean", F), dtype=torch.float32)
        std = torch.tensor(validate.vector(norm["std"], "normalisation.std", F, positive=True), dtype=torch.float32)
        return cls(
            spec,
            [tensors[f"layers.{i}.weight"] for i in range(n)],
            [tensors[f"layers.{i}.bias"] for i in range(n)],
            mean,
            std,
            validate.number(norm["output_scale"], "normalisation.output_scale", positive=True),
            config["quantiles"],
            config["level"],
        )

    def __repr__(self) -> str:
        return f"MLPRisk(F={self.spec.n_features}, hidden={self.hidden}, quantiles={self.taus}, level={self.level})"
