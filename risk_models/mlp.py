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
from torch_mppi.samples import PlanContext
from torch_mppi.trajectory import TrajectoryBatch

from .features import FeatureExtractor, FeatureSpec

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


class MLPRisk:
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
        j = self._j
        W[-1] = W[-1][: j + 1] * self.scale
        B[-1] = B[-1][: j + 1] * self.scale
        self._folded64 = [(w.t().contiguous(), b) for w, b in zip(W, B)]
        self._by_dtype: dict = {}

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
            out = torch.nn.functional.softplus(torch.addmm(b, h, w), beta=1.0 / self.scale)
            out = out[:, 0] if self._j == 0 else out.sum(-1)
            return out.reshape(lead)

    def __call__(self, batch: TrajectoryBatch) -> Tensor:
        """``d_hat_H`` of shape ``batch.pos.shape[:-2]`` [m], in the batch's dtype."""
        with torch.no_grad():
            return self.predict_features(self.features(batch))

    def fused(self, context: PlanContext):
        """The planner's per-plan form (:func:`torch_mppi.costs.fused_estimator`): the same
        function of the samples as ``self(samples.batch)``, to float32 rounding, with the
        features' linear part folded into the first layer.

        Every feature but the 6 summaries is linear in the waypoints given the start state
        (velocity, acceleration and jerk on the grid, the horizon means), followed by the
        rotation to the heading. So, per plan, in float64: the grid rows as a map of the
        waypoints (relative to ``p0``: the features are translation invariant), times the first
        layer's columns, for the cosine and sine parts of the rotation and for z. Per iteration
        the first layer is then one ``(N, 3P + 4) @ (3P + 4, H)`` product of the waypoints and the
        4 sample-dependent summaries (``v_max, a_max, j_max, a_perp_max``; ``|v(0)|, |a(0)|`` are
        constants), plus the heading blend when the start is slower than twice
        ``heading_speed`` (else the heading is ``v(0)``'s, constant, and folded as well)."""
        c = self.features.constants(context.t)  # validates the horizon
        A = context.A.detach().to("cpu", torch.float64)  # (4K, P+3)
        P, R = context.P, c.R
        rows, w = torch.as_tensor(c.rows_np), torch.as_tensor(c.w_np)
        Zmap = w[0, :, None] * A[rows[0]] + w[1, :, None] * A[rows[1]]  # (R, P+3): grid rows + means
        start = context.start.detach().to("cpu", torch.float64).clone()
        p0 = context.start[0].clone()
        start[0] = 0.0  # relative to p0
        Z0, Zw = Zmap[:, :3] @ start, Zmap[:, 3:]  # (R, 3) constant part per axis, (R, P)
        W1T, b1 = self._folded64[0]
        W1 = W1T.t()  # (H, F), normalisation folded in
        Wx, Wy, Wz, Ws = W1[:, :R], W1[:, R : 2 * R], W1[:, 2 * R : 3 * R], W1[:, 3 * R :]
        u, v, zz = Wx @ Zw, Wy @ Zw, Wz @ Zw  # (H, P)
        H = W1.shape[0]
        n_in = 3 * P + 4
        C = torch.zeros(3, n_in, H, dtype=torch.float64)  # blocks: cos part, sin part, the rest
        for p in range(P):
            C[0, 3 * p], C[0, 3 * p + 1] = u[:, p], v[:, p]
            C[1, 3 * p], C[1, 3 * p + 1] = -v[:, p], u[:, p]
            C[2, 3 * p + 2] = zz[:, p]
        C[2, 3 * P :] = Ws[:, :4].t()  # the sample-dependent summaries
        v0, a0 = start[1], start[2]
        bias = torch.stack(
            [
                Wx @ Z0[:, 0] + Wy @ Z0[:, 1],
                Wx @ Z0[:, 1] - Wy @ Z0[:, 0],
                b1 + Wz @ Z0[:, 2] + Ws[:, 4] * v0.norm() + Ws[:, 5] * a0.norm(),
            ]
        )  # (3, H)
        hs, hms, span = c.heading_np
        gate0 = min(max(float(v0[:2].norm()) / hs - 1.0, 0.0), 1.0)
        dtype, dev = context.t.dtype, context.t.device
        layers = self._params(dtype, dev)[1:]
        last_w, last_b = layers[-1]
        beta, j, eps2 = 1.0 / self.scale, self._j, c.eps2
        if gate0 == 1.0:  # the heading is v(0)'s for every sample: fold the rotation too
            h = v0[:2] / v0[:2].norm().clamp_min(1e-12)
            first_w = h[0] * C[0] + h[1] * C[1] + C[2]  # (3P + 4, H)
            first_b = h[0] * bias[0] + h[1] * bias[1] + bias[2]
        else:
            first_w = C.permute(1, 0, 2).reshape(n_in, 3 * H)  # cos, sin and rest blocks side by side
            first_b = bias.reshape(3 * H)
        # the first layer's bias as one more input row of ones (no broadcast copy of the bias)
        first = torch.cat([first_w, first_b.unsqueeze(0)]).to(dtype=dtype, device=dev)  # (n_in + 1, H or 3H)
        p0_rows = p0.repeat(P).unsqueeze(-1)  # (3P, 1)

        def first_layer_folded(inp: Tensor) -> Tensor:
            return torch.mm(inp.t(), first)

        x_axis = torch.tensor([1.0, 0.0], dtype=dtype, device=dev)
        v0xy = v0[:2].to(dtype=dtype, device=dev)
        inv_hms, inv_span = 1.0 / hms, 1.0 / span

        def first_layer_blended(inp: Tensor) -> Tensor:
            """The heading blended per sample from v(0) and the mean velocity (module doc of
            ``risk_models.features``), applied to the cos / sin blocks."""
            g = torch.mm(inp.t(), first)  # (N, 3H)
            hm = inp[3 * (P - 1) : 3 * (P - 1) + 2].t() * inv_span  # mean velocity (r_P - p0) / span
            g1 = torch.linalg.vector_norm(hm, dim=-1, keepdim=True).mul_(inv_hms).sub_(1.0).clamp_(0.0, 1.0)
            hd = torch.lerp(torch.lerp(x_axis, hm, g1), v0xy, gate0)
            hd = hd / torch.linalg.vector_norm(hd, dim=-1, keepdim=True).clamp_min_(1e-12)
            return torch.addcmul(g[:, 2 * H :], hd[:, :1], g[:, :H]).addcmul_(hd[:, 1:], g[:, H : 2 * H])

        first_layer = first_layer_folded if gate0 == 1.0 else first_layer_blended  # resolved once per plan

        def bound(s) -> Tensor:
            N, K = s.N, s.K
            sq = s.sq
            # the inputs transposed, (n_in + 1, N): contiguous rows, written without strided copies
            inp = s.X.new_empty(n_in + 1, N)
            torch.sub(s.waypoints.view(N, 3 * P).t(), p0_rows, out=inp[: 3 * P])  # relative waypoints
            b = s.blocks  # index 4 c + d
            va = b[1] * b[2]
            va.addcmul_(b[5], b[6]).addcmul_(b[9], b[10])  # v . a (K, N)
            n2v = sq[:K]
            cross2 = torch.addcmul(n2v * sq[K : 2 * K], va, va, value=-1.0).div_(n2v + eps2)  # |v x a|^2 / ..
            torch.amax(sq.view(3, K, N), 1, out=inp[3 * P : 3 * P + 3])  # max |v|^2, |a|^2, |j|^2
            torch.amax(cross2, 0, out=inp[3 * P + 3])
            inp[3 * P : n_in].clamp_(min=0.0).sqrt_()
            inp[n_in].fill_(1.0)
            h = first_layer(inp).relu_()
            for wl, bl in layers[:-1]:
                h = torch.addmm(bl, h, wl).relu_()
            out = torch.nn.functional.softplus(torch.addmm(last_b, h, last_w), beta=beta)
            return out[:, 0] if j == 0 else out.sum(-1)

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

    @staticmethod
    def expected_shapes(config: dict) -> dict[str, tuple]:
        hidden = config["hidden"]
        if not isinstance(hidden, (list, tuple)) or not isinstance(config["quantiles"], (list, tuple)):
            validate.fail("hidden and quantiles", "lists", (hidden, config["quantiles"]))
        dims = (
            [validate.integer(config["n_features"], "n_features", min=1)]
            + [validate.integer(h, f"hidden[{i}]", min=1) for i, h in enumerate(hidden)]
            + [len(config["quantiles"])]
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
