"""Trajectory -> feature tensors for the risk models (translation and yaw invariant).

One function, :func:`trajectory_features`, turns a :class:`~torch_mppi.trajectory.TrajectoryBatch`
``(N, K, 3)`` into features ``(N, F)``: the training code calls it (through
:func:`dataset_features`) on the collected trajectories, and the planner's per-plan form
(:meth:`FeatureExtractor.for_plan`) gives the same features (Performance, below).

Feature spec (``FeatureSpec(n_grid=G, horizon=H)``, version ``risk_features/v1``):

* **Frame.**  Gravity-aligned (z stays world z-up) and rotated about z to the initial heading,
  so the features are invariant to translations and yaw rotations of the trajectory.  The heading
  is the horizontal (xy) initial velocity ``v(0)`` when ``|v_xy(0)| >= 2 heading_speed``
  (default 0.1 m/s); below ``heading_speed`` it is the horizontal mean velocity over the horizon,
  i.e. the direction to the end point (the vehicle starts at rest), itself replaced by world x
  below ``heading_mean_speed`` (0.02 m/s = 0.1 m over 5 s: a vertical or hovering trajectory,
  whose horizontal features are ~0 anyway); between a threshold and twice it the two vectors are
  blended linearly, so the heading is continuous in the trajectory.  The blend weights depend
  on rotation-invariant lengths only, so the heading rotates with the trajectory and the
  features are exactly yaw invariant, except in the world-x fallback region.

* **Grid block** ``3 * (3G + 3)`` values: velocity, acceleration and jerk at ``G`` fixed times
  ``linspace(0, H, G)`` obtained by linear interpolation of the batch's ``K`` samples (so the
  features do not depend on ``K``; grid time 0 holds the initial velocity and acceleration),
  followed by the horizon means of velocity, acceleration and jerk, ``(x(H) - x(0)) / H`` from
  position, velocity and acceleration.  Order: all rotated-x components (vel grid, acc grid,
  jerk grid, 3 means), then all rotated-y, then all z.

* **Summaries** (6 values, from the batch's own ``K`` samples, so maxima are not smoothed by
  the grid): ``v_max, a_max, j_max`` (max norms), ``a_perp_max = max |v x a| / sqrt(|v|^2 + eps^2)``
  (the largest centripetal acceleration = curvature x speed^2, regularised at rest),
  ``|v(0)|``, ``|a(0)|``.

``F = 9 (G + 1) + 6`` (114 for the default ``G = 11``).  :func:`feature_names` lists them.

The horizon means use the batch's own span ``t[-1] - t[0]`` (= ``H`` for the trained horizon).

Performance: everything that depends only on ``t`` (gather rows and blend weights) is computed
once per distinct ``t`` by a :class:`FeatureExtractor`, which keeps it for the last few ``t``
(keyed on the values, dtype and device of ``t``: a ``torch.equal`` against a stored copy, so an
in-place change of ``t`` is seen).  :class:`~risk_models.mlp.MLPRisk` holds one, so the planner
(same ``t`` every iteration) pays one small comparison per call.  A call is one gather plus ~35
small elementwise / reduction ops, no GEMM, no reductions over the size-3 axis (slow on CPU).
The planner does not call it per iteration. :meth:`FeatureExtractor.for_plan` gives the same
features in the planner's time-major layout (:class:`torch_mppi.samples.Samples`), as a
:class:`PlanFeatures`: their linear part as a map of the waypoints, fixed for one plan, and the
per-sample summaries and heading as functions of the samples; :meth:`risk_models.mlp.MLPRisk.fused`
folds that map into the MLP's first layer once per plan; equal to float32 rounding
(``tests/test_hotpath.py``).  :func:`trajectory_features` is the uncached one-off form.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from torch_mppi import validate
from torch_mppi.estimator import PlanInputs  # a planner concept, re-exported here
from torch_mppi.trajectory import TrajectoryBatch

if TYPE_CHECKING:
    from torch_mppi.samples import PlanContext, Samples

__all__ = [
    "FeatureSpec",
    "FEATURE_VERSION",
    "PlanInputs",
    "PLAN_INPUT_NAMES",
    "plan_inputs_matrix",
    "rotate_plan_inputs",
    "FeatureExtractor",
    "PlanFeatures",
    "trajectory_features",
    "feature_names",
    "dataset_features",
    "max_speed",
]

FEATURE_VERSION = "risk_features/v1"
_N_SUMMARY = 6
#: the plan-time inputs (:class:`PlanInputs`) appended to the features when
#: ``FeatureSpec.plan_inputs``: position and velocity tracking error in the heading frame, window
PLAN_INPUT_NAMES = ("e_pos_x", "e_pos_y", "e_pos_z", "e_vel_x", "e_vel_y", "e_vel_z", "window_s")
N_PLAN_INPUTS = len(PLAN_INPUT_NAMES)


@dataclass(frozen=True)
class FeatureSpec:
    """What :func:`trajectory_features` computes (stored in every checkpoint).

    Attributes:
        n_grid: number ``G >= 2`` of feature times ``linspace(0, horizon, G)``.
        horizon: span [s] of the feature grid; the batch's ``t`` must cover ``[0, horizon]``.
            The paper's trajectories: ``P * T = 2 * 2.5 = 5 s``.
        heading_speed, heading_mean_speed: thresholds [m/s] of the heading choice (module doc).
        eps_speed: regulariser [m/s] of the curvature summaries.
        version: feature code version; a checkpoint with another version is refused.
    """

    n_grid: int = 11
    horizon: float = 5.0
    heading_speed: float = 0.05
    heading_mean_speed: float = 0.02
    eps_speed: float = 0.1
    version: str = FEATURE_VERSION
    plan_inputs: bool = False
    default_window: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "n_grid", validate.integer(self.n_grid, "FeatureSpec.n_grid", min=2))
        names = ("horizon", "heading_speed", "heading_mean_speed", "eps_speed", "default_window")
        for name in names:
            object.__setattr__(self, name, validate.number(getattr(self, name), f"FeatureSpec.{name}", positive=True))
        if self.version != FEATURE_VERSION:
            validate.fail("FeatureSpec.version", f"{FEATURE_VERSION!r} (this code)", self.version)
        object.__setattr__(self, "plan_inputs", validate.boolean(self.plan_inputs, "FeatureSpec.plan_inputs"))

    @property
    def n_trajectory_features(self) -> int:
        """``9 (G + 1) + 6``: the features of the trajectory alone."""
        return 9 * (self.n_grid + 1) + _N_SUMMARY

    @property
    def n_features(self) -> int:
        """``F = 9 (G + 1) + 6``, plus the 7 plan-time inputs when ``plan_inputs``."""
        return self.n_trajectory_features + (N_PLAN_INPUTS if self.plan_inputs else 0)

    def grid(self) -> np.ndarray:
        """Feature times ``(G,)`` [s], float64."""
        return np.linspace(0.0, self.horizon, self.n_grid)

    def to_dict(self) -> dict:
        """The spec as stored in a checkpoint; a spec without plan inputs is written as before
        (v0.3's keys), so old and new files of the same model are alike."""
        d = asdict(self)
        if not self.plan_inputs:
            d.pop("plan_inputs"), d.pop("default_window")
        return d

    @classmethod
    def from_dict(cls, d: dict) -> FeatureSpec:
        if not isinstance(d, dict):
            raise ValueError(f"feature spec must be a JSON object, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"feature spec has unknown keys {sorted(unknown)}")
        return cls(**d)


def feature_names(spec: FeatureSpec = FeatureSpec()) -> list[str]:
    """Human-readable names of the ``F`` features, in order."""
    rows = [f"{q}@{tg:.3g}s" for q in ("vel", "acc", "jerk") for tg in spec.grid()]
    rows += ["vel@mean", "acc@mean", "jerk@mean"]
    names = [f"{r}_{a}" for a in "xyz" for r in rows]
    names += ["v_max", "a_max", "j_max", "a_perp_max", "speed0", "acc0"]
    return names + (list(PLAN_INPUT_NAMES) if spec.plan_inputs else [])


# --------------------------------------------------------------------------- plan-time inputs
def plan_inputs_matrix(inputs, n: int, spec: FeatureSpec, dtype) -> Tensor:
    """``(n, 7)`` raw plan inputs (world frame) from ``None`` (no tracking error, the spec's
    ``default_window``), a :class:`PlanInputs`, or an array ``(7,)`` / ``(n, 7)``."""
    if inputs is None:
        inputs = PlanInputs(window=spec.default_window)
    x = inputs.vector(dtype) if isinstance(inputs, PlanInputs) else torch.as_tensor(inputs, dtype=dtype)
    if x.shape == (N_PLAN_INPUTS,):
        x = x.expand(n, N_PLAN_INPUTS)
    if tuple(x.shape) != (n, N_PLAN_INPUTS):
        raise ValueError(f"plan inputs must have shape (7,) or ({n}, 7), got {tuple(x.shape)}")
    if not bool(torch.isfinite(x).all()):
        raise ValueError("plan inputs must be finite")
    return x


def rotate_plan_inputs(x: Tensor, heading: Tensor) -> Tensor:
    """``(n, 7)`` plan inputs with their x, y components rotated into the heading frame
    ``(cos, sin)`` ``(n, 2)`` (``x' = c x + s y``, ``y' = c y - s x``, as the features)."""
    co, si = heading[:, 0], heading[:, 1]
    out = x.clone()
    for i in (0, 3):
        out[:, i] = co * x[:, i] + si * x[:, i + 1]
        out[:, i + 1] = co * x[:, i + 1] - si * x[:, i]
    return out


# --------------------------------------------------------------------------- cached constants
class _Consts:
    """Per-(spec, t, dtype, device) constants of the hot path (built once per distinct ``t``).

    The hot path reads ``full (N, 4K, 3)``: ``[pos; vel; acc; jerk]`` stacked along time
    (a free view of the planner's and ``TrajectoryBatch.from_coefficients``' memory layout).
    ``Z = full[:, rows_a] * wa + full[:, rows_b] * wb`` gives, in one gather and two fused ops,
    the ``3G`` interpolated rows (vel, acc, jerk on the grid) and the 3 horizon means
    ``(x(end) - x(0)) / span`` of vel, acc, jerk (exact, from pos, vel, acc).
    """

    __slots__ = (
        "rows",
        "R",
        "wa",
        "wb",
        "wa_row",
        "wb_row",
        "head_rows",
        "inv_w",
        "minus1",
        "x_axis",
        "ones3",
        "K",
        "eps2",
        "rows_np",
        "w_np",
        "heading_np",
    )

    def __init__(self, spec: FeatureSpec, t: Tensor):
        t64 = t.detach().to("cpu", torch.float64).numpy()
        K = t64.shape[0]
        tol = 1e-6 * max(spec.horizon, 1.0)
        if K < 2 or not np.all(np.diff(t64) > 0):
            raise ValueError(f"batch.t must hold K >= 2 strictly increasing times, got {t64.tolist()[:8]}...")
        if t64[0] > tol or t64[-1] < spec.horizon - tol:
            raise ValueError(
                f"batch.t covers [{t64[0]:g}, {t64[-1]:g}] s but the risk model's feature grid spans "
                f"[0, {spec.horizon:g}] s (FeatureSpec.horizon); plan with the horizon the model was trained on"
            )
        G = spec.n_grid
        tg = spec.grid()
        j = np.clip(np.searchsorted(t64, tg, side="right") - 1, 0, K - 2)
        lam = np.clip((tg - t64[j]) / (t64[j + 1] - t64[j]), 0.0, 1.0)
        span = t64[-1] - t64[0]
        rows_a, rows_b, wa, wb = [], [], [], []
        for q in (1, 2, 3):  # vel, acc, jerk blocks
            rows_a += list(q * K + j)
            rows_b += list(q * K + j + 1)
            wa += list(1.0 - lam)
            wb += list(lam)
        for q in (0, 1, 2):  # mean of the derivative of pos, vel, acc: (x(end) - x(0)) / span
            rows_a.append(q * K)
            rows_b.append(q * K + K - 1)
            wa.append(-1.0 / span)
            wb.append(1.0 / span)
        dtype, device = t.dtype, t.device
        self.K = K
        self.eps2 = spec.eps_speed**2
        # float64 copies for the features' linear map of one plan's waypoints (PlanFeatures)
        self.rows_np = np.array([rows_a, rows_b])  # (2, R)
        self.w_np = np.array([wa, wb])  # (2, R)
        self.heading_np = (spec.heading_speed, spec.heading_mean_speed, span)
        self.R = len(rows_a)  # 3G + 3
        with torch.inference_mode(False):  # plain tensors, usable in and outside inference mode
            self.rows = torch.tensor(rows_a + rows_b, device=device)
            self.wa = torch.tensor(wa, dtype=dtype, device=device).unsqueeze(-1)  # (R, 1)
            self.wb = torch.tensor(wb, dtype=dtype, device=device).unsqueeze(-1)
            self.wa_row, self.wb_row = self.wa[:, 0].contiguous(), self.wb[:, 0].contiguous()  # (R,)
            # heading candidates, rows of Z: v(0) (row 0), mean velocity (row 3G)
            self.head_rows = torch.tensor([0, 3 * G], device=device)
            # gates: 0 below the threshold, 1 above threshold + ramp (linear in between)
            lo = np.array([spec.heading_speed, spec.heading_mean_speed])
            self.inv_w = torch.tensor(1.0 / lo, dtype=dtype, device=device)  # ramp width = threshold
            self.minus1 = torch.tensor(-1.0, dtype=dtype, device=device)
            self.x_axis = torch.tensor([1.0, 0.0], dtype=dtype, device=device)
            self.ones3 = torch.ones(3, dtype=dtype, device=device)


class FeatureExtractor:
    """:func:`trajectory_features` for one spec, with the ``t``-dependent constants kept for the
    last ``cache_size`` distinct ``t`` (module doc).  ``extractor(batch) -> (..., F)``.

    The key is public state only: a ``t`` matches a stored entry when dtype, device and shape
    agree and ``torch.equal`` holds against the stored copy, so mutating ``t`` in place (or
    passing a new tensor with other values) rebuilds the constants.
    """

    __slots__ = ("spec", "cache_size", "_entries")
    #: ``__call__`` takes ``inputs=`` (:func:`torch_mppi.costs.call_estimator` hands them on)
    takes_plan_inputs = True

    def __init__(self, spec: FeatureSpec = FeatureSpec(), cache_size: int = 4):
        if not isinstance(spec, FeatureSpec):
            validate.fail("spec", "a FeatureSpec", spec, TypeError)
        self.spec = spec
        self.cache_size = validate.integer(cache_size, "cache_size", min=1)
        self._entries: list = []  # [(t copy, _Consts)], most recent first

    def constants(self, t: Tensor) -> _Consts:
        """The constants of sample times ``t (K,)`` (built, validated and stored on a miss)."""
        entries = self._entries
        for i, (tc, c) in enumerate(entries):
            if tc.dtype == t.dtype and tc.device == t.device and tc.shape == t.shape and torch.equal(tc, t):
                if i:
                    entries.insert(0, entries.pop(i))
                return c
        c = _Consts(self.spec, t)
        with torch.inference_mode(False):  # a plain copy, comparable in and outside inference mode
            tc = t.detach().clone()
        entries.insert(0, (tc, c))
        del entries[self.cache_size :]
        return c

    def __call__(self, batch: TrajectoryBatch, inputs=None) -> Tensor:
        """Features ``(..., F)``; ``inputs``: the plan inputs (:func:`plan_inputs_matrix`),
        used only when the spec has ``plan_inputs``."""
        return _features(batch, self.spec, self.constants(batch.t), inputs)

    def for_plan(self, context: PlanContext) -> PlanFeatures:
        """The features of the samples of one plan (``context``: its sample map ``A``, times
        ``t`` and start state) in the planner's time-major layout (:class:`PlanFeatures`).

        Raises:
            ValueError: ``context.t`` does not cover ``[0, spec.horizon]`` or is not increasing.
        """
        return PlanFeatures(self.constants(context.t), context, self.spec)

    def __repr__(self) -> str:
        return f"FeatureExtractor({self.spec!r})"


class PlanFeatures:
    """The features of one plan's samples (:meth:`FeatureExtractor.for_plan`), for samples in the
    planner's time-major layout (:class:`torch_mppi.samples.Samples`, built by the plan's sample
    map from its start state): the same features as :func:`trajectory_features`, split into what
    is fixed for the plan and what each sample adds.

    Given the start state ``p0, v0, a0``, every feature but the summaries is linear in the
    waypoints: the ``R = 3G + 3`` grid and mean rows of axis ``c`` are
    ``offset[:, c] + weights @ (r[:, c] - p0[c])`` (relative to ``p0``: the features are
    translation invariant).  The features are these rows' x and y rotated to the heading
    ``(cos, sin)`` (``x' = cos x + sin y``, ``y' = cos y - sin x``), their z, then the 6
    summaries, of which ``|v(0)|, |a(0)|`` are constants of the plan (:attr:`start_norms`) and
    ``v_max, a_max, j_max, a_perp_max`` are per sample (:meth:`inputs`).  The heading is ``v(0)``'s
    for every sample when ``|v_xy(0)| >= 2 heading_speed`` (:attr:`heading`); otherwise it is
    blended per sample with the mean velocity (:meth:`heading_of`; module doc).

    Attributes:
        P: waypoints per sample; R: grid and mean rows per axis; n_inputs: ``3P + 4``, the rows
            that :meth:`inputs` writes.
        weights: ``(R, P)`` float64, the rows' weights of the relative waypoints (every axis).
        offset: ``(R, 3)`` float64, the rows' constant part per axis (from ``v0, a0``).
        start_norms: ``(2,)`` float64, ``|v(0)|, |a(0)|``.
        heading: ``(2,)`` float64, the unit heading of every sample; ``None`` when it is
            blended per sample.
        inputs_raw: ``(7,)`` float64 the plan-time inputs in the world frame (``None`` for a
            spec without them): rotated with the heading like the grid rows, so they fold into
            the first layer's bias.
    """

    __slots__ = (
        "P",
        "R",
        "n_inputs",
        "weights",
        "offset",
        "start_norms",
        "heading",
        "_p0_rows",
        "_eps2",
        "_gate0",
        "_v0xy",
        "_x_axis",
        "_inv_mean_speed",
        "_inv_span",
        "inputs_raw",
    )

    def __init__(self, c: _Consts, context: PlanContext, spec: FeatureSpec | None = None):
        A = context.A.detach().to("cpu", torch.float64)  # (4K, P+3)
        self.P, self.R = context.P, c.R
        self.n_inputs = 3 * self.P + 4
        rows, w = torch.as_tensor(c.rows_np), torch.as_tensor(c.w_np)
        Zmap = w[0, :, None] * A[rows[0]] + w[1, :, None] * A[rows[1]]  # (R, P+3): grid rows + means
        start = context.start.detach().to("cpu", torch.float64).clone()
        start[0] = 0.0  # relative to p0
        self.offset, self.weights = Zmap[:, :3] @ start, Zmap[:, 3:]
        v0, a0 = start[1], start[2]
        self.start_norms = torch.stack([v0.norm(), a0.norm()])
        heading_speed, mean_speed, span = c.heading_np
        self._gate0 = min(max(float(v0[:2].norm()) / heading_speed - 1.0, 0.0), 1.0)
        self.heading = v0[:2] / v0[:2].norm().clamp_min(1e-12) if self._gate0 == 1.0 else None
        dtype, dev = context.t.dtype, context.t.device
        self._p0_rows = context.start[0].clone().repeat(self.P).unsqueeze(-1)  # (3P, 1)
        self._eps2 = c.eps2
        self._x_axis = torch.tensor([1.0, 0.0], dtype=dtype, device=dev)
        self._v0xy = v0[:2].to(dtype=dtype, device=dev)
        self._inv_mean_speed, self._inv_span = 1.0 / mean_speed, 1.0 / span
        # the plan-time inputs (world frame, float64), for a spec with plan_inputs
        self.inputs_raw = (
            plan_inputs_matrix(context.inputs, 1, spec, torch.float64)[0]
            if spec is not None and spec.plan_inputs
            else None
        )

    def inputs(self, s: Samples, out: Tensor) -> Tensor:
        """The per-sample part of the features, written into the rows ``out[:n_inputs]`` of
        ``out (>= n_inputs, N)`` (the samples' dtype) and returned: the relative waypoints
        ``r[n, p, c] - p0[c]`` in row ``3p + c``, then ``v_max, a_max, j_max, a_perp_max``."""
        N, K, P = s.N, s.K, self.P
        torch.sub(s.waypoints.view(N, 3 * P).t(), self._p0_rows, out=out[: 3 * P])
        sq, b = s.sq, s.blocks  # blocks: index 4 c + d
        va = b[1] * b[2]
        va.addcmul_(b[5], b[6]).addcmul_(b[9], b[10])  # v . a (K, N)
        n2v = sq[:K]
        cross2 = torch.addcmul(n2v * sq[K : 2 * K], va, va, value=-1.0).div_(n2v + self._eps2)  # |v x a|^2 / ..
        torch.amax(sq.view(3, K, N), 1, out=out[3 * P : 3 * P + 3])  # max |v|^2, |a|^2, |j|^2
        torch.amax(cross2, 0, out=out[3 * P + 3])
        out[3 * P : self.n_inputs].clamp_(min=0.0).sqrt_()
        return out

    def heading_of(self, inputs: Tensor) -> Tensor:
        """``(N, 2)`` the unit heading ``(cos, sin)`` of each sample from its :meth:`inputs`
        ``(>= n_inputs, N)``: ``v(0)``'s blended with the mean velocity ``(r_P - p0) / span``
        (the samples end at their last waypoint), itself blended with world x (module doc)."""
        i = 3 * (self.P - 1)
        hm = inputs[i : i + 2].t() * self._inv_span  # mean velocity (r_P - p0) / span
        g1 = torch.linalg.vector_norm(hm, dim=-1, keepdim=True).mul_(self._inv_mean_speed).sub_(1.0).clamp_(0.0, 1.0)
        hd = torch.lerp(torch.lerp(self._x_axis, hm, g1), self._v0xy, self._gate0)
        return hd / torch.linalg.vector_norm(hd, dim=-1, keepdim=True).clamp_min_(1e-12)


def _stacked(batch: TrajectoryBatch) -> Tensor:
    """``(N, 4K, 3)`` = ``[pos; vel; acc; jerk]`` along time.  A view when the four tensors are
    consecutive blocks of one buffer with equal strides (``TrajectoryBatch.from_coefficients``'
    contiguous layout and the planner's time-major views), else a copy."""
    pos, vel, acc, jerk = batch.pos, batch.vel, batch.acc, batch.jerk
    K = pos.shape[-2]
    if pos.ndim == 3:
        # one storage (torch keeps one Python object per storage; were it not so, the check would
        # fail safe to the copy), equal strides and consecutive offsets: the blocks of one window
        st, off, step, mem = pos.stride(), pos.storage_offset(), K * pos.stride(1), pos.untyped_storage()
        if (
            step > 0
            and vel.stride() == st
            and acc.stride() == st
            and jerk.stride() == st
            and vel.storage_offset() == off + step
            and acc.storage_offset() == off + 2 * step
            and jerk.storage_offset() == off + 3 * step
            and vel.untyped_storage() is mem
            and acc.untyped_storage() is mem
            and jerk.untyped_storage() is mem
        ):
            return pos.as_strided((pos.shape[0], 4 * K, 3), st).contiguous()  # one copy at most
    return torch.cat([x.reshape(-1, K, 3) for x in (pos, vel, acc, jerk)], 1)


def trajectory_features(batch: TrajectoryBatch, spec: FeatureSpec = FeatureSpec(), inputs=None) -> Tensor:
    """Features ``(..., F)`` of a batch ``(..., K, 3)``, in the batch's dtype (see module doc).

    Plain tensor algebra, no state: the ``t`` constants are rebuilt on every call; repeated
    calls go through a :class:`FeatureExtractor`, which keeps them.
    Feature order: rotated-x of the ``3G + 3`` grid/mean columns, then rotated-y, then z, then
    the 6 summaries (:func:`feature_names` spells it out).

    Raises:
        ValueError: ``batch.t`` does not cover ``[0, spec.horizon]`` or is not increasing.
    """
    return _features(batch, spec, _Consts(spec, batch.t), inputs)


def _features(batch: TrajectoryBatch, spec: FeatureSpec, c: _Consts, inputs=None) -> Tensor:
    lead = batch.pos.shape[:-2]
    K, R = c.K, c.R
    full = _stacked(batch)  # (N, 4K, 3)
    N = full.shape[0]
    sel = full.index_select(1, c.rows)  # (N, 2R, 3)
    Z = torch.addcmul(sel[:, :R] * c.wa, sel[:, R:], c.wb)  # (N, R, 3): grid rows + means
    # heading (cos, sin): v(0)_xy, blended into the mean velocity (direction to the end point)
    # below heading_speed, blended into world x below heading_mean_speed.  The blend weights are
    # functions of rotation-invariant lengths, so the heading rotates with the trajectory.
    H = Z[:, c.head_rows, :2]  # (N, 2, 2): xy of [v(0), v_mean]
    gate = torch.addcmul(c.minus1, torch.linalg.vector_norm(H, dim=-1), c.inv_w).clamp_(0.0, 1.0)  # (N, 2)
    h = torch.lerp(torch.lerp(c.x_axis, H[:, 1], gate[:, 1:]), H[:, 0], gate[:, :1])  # (N, 2)
    h = h / torch.linalg.vector_norm(h, dim=-1, keepdim=True).clamp_min_(1e-12)
    co, si = h[:, 0:1], h[:, 1:2]  # (N, 1)
    zx, zy = Z[..., 0], Z[..., 1]  # (N, R)
    xr = torch.addcmul(co * zx, si, zy)  # x' = c x + s y
    yr = torch.addcmul(co * zy, si, zx, value=-1.0)  # y' = c y - s x
    # summaries from the batch's own samples
    b = full[:, K:]  # (N, 3K, 3): vel, acc, jerk
    n2 = torch.matmul(b * b, c.ones3)  # (N, 3K): |v|^2, |a|^2, |j|^2
    n2v = n2[:, :K]
    va = torch.matmul(b[:, :K] * b[:, K : 2 * K], c.ones3)  # (N, K): v . a
    cross2 = torch.addcmul(n2v * n2[:, K : 2 * K], va, va, value=-1.0)  # |v x a|^2
    summ = (
        torch.cat(
            (n2.view(N, 3, K).amax(-1), (cross2 / (n2v + c.eps2)).amax(-1, keepdim=True), n2[:, 0 : K + 1 : K]), -1
        )
        .clamp_(min=0.0)
        .sqrt_()
    )  # (N, 6)
    parts = [xr, yr, Z[..., 2], summ]
    if spec.plan_inputs:
        parts.append(rotate_plan_inputs(plan_inputs_matrix(inputs, N, spec, summ.dtype), h))
    return torch.cat(parts, -1).reshape(*lead, spec.n_features)


def max_speed(batch: TrajectoryBatch) -> Tensor:
    """``v_max (...)``: the largest speed over the batch's samples (what ``VmaxLinear`` reads)."""
    return torch.linalg.vector_norm(batch.vel, dim=-1).amax(dim=-1)


def dataset_features(
    coefficients, T, t, spec: FeatureSpec = FeatureSpec(), chunk: int = 4096, dtype=torch.float32, inputs=None
) -> Tensor:
    """Features ``(M, F)`` of stored trajectories, through the planner's own code path.

    Args:
        coefficients: ``(M, P, 6, 3)`` min-jerk coefficients (the collected dataset's).
        T: segment duration [s]; ``t (K,)``: sample times (the dataset's).
        spec: the feature spec; ``chunk``: trajectories per batch (bounds memory).
        dtype: dtype in which trajectories and features are computed (float32, as the planner).
        inputs: ``(M, 7)`` raw plan inputs (:func:`plan_inputs_matrix`; world frame), for a spec
            with ``plan_inputs``; ``None``: none known (zero error, the default window).
    """
    fe = FeatureExtractor(spec)
    return over_stored(fe, coefficients, T, t, chunk, dtype, empty=(spec.n_features,), inputs=inputs)


def over_stored(
    fn, coefficients, T, t, chunk: int = 4096, dtype=torch.float32, empty: tuple = (), inputs=None
) -> Tensor:
    """``fn(batch)`` over stored trajectories ``coefficients (M, P, 6, 3)`` sampled at ``t (K,)``
    as :class:`TrajectoryBatch` es of ``chunk`` trajectories (the planner's code path), concatenated
    along the first axis. ``empty``: trailing shape of the result when ``M = 0``. ``inputs``
    ``(M, 7)``: per-trajectory plan inputs handed on as ``fn(batch, inputs=...)``
    (:func:`torch_mppi.costs.call_estimator`)."""
    from torch_mppi.costs import call_estimator

    coeffs = torch.as_tensor(np.asarray(coefficients) if not isinstance(coefficients, Tensor) else coefficients)
    if coeffs.ndim != 4 or coeffs.shape[-2:] != (6, 3):
        raise ValueError(f"coefficients must have shape (M, P, 6, 3), got {tuple(coeffs.shape)}")
    chunk = validate.integer(chunk, "chunk", min=1)
    coeffs = coeffs.to(dtype)
    t = torch.as_tensor(np.asarray(t) if not isinstance(t, Tensor) else t, dtype=dtype)
    if inputs is not None:
        inputs = torch.as_tensor(np.asarray(inputs) if not isinstance(inputs, Tensor) else inputs, dtype=dtype)
        if tuple(inputs.shape) != (coeffs.shape[0], N_PLAN_INPUTS):
            raise ValueError(f"inputs must have shape ({coeffs.shape[0]}, 7), got {tuple(inputs.shape)}")
    with torch.no_grad():
        out = [
            call_estimator(
                fn,
                TrajectoryBatch.from_coefficients(coeffs[i : i + chunk], float(T), t),
                None if inputs is None else inputs[i : i + chunk],
            )
            for i in range(0, coeffs.shape[0], chunk)
        ]
    return torch.cat(out, 0) if out else torch.zeros(0, *empty, dtype=dtype)
