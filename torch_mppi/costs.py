"""Cost terms over a :class:`~torch_mppi.trajectory.TrajectoryBatch` (paper Eq. 10-14).

Every term is a small callable with a ``name`` and a ``weight``; all read the same batch and
return an ``(N,)`` cost (weight already applied), so the planner can sum them and report the
per-term breakdown of the plan it returns (Nav2-style "critics").

Integration rule
----------------
Running costs ``integral_0^{PT} c(t) dt`` are evaluated with the trapezoid rule on the batch's
sample times: ``c (N, K) @ batch.weights (K,)``.  The planner samples K equally spaced times
``t_k = k * P*T / (K-1)``, ``k = 0..K-1`` (both ends included; default K = 51, dt = 0.1 s over the
paper's 5 s horizon).  Terminal costs read the last sample ``t = P*T``.

Terms
-----
* :class:`GoalCost` -- ``w_g ||x(PT) - x_g||`` (Eq. 11).
* :class:`ProgressCost` -- ``w_p integral ||x(t) - x_g|| dt``.  **Our addition to the paper's
  cost**: with the terminal term alone the first waypoint has no cost of its own, so MPPI
  random-walks it (a prototype wandered and never finished a lap).  Rewarding early progress
  pins r1 down and favours reaching the goal sooner.
* Flatness constraints ``C_ct`` (Eq. 12; heavy penalties, zero inside the limits):
  :class:`SpeedLimit` (``||v|| <= v_max``), :class:`ThrustLimit` (``||a + g e3|| <= a_max``: the
  mass-normalised thrust the motors can give), :class:`TiltLimit` (angle between the thrust
  direction ``a + g e3`` and ``e3``), :class:`BodyRateLimit` (``||j|| <= omega_max ||a + g e3||``,
  since ``||j|| / ||a + g e3||`` bounds the roll/pitch rate by differential flatness) and
  :class:`FlightVolume` (metres by which the vehicle's collision sphere leaves the flight
  volume). Each penalty is zero inside its limit and linear in the excess (units in each class).
* :class:`ObstacleCost` -- ``w_obs integral 1[d(x(t)) < r_vehicle + margin] dt`` (Eq. 13), the
  indicator of being inside an obstacle inflated by the vehicle radius (and an optional margin).
* :class:`RiskCost` -- ``w_rho integral rho dt`` with ``rho = max(0, d_hat_H / d_obs - 1)``
  (Eq. 9, 14), ``d_obs(t) = d(x(t)) - r_vehicle`` the clearance of the vehicle's collision sphere
  to the nearest obstacle or flight-volume boundary, and ``d_hat_H (N,)`` from a
  :class:`RiskEstimator`.  Guard: ``d_obs`` is clamped below at ``min_clearance`` (1 mm), so a
  sample already touching an obstacle gets a large finite risk (``~ d_hat_H / 1 mm``) instead of
  a division by zero or a negative, "safe-looking" ratio; the obstacle term penalises it anyway.

Terms that need the distance field read ``batch.distance`` (filled by the planner from the
world's ESDF); call ``batch.with_distance(world.esdf(batch.pos))`` when using them directly.
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

from .trajectory import TrajectoryBatch, _norm3

__all__ = [
    "RiskEstimator",
    "ConstantRisk",
    "CostTerm",
    "RunningCost",
    "TerminalCost",
    "GoalCost",
    "ProgressCost",
    "SpeedLimit",
    "ThrustLimit",
    "TiltLimit",
    "BodyRateLimit",
    "FlightVolume",
    "ObstacleCost",
    "RiskCost",
    "GRAVITY",
]


@runtime_checkable
class RiskEstimator(Protocol):
    """Anything that bounds the tracking error of commanded trajectories.

    ``estimator(batch)`` returns ``d_hat_H`` of shape ``batch.pos.shape[:-2]`` (one bound per
    trajectory) in metres, in the batch's dtype.
    """

    def __call__(self, batch: TrajectoryBatch) -> Tensor: ...


@dataclass(frozen=True)
class ConstantRisk:
    """The simplest :class:`RiskEstimator`: the same bound ``d`` [m] for every trajectory."""

    d: float

    def __post_init__(self):
        if not (isinstance(self.d, (int, float)) and math.isfinite(self.d) and self.d >= 0):
            raise ValueError(f"ConstantRisk.d must be a finite distance >= 0 in metres, got {self.d!r}")

    def __call__(self, batch: TrajectoryBatch) -> Tensor:
        return batch.pos.new_full(batch.pos.shape[:-2], float(self.d))


def _need_distance(batch: TrajectoryBatch, who: str) -> Tensor:
    if batch.distance is None:
        raise ValueError(f"{who} needs batch.distance; build it with batch.with_distance(world.esdf(batch.pos))")
    return batch.distance


class CostTerm(ABC):
    """A weighted cost term. ``term(batch, goal) -> (N,)``; subclasses set ``name``.

    Running terms (:class:`RunningCost`) expose their unweighted ``integrand (N, K)`` so the
    planner can integrate all of them with one product; terminal terms
    (:class:`TerminalCost`) expose their unweighted ``value (N,)``.
    """

    name = "term"

    def __init__(self, weight: float):
        if not isinstance(weight, (int, float)) or not math.isfinite(weight) or weight < 0:
            raise ValueError(f"{type(self).__name__}.weight must be finite and >= 0, got {weight!r}")
        self.weight = float(weight)

    @abstractmethod
    def __call__(self, batch: TrajectoryBatch, goal: Tensor) -> Tensor:
        """Weighted cost ``(N,)`` of every trajectory in ``batch`` for goal ``(3,)``."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(weight={self.weight:g})"


class RunningCost(CostTerm):
    """``weight * integral_0^{PT} integrand(t) dt`` (trapezoid rule on ``batch.weights``)."""

    @abstractmethod
    def integrand(self, batch: TrajectoryBatch, goal: Tensor) -> Tensor:
        """Unweighted integrand ``(N, K)``."""

    def __call__(self, batch, goal):
        return (self.integrand(batch, goal) @ batch.weights) * self.weight


class TerminalCost(CostTerm):
    """``weight * value(x(PT))``."""

    @abstractmethod
    def value(self, batch: TrajectoryBatch, goal: Tensor) -> Tensor:
        """Unweighted terminal value ``(N,)``."""

    def __call__(self, batch, goal):
        return self.value(batch, goal) * self.weight


class GoalCost(TerminalCost):
    """``w_g ||x(PT) - x_g||`` [m] (Eq. 11)."""

    name = "goal"

    def value(self, batch, goal):
        return _norm3(batch.pos[..., -1, :] - goal)


class ProgressCost(RunningCost):
    """``w_p integral ||x(t) - x_g|| dt`` [m s] -- our addition, see the module docstring."""

    name = "progress"

    def integrand(self, batch, goal):
        return _norm3(batch.pos - goal)


class _Limit(RunningCost):
    """Penalty on a limited quantity: zero inside the limit, linear in the excess outside."""

    def __init__(self, weight: float, limit: float):
        super().__init__(weight)
        if not isinstance(limit, (int, float)) or not math.isfinite(limit) or limit <= 0:
            raise ValueError(f"{type(self).__name__}.limit must be positive and finite, got {limit!r}")
        self.limit = float(limit)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(weight={self.weight:g}, limit={self.limit:g})"


class SpeedLimit(_Limit):
    """Excess speed ``max(0, ||v|| - v_max)`` [m/s]."""

    name = "speed"

    def integrand(self, batch, goal):
        return (batch.speed - self.limit).clamp_(min=0)


class ThrustLimit(_Limit):
    """Excess mass-normalised thrust ``max(0, ||a + g e3|| - limit)`` [m/s^2]."""

    name = "thrust"

    def integrand(self, batch, goal):
        return (batch.thrust_norm - self.limit).clamp_(min=0)


class TiltLimit(_Limit):
    """Tilt of the thrust direction beyond ``limit`` [rad] from vertical, measured as
    ``max(0, cos(limit) ||f|| - f_z)`` [m/s^2] (``f = a + g e3``): zero inside the cone, growing
    with the excess, and correct for any sign of ``f_z`` (no division, no arccos)."""

    name = "tilt"

    def __init__(self, weight: float, limit: float):
        super().__init__(weight, limit)
        if self.limit >= math.pi:
            raise ValueError(f"TiltLimit.limit must be below pi rad, got {limit!r}")
        self._cos = math.cos(self.limit)

    def integrand(self, batch, goal):
        return torch.sub(batch.thrust_norm * self._cos, batch.thrust[..., 2]).clamp_(min=0)


class BodyRateLimit(_Limit):
    """Body-rate limit ``omega_max`` [rad/s]. Differential flatness gives
    ``|omega_xy| <= ||j|| / ||a + g e3||``; the penalty is ``max(0, ||j|| - omega_max ||f||)``
    [m/s^3] (no division by a thrust that may vanish)."""

    name = "body_rate"

    def integrand(self, batch, goal):
        return torch.add(batch.jerk_norm, batch.thrust_norm, alpha=-self.limit).clamp_(min=0)


class FlightVolume(RunningCost):
    """Metres by which the vehicle's collision sphere leaves the flight volume (summed over axes)."""

    name = "bounds"

    def __init__(self, weight: float, bounds, radius: float = 0.0):
        super().__init__(weight)
        lo, hi = (torch.as_tensor(b, dtype=torch.float64) for b in bounds)
        if radius < 0 or bool(((hi - lo) <= 2 * radius).any()):
            raise ValueError(f"FlightVolume radius must be >= 0 and fit inside the bounds, got {radius}")
        self._center, self._half = (lo + hi) / 2, (hi - lo) / 2 - radius
        self._cast: dict = {}

    def _constants(self, like: Tensor) -> tuple[Tensor, Tensor]:
        key = (like.dtype, like.device)
        if key not in self._cast:
            self._cast[key] = (self._center.to(device=like.device, dtype=like.dtype),
                               self._half.to(device=like.device, dtype=like.dtype))
        return self._cast[key]

    def integrand(self, batch, goal):
        c, h = self._constants(batch.pos)
        return (batch.pos - c).abs_().sub_(h).clamp_(min=0).sum(dim=-1)


class ObstacleCost(RunningCost):
    """Indicator of being inside an obstacle inflated by ``radius + margin`` (Eq. 13) [s]."""

    name = "obstacle"

    def __init__(self, weight: float, radius: float, margin: float = 0.0):
        super().__init__(weight)
        if radius < 0 or margin < 0:
            raise ValueError(f"ObstacleCost radius and margin must be >= 0, got {radius}, {margin}")
        self.threshold = float(radius + margin)

    def integrand(self, batch, goal):
        d = _need_distance(batch, "ObstacleCost")
        return (d < self.threshold).to(d.dtype)


class RiskCost(RunningCost):
    """``w_rho integral max(0, d_hat_H / d_obs - 1) dt`` (Eq. 9, 14)."""

    name = "risk"

    def __init__(self, weight: float, estimator: RiskEstimator, radius: float, min_clearance: float = 1e-3):
        super().__init__(weight)
        if not callable(estimator):
            raise TypeError(f"RiskCost.estimator must be a RiskEstimator (callable on a TrajectoryBatch), got {estimator!r}")
        if not min_clearance > 0:
            raise ValueError(f"RiskCost.min_clearance must be > 0, got {min_clearance}")
        self.estimator = estimator
        self.radius = float(radius)
        self.min_clearance = float(min_clearance)

    def rho(self, batch: TrajectoryBatch) -> Tensor:
        """The risk measure ``rho (N, K)``."""
        d = _need_distance(batch, "RiskCost")
        d_obs = (d - self.radius).clamp_(min=self.min_clearance)
        d_hat = self.estimator(batch)
        return torch.div(d_hat.unsqueeze(-1), d_obs).sub_(1.0).clamp_(min=0)

    def integrand(self, batch, goal):
        return self.rho(batch)

    def __repr__(self) -> str:
        return f"RiskCost(weight={self.weight:g}, estimator={self.estimator!r})"
