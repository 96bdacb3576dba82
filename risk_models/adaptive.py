"""Online recalibration in flight: adaptive conformal inference on the bound's offset.

:class:`AdaptiveConformal` wraps a (usually already split-conformal calibrated) estimator and
adds an offset [m] that it updates after every executed segment from whether the flown tracking
error exceeded the bound the planner used (Gibbs & Candès 2021, "Adaptive conformal inference
under distribution shift", on an additive offset: the "quantile tracking" form of Angelopoulos,
Candès & Tibshirani 2023, "Conformal PID control")::

    d_hat_t      = max(0, estimator(plan_t) + offset_t)         (what the planner sees)
    err_t        = 1[d_flown_t > d_hat_t]                       (after segment t is flown)
    offset_{t+1} = offset_t + gamma * (err_t - alpha)

One call per executed segment: ``model.update(d_flown, d_hat)`` (or ``model.observe(covered)``);
the next ``model(batch)`` -- the planner's next plan -- uses the new offset. A miss raises the
bound by ``gamma (1 - alpha)``, a hit lowers it by ``gamma alpha``: at the target rate the two
balance.

Step size ``gamma`` [m]. Default rule: ``gamma = GAMMA_FRACTION * scale`` with
``GAMMA_FRACTION = 0.05`` and ``scale`` [m] the bound's scale: the ``scale`` argument if given
(e.g. the calibrated model's mean bound from its checkpoint metrics), else the first bound
``d_hat`` passed to :meth:`update`. Trade-off: after a shift that needs the offset to grow by
``Delta``, the bound catches up in about ``Delta / (gamma (1 - alpha))`` segments (~21 for a
doubling of the error with the default), and the bound jitters by ``~gamma`` (5 % of scale);
the long-run coverage error below is ``<= (B + gamma) / (gamma T)`` (~21 / T for ``B ~ scale``).

Guarantee (deterministic, for *any* sequence of errors; the argument of Gibbs & Candès'
Prop. 4.1, on the offset): if the scores ``s_t = d_flown_t - estimator(plan_t)`` lie in an
interval of length ``B`` and the offset starts in it, the offset stays in it widened by
``gamma`` (above it every segment is a hit, below it a miss), and over any ``T``
consecutive updates the miss rate satisfies ``|mean(err) - alpha| = |offset_end - offset_start|
/ (gamma T) <= (B + gamma) / (gamma T)``. (The clamp at 0 only matters when the offset is far
below every bound; it then turns hits into misses, which raise the offset, so the bound never
goes negative and the argument is unchanged.)

``variant="ratio"`` adapts a *factor* instead of an offset (issue 28): ``d_hat_t = max(0,
estimator(plan_t)) * exp(theta_t)`` with ``theta_{t+1} = theta_t + eta (err_t - alpha)`` in log
units. The same argument (on ``theta``, with the log of the window's ratio score as the score)
gives the same long-run guarantee, and the step scales itself with the bound: a miss widens the
tube by ``exp(eta (1 - alpha))`` (x1.33 at the default ``eta = RATIO_ETA = 0.3``), so a shift from
millimetres to centimetres is followed in a few windows, where a fixed additive step of about
1 mm needs tens. It is the form for a tube: the whole tube is scaled, its shape kept.

``variant="pid"`` adds the conformal-PID integrator (Angelopoulos et al. 2023, Sec. 2.2):
``offset = q_t + r_t(S_t)`` with ``q_t`` the quantile tracking above, ``S_t = sum_{i<=t}
(err_i - alpha)`` and the saturation ``r_t(x) = k_i * tan(x log(t) / (t c_sat))``, its argument
clipped to ``[-1.5, 1.5]`` rad (a large but finite bound instead of the paper's infinity, so a
plan stays computable). It reacts faster to a sustained shift; the guarantee above is the
quantile-tracking part's.

Which guarantee holds where (copied to the README):

* **Split conformal** (:class:`~risk_models.Calibrated`): marginal coverage ``P(d_H <= d_hat)
  >= 1 - alpha`` on trajectories *exchangeable with the calibration set* (same vehicle,
  controller, disturbances and trajectory distribution as the collected data), averaged over the
  draw of the calibration set. Under a shift (wind, payload, another vehicle) it promises
  nothing.
* **Adaptive conformal** (this module): *long-run* coverage under *arbitrary* shift: the miss
  rate over the executed segments of a run tends to ``alpha``, within ``(B + gamma) / (gamma T)``
  after ``T`` segments, whatever the errors do. It is a frequency statement over time; at a
  given moment right after a shift the bound can be too small for a while (about ``Delta /
  (gamma (1 - alpha))`` segments).
* **Neither** makes a promise about an individual flight or segment: a given segment can exceed
  its bound (a fraction ``alpha`` of them are meant to), and a short flight can see more misses
  than ``alpha``.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from torch_mppi import validate
from torch_mppi.estimator import DerivedBound, call_estimator, fused_estimator
from torch_mppi.trajectory import TrajectoryBatch

__all__ = ["AdaptiveConformal", "GAMMA_FRACTION", "RATIO_ETA", "VARIANTS"]

GAMMA_FRACTION = 0.05
#: the ``ratio`` variant's step [log units]: chosen on dev (docs/results/README.md, "Shift")
RATIO_ETA = 0.3
VARIANTS = ("aci", "pid", "ratio")
_PID_CLIP = 1.5  # [rad] bound of the tan argument of the PID saturation
#: the attributes that change with updates (:meth:`AdaptiveConformal.snapshot`)
_STATE = ("gamma", "scale", "k_i", "_q", "_integral", "offset", "_log", "factor", "n_updates", "n_covered")


def _alpha(alpha) -> float:
    a = validate.number(alpha, "alpha")
    if not 0.0 < a < 1.0:
        validate.fail("alpha", "in (0, 1)", alpha)
    return a


def _values(x, name: str) -> np.ndarray:
    if isinstance(x, Tensor):
        x = x.detach().cpu().double().numpy()
    if isinstance(x, (bool, np.bool_)):
        validate.fail(name, "a number or a 1-D array of numbers [m]", x)
    try:
        a = np.atleast_1d(np.asarray(x, dtype=np.float64))
    except (TypeError, ValueError):
        validate.fail(name, "a number or a 1-D array of numbers [m]", x)
    if a.ndim != 1 or not np.all(np.isfinite(a)) or np.any(a < 0):
        validate.fail(name, "finite and >= 0 (a number or a 1-D array) [m]", x)
    return a


class AdaptiveConformal(DerivedBound):
    """``RiskEstimator``: ``max(0, estimator(batch) + offset)`` [m], ``offset`` updated online
    (module doc).

    Args:
        estimator: any ``RiskEstimator`` (typically ``risk_models.load(...)``: calibrated).
        alpha: target miss rate in (0, 1).
        gamma: step size [m] > 0; ``None``: ``gamma_fraction * scale`` (module doc).
        scale: the bound's scale [m] > 0 for the default ``gamma``; ``None``: the first ``d_hat``
            given to :meth:`update` (then ``gamma`` is fixed from there on).
        gamma_fraction: the default rule's fraction (``GAMMA_FRACTION = 0.05``).
        offset: initial offset [m] (0: start from the wrapped estimator's calibration).
        variant: ``"aci"`` (quantile tracking), ``"pid"`` (plus the conformal-PID integrator) or
            ``"ratio"`` (a factor on the bound, adapted in log units with step ``eta``).
        eta: the ``ratio`` variant's step (log units, default :data:`RATIO_ETA`).
        k_i, c_sat: the PID integrator's gain [m] (``None``: ``scale``, i.e. ``gamma /
            gamma_fraction``) and saturation constant.

    State (public, read-only by convention): ``offset`` [m], ``n_updates``, ``n_covered``,
    ``coverage_so_far`` (``n_covered / n_updates``, NaN before the first update), ``gamma``
    (``None`` until known).
    """

    kind = "adaptive_conformal"

    def __init__(
        self,
        estimator,
        alpha: float = 0.05,
        gamma: float | None = None,
        *,
        scale: float | None = None,
        gamma_fraction: float = GAMMA_FRACTION,
        offset: float = 0.0,
        variant: str = "aci",
        k_i: float | None = None,
        c_sat: float = 2.0,
        eta: float = RATIO_ETA,
    ):
        super().__init__(estimator)
        self.alpha = _alpha(alpha)
        self.gamma_fraction = validate.number(gamma_fraction, "gamma_fraction", positive=True)
        self.scale = None if scale is None else validate.number(scale, "scale", positive=True)
        self._gamma0 = None if gamma is None else validate.number(gamma, "gamma", positive=True)
        self.initial_offset = validate.number(offset, "offset")
        self.variant = validate.one_of(variant, "variant", VARIANTS)
        self.eta = validate.number(eta, "eta", positive=True, max=10.0)
        self._k_i0 = None if k_i is None else validate.number(k_i, "k_i", positive=True)
        self.c_sat = validate.number(c_sat, "c_sat", positive=True)
        self.reset()

    # ---------------------------------------------------------------- state
    def reset(self) -> None:
        """Back to the initial offset, no updates (``gamma`` from ``scale=None`` is re-learned)."""
        self.gamma = (
            self._gamma0
            if self._gamma0 is not None
            else (None if self.scale is None else self.gamma_fraction * self.scale)
        )
        self.k_i = self._k_i0
        self._q = self.initial_offset  # quantile-tracking part
        self._integral = 0.0  # sum of (err - alpha)
        self.offset = self.initial_offset
        self._log, self.factor = 0.0, 1.0  # the ratio variant's log factor and factor
        self.n_updates = 0
        self.n_covered = 0

    def snapshot(self) -> dict:
        """Everything :meth:`restore` needs to undo later updates (a plain dict)."""
        return {k: getattr(self, k) for k in _STATE}

    def restore(self, snapshot: dict) -> None:
        """Back to the state of an earlier :meth:`snapshot` (e.g. an update made for a segment
        whose successor plan was not sent)."""
        if not isinstance(snapshot, dict) or set(snapshot) != set(_STATE):
            validate.fail("snapshot", "a dict from AdaptiveConformal.snapshot()", snapshot)
        for k in _STATE:
            setattr(self, k, snapshot[k])

    @property
    def state_key(self) -> tuple[float, float]:
        """What the bounds depend on besides the trajectory (the offset and factor): a planner
        recomputes what it derives from this estimator (its hover bound) only when it changes."""
        return (self.offset, self.factor)

    @property
    def coverage_so_far(self) -> float:
        """Fraction of updates whose flown error was within the bound (NaN before any)."""
        return self.n_covered / self.n_updates if self.n_updates else math.nan

    def state(self) -> dict:
        """The state as a JSON-ready dict (for logs and results files)."""
        return {
            "kind": self.kind,
            "variant": self.variant,
            "alpha": self.alpha,
            "gamma_m": self.gamma,
            "offset_m": self.offset,
            **({"eta": self.eta, "factor": self.factor} if self.variant == "ratio" else {}),
            "n_updates": self.n_updates,
            "n_covered": self.n_covered,
            "coverage_so_far": None if not self.n_updates else self.coverage_so_far,
        }

    # ---------------------------------------------------------------- learning
    def observe(self, covered) -> float:
        """Update from one executed segment: ``covered`` = the flown error was within the bound
        the planner used (a bool, or a 1-D array of them in flight order). Returns the new offset."""
        if isinstance(covered, Tensor):
            covered = covered.detach().cpu().numpy()
        c = np.atleast_1d(np.asarray(covered))
        if c.ndim != 1 or c.dtype != np.bool_:
            validate.fail("covered", "a bool or a 1-D array of bools", covered)
        if self.gamma is None and self.variant != "ratio":
            raise ValueError(
                "gamma is unknown: give AdaptiveConformal a gamma or a scale, or call "
                "update(d_flown, d_hat) first (its first d_hat sets the scale)"
            )
        for ok in c.tolist():
            self._step(not ok)
        return self.offset

    def update(self, d_flown, d_hat) -> float:
        """Update from executed segment(s): ``d_flown`` the flown Hausdorff distance [m], ``d_hat``
        the bound [m] the planner used for it (``self(batch)`` at plan time); numbers, or 1-D
        arrays in flight order. A miss is ``d_flown > d_hat``. Returns the new offset."""
        d, b = _values(d_flown, "d_flown"), _values(d_hat, "d_hat")
        if d.shape != b.shape:
            raise ValueError(f"d_flown and d_hat must have the same shape, got {d.shape} and {b.shape}")
        if self.gamma is None:
            if b[0] <= 0:
                validate.fail("d_hat (the first one sets the default gamma's scale)", "> 0", float(b[0]))
            self.scale = float(b[0])
            self.gamma = self.gamma_fraction * self.scale
        return self.observe(d <= b)

    def update_window(self, excess, d_hat) -> float:
        """Update from executed window(s) scored as the bound is calibrated: ``excess`` [m] how
        far each window left the tube it was planned with (``tube_excess`` of a segment record,
        :func:`risk_models.hausdorff.window_excess`: a miss is ``excess > 0``), ``d_hat`` [m] its
        bound (the first one sets the default additive step's scale). Returns the new offset."""
        e = np.atleast_1d(np.asarray(excess, dtype=np.float64))
        b = _values(d_hat, "d_hat")
        if e.ndim != 1 or e.shape != b.shape or not np.all(np.isfinite(e)):
            validate.fail("excess", f"finite numbers, one per d_hat ({b.shape[0]})", excess)
        if self.gamma is None and self.variant != "ratio":
            if b[0] <= 0:
                validate.fail("d_hat (the first one sets the default gamma's scale)", "> 0", float(b[0]))
            self.scale = float(b[0])
            self.gamma = self.gamma_fraction * self.scale
        return self.observe(e <= 0)

    def _step(self, miss: bool) -> None:
        e = (1.0 if miss else 0.0) - self.alpha
        self.n_updates += 1
        self.n_covered += 0 if miss else 1
        if self.variant == "ratio":
            self._log += self.eta * e
            self.factor = math.exp(self._log)
            return
        self._q += self.gamma * e
        if self.variant == "aci":
            self.offset = self._q
            return
        self._integral += e
        t = self.n_updates
        k_i = self.k_i if self.k_i is not None else self.gamma / self.gamma_fraction
        arg = 0.0 if t < 2 else self._integral * math.log(t) / (t * self.c_sat)
        self.offset = self._q + k_i * math.tan(max(-_PID_CLIP, min(_PID_CLIP, arg)))

    # ---------------------------------------------------------------- RiskEstimator
    def apply(self, bound) -> Tensor:
        """Adapted bound from the wrapped estimator's bounds (any shape)."""
        return (torch.as_tensor(bound).clamp_min(0.0) * self.factor + self.offset).clamp_min(0.0)

    def __call__(self, batch: TrajectoryBatch, inputs=None) -> Tensor:
        """``d_hat_H`` of shape ``batch.pos.shape[:-2]`` [m] with the current offset."""
        with torch.no_grad():
            return self.apply(call_estimator(self.estimator, batch, inputs))

    def fused(self, context):
        """The planner's per-plan form (:func:`torch_mppi.estimator.fused_estimator`); the offset
        is read at every call, so an update between plans is seen."""
        inner = fused_estimator(self.estimator, context)
        if self.variant == "ratio":
            return lambda samples: inner(samples).clamp_min(0.0).mul_(self.factor).add_(self.offset).clamp_min_(0.0)
        return lambda samples: (inner(samples) + self.offset).clamp_min_(0.0)

    def __repr__(self) -> str:
        g = "None" if self.gamma is None else f"{self.gamma:.4g}"
        return (
            f"AdaptiveConformal({self.estimator!r}, alpha={self.alpha}, gamma={g}, variant={self.variant!r}, "
            f"offset={self.offset:.4g}, factor={self.factor:.4g}, n_updates={self.n_updates})"
        )
