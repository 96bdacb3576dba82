"""Cost terms over a :class:`~torch_mppi.trajectory.TrajectoryBatch` (paper Eq. 10-14).

Every term is a small unit with a ``name`` and a ``weight``; all read the same batch and
``term(batch, goal)`` returns an ``(N,)`` cost (weight applied), so a user can evaluate any of
them alone and the planner reports the per-term breakdown of the plan it returns (Nav2-style
"critics").  Every term is ``weight * integrand @ quadrature (K,)`` with one production integrand,
:meth:`CostTerm.time_major`, on the planner's time-major samples (:mod:`torch_mppi.samples`):
the planner integrates all terms with one product each, and terms that share an integrand (same
``key``: the goal and progress terms both read ``||x(t) - x_g||``) compute it once.  A
:class:`~torch_mppi.trajectory.TrajectoryBatch` from anywhere else is converted to that layout
(:meth:`Samples.from_batch <torch_mppi.samples.Samples.from_batch>`), so a term has one
implementation whatever it is called on; the readable ``(N, K)`` reference forms of the built-in
terms live in the tests (``tests/reference_costs.py``), with the equivalence tests.

Per-plan inputs are **arguments**: once per plan the planner hands every term the plan's
:class:`~torch_mppi.samples.PlanContext` (start state, goal, sample map) and gets back the term's
integrand for that plan (:meth:`CostTerm.prepare`); no term keeps state that a caller must bind
or reset.

Integration rule
----------------
Running costs ``integral_0^{PT} c(t) dt`` use the trapezoid rule on the batch's sample times,
``c (N, K) @ batch.weights (K,)``.  The planner samples K equally spaced times
``t_k = k * P*T / (K-1)``, ``k = 0..K-1`` (both ends included; default K = 51, dt = 0.1 s over the
paper's 5 s horizon).  Terminal costs put all their weight on the last sample, ``t = P*T``.

Terms
-----
* :class:`GoalCost` -- ``w_g D(x(PT))`` (Eq. 11) with ``D`` the distance to the goal.
* :class:`ProgressCost` -- ``w_p integral D(x(t)) dt``.  **Our addition to the paper's
  cost**: with the terminal term alone the first waypoint has no cost of its own, so MPPI
  random-walks it.  Rewarding early progress pins r1 down and favours reaching the goal sooner.

  Both take ``metric``: ``"euclidean"`` (the paper: ``D = ||x - x_g||``) or ``"geodesic"``
  (**our change**: ``D`` = the world's cost-to-go, the length of the shortest collision-free
  path to the goal, :meth:`torch_mppi.world.World.cost_to_go`).  The Euclidean distance has
  local minima behind obstacles -- a plan pulled straight at the goal stops in front of a
  trunk; the cost-to-go decreases along every detour that leads to the goal.  A geodesic term
  looks its goal's field up once per plan (:meth:`CostTerm.prepare`; the world keeps the one
  cache of fields), so its integrand is one ``grid_sample`` lookup, like the ESDF.
* :class:`FlatnessConstraints` -- ``C_ct`` (Eq. 12): by differential flatness the commanded
  thrust and attitude follow from the trajectory, so the speed limit (``||v|| <= v_max``), the
  thrust limit (``||a + g e3|| <= thrust_max``, mass-normalised), the tilt limit (thrust direction
  within ``tilt_max`` of vertical) and the body-rate limit (``||j|| <= omega_max ||a + g e3||``,
  since ``||j|| / ||a + g e3||`` bounds the roll/pitch rate) are checked at every sample time.
  Each penalty is zero inside its limit and linear in the excess; with a heavy weight.
* :class:`FlightVolume` -- metres by which the collision sphere leaves the flight volume.  Not in
  the planner's default cost: the volume's exterior is part of the world's distance field, so
  the obstacle term already penalises leaving it (and the exact check rejects it).
* :class:`ObstacleCost` -- ``w_obs integral 1[d(x(t)) < r_vehicle + margin] dt`` (Eq. 13), the
  indicator of being inside an obstacle (or outside the flight volume) inflated by the vehicle
  radius and an optional margin.
* :class:`PenetrationCost` -- ``w_pen integral max(0, r_vehicle + margin - d(x(t))) dt`` [m s]:
  **our addition**, next to the indicator.  The indicator is flat: every sample in collision
  costs the same, so MPPI has no direction out of an obstacle once all its samples are inside.
  The penetration depth is graded (0 outside, growing linearly inside), so samples that are
  less deep win and the mean is pushed out.
* :class:`RiskCost` -- ``w_rho integral rho dt`` with ``rho = max(0, d_hat_H / d_obs - 1)``
  (Eq. 9, 14), ``d_obs(t) = d(x(t)) - r_vehicle`` the clearance of the vehicle's collision sphere
  to the nearest obstacle or flight-volume boundary, and ``d_hat_H (N,)`` from a
  :class:`RiskEstimator`.  Guard: ``d_obs`` is clamped below at ``min_clearance`` (1 mm), so a
  sample already touching an obstacle gets a large finite risk (``~ d_hat_H / 1 mm``) instead of
  a division by zero or a negative, "safe-looking" ratio; the obstacle term penalises it anyway.

* :class:`BoundClearanceCost` -- ``w_bound integral max(0, min(d_hat, d_obs(0)) - d_obs(t)) dt``
  [m s] (issue #27): the bound-clearance rule of the exact check (:mod:`torch_mppi.safety`) as a
  soft constraint with the same ``d_hat`` and the same ``min(d_hat, d(0))`` form, so that MPPI
  searches where the check will accept; ``d_obs(0)`` is the start's exact clearance.

Terms that need the distance field read the samples' ``distance`` (filled by the planner from
the world's ESDF); call ``batch.with_distance(world.esdf(batch.pos))`` when using them directly.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable
from dataclasses import dataclass

import torch
from torch import Tensor

from . import validate
from .estimator import RiskEstimator, as_estimator, call_estimator, fused_estimator, time_major
from .fields import FieldOptions
from .samples import PlanContext, Samples
from .trajectory import TrajectoryBatch

__all__ = [
    "RiskEstimator",
    "ConstantRisk",
    "CostTerm",
    "GoalCost",
    "ProgressCost",
    "FlatnessConstraints",
    "FlightVolume",
    "ObstacleCost",
    "PenetrationCost",
    "RiskCost",
    "BoundClearanceCost",
    "GOAL_METRICS",
    "fused_estimator",
    "d_hat_fold",
    "call_estimator",
    "batch_context",
]

#: the goal distances of :class:`GoalCost` / :class:`ProgressCost`
GOAL_METRICS = ("euclidean", "geodesic")

#: a term's integrand for one plan: time-major samples -> ``(rows * K, N)``
Integrand = Callable[[Samples], Tensor]


@dataclass(frozen=True)
class ConstantRisk(RiskEstimator):
    """The simplest :class:`~torch_mppi.estimator.RiskEstimator`: the same bound ``d`` [m] for
    every trajectory."""

    d: float
    kind = "constant"

    def __post_init__(self):
        object.__setattr__(self, "d", validate.number(self.d, "ConstantRisk.d [m]", nonneg=True))

    def __call__(self, batch: TrajectoryBatch, inputs=None) -> Tensor:
        return batch.pos.new_full(batch.pos.shape[:-2], float(self.d))

    def fused(self, context: PlanContext):
        """The planner's per-plan form (:func:`fused_estimator`)."""
        d = float(self.d)
        return lambda samples: samples.X.new_full((samples.N,), d)


def _finite(x, name: str, positive: bool = False) -> float:
    return validate.number(x, name, positive=positive, nonneg=not positive)


def _need_distance(samples: Samples, who: str) -> Tensor:
    if samples.distance is None:
        raise ValueError(f"{who} needs batch.distance; build it with batch.with_distance(world.esdf(batch.pos))")
    return samples.distance


class CostTerm:
    """A weighted cost term: ``weight * integrand @ quadrature (K,)``.

    Subclasses set ``name`` and implement :meth:`time_major`, the term's integrand on the
    planner's time-major samples ``(time_major_rows * K, N)`` (``time_major_rows`` blocks of
    ``(K, N)`` that share the quadrature weights); a term whose integrand needs per-plan inputs
    beyond the goal overrides :meth:`prepare` instead. A user term may implement the readable
    ``integrand(batch, goal) -> (N, K)`` on a :class:`~torch_mppi.trajectory.TrajectoryBatch`
    instead (it then reads the samples' batch views, no copy). Running costs integrate over the
    horizon (``quadrature`` = the trapezoid weights); terminal costs set ``terminal = True`` and
    read the last sample only. Terms with equal :attr:`key` have equal integrands, which the
    planner then computes once.
    """

    name = "term"
    terminal = False
    #: ``time_major`` returns ``(time_major_rows * K, N)``: blocks that share the weights (summed)
    time_major_rows = 1

    def __init_subclass__(cls, **kw):
        super().__init_subclass__(**kw)
        own = lambda m: getattr(cls, m) is not getattr(CostTerm, m)  # noqa: E731
        if not (own("time_major") or own("prepare") or own("integrand")):
            raise TypeError(f"{cls.__name__} must implement CostTerm.time_major (or integrand)")

    def __init__(self, weight: float):
        self.weight = _finite(weight, f"{type(self).__name__}.weight")

    @property
    def key(self) -> Hashable:
        """Identifies the integrand: terms with equal keys compute the same integrand."""
        return id(self)

    def time_major(self, samples: Samples, goal: Tensor | None) -> Tensor:
        """The unweighted integrand ``(time_major_rows * K, N)`` on time-major samples."""
        return self.integrand(samples.batch, goal).t()

    def prepare(self, context: PlanContext) -> Integrand:
        """This term's integrand for one plan (``context``: the plan's start, goal and sample
        map), a function of the plan's samples. Called once per ``plan()`` call; the term keeps
        nothing of it."""
        goal, f = context.goal, self.time_major
        return lambda samples: f(samples, goal)

    def distance_need(self, context: PlanContext):
        """What this term reads of the samples' distance, for one plan: ``None`` (nothing), or a
        function ``samples -> float | (N,) tensor`` giving the largest distance [m] at which the
        integrand can be nonzero (``math.inf``: any). The planner's interval clearance is refined
        only below the largest need of the plan's terms (:mod:`torch_mppi.clearance`), so a
        term that reads the distance and does not declare it gets a looser (still lower) bound
        above the other terms' needs (above ``PlannerConfig.clearance_refine`` if none declares
        one)."""
        return None

    def integrand(self, batch: TrajectoryBatch, goal: Tensor | None) -> Tensor:
        """The unweighted integrand ``(N, K)`` of any batch (the time-major one, transposed;
        ``time_major_rows`` blocks summed)."""
        return self._summed(Samples.from_batch(batch), batch_context(batch, goal))

    def _summed(self, samples: Samples, context: PlanContext) -> Tensor:
        I = self.prepare(context)(samples)
        return I.view(self.time_major_rows, samples.K, -1).sum(0).t()

    def cost(self, samples: Samples, context: PlanContext) -> Tensor:
        """Weighted cost ``(N,)`` of ``samples`` in ``context`` (e.g. one
        :meth:`Samples.from_batch <torch_mppi.samples.Samples.from_batch>` shared by all terms)."""
        return (self._summed(samples, context) @ self.quadrature(samples.weights)) * self.weight

    def quadrature(self, weights: Tensor) -> Tensor:
        """Quadrature weights ``(K,)`` given the batch's trapezoid weights."""
        if not self.terminal:
            return weights
        q = torch.zeros_like(weights)
        q[-1] = 1.0
        return q

    def __call__(self, batch: TrajectoryBatch, goal: Tensor | None) -> Tensor:
        """Weighted cost ``(N,)`` of every trajectory in ``batch`` for goal ``(3,)``."""
        return self.cost(Samples.from_batch(batch), batch_context(batch, goal))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(weight={self.weight:g})"


def batch_context(batch: TrajectoryBatch, goal) -> PlanContext:
    """The context of trajectories with no common start (any batch)."""
    goal = None if goal is None else torch.as_tensor(goal, dtype=batch.pos.dtype)
    return PlanContext(A=None, t=batch.t, weights=batch.weights, start=None, goal=goal)


class _GoalDistance(CostTerm):
    """Distance to the goal: Euclidean, or the world's geodesic cost-to-go.

    Args:
        weight: the term's weight.
        metric: ``"euclidean"`` (``||x - x_g||``) or ``"geodesic"`` (the cost-to-go of
            ``world.cost_to_go(goal, options)``).
        world: the :class:`~torch_mppi.world.World` (needed for ``"geodesic"``).
        options: the cost-to-go grid, a :class:`~torch_mppi.fields.FieldOptions` (``"geodesic"``
            only; default ``FieldOptions()``); ``resolution``, ``margin``, ``radius`` [m] are
            accepted instead, as before.

    A geodesic term reads its goal's field from the world's cache, once per plan
    (:meth:`prepare`).
    """

    def __init__(
        self,
        weight: float,
        metric: str = "euclidean",
        world=None,
        options: FieldOptions | None = None,
        *,
        resolution: float | None = None,
        margin: float | None = None,
        radius: float | None = None,
    ):
        super().__init__(weight)
        who = type(self).__name__
        self.metric = validate.one_of(metric, f"{who}.metric", GOAL_METRICS)
        self.world = world
        self.options = None
        if self.metric == "geodesic":
            if world is None or not callable(getattr(world, "cost_to_go", None)):
                validate.fail(f"{who}.world", "a World (the geodesic metric needs its cost_to_go)", world)
            self.options = FieldOptions.of(
                options, resolution=resolution, margin=margin, radius=radius, name=f"{who}.options"
            )
            self.prepare = self._prepare_geodesic  # resolved once: no metric branch per plan

    @property
    def key(self) -> Hashable:
        if self.metric == "euclidean":
            return "goal_distance"
        return ("goal_geodesic", id(self.world), self.options)

    def field(self, goal: Tensor):
        """The cost-to-go field of ``goal (3,)`` in ``goal``'s dtype (the world's cache).

        Raises ValueError (naming the goal) if the goal lies inside an inflated obstacle."""
        return self.world.cost_to_go(tuple(goal.tolist()), self.options, dtype=goal.dtype)

    def time_major(self, samples, goal):
        g = goal.tolist()
        dx = samples.x - g[0]
        d = torch.addcmul(dx.mul_(dx), dy := samples.y - g[1], dy)
        return d.addcmul_(dz := samples.z - g[2], dz).sqrt_()

    def _prepare_geodesic(self, context: PlanContext) -> Integrand:
        return self.field(context.goal).time_major

    def __repr__(self) -> str:
        return f"{type(self).__name__}(weight={self.weight:g}, metric={self.metric!r})"


class GoalCost(_GoalDistance):
    """``w_g D(x(PT))`` [m] (Eq. 11); ``D`` Euclidean or geodesic (``metric``)."""

    name = "goal"
    terminal = True


class ProgressCost(_GoalDistance):
    """``w_p integral D(x(t)) dt`` [m s] -- our addition, see the module docstring."""

    name = "progress"


class FlatnessConstraints(CostTerm):
    """``C_ct``: speed, thrust, tilt and body-rate limits from differential flatness.

    The integrand is the sum of four excesses, each zero inside its limit:
    ``max(0, ||v|| - v_max)`` [m/s] + ``max(0, ||f|| - thrust_max)`` [m/s^2] +
    ``max(0, cos(tilt_max) ||f|| - f_z)`` [m/s^2] (the thrust direction outside the tilt cone;
    correct for any sign of ``f_z``, no division or arccos) + ``max(0, ||j|| - omega_max ||f||)``
    [m/s^3], with ``f = a + g e3``. All four are linear in the samples' ``kinematics``.
    """

    name = "constraints"
    parts = ("speed", "thrust", "tilt", "body_rate")
    time_major_rows = 4  # the four excesses, integrated with the same weights

    def __init__(self, weight: float, v_max: float, thrust_max: float, tilt_max: float, body_rate_max: float):
        super().__init__(weight)
        self.v_max = _finite(v_max, "v_max", positive=True)
        self.thrust_max = _finite(thrust_max, "thrust_max", positive=True)
        self.tilt_max = _finite(tilt_max, "tilt_max", positive=True)
        if self.tilt_max >= math.pi:
            raise ValueError(f"tilt_max must be below pi rad, got {tilt_max!r}")
        self.body_rate_max = _finite(body_rate_max, "body_rate_max", positive=True)
        self._cos = math.cos(self.tilt_max)

    def violations(self, batch: TrajectoryBatch) -> Tensor:
        """The four excesses ``(N, 4, K)`` in the order of :attr:`parts`."""
        e = self.time_major(Samples.from_batch(batch), None)
        return e.view(4, batch.t.shape[0], -1).permute(2, 0, 1)

    def time_major(self, samples, goal):
        """The four excesses ``(4K, N)`` (rows speed, thrust, tilt, body rate), clamped at 0."""
        speed, f, j, fz = samples.kinematics  # (K, N) each
        K = samples.K
        e = samples.buffer("flatness", (4 * K, samples.N))
        torch.sub(speed, self.v_max, out=e[:K])
        torch.sub(f, self.thrust_max, out=e[K : 2 * K])
        torch.mul(f, self._cos, out=e[2 * K : 3 * K]).sub_(fz)
        torch.mul(f, -self.body_rate_max, out=e[3 * K :]).add_(j)
        return e.clamp_(min=0)

    def __repr__(self) -> str:
        return (
            f"FlatnessConstraints(weight={self.weight:g}, v_max={self.v_max:g}, thrust_max={self.thrust_max:g}, "
            f"tilt_max={self.tilt_max:g}, body_rate_max={self.body_rate_max:g})"
        )


class FlightVolume(CostTerm):
    """Metres by which the vehicle's collision sphere leaves the flight volume (summed over axes)."""

    name = "bounds"

    def __init__(self, weight: float, bounds, radius: float = 0.0):
        super().__init__(weight)
        lo, hi = (torch.as_tensor(b, dtype=torch.float64) for b in bounds)
        if radius < 0 or bool(((hi - lo) <= 2 * radius).any()):
            raise ValueError(f"FlightVolume radius must be >= 0 and fit inside the bounds, got {radius}")
        self._center, self._half = (lo + hi) / 2, (hi - lo) / 2 - radius

    def time_major(self, samples, goal):
        like = samples.X
        out = like.new_zeros(samples.K, samples.N)
        for c, (m, h) in enumerate(zip(self._center.tolist(), self._half.tolist())):
            out.add_((samples.block(0, c) - m).abs_().sub_(h).clamp_(min=0))
        return out


class ObstacleCost(CostTerm):
    """Indicator of being inside an obstacle inflated by ``radius + margin`` (Eq. 13) [s]."""

    name = "obstacle"

    def __init__(self, weight: float, radius: float, margin: float = 0.0):
        super().__init__(weight)
        self.threshold = _finite(radius, "ObstacleCost.radius") + _finite(margin, "ObstacleCost.margin")

    def distance_need(self, context: PlanContext):
        threshold = self.threshold
        return lambda samples: threshold

    def time_major(self, samples, goal):
        # 1[d < threshold] as sign(threshold - d) clamped at 0 (0 at equality, as '<'): two
        # float ops instead of a comparison and a bool -> float conversion (slower on CPU)
        return torch.sub(self.threshold, _need_distance(samples, "ObstacleCost")).sign_().clamp_(min=0)


class PenetrationCost(CostTerm):
    """``w_pen integral max(0, radius + margin - d(x(t))) dt`` [m s]: the depth of the vehicle's
    sphere inside the obstacles inflated by ``margin`` -- a graded companion of the indicator
    :class:`ObstacleCost` (0 outside, pointing out of the obstacle inside)."""

    name = "penetration"

    def __init__(self, weight: float, radius: float, margin: float = 0.0):
        super().__init__(weight)
        self.threshold = _finite(radius, "PenetrationCost.radius") + _finite(margin, "PenetrationCost.margin")

    def distance_need(self, context: PlanContext):
        threshold = self.threshold
        return lambda samples: threshold

    def time_major(self, samples, goal):
        return (self.threshold - _need_distance(samples, "PenetrationCost")).clamp_(min=0)


class RiskCost(CostTerm):
    """``w_rho integral max(0, d_hat_H / d_obs - 1) dt`` (Eq. 9, 14).

    The estimator is this term's, given at construction (an adaptive recalibration is an
    estimator wrapper, :class:`risk_models.AdaptiveConformal`, handed in the same way). Per plan
    the term folds what the estimator can into the plan (:func:`fused_estimator`, for samples of
    the plan's start); on a batch without a common start it calls the estimator on the batch.
    """

    name = "risk"

    def __init__(self, weight: float, estimator: RiskEstimator, radius: float, min_clearance: float = 1e-3):
        super().__init__(weight)
        self.estimator = as_estimator(estimator, "RiskCost.estimator")
        self.radius = _finite(radius, "RiskCost.radius")
        self.min_clearance = _finite(min_clearance, "RiskCost.min_clearance", positive=True)

    def rho(self, batch: TrajectoryBatch) -> Tensor:
        """The risk measure ``rho (N, K)``."""
        return self.integrand(batch, None)

    def prepare(self, context: PlanContext) -> Integrand:
        d_hat_of = d_hat_fold(self.estimator, context)
        r, m = self.radius, self.min_clearance

        def rho(samples: Samples) -> Tensor:
            d_hat = samples.memo(d_hat_of)  # (N,), shared with the bound-clearance term
            d_obs = (_need_distance(samples, "RiskCost") - r).clamp_(min=m)  # (K, N)
            return torch.div(d_hat, d_obs).sub_(1.0).clamp_(min=0)

        return rho

    def distance_need(self, context: PlanContext):
        """``rho > 0`` only where ``d_obs < d_hat``: the distance ``radius + d_hat`` (per sample)."""
        return _within_bound(self.estimator, self.radius, context)

    def __repr__(self) -> str:
        return f"RiskCost(weight={self.weight:g}, estimator={self.estimator!r})"


class BoundClearanceCost(CostTerm):
    """``w_bound integral max(0, min(d_hat, d_obs(0)) - d_obs(t)) dt`` [m s]: the exact check's
    bound-clearance rule as a soft constraint (module doc).

    ``d_hat (N,)`` is the risk term's (the same estimator and fold; computed once per iteration
    for both), ``d_obs(t) = d(x(t)) - radius`` the clearance the samples' distance gives (the
    planner's interval bound, :mod:`torch_mppi.clearance`), ``d_obs(0)`` the exact clearance of
    the plan's start (``world.signed_distance``), as the check reads it, less ``start_tolerance``
    [m]: from a start closer than ``d_hat`` the rule is "never closer than the start", which a
    lower bound cannot prove (it is below the start's clearance by its own slack), so the planner
    sets the tolerance to that slack and the rule's last fraction of a millimetre is left to the
    exact check. Linear in the shortfall, zero where the rule holds.
    """

    name = "bound"

    def __init__(self, weight: float, estimator: RiskEstimator, radius: float, world, start_tolerance: float = 0.0):
        super().__init__(weight)
        if not callable(getattr(world, "signed_distance", None)):
            validate.fail("BoundClearanceCost.world", "a World (the start's exact clearance)", world)
        self.estimator, self.world = as_estimator(estimator, "BoundClearanceCost.estimator"), world
        self.radius = _finite(radius, "BoundClearanceCost.radius")
        self.start_tolerance = _finite(start_tolerance, "BoundClearanceCost.start_tolerance")

    def prepare(self, context: PlanContext) -> Integrand:
        r, tol = self.radius, self.start_tolerance
        d_hat_of = d_hat_fold(self.estimator, context)
        if context.start is not None:
            c0 = float(self.world.signed_distance(context.start[0].double(), radius=r)) - tol
            start_clearance = lambda samples: c0  # noqa: E731
        else:  # trajectories with no common start: each one's first sample
            start_clearance = lambda samples: _need_distance(samples, "BoundClearanceCost")[0] - (r + tol)  # noqa: E731

        def shortfall(samples: Samples) -> Tensor:
            need = samples.memo(d_hat_of).clamp(max=start_clearance(samples)) + r  # (N,) as a distance
            return torch.sub(need, _need_distance(samples, "BoundClearanceCost")).clamp_(min=0)

        return shortfall

    def distance_need(self, context: PlanContext):
        """Nonzero only below ``radius + min(d_hat, d_obs(0)) <= radius + d_hat`` (the risk term's)."""
        return _within_bound(self.estimator, self.radius, context)

    def __repr__(self) -> str:
        return f"BoundClearanceCost(weight={self.weight:g}, estimator={self.estimator!r})"


def _within_bound(estimator, radius: float, context: PlanContext):
    """``samples -> radius + d_hat (N,)``: the distance below which a bound-reading term of the
    plan is nonzero (the risk and bound-clearance terms' :meth:`CostTerm.distance_need`; a
    tube's largest value over the horizon)."""
    d_hat_of = d_hat_fold(estimator, context)
    if estimator.tube:  # (K, N): the largest value over the horizon
        return lambda samples: samples.memo(d_hat_of).amax(0).add_(radius)
    return lambda samples: samples.memo(d_hat_of) + radius


def d_hat_fold(estimator, context: PlanContext):
    """The plan's ``samples -> d_hat (N,)`` of ``estimator``: folded for the plan's start
    (:func:`fused_estimator`), or (no common start) called on the samples' batch. Made once per
    plan and estimator and kept in ``context.folds``, so every term of the plan reads the same
    function and :meth:`Samples.memo <torch_mppi.samples.Samples.memo>` computes ``d_hat`` once."""
    fold = context.folds.get(id(estimator))
    if fold is None or fold[0] is not estimator:
        if context.start is not None:
            f = fused_estimator(estimator, context)
        else:
            inputs = context.inputs
            f = lambda s: time_major(call_estimator(estimator, s.batch, inputs))  # noqa: E731
        fold = context.folds[id(estimator)] = (estimator, f)
    return fold[1]
