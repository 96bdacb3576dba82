"""MPPI over waypoints (paper Eq. 15-17), batched in torch on the CPU.

Each iteration perturbs the current waypoints ``R_k (P, 3)`` with ``N`` Gaussian samples
``eps_i ~ N(0, diag(sigma)^2)``, builds all ``N`` min-jerk trajectories at the ``K`` cost sample
times with *one* matrix product (the boundary-value map and the evaluation basis are folded into
a precomputed ``(4K, P)`` matrix at construction), evaluates every cost term on the batch,
and updates ``R_{k+1} = R_k + sum_i w_i eps_i`` with ``w_i ∝ exp(-(S_i - min S) / lambda)``
(a softmax, numerically stable).  Sample 0 always has zero noise, so the cost of the current
mean is part of every batch (``PlanResult.cost_history``).

Everything that does not change during a ``plan()`` call -- the start-state contribution to
the trajectories, the cost terms, the noise scale -- is resolved before the loop; the loop
itself has no Python branches on data.

Safety (the paper's Problem 1): the returned plan is checked *exactly* with python-fcl (the
vehicle's collision sphere swept along the whole horizon, stopping segment included) and must
end no farther from the goal than it started (in the goal metric, ``PlannerConfig.goal_metric``).
Risk planners also require the *stop* to keep the clearance that the risk term wants at hover
(``stop_clearance``: the sphere's clearance over the last ``stop_window`` seconds of the horizon
is at least the estimator's bound for a hovering trajectory), so that a stall -- flying the last
feasible plan to its stop -- never parks the vehicle closer to an obstacle than that.  If the
final mean fails, the lowest-cost sample seen over all iterations is tried; if both fail, the
result is flagged ``feasible=False`` and holds the safer of the two (larger exact clearance) --
never NaN.

Beyond the paper (all off in :meth:`PlannerConfig.paper`, on by default):

* **Geodesic goal distance** (``goal_metric="geodesic"``): the goal and progress terms and the
  progress rule read the world's cost-to-go (:meth:`World.cost_to_go`, built once per goal and
  cached) instead of the Euclidean distance, which has local minima behind obstacles.  A goal
  that cannot be reached from ``p0`` raises ValueError at planning time.
* **Warm-start candidates** (``warm_start_candidates``): every plan evaluates, in one batch,
  the caller's warm start (e.g. the previous plan, shifted), the straight line, waypoints at
  arc lengths ``s, 2s`` along the cost-to-go route (``route_lookaheads`` plus the longest one the
  speed limit allows) and a stop near the current state, and runs MPPI from the cheapest
  (``PlanResult.warm_start`` names it).
* **A cost that sees between its samples** (``clearance="interval"``, issue #27;
  :mod:`torch_mppi.clearance`): every clearance-reading term reads a lower bound of the distance
  over the intervals next to each cost sample, and the bound-clearance rule is priced
  (:class:`~torch_mppi.costs.BoundClearanceCost`), so MPPI searches where the exact check will
  accept; ``PlanResult.failed_checks`` says which part of the check a refused plan failed.
* **Recovery** (``recovery``): an infeasible plan escalates through a bounded ladder of re-runs,
  each ``recovery_iters`` iterations from the best warm start: ``"sigma"`` (sigma x
  ``recovery_sigma_scale``), ``"samples"`` (also N x ``recovery_samples_scale``), ``"lookahead"``
  (the same, started from the best of the short route candidates ``recovery_lookaheads``).
  ``PlanResult.recovery`` names the stage that produced the returned plan (``None``: the base
  run); a plan still infeasible after the last stage is a stall for the caller.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from . import validate
from .bounds import PlanBounds
from .clearance import make_clearance
from .config import THRUST_AUTHORITY, PlannerConfig
from .cost_model import CostModel, PlanCost, build_samples, distance_need
from .costs import (
    BoundClearanceCost,
    CostTerm,
    FlatnessConstraints,
    GoalCost,
    ObstacleCost,
    PenetrationCost,
    ProgressCost,
    RiskCost,
    batch_context,
)
from .estimator import PlanInputs, RiskEstimator, as_estimator
from .mppi import Adapt, Stop, anytime_mppi, mppi
from .recovery import ladder, recover
from .safety import MAX_CHECK_DT, SafetyCheck
from .samples import PlanContext, Samples
from .trajectory import (
    TrajectoryBatch,
    boundary_map,
    evaluate,
    sample_basis,
    trapezoid_weights,
)
from .validate import fmt_point
from .warm_start import WarmStarts, pick
from .world import World

__all__ = [
    "CHECKS",
    "PlannerConfig",
    "PlanResult",
    "MPPIPlanner",
    "StartStateError",
    "MAX_CHECK_DT",
    "THRUST_AUTHORITY",
]


#: the parts of the exact check a plan can fail (:attr:`PlanResult.failed_checks`), in order
CHECKS = ("collision", "bound", "progress", "stop")


@dataclass
class PlanResult:
    """What :meth:`MPPIPlanner.plan` returns (CPU tensors, the planner's dtype).

    Attributes:
        waypoints: ``(P, 3)`` the plan's waypoints ``R``.
        coefficients: ``(P, 6, 3)`` min-jerk coefficients, usable with
            :func:`torch_mppi.trajectory.evaluate` (segment duration ``T``).
        feasible: the plan satisfies Problem 1 (exactly collision-free over the whole horizon
            and ends no farther from the goal than it started).
        collision_free, progress_ok: the two halves of ``feasible``.
        cost: total cost of the plan; ``cost_terms`` its per-term breakdown (name -> float).
            Both are computed on first read (one evaluation of the plan's cost), not by
            ``plan()``: a closed loop that never reads them does not pay for them.
        cost_history: ``(iterations,)`` cost of the mean ``R_k`` at every iteration.
        ess: effective sample size ``1 / sum w_i^2`` of the last iteration.
        min_clearance: exact clearance [m] of the vehicle's collision sphere along the plan
            (negative: penetration).
        source: ``"mean"`` (the paper's ``R_{n_iter}``), ``"best_sample"`` (the fallback) or
            ``"ranked_sample"`` (one of the last iteration's samples: ``fallback_samples``).
        stop_ok: the stop keeps the hover clearance (always True without ``stop_clearance``);
            the third part of ``feasible``.
        bound_ok: the plan keeps its own bound ``d_hat`` from every obstacle, or never gets
            closer than it starts (the bound-clearance rule; always True without it, and not
            judged for a plan that collides); the fourth part of ``feasible``.
        warm_start: the warm-start candidate MPPI started from: ``"given"`` (the caller's),
            ``"straight"``, ``"route<s>"`` (route lookahead ``s`` m) or ``"stop"``.
        recovery: the recovery stage that produced the plan (``"sigma"``, ``"samples"``,
            ``"lookahead"``), or ``None`` for the base run (also when recovery failed:
            ``recovery_tried`` lists the stages run).
        inputs: the plan-time inputs the risk estimator was given (``risk_models.PlanInputs``),
            or ``None``.
        iterations: MPPI iterations of the base run (recovery stages not counted).
        evaluations: trajectories whose cost was evaluated: the warm-start candidates, the base
            run's samples and every recovery stage's.
        stop_reason: why the base run stopped: ``"max_iters"`` (its iteration cap: ``max_iters``,
            else ``n_iter``), ``"budget"`` (the CPU-time budget) or ``"converged"`` (``tol``).
        cpu_time_s: the thread's CPU time [s] of the ``plan()`` call (``time.thread_time``).
        sampling_sigma: ``(P, 3)`` the base run's final sampling standard deviation [m] (the
            configured sigma unless ``sigma_adapt``): what a plan warm-started from this result
            starts from when ``sigma_adapt`` is on.
        samples: (``plan(keep_samples=True)`` only, else ``None``) ``(N, P, 3)`` the waypoint
            sets sampled in the last MPPI iteration of the base run (not of a recovery stage),
            and ``sample_costs`` ``(N,)`` their total costs; their trajectories from this plan's
            start: ``planner.trajectories(result.samples, torch.stack([p0, v0, a0]))``.
    """

    waypoints: Tensor
    coefficients: Tensor
    T: float
    feasible: bool
    collision_free: bool
    progress_ok: bool
    cost_history: Tensor
    ess: float
    iterations: int
    wall_time_s: float
    min_clearance: float
    source: str
    p0: Tensor
    v0: Tensor
    a0: Tensor
    goal: Tensor
    stop_ok: bool = True
    bound_ok: bool = True
    warm_start: str = "given"
    recovery: str | None = None
    recovery_tried: tuple[str, ...] = ()
    inputs: object | None = None
    evaluations: int = 0
    stop_reason: str = "max_iters"
    cpu_time_s: float = 0.0
    sampling_sigma: Tensor | None = None
    samples: Tensor | None = None
    sample_costs: Tensor | None = None
    #: the per-term costs once computed, or the function that computes them (``cost_terms``)
    _terms: dict | None = field(default=None, repr=False, compare=False)
    _breakdown: object | None = field(default=None, repr=False, compare=False)

    @property
    def cost_terms(self) -> dict[str, float]:
        if self._terms is None:
            if self._breakdown is None:
                raise ValueError("this PlanResult carries no cost breakdown (it was not made by MPPIPlanner.plan)")
            self._terms = self._breakdown()
            self._breakdown = None  # the plan's cost function is released once read
        return self._terms

    @property
    def cost(self) -> float:
        return float(sum(self.cost_terms.values()))

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_terms"], state["_breakdown"] = self.cost_terms, None  # a closure does not pickle
        return state

    @property
    def horizon(self) -> float:
        return self.coefficients.shape[0] * self.T

    @property
    def failed_checks(self) -> tuple[str, ...]:
        """The parts of the exact check the plan failed, in the order of :data:`CHECKS`
        (``"collision"``, ``"bound"``, ``"progress"``, ``"stop"``); empty for a feasible plan."""
        ok = (self.collision_free, self.bound_ok, self.progress_ok, self.stop_ok)
        return tuple(name for name, passed in zip(CHECKS, ok) if not passed)

    @property
    def stall(self) -> bool:
        """The plan is infeasible: the caller keeps flying its previous plan to its stop."""
        return not self.feasible

    def sample(self, t, derivatives: int = 3) -> tuple[Tensor, ...]:
        """Evaluate the plan at times ``t (K,)`` in ``[0, P*T]``."""
        return evaluate(self.coefficients, self.T, t, derivatives)

    def state_at(self, t: float) -> tuple[Tensor, Tensor, Tensor]:
        """Commanded (p, v, a) ``(3,)`` at time ``t`` (clamped to the horizon)."""
        t = min(max(float(t), 0.0), self.horizon)
        p, v, a = self.sample(torch.tensor([t], dtype=self.coefficients.dtype), derivatives=2)
        return p[0], v[0], a[0]

    def shifted(self, dt: float) -> Tensor:
        """Warm start for the next plan made ``dt`` seconds later: this plan at times
        ``dt + k*T`` (k = 1..P), clamped to its end point ``r_P``. ``(P, 3)``."""
        P = self.coefficients.shape[0]
        t = torch.clamp(float(dt) + self.T * torch.arange(1, P + 1, dtype=self.coefficients.dtype), max=self.horizon)
        return self.sample(t, derivatives=0)[0]


def _vec3(x, name: str, dtype) -> Tensor:
    return torch.tensor(validate.array(x, name, (3,)), dtype=dtype)


#: [m/s], [m/s^2] largest start velocity / acceleration the planner accepts
MAX_START_SPEED, MAX_START_ACCEL = 100.0, 1000.0


class StartStateError(ValueError):
    """The documented rejection of an unplannable start state (``p0`` inside an obstacle or
    outside the flight volume). A closed loop treats it as an infeasible plan (keep flying the
    previous trajectory); every other ``ValueError`` is a real input fault and must stop the run."""


def _inputs(world: World, P: int, dtype, p0, v0, a0, goal, warm_start):
    """``plan()``'s arguments validated and in the planner's dtype: ``(p0, v0, a0, goal, R0)``."""
    p0, v0, a0, goal = (_vec3(x, n, dtype) for x, n in ((p0, "p0"), (v0, "v0"), (a0, "a0"), (goal, "goal")))
    for x, n, cap in ((v0, "v0", MAX_START_SPEED), (a0, "a0", MAX_START_ACCEL)):
        if float(x.double().norm()) > cap:
            validate.fail(n, f"a vector of norm <= {cap:g} (SI units)", x.tolist())
    if float(world.signed_distance(p0.double())) < 0:
        raise StartStateError(f"p0 {p0.tolist()} lies inside an obstacle or outside the flight volume")
    lo, hi = world.bounds
    if any(g < l or g > h for g, l, h in zip(goal.tolist(), lo, hi)):
        raise ValueError(f"goal {goal.tolist()} lies outside the flight volume {world.bounds}")
    if warm_start is None:
        return p0, v0, a0, goal, None
    if isinstance(warm_start, PlanResult):
        warm_start = warm_start.waypoints
    try:
        R0 = torch.as_tensor(warm_start, dtype=dtype).detach().cpu().clone()
    except (TypeError, ValueError, RuntimeError):
        raise TypeError(f"warm_start must be a (P, 3) tensor, a PlanResult or None, got {warm_start!r}") from None
    if R0.shape != (P, 3):
        raise ValueError(f"warm_start must have shape (P, 3) = ({P}, 3), got {tuple(R0.shape)}")
    if not bool(torch.isfinite(R0).all()):
        raise ValueError("warm_start must be finite")
    return p0, v0, a0, goal, R0


def _stop(c: PlannerConfig, budget_ms, tol, max_iters, cpu_start: float) -> Stop | None:
    """The anytime stop rule of a ``plan()`` call (validated), or None for the paper's loop."""
    if budget_ms is not None:
        budget_ms = validate.number(budget_ms, "budget_ms", positive=True, max=1e9)
    if tol is not None:
        tol = validate.number(tol, "tol", nonneg=True, max=1.0)
    if max_iters is not None:
        max_iters = validate.integer(max_iters, "max_iters", min=1, max=10**9)
    if budget_ms is None and tol is None and max_iters is None and not c.anytime_loop:
        return None
    return Stop(
        max_iters=c.n_iter if max_iters is None else max_iters,
        budget_s=None if budget_ms is None else budget_ms * 1e-3,
        t0=cpu_start,
        tol=c.tol if tol is None else tol,
        window=c.converge_window,
        ess_ratio=c.ess_ratio,
    )


def _ranked(run, k: int) -> list[tuple[str, Tensor]]:
    """The ``k`` lowest-cost samples of the run's last iteration, in order of cost, without the
    run's best sample (checked already): the candidates of ``fallback_samples``."""
    order = torch.argsort(run.last_costs, stable=True)[: k + 1].tolist()
    cands = [run.last_samples[i] for i in order]
    return [("ranked_sample", R) for R in cands if not torch.equal(R, run.best)][:k]


@torch.inference_mode()
def _breakdown_of(cost: PlanCost, waypoints: Tensor) -> dict[str, float]:
    """The per-term costs of one plan's waypoints ``(1, P, 3)`` (read lazily by ``PlanResult``)."""
    return {k: float(v[0]) for k, v in cost.breakdown(waypoints).items()}


def _terms(world: World, c: PlannerConfig, risk, extra_terms, slack: float = 0.0) -> tuple[CostTerm, ...]:
    """The planner's cost terms for ``c`` (zero-weight terms dropped: no work for them);
    ``slack``: the clearance bound's own slack [m] (the bound-clearance term's start tolerance)."""
    r = c.vehicle_radius
    goal_kw = dict(metric=c.goal_metric, world=world, options=c.field_options)
    terms: list[CostTerm] = [
        GoalCost(c.w_goal, **goal_kw),
        ProgressCost(c.w_progress, **goal_kw),
        FlatnessConstraints(c.w_constraint, c.v_max, c.thrust_max, c.tilt_max, c.body_rate_max),
        ObstacleCost(c.w_obstacle, r, c.obstacle_margin),
        PenetrationCost(c.w_penetration, r, c.obstacle_margin),
    ]
    if risk is not None and c.w_risk > 0:
        risk.check_horizon(c.horizon)  # a learned bound is only valid for its trained horizon
        terms.append(RiskCost(c.w_risk, risk, r))
        if c.bound_clearance is not False:  # the bound-clearance rule, priced (issue #27)
            terms.append(BoundClearanceCost(c.w_bound, risk, r, world, start_tolerance=slack + 1e-3))
    for i, t in enumerate(extra_terms):
        if not isinstance(t, CostTerm):
            raise TypeError(f"extra_terms[{i}] must be a torch_mppi.costs.CostTerm, got {type(t).__name__}")
        terms.append(t)
    terms = tuple(t for t in terms if t.weight > 0)
    if not terms:
        raise ValueError("the planner needs at least one cost term with a positive weight")
    return terms


def _plan_result(
    chosen, cost: PlanCost, run, T: float, winner: str, stage, tried, t_start: float, evaluations: int, keep: bool
) -> PlanResult:
    """The :class:`PlanResult` of the chosen candidate (its cost breakdown from the plan's cost,
    on first read; the last iteration's samples only with ``keep``: ``plan(keep_samples=)``)."""
    cost.release()  # the hot path's buffers go; the breakdown below builds its own samples
    wp = chosen.waypoints.unsqueeze(0)
    p0, v0, a0 = cost.context.start
    return PlanResult(
        waypoints=chosen.waypoints,
        coefficients=chosen.coefficients,
        T=T,
        feasible=chosen.feasible,
        collision_free=chosen.collision_free,
        progress_ok=chosen.progress_ok,
        cost_history=run.history,
        ess=run.ess,
        iterations=run.iterations,
        wall_time_s=time.perf_counter() - t_start,
        min_clearance=chosen.clearance,
        source=chosen.source.split(":")[-1],
        p0=p0,
        v0=v0,
        a0=a0,
        goal=cost.context.goal,
        stop_ok=chosen.stop_ok,
        bound_ok=chosen.bound_ok,
        warm_start=winner,
        recovery=stage,
        recovery_tried=tried,
        inputs=cost.context.inputs,
        samples=run.last_samples if keep else None,
        sample_costs=run.last_costs if keep else None,
        evaluations=evaluations,
        stop_reason=run.stop_reason,
        sampling_sigma=run.sigma,
        _breakdown=lambda: _breakdown_of(cost, wp),
    )


def _clearance_of(c: PlannerConfig, esdf, dtype):
    """What the cost terms read as the samples' distance (:mod:`torch_mppi.clearance`)."""
    refine = c.obstacle_margin + c.clearance_refine
    return make_clearance(c.clearance, esdf, c.P, c.T, c.K, c.vehicle_radius, c.clearance_dt, refine, dtype, c.check_dt)


def _sample_map(c: PlannerConfig, t64: Tensor) -> Tensor:
    """``(4K, P+3)`` float64: boundary values ``[p0, v0, a0, r_1..r_P]`` -> samples (rows
    ``d*K + k``) at the times ``t64``; the columns of ``v_end = a_end = 0`` (the stop of Sec.
    IV-D) never contribute."""
    basis = sample_basis(c.P, c.T, t64, 3, torch.float64)  # (4, K, 6P)
    M = boundary_map(c.P, c.T, torch.float64)  # (6P, P+5)
    return (basis @ M).reshape(4 * c.K, c.P + 5)[:, : c.P + 3].contiguous()


class MPPIPlanner:
    """Waypoint-space MPPI planner (paper Sec. IV-C), assembled from parts with one concept each:
    the cost (:mod:`torch_mppi.cost_model`), the warm starts, the MPPI iteration, the exact check
    and its bounds (:mod:`torch_mppi.bounds`), the recovery ladder. Plans do not depend on earlier
    calls; the per-plan inputs go to the parts as arguments.

    Args:
        world: obstacles and flight volume. Its ESDF is built here (once); geodesic cost-to-go
            fields are built on first use of a goal (and cached by the world).
        config: :class:`PlannerConfig` (weights, limits, sampling).
        risk: a :class:`~torch_mppi.estimator.RiskEstimator` (e.g. ``ConstantRisk(0.03)``, a
            checkpoint from ``risk_models.load``, or one wrapped for online recalibration,
            ``risk_models.AdaptiveConformal``); ``None`` or ``w_risk = 0`` disables the risk term
            (the paper's risk-agnostic baseline).
        extra_terms: further :class:`~torch_mppi.costs.CostTerm` objects added to the cost.
        dtype: planner dtype (float32 by default).
    """

    def __init__(
        self,
        world: World,
        config: PlannerConfig | None = None,
        risk: RiskEstimator | None = None,
        extra_terms: Sequence[CostTerm] = (),
        dtype=torch.float32,
    ):
        if not isinstance(world, World):
            raise TypeError(f"world must be a torch_mppi.world.World, got {type(world).__name__}")
        config = PlannerConfig() if config is None else config
        if not isinstance(config, PlannerConfig):
            raise TypeError(f"config must be a PlannerConfig, got {type(config).__name__}")
        risk = None if risk is None else as_estimator(risk, "risk")
        self.world, self.config, self.dtype = world, config, dtype
        self._risk, self._extra = risk, tuple(extra_terms)
        c = config
        self._esdf = world.esdf.to(dtype=dtype)
        self._clearance = _clearance_of(c, self._esdf, dtype)
        t64 = torch.linspace(0.0, c.horizon, c.K, dtype=torch.float64)
        self._A64 = _sample_map(c, t64)
        self._A = self._A64.to(dtype)
        self._t = t64.to(dtype)
        self._wq = trapezoid_weights(self._t)
        self._sigma = torch.tensor(c.sigma, dtype=dtype)
        self._field_options = c.field_options
        self.terms: tuple[CostTerm, ...] = _terms(world, c, risk, self._extra, getattr(self._clearance, "slack", 0.0))
        self.cost_model = CostModel(self.terms, self._wq)
        # the planner needs the field itself for the progress rule and the route candidates
        self._geodesic = c.goal_metric == "geodesic"
        self._needs_field = self._geodesic or c.warm_start_candidates or c.recovery
        self._warm = WarmStarts(world, c.warm_start, c.P, c.T, c.v_max, c.vehicle_radius + c.geodesic_margin, dtype)
        self._safety = SafetyCheck(world, c.P, c.T, c.vehicle_radius, c.check_dt, c.stop_window, bound_t=t64)
        self._ladder = ladder(c.recovery_ladder, c.N, self._sigma)
        self._adapt = Adapt(c.sigma_adapt, c.sigma_floor, c.sigma_ceiling) if c.sigma_adapt > 0 else None
        # the spread a plan starts from unless carried over from a PlanResult (None: sigma)
        self._sigma_start = None if c.sigma_start == 1.0 else self._sigma.expand(c.P, 3) * c.sigma_start
        # the stop-clearance rule: the bound the risk term wants at hover (0 without a risk term)
        has_risk = any(isinstance(t, RiskCost) for t in self.terms)
        stop_rule = has_risk if c.stop_clearance is None else c.stop_clearance
        stop_rule = None if not stop_rule else ("hover" if has_risk else "zero")
        self._bounds = PlanBounds(risk, self._A, self._esdf, self._t, self._wq, dtype, stop_rule)
        # the bound-clearance rule (torch_mppi.safety): on by default with a risk term
        self._bound_rule = has_risk and (c.bound_clearance is None or c.bound_clearance)

    @property
    def sample_times(self) -> Tensor:
        """``(K,)`` the cost sample times [s] over the horizon (the planner's dtype)."""
        return self._t

    @property
    def quadrature_weights(self) -> Tensor:
        """``(K,)`` the trapezoid weights of :attr:`sample_times`."""
        return self._wq

    @property
    def sample_map(self) -> Tensor:
        """``(4K, P+3)`` boundary values ``[p0, v0, a0, r_1..r_P]`` -> samples (the planner's dtype)."""
        return self._A

    @property
    def esdf(self):
        """The world's ESDF in the planner's dtype (what the cost terms read)."""
        return self._esdf

    @property
    def risk(self) -> RiskEstimator | None:
        """The risk estimator given at construction (read-only; another: :meth:`with_risk`)."""
        return self._risk

    def with_risk(self, risk: RiskEstimator | None) -> MPPIPlanner:
        """A planner like this one (its class, world, config, extra terms, dtype) with the estimator ``risk``:
        e.g. ``planner.with_risk(risk_models.AdaptiveConformal(planner.risk))``."""
        return type(self)(self.world, self.config, risk, self._extra, self.dtype)

    @property
    def stop_bound(self) -> float | None:
        """The clearance [m] the stop must keep (``None``: no stop-clearance rule): the risk
        estimator's bound for a hovering trajectory (:meth:`hover_bound`), as it stands now
        (computed again only when the estimator's ``state_key`` changes)."""
        return self._bounds.stop_bound()

    def hover_bound(self) -> float:
        """The risk estimator's bound ``d_hat_H`` [m] for a hovering trajectory (zero velocity,
        acceleration and jerk over the horizon); 0 without a risk estimator."""
        return self._bounds.hover()

    def trajectories(self, waypoints: Tensor, start: Tensor) -> TrajectoryBatch:
        """The trajectories of waypoint sets ``(N, P, 3)`` from ``start (3, 3)`` (rows p0, v0, a0)
        as a :class:`TrajectoryBatch` of views of :meth:`samples`."""
        return self.samples(waypoints, start).batch

    def samples(self, waypoints: Tensor, start: Tensor) -> Samples:
        """The time-major :class:`~torch_mppi.samples.Samples` of waypoint sets ``(N, P, 3)`` from
        ``start (3, 3)``, with the distance the cost terms read (:mod:`torch_mppi.clearance`)."""
        need = None
        if self._clearance.takes_need:  # refined below what the terms read, as in a plan's cost
            need = distance_need(self.terms, self.context(start))
        return build_samples(self._A, self._clearance, start, waypoints, self._t, self._wq, need=need)

    def context(self, start: Tensor | None, goal: Tensor | None = None, inputs=None) -> PlanContext:
        """The :class:`~torch_mppi.samples.PlanContext` every cost term is handed: a plan from
        ``start (3, 3)`` toward ``goal (3,)`` with the plan-time ``inputs`` (or ``None``)."""
        goal = None if goal is None else torch.as_tensor(goal, dtype=self.dtype)
        return PlanContext(A=self._A64, t=self._t, weights=self._wq, start=start, goal=goal, inputs=inputs)

    def bound(self, result: PlanResult) -> float | None:
        """``d_hat`` [m] the planner's risk estimator gives the plan ``result`` (its full-horizon
        trajectory, with the plan-time inputs it was made with): for a tube, its largest value
        (:meth:`tube` gives all of them); ``None`` without an estimator (:mod:`torch_mppi.bounds`)."""
        return None if self._risk is None else float(self._bounds.of_result(result).max())

    def tube(self, result: PlanResult) -> tuple | None:
        """A tube estimator's bound of the plan ``result`` as ``(t, d_hat)``: numpy ``(K,)`` sample
        times [s after the plan's start] and values [m]; ``None`` for a constant bound or without
        an estimator."""
        if self._risk is None or not self._bounds.is_tube:
            return None
        return self._t.double().numpy().copy(), self._bounds.of_result(result).double().numpy()

    def plan_cost(self, context: PlanContext) -> PlanCost:
        """The cost function of one plan, ``waypoints (N, P, 3) -> S (N,)``: every term prepared
        for ``context`` once (a risk estimator folds its start-dependent work here)."""
        return self.cost_model.bind(context, self._A, self._clearance)

    def total_cost(self, batch: Samples | TrajectoryBatch, goal, out: Tensor | None = None) -> Tensor:
        """Total cost ``S (N,)`` of :meth:`samples` (prepared for their start) or of a
        :class:`TrajectoryBatch` (no common start) toward ``goal (3,)`` or a :class:`PlanContext`;
        for many evaluations of one plan, build its cost once (:meth:`plan_cost`)."""
        if isinstance(batch, Samples):
            ctx = goal if isinstance(goal, PlanContext) else self.context(batch.start, goal)
            return self.plan_cost(ctx).total(batch, out)
        S = sum(self.cost_breakdown(batch, goal.goal if isinstance(goal, PlanContext) else goal).values())
        return S if out is None else out.copy_(S)

    def cost_breakdown(self, batch: TrajectoryBatch, goal: Tensor) -> dict[str, Tensor]:
        """Per-term costs ``name -> (N,)`` of a batch (terms with equal names are summed); the
        batch is converted to the time-major layout once for all terms."""
        samples, ctx = Samples.from_batch(batch), batch_context(batch, goal)
        out: dict[str, Tensor] = {}
        for term in self.terms:
            cost = term.cost(samples, ctx)
            out[term.name] = out[term.name] + cost if term.name in out else cost
        return out

    def cost_to_go(self, goal):
        """The geodesic cost-to-go of ``goal (3,)`` (the world's cache, the planner's grid options);
        ValueError naming the goal if it lies in an inflated obstacle."""
        goal = _vec3(goal, "goal", self.dtype)
        return self.world.cost_to_go(tuple(goal.tolist()), self._field_options, dtype=self.dtype)

    def goal_distance(self, points: Tensor, goal: Tensor, field=None) -> Tensor:
        """Distance ``(...)`` of ``points (..., 3)`` to the goal in the planner's metric."""
        if self._geodesic:
            return field.distance(points)
        return (points - goal).norm(dim=-1)

    def _goal_field(self, goal: Tensor):
        """The goal's cost-to-go when the plan needs it (else None)."""
        if not self._needs_field:
            return None
        try:
            return self.cost_to_go(goal)
        except ValueError as e:
            raise ValueError(f"goal {fmt_point(goal)} cannot be planned to: {e}") from None

    # ------------------------------------------------------------------ main entry
    @torch.inference_mode()
    def plan(
        self,
        p0,
        v0,
        a0,
        goal,
        warm_start=None,
        seed: int | None = None,
        generator: torch.Generator | None = None,
        inputs=None,
        budget_ms: float | None = None,
        tol: float | None = None,
        max_iters: int | None = None,
        keep_samples: bool = False,
    ) -> PlanResult:
        """Plan from state (p0, v0, a0) toward ``goal`` (all ``(3,)``).

        Args:
            warm_start: initial waypoints ``R_0 (P, 3)``, a previous :class:`PlanResult`, or
                ``None`` (the straight line); with ``warm_start_candidates`` one candidate of several.
            seed: seed of the sampling noise, or pass ``generator``; neither: seed 0 (deterministic).
            inputs: what the risk estimator is told at plan time (:class:`~torch_mppi.PlanInputs`:
                the tracking error at takeover and the window); ``None``: the estimator's defaults.
            budget_ms: the anytime CPU-time budget [ms] of the MPPI iterations (thread time; the
                check and recovery come on top). **Its stop point depends on timing**: for
                reproducible runs give ``max_iters``; ``PlanResult.iterations`` and
                ``stop_reason`` say where and why it stopped.
            tol: the convergence tolerance (``None``: the config's; ``0``: never stop on it).
            max_iters: the iteration cap (``None``: ``n_iter``). With none of the three and a
                config without anytime options the paper's loop runs; otherwise the anytime loop
                (:func:`torch_mppi.mppi.anytime_mppi`), deterministic given the seed and the
                number of iterations run.
            keep_samples: also return the last iteration's samples and costs (a live view).

        Raises:
            ValueError: bad input, or (geodesic metric, candidates or recovery on) a goal inside
                an inflated obstacle or not reachable from ``p0``.
        """
        t_start, cpu_start = time.perf_counter(), time.thread_time()
        c = self.config
        stop = _stop(c, budget_ms, tol, max_iters, cpu_start)
        p0, v0, a0, goal, given = _inputs(self.world, c.P, self.dtype, p0, v0, a0, goal, warm_start)
        carried = getattr(warm_start, "sampling_sigma", None) if isinstance(warm_start, PlanResult) else None
        if generator is None:
            generator = torch.Generator().manual_seed(0 if seed is None else int(seed))
        field = self._goal_field(goal)
        start = torch.stack([p0, v0, a0])  # (3, 3)
        keep_samples = validate.boolean(keep_samples, "keep_samples")
        if inputs is not None and not isinstance(inputs, PlanInputs):
            raise TypeError(f"inputs must be a torch_mppi.PlanInputs or None, got {type(inputs).__name__}")
        cost = self.plan_cost(self.context(start, goal, inputs))
        candidates, route = self._warm.candidates(given, start, goal, field)
        winner, R0 = pick(cost, candidates)
        start_sigma = carried if winner == "given" and carried is not None else self._sigma_start
        run = self._base_run(cost, R0, generator, stop, start_sigma, keep_samples or c.fallback_samples > 0)
        evaluations = (len(candidates) if len(candidates) > 1 else 0) + run.evaluations
        dist, stop_bound = (lambda pts: self.goal_distance(pts, goal, field)), self.stop_bound
        bound_of = self._bounds.candidate(start, inputs) if self._bound_rule else None
        check = lambda cands: self._safety.first_feasible(cands, start, dist, stop_bound, bound_of)  # noqa: E731
        checked = check([("mean", run.mean), ("best_sample", run.best)])
        if not checked[-1].feasible and c.fallback_samples:
            checked += check(_ranked(run, c.fallback_samples))
        stage, tried = None, ()
        if not checked[-1].feasible and self._ladder:
            stage, tried, more, spent = self._recover(
                cost, (winner, R0), route, field, goal, check, generator, cpu_start
            )
            checked += more
            evaluations += spent
        chosen = checked[-1] if checked[-1].feasible else max(checked, key=lambda x: x.clearance)
        result = _plan_result(chosen, cost, run, c.T, winner, stage, tried, t_start, evaluations, keep_samples)
        result.cpu_time_s = time.thread_time() - cpu_start
        return result

    def _recover(self, cost: PlanCost, start_from, route, field, goal, check, generator, cpu_start: float):
        """The recovery ladder after a refused base run (:func:`torch_mppi.recovery.recover`), its
        short route candidates from ``route`` (made here if the warm starts did not), bounded by
        ``recovery_budget_ms`` of the plan's CPU time if set."""
        c = self.config
        if route is None and not c.warm_start_candidates:
            route = self._warm.route(field, cost.context.start[0], goal)
        short = lambda: self._warm.along(route, c.recovery_lookaheads)  # noqa: E731
        deadline = None if c.recovery_budget_ms is None else cpu_start + c.recovery_budget_ms * 1e-3
        return recover(self._ladder, cost, start_from, short, check, generator, c.temperature, deadline)

    def _base_run(self, cost: PlanCost, R0: Tensor, generator, stop: Stop | None, start_sigma, keep_last: bool):
        """The base MPPI run from ``R0``: the paper's loop (``stop`` None) or the anytime loop."""
        c = self.config
        if stop is None:  # the paper's loop, bit for bit
            return mppi(cost, R0, generator, c.n_iter, c.N, self._sigma, c.temperature, keep_last=keep_last)
        return anytime_mppi(
            cost,
            R0,
            generator,
            c.N,
            self._sigma,
            c.temperature,
            stop,
            self._adapt,
            c.elites,
            start_sigma,
            keep_last=keep_last,
        )

    def exact_check(self, coefficients: Tensor) -> tuple[float, bool]:
        """Exact safety check of one trajectory ``(P, 6, 3)`` over its whole horizon
        (:meth:`torch_mppi.safety.SafetyCheck.exact`: the vehicle's sphere swept along chords
        every ``check_dt``, conservative for any ``check_dt <= MAX_CHECK_DT``). Returns
        ``(min_clearance, collision_free)``: the sphere's exact clearance [m] at the sample
        points and the swept-capsule verdict."""
        return self._safety.exact(coefficients)[1:]

    def __repr__(self) -> str:
        return f"MPPIPlanner({self.world!r}, terms={[t.name for t in self.terms]})"
