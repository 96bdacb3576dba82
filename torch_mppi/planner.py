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
* **Recovery** (``recovery``): an infeasible plan escalates through a bounded ladder of re-runs,
  each ``recovery_iters`` iterations from the best warm start: ``"sigma"`` (sigma x
  ``recovery_sigma_scale``), ``"samples"`` (also N x ``recovery_samples_scale``), ``"lookahead"``
  (the same, started from the best of the short route candidates ``recovery_lookaheads``).
  ``PlanResult.recovery`` names the stage that produced the returned plan (``None``: the base
  run); a plan still infeasible after the last stage is a stall for the caller.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import Tensor

from . import validate
from ._heap import keep_heap as _keep_heap_once
from .costs import (
    GOAL_METRICS,
    CostTerm,
    FlatnessConstraints,
    GoalCost,
    ObstacleCost,
    PenetrationCost,
    ProgressCost,
    RiskCost,
    RiskEstimator,
    _GoalDistance,
)
from .samples import PlanContext, Samples
from .trajectory import (
    TrajectoryBatch,
    boundary_map,
    evaluate,
    min_jerk_coefficients,
    sample_basis,
    trapezoid_weights,
)
from .world import World

__all__ = ["PlannerConfig", "PlanResult", "MPPIPlanner", "StartStateError", "MAX_CHECK_DT"]


#: share of the vehicle's full thrust the planner may use (:meth:`PlannerConfig.for_vehicle`):
#: the controller keeps 20 % authority to correct tracking errors
THRUST_AUTHORITY = 0.8


@dataclass(frozen=True)
class PlannerConfig:
    """Planner parameters; symbols as in the paper.

    Values the paper leaves open were chosen by measurement (``benchmarks/tune_planner.py``
    and the README's "Parameters" section give the numbers).

    Attributes:
        P: waypoints per trajectory (segments).
        T: duration of each segment [s]; the horizon is ``P*T``.
        N: samples per MPPI iteration.
        n_iter: MPPI iterations per ``plan()`` call.
        sigma: standard deviation [m] of the waypoint perturbation per axis (x, y, z): the
            paper's ``Sigma = diag(0.15, 0.15, 0.0)`` m. A zero axis is never perturbed.
        temperature: ``lambda`` of the MPPI weights ``exp(-(S_i - min S)/lambda)``, in cost units.
        K: cost sample times over the horizon (both ends included): dt = P*T/(K-1).
        w_goal, w_progress, w_obstacle, w_risk, w_constraint: cost weights
            (``w_constraint`` is shared by the speed, thrust, tilt, body-rate and volume terms).
            ``w_risk = 5`` was chosen by measurement (issue #9) on tuning forests only (dev seeds
            3-16, difficulty 0.5, 1 lap each, ``benchmarks/completion.py --w-risk-sweep``, risk
            planner with the MLP checkpoint and the default config): collisions / forests
            flown: w_risk 0: 5/6, 2: 1/6, 5: 1/14, 10: 1/6, 20: 1/14, 40: 1/14; mean lap time
            14.0 s at 0 and 14.16 s for every w_risk in 2..40 on seeds 3-8 (14.77, 14.77, 14.88 s
            at 5, 20, 40 on seeds 9-16). No weight reached 0 collisions there: the remaining
            ones are 2-3 mm grazes where the tracking error exceeds the (95 %) bound, not a
            weight effect, so the least weight at the lowest collision count is kept.
        v_max [m/s], thrust_max [m/s^2, mass-normalised], tilt_max [rad], body_rate_max [rad/s]:
            flatness limits for a Crazyflie 2 (thrust-to-weight 2.25 -> 22.07 m/s^2 at full thrust;
            we leave the controller 20 % authority: 0.8 x 22.07 = 17.66; the default 17.5 is the
            crazyflie2's, rounded down, and ``sim.evaluate.make_planner`` sets the exact value from
            the vehicle TOML, as it does ``vehicle_radius``).
        vehicle_radius: the collision sphere [m] (the crazyflie2's 0.06 m with props; the closed
            loop takes it from the vehicle TOML).
        obstacle_margin: extra inflation [m] of obstacles in the obstacle term (the ``inflate``
            baseline sets it to the tracking-error bound at top speed).
        check_dt: time step [s] of the exact python-fcl check of the returned plan.
        goal_metric: ``"geodesic"`` (default: the world's cost-to-go, see the module docstring)
            or ``"euclidean"`` (the paper) for the goal and progress terms and the progress rule.
        geodesic_resolution, geodesic_margin: grid spacing [m] and extra inflation [m] of the
            cost-to-go (obstacles inflated by ``vehicle_radius + geodesic_margin``).
        w_penetration: weight of the graded penetration-depth term
            (:class:`~torch_mppi.costs.PenetrationCost`) next to the indicator; 0 disables it.
            It matters when every sample starts in collision: plans from a straight-line warm
            start through the wall of ``tests/data/blocked_line.toml`` (3 starts x 6 seeds, no
            candidates, no recovery) were feasible 0/18 at 0, 6/18 at 1000, 6/18 at 10000. With
            the route warm starts it changed nothing measurable (6 tuning forests, no-risk,
            no recovery: identical laps at 0, 1000, 10000).
        warm_start_candidates: start MPPI from the cheapest of several warm starts.
        route_lookaheads: arc lengths ``s`` [m]; each gives a candidate with r1 at ``s`` and r_P
            at ``P s`` along the cost-to-go route (clamped to the goal). The longest lookahead
            the speed limit allows (a rest-to-rest min-jerk segment peaks at 1.875 x its
            average speed: ``s = v_max T / 1.875``) is always added; longer ones are dropped.
        recovery: escalate an infeasible plan through the recovery ladder.
        recovery_iters: MPPI iterations of each recovery stage (bounds its time).
        recovery_sigma_scale, recovery_samples_scale: the ladder's sigma and N multipliers.
        recovery_lookaheads: the short route lookaheads [m] of the last stage.
        stop_clearance: require the stop to keep the hover clearance (module docstring);
            ``None`` = on for planners with a risk term.
        stop_window: the stop's duration [s] at the end of the horizon that is checked.
    """

    P: int = 2
    T: float = 2.5
    N: int = 50
    n_iter: int = 200
    sigma: tuple[float, float, float] = (0.15, 0.15, 0.0)
    temperature: float = 0.02
    K: int = 51
    w_goal: float = 1.0
    w_progress: float = 0.3
    w_obstacle: float = 1000.0
    w_risk: float = 5.0
    w_constraint: float = 100.0
    v_max: float = 3.0
    thrust_max: float = 17.5
    tilt_max: float = 0.75
    body_rate_max: float = 6.0
    vehicle_radius: float = 0.06
    obstacle_margin: float = 0.0
    check_dt: float = 0.01
    goal_metric: str = "geodesic"
    geodesic_resolution: float = 0.05
    geodesic_margin: float = 0.02
    w_penetration: float = 1000.0
    warm_start_candidates: bool = True
    route_lookaheads: tuple[float, ...] = (0.5, 1.0, 1.5, 2.5)
    recovery: bool = True
    recovery_iters: int = 60
    recovery_sigma_scale: float = 3.0
    recovery_samples_scale: int = 4
    recovery_lookaheads: tuple[float, ...] = (0.25, 0.5)
    stop_clearance: bool | None = None
    stop_window: float = 0.5

    def __post_init__(self):
        name = lambda f: f"PlannerConfig.{f}"  # noqa: E731
        for f, lo in (("P", 1), ("N", 2), ("n_iter", 1), ("K", 2)):
            object.__setattr__(self, f, validate.integer(getattr(self, f), name(f), min=lo))
        # upper bounds keep every input where float32 arithmetic stays meaningful, so an absurd
        # value is blamed on itself (not on "waypoints must be finite" deep inside)
        for f in ("T", "v_max", "thrust_max", "tilt_max", "body_rate_max"):
            object.__setattr__(self, f, validate.number(getattr(self, f), name(f), positive=True, max=1e4))
        object.__setattr__(
            self, "temperature", validate.number(self.temperature, name("temperature"), min=1e-8, max=1e8)
        )
        object.__setattr__(
            self, "check_dt", validate.number(self.check_dt, name("check_dt"), positive=True, max=MAX_CHECK_DT)
        )
        for f in ("w_goal", "w_progress", "w_obstacle", "w_risk", "w_constraint"):
            object.__setattr__(self, f, validate.number(getattr(self, f), name(f), nonneg=True, max=1e9))
        for f in ("vehicle_radius", "obstacle_margin"):
            object.__setattr__(self, f, validate.number(getattr(self, f), name(f), nonneg=True, max=10.0))
        sigma = validate.vec3(self.sigma, name("sigma"), nonneg=True, max=100.0)
        if not any(sigma):
            validate.fail(name("sigma"), "3 standard deviations >= 0, not all zero", self.sigma)
        object.__setattr__(self, "sigma", sigma)
        put = lambda f, v: object.__setattr__(self, f, v)  # noqa: E731
        put("goal_metric", validate.one_of(self.goal_metric, name("goal_metric"), GOAL_METRICS))
        put(
            "geodesic_resolution", validate.number(self.geodesic_resolution, name("geodesic_resolution"), positive=True)
        )
        for f in ("geodesic_margin", "w_penetration"):
            put(f, validate.number(getattr(self, f), name(f), nonneg=True))
        for f in ("warm_start_candidates", "recovery"):
            put(f, validate.boolean(getattr(self, f), name(f)))
        for f in ("route_lookaheads", "recovery_lookaheads"):
            v = getattr(self, f)
            if isinstance(v, (str, bytes)) or not hasattr(v, "__len__"):
                validate.fail(name(f), "a sequence of positive lengths [m]", v)
            put(f, tuple(validate.number(x, f"{name(f)}[{i}]", positive=True) for i, x in enumerate(v)))
        put("recovery_iters", validate.integer(self.recovery_iters, name("recovery_iters"), min=1))
        put(
            "recovery_samples_scale",
            validate.integer(self.recovery_samples_scale, name("recovery_samples_scale"), min=1),
        )
        put(
            "recovery_sigma_scale",
            validate.number(self.recovery_sigma_scale, name("recovery_sigma_scale"), positive=True),
        )
        if self.stop_clearance is not None:
            put("stop_clearance", validate.boolean(self.stop_clearance, name("stop_clearance")))
        put("stop_window", validate.number(self.stop_window, name("stop_window"), nonneg=True))

    @classmethod
    def paper(cls, **overrides) -> PlannerConfig:
        """The paper's setting: P=2, T=2.5 s, N=50, n_iter=200, Sigma=diag(0.15, 0.15, 0) m, the
        Euclidean goal distance, the indicator obstacle term only, one warm start, no recovery
        and no stop-clearance rule."""
        return cls(
            **{
                **dict(
                    P=2,
                    T=2.5,
                    N=50,
                    n_iter=200,
                    sigma=(0.15, 0.15, 0.0),
                    goal_metric="euclidean",
                    w_penetration=0.0,
                    warm_start_candidates=False,
                    recovery=False,
                    stop_clearance=False,
                ),
                **overrides,
            }
        )

    @classmethod
    def fast(cls, **overrides) -> PlannerConfig:
        """The time-to-quality preset chosen by ``benchmarks/planner_quality.py``: the defaults
        with N=250 samples x n_iter=16 iterations and lambda=0.01 (4 000 trajectory evaluations
        per plan instead of the paper's 10 000; K=51 and Sigma stay: K=26 misses thin walls).
        On its 12 in-motion scenes x 3 seeds with the shipped MLP risk, scored with one fixed
        reference cost, it matched the paper budget's median and mean cost (<= 1.01x) with no
        more infeasible plans, with either goal metric, in ~1/4 of the CPU time
        (``benchmarks/results/planner_quality.json``)."""
        return cls(**{**dict(N=250, n_iter=16, temperature=0.01), **overrides})

    def for_vehicle(self, vehicle, thrust_authority: float = THRUST_AUTHORITY) -> PlannerConfig:
        """This config with the vehicle's facts: ``vehicle_radius = vehicle.collision_radius`` and
        ``thrust_max = thrust_authority * vehicle.max_acceleration`` (the mass-normalised full
        thrust; 0.8 x 22.07 = 17.66 m/s^2 for the Crazyflie 2). ``vehicle`` is any object with
        those two attributes (``sim.vehicle.VehicleParams``); every other field is kept."""
        radius = getattr(vehicle, "collision_radius", None)
        full = getattr(vehicle, "max_acceleration", None)
        if radius is None or full is None:
            validate.fail("vehicle", "an object with collision_radius and max_acceleration", vehicle)
        authority = validate.number(thrust_authority, "thrust_authority", positive=True, max=1.0)
        return replace(self, vehicle_radius=radius, thrust_max=authority * full)

    @property
    def horizon(self) -> float:
        return self.P * self.T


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
        cost_history: ``(n_iter,)`` cost of the mean ``R_k`` at every iteration.
        ess: effective sample size ``1 / sum w_i^2`` of the last iteration.
        min_clearance: exact clearance [m] of the vehicle's collision sphere along the plan
            (negative: penetration).
        source: ``"mean"`` (the paper's ``R_{n_iter}``) or ``"best_sample"`` (the fallback).
        stop_ok: the stop keeps the hover clearance (always True without ``stop_clearance``);
            the third part of ``feasible``.
        warm_start: the warm-start candidate MPPI started from: ``"given"`` (the caller's),
            ``"straight"``, ``"route<s>"`` (route lookahead ``s`` m) or ``"stop"``.
        recovery: the recovery stage that produced the plan (``"sigma"``, ``"samples"``,
            ``"lookahead"``), or ``None`` for the base run (also when recovery failed:
            ``recovery_tried`` lists the stages run).
    """

    waypoints: Tensor
    coefficients: Tensor
    T: float
    feasible: bool
    collision_free: bool
    progress_ok: bool
    cost: float
    cost_terms: dict[str, float]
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
    warm_start: str = "given"
    recovery: str | None = None
    recovery_tried: tuple[str, ...] = ()

    @property
    def horizon(self) -> float:
        return self.coefficients.shape[0] * self.T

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


def _fmt(t: Tensor) -> str:
    """A point for messages: ``(x, y, z)`` with 4 significant digits."""
    return "(" + ", ".join(f"{v:.4g}" for v in t.tolist()) + ")"


def _vec3(x, name: str, dtype) -> Tensor:
    return torch.tensor(validate.array(x, name, (3,)), dtype=dtype)


#: [s] largest time step of the exact check: the chord between two samples deviates from the
#: spline by at most a_max dt^2 / 8 (1.4 mm at 27 m/s^2), and the check inflates the swept sphere
#: by that bound, so a coarse step can only make the check more conservative, never blind
MAX_CHECK_DT = 0.02

#: [m/s], [m/s^2] largest start velocity / acceleration the planner accepts
MAX_START_SPEED, MAX_START_ACCEL = 100.0, 1000.0


_heap_kept = False


def _keep_heap() -> None:
    """Once per process, on the first batch: keep freed heap memory (``torch_mppi._heap``)."""
    global _heap_kept
    _keep_heap_once()
    _heap_kept = True


class StartStateError(ValueError):
    """The documented rejection of an unplannable start state (``p0`` inside an obstacle or
    outside the flight volume). A closed loop treats it as an infeasible plan (keep flying the
    previous trajectory); every other ``ValueError`` is a real input fault and must stop the run."""


@dataclass(frozen=True)
class _Checked:
    """One candidate plan after the exact check of :meth:`MPPIPlanner._finish`."""

    source: str
    waypoints: Tensor
    coefficients: Tensor
    clearance: float
    collision_free: bool
    progress_ok: bool
    stop_ok: bool = True

    @property
    def feasible(self) -> bool:
        return self.collision_free and self.progress_ok and self.stop_ok


class MPPIPlanner:
    """Waypoint-space MPPI planner (paper Sec. IV-C).

    Args:
        world: obstacles and flight volume. Its ESDF is built here (once); geodesic cost-to-go
            fields are built on first use of a goal (and cached by the world).
        config: :class:`PlannerConfig` (weights, limits, sampling).
        risk: a :class:`~torch_mppi.costs.RiskEstimator` (e.g. ``ConstantRisk(0.03)`` or a
            checkpoint from ``risk_models.load``); ``None`` or ``w_risk = 0`` disables the risk
            term (the paper's risk-agnostic baseline).
        extra_terms: further :class:`~torch_mppi.costs.CostTerm` objects added to the cost.
        dtype: planner dtype (float32 by default).

    Attributes:
        stop_bound: the clearance [m] the stop must keep (``None``: no stop-clearance rule):
            the estimator's bound for a hovering trajectory.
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
        if risk is not None and not callable(risk):
            raise TypeError(f"risk must be a RiskEstimator (callable on a TrajectoryBatch), got {risk!r}")
        self.world, self.config, self.risk, self.dtype = world, config, risk, dtype
        c = config
        self._esdf = world.esdf.to(dtype=dtype)
        self._t = torch.linspace(0.0, c.horizon, c.K, dtype=torch.float64)
        basis = sample_basis(c.P, c.T, self._t, 3, torch.float64)  # (4, K, 6P)
        M = boundary_map(c.P, c.T, torch.float64)  # (6P, P+5)
        # (4K, P+3): boundary values [p0, v0, a0, r_1..r_P] -> samples (rows d*K + k); the
        # columns of v_end = a_end = 0 (the stop of Sec. IV-D) never contribute
        self._A64 = (basis @ M).reshape(4 * c.K, c.P + 5)[:, : c.P + 3].contiguous()
        self._A = self._A64.to(dtype)
        self._t = self._t.to(dtype)
        self._wq = trapezoid_weights(self._t)
        self._sigma = torch.tensor(c.sigma, dtype=dtype)
        r = c.vehicle_radius
        self._field_options = dict(resolution=c.geodesic_resolution, margin=c.geodesic_margin, radius=r)
        goal_kw = dict(metric=c.goal_metric, world=world, **self._field_options)
        terms: list[CostTerm] = [
            GoalCost(c.w_goal, **goal_kw),
            ProgressCost(c.w_progress, **goal_kw),
            FlatnessConstraints(c.w_constraint, c.v_max, c.thrust_max, c.tilt_max, c.body_rate_max),
            ObstacleCost(c.w_obstacle, r, c.obstacle_margin),
            PenetrationCost(c.w_penetration, r, c.obstacle_margin),
        ]
        has_risk = risk is not None and c.w_risk > 0
        if has_risk:
            if hasattr(risk, "check_horizon"):  # a learned bound is only valid for its trained horizon
                risk.check_horizon(c.horizon)
            terms.append(RiskCost(c.w_risk, risk, r))
        for i, t in enumerate(extra_terms):
            if not isinstance(t, CostTerm):
                raise TypeError(f"extra_terms[{i}] must be a torch_mppi.costs.CostTerm, got {type(t).__name__}")
            terms.append(t)
        # zero-weight terms are dropped at construction: no work for them in the loop
        self.terms: tuple[CostTerm, ...] = tuple(t for t in terms if t.weight > 0)
        if not self.terms:
            raise ValueError("the planner needs at least one cost term with a positive weight")
        # geodesic goal terms are bound to their goal's cost-to-go once per plan() call
        self._bindable = tuple(t for t in self.terms if isinstance(t, _GoalDistance) and t.metric == "geodesic")
        # the planner needs the field itself for the progress rule and the route candidates
        self._geodesic = c.goal_metric == "geodesic"
        self._needs_field = self._geodesic or c.warm_start_candidates or c.recovery
        self._fields: dict = {}
        # terms sharing an integrand (equal key) are computed once; all integrals then come out
        # of one product: S = stack(integrands) (N, n*K) @ W (n*K,)
        groups: dict = {}
        for t in self.terms:
            w = t.weight * t.quadrature(self._wq)
            groups[t.key] = (groups[t.key][0], groups[t.key][1] + w) if t.key in groups else (t, w)
        # the hot path reads each term's time-major integrand (K, N) (torch_mppi.samples)
        self._groups = tuple(t for t, _ in groups.values())
        self._integrands = tuple(t.time_major for t in self._groups)
        self._W = torch.stack([w for _, w in groups.values()]).reshape(-1).contiguous()
        # time-major integrands may stack several (K, N) blocks that share the weights
        # (CostTerm.time_major_rows): their weights are tiled once here
        self._W_tm = tuple(w.repeat(t.time_major_rows).contiguous() for t, w in groups.values())
        # the stop-clearance rule: the bound the risk term wants at hover
        stop_rule = has_risk if c.stop_clearance is None else c.stop_clearance
        self.stop_bound: float | None = None
        if stop_rule:
            self.stop_bound = self.hover_bound() if has_risk else 0.0
        # warm-start lookaheads: the configured ones the speed limit allows, plus the longest
        s_flat = c.v_max * c.T / 1.875
        self._lookaheads = tuple(sorted({*(s for s in c.route_lookaheads if s <= s_flat), s_flat}))
        # the recovery ladder: (stage, sigma, N, iterations, start from the short route candidates)
        sig, n_up, it = c.recovery_sigma_scale, c.N * c.recovery_samples_scale, c.recovery_iters
        self._ladder = (
            (
                ("sigma", self._sigma * sig, c.N, it, False),
                ("samples", self._sigma * sig, n_up, it, False),
                ("lookahead", self._sigma * sig, n_up, it, True),
            )
            if c.recovery
            else ()
        )

    # ------------------------------------------------------------------ helpers
    def hover_bound(self) -> float:
        """The risk estimator's bound ``d_hat_H`` [m] for a hovering trajectory (zero velocity,
        acceleration and jerk over the horizon); 0 without a risk estimator."""
        if self.risk is None:
            return 0.0
        zeros = torch.zeros(1, self.config.K, 3, dtype=self.dtype)
        batch = TrajectoryBatch(pos=zeros, vel=zeros, acc=zeros, jerk=zeros, t=self._t, weights=self._wq)
        with torch.inference_mode():
            return float(self.risk(batch).reshape(-1)[0])

    def trajectories(self, waypoints: Tensor, start: Tensor) -> TrajectoryBatch:
        """Sample the trajectories of waypoint sets ``(N, P, 3)`` from start state ``start``
        ``(3, 3)`` = rows (p0, v0, a0), with the ESDF distance: a :class:`TrajectoryBatch` of
        views of the planner's time-major samples (:meth:`samples`)."""
        return self.samples(waypoints, start).batch

    def samples(self, waypoints: Tensor, start: Tensor) -> Samples:
        """The planner's time-major :class:`~torch_mppi.samples.Samples` of waypoint sets
        ``(N, P, 3)`` from ``start (3, 3)``, with the ESDF distance: one matrix product and one
        distance lookup."""
        if not _heap_kept:
            _keep_heap()
        s = Samples.build(self._A, start, waypoints, self._t, self._wq)
        s.distance = self._esdf.time_major(s)
        return s

    def context(self, start: Tensor) -> PlanContext:
        """What stays fixed while planning from ``start (3, 3)`` (rows p0, v0, a0); every term
        is bound to it (:meth:`~torch_mppi.costs.CostTerm.bind_plan`: a risk estimator folds
        its start-dependent work here). ``plan`` does this once per call."""
        ctx = PlanContext(A=self._A64, t=self._t, weights=self._wq, start=start)
        for term in self.terms:
            term.bind_plan(ctx)
        return ctx

    def total_cost(self, batch: Samples | TrajectoryBatch, goal: Tensor, out: Tensor | None = None) -> Tensor:
        """Total cost ``S (N,)``.

        On :class:`~torch_mppi.samples.Samples` (:meth:`samples`) this is the MPPI hot path:
        each distinct integrand once, time-major ``(K, N)``, then ``S = sum_i I_i^T W_i``,
        accumulated term by term (call :meth:`context` for the samples' start first; ``plan``
        does). On a :class:`TrajectoryBatch` it is the per-term reference, ``sum`` of every
        term's ``integrand @ weights``. Geodesic goal terms must be bound to ``goal``
        (:meth:`bind_goal`; ``plan`` does it)."""
        if not isinstance(batch, Samples):
            W = self._W.view(len(self._groups), -1)
            S = torch.mv(self._groups[0].integrand(batch, goal), W[0], out=out)
            for i, t in enumerate(self._groups[1:], 1):
                S.addmv_(t.integrand(batch, goal), W[i])
            return S
        f0, *rest = self._integrands
        W = self._W_tm
        S = torch.mv(f0(batch, goal).t(), W[0], out=out)
        for i, f in enumerate(rest, 1):
            S.addmv_(f(batch, goal).t(), W[i])
        return S

    def cost_breakdown(self, batch: TrajectoryBatch, goal: Tensor) -> dict[str, Tensor]:
        """Per-term costs ``name -> (N,)`` of a batch (terms with equal names are summed)."""
        out: dict[str, Tensor] = {}
        for term in self.terms:
            cost = term(batch, goal)
            out[term.name] = out[term.name] + cost if term.name in out else cost
        return out

    def cost_to_go(self, goal):
        """The geodesic cost-to-go of ``goal (3,)`` in the planner's dtype (cached), with the
        planner's grid options; ValueError naming the goal if it lies in an inflated obstacle."""
        goal = _vec3(goal, "goal", self.dtype)
        key = tuple(goal.tolist())
        f = self._fields.get(key)
        if f is None:
            f = self.world.cost_to_go(key, **self._field_options).to(dtype=self.dtype)
            f.use_esdf(self.world.esdf)  # routes certified mostly by ESDF lookups (same verdicts)
            while len(self._fields) >= 16:
                self._fields.pop(next(iter(self._fields)))
            self._fields[key] = f
        return f

    def bind_goal(self, goal) -> object | None:
        """Bind the geodesic goal terms to ``goal``'s cost-to-go (returned; None if the planner
        needs none)."""
        if not self._needs_field:
            return None
        goal = _vec3(goal, "goal", self.dtype)
        field = self.cost_to_go(goal)
        for t in self._bindable:
            same = t.world is self.world and t.field_options == self._field_options
            t.bind(goal, field if same else None)
        return field

    def goal_distance(self, points: Tensor, goal: Tensor, field=None) -> Tensor:
        """Distance ``(...)`` of ``points (..., 3)`` to the goal in the planner's metric."""
        if self._geodesic:
            return field.distance(points)
        return (points - goal).norm(dim=-1)

    def _validate(self, p0, v0, a0, goal, warm_start):
        dt = self.dtype
        p0, v0, a0, goal = (_vec3(x, n, dt) for x, n in ((p0, "p0"), (v0, "v0"), (a0, "a0"), (goal, "goal")))
        for x, n, cap in ((v0, "v0", MAX_START_SPEED), (a0, "a0", MAX_START_ACCEL)):
            if float(x.double().norm()) > cap:
                validate.fail(n, f"a vector of norm <= {cap:g} (SI units)", x.tolist())
        if float(self.world.signed_distance(p0.double())) < 0:
            raise StartStateError(f"p0 {p0.tolist()} lies inside an obstacle or outside the flight volume")
        lo, hi = self.world.bounds
        if any(g < l or g > h for g, l, h in zip(goal.tolist(), lo, hi)):
            raise ValueError(f"goal {goal.tolist()} lies outside the flight volume {self.world.bounds}")
        P = self.config.P
        if warm_start is None:
            R0 = None
        else:
            if isinstance(warm_start, PlanResult):
                warm_start = warm_start.waypoints
            try:
                R0 = torch.as_tensor(warm_start, dtype=dt).detach().cpu().clone()
            except (TypeError, ValueError, RuntimeError):
                raise TypeError(
                    f"warm_start must be a (P, 3) tensor, a PlanResult or None, got {warm_start!r}"
                ) from None
            if R0.shape != (P, 3):
                raise ValueError(f"warm_start must have shape (P, 3) = ({P}, 3), got {tuple(R0.shape)}")
            if not bool(torch.isfinite(R0).all()):
                raise ValueError("warm_start must be finite")
        return p0, v0, a0, goal, R0

    def _straight(self, p0: Tensor, goal: Tensor) -> Tensor:
        P = self.config.P
        frac = torch.arange(1, P + 1, dtype=self.dtype).unsqueeze(-1) / P
        return p0 + frac * (goal - p0)

    def _route(self, field, p0: Tensor, goal: Tensor):
        """The cost-to-go route from ``p0`` (arc lengths ``(M,)``, points ``(M, 3)``), or None
        when ``p0`` lies in an obstacle's inflation band with no route out. Raises ValueError
        when ``p0`` is in the inflated free space but not connected to the goal."""
        try:
            pts = field.route(p0)
        except ValueError as e:
            rho = self.config.vehicle_radius + self.config.geodesic_margin
            if float(self.world.signed_distance(p0.double())) >= rho:
                raise ValueError(f"goal {_fmt(goal)} cannot be reached from p0 {_fmt(p0)}: {e}") from None
            return None
        if getattr(field, "dims", 3) == 2:  # 2-D routes are flown at p0's height: blend to the goal's
            L = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
            cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
            frac = cum / L if L > 0 else np.ones_like(cum)
            pts = pts.copy()
            pts[:, 2] = float(p0[2]) + frac * (float(goal[2]) - float(p0[2]))
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        return cum, pts

    def _route_candidates(self, route, lookaheads) -> list[tuple[str, Tensor]]:
        """Waypoints at arc lengths ``s, 2s, .., P s`` along the route, for each lookahead."""
        if route is None:
            return []
        cum, pts = route
        P = self.config.P
        out = []
        for s in lookaheads:
            a = np.minimum(s * np.arange(1, P + 1), cum[-1])
            R = np.stack([np.interp(a, cum, pts[:, i]) for i in range(3)], axis=1)
            out.append((f"route{s:g}", torch.as_tensor(R, dtype=self.dtype)))
        return out

    def _stop(self, p0: Tensor, v0: Tensor, a0: Tensor) -> Tensor:
        """Stop near the current state: r1 = ... = r_P at the end point of the smoothest
        (free-end-point min-jerk) stop within one segment, ``p0 + v0 T/2 + a0 T^2/12``."""
        T = self.config.T
        return (p0 + v0 * (T / 2) + a0 * (T * T / 12)).expand(self.config.P, 3).clone()

    def _pick(self, start: Tensor, goal: Tensor, candidates: list[tuple[str, Tensor]]) -> tuple[str, Tensor]:
        """The cheapest candidate: all evaluated in one batch."""
        if len(candidates) == 1:
            return candidates[0]
        S = self.total_cost(self.samples(torch.stack([R for _, R in candidates]), start), goal)
        return candidates[int(S.argmin())]

    def _mppi(
        self, start: Tensor, R: Tensor, goal: Tensor, generator: torch.Generator, n_iter: int, N: int, sigma: Tensor
    ):
        """``n_iter`` MPPI iterations of ``N`` samples from ``R``: the paper's loop."""
        c = self.config
        # all the noise of this call at once; sample 0 of every iteration is the current mean
        eps = torch.randn(n_iter, N, c.P, 3, generator=generator, dtype=self.dtype).mul_(sigma)
        eps[:, 0] = 0.0
        samples = torch.empty_like(eps)  # every sample evaluated, kept for the fallback
        S = torch.empty(n_iter, N, dtype=self.dtype)
        inv_lam = -1.0 / c.temperature
        total_cost, make_samples, NP3 = self.total_cost, self.samples, c.P * 3
        for k in range(n_iter):
            torch.add(R, eps[k], out=samples[k])
            total_cost(make_samples(samples[k], start), goal, out=S[k])  # all N trajectories at once
            w = torch.softmax(S[k] * inv_lam, dim=0)  # exp(-(S - min S)/lambda), normalised
            R = R + (w @ eps[k].view(N, NP3)).view(c.P, 3)
        best = int(S.argmin())
        return R, samples.view(-1, c.P, 3)[best], S[:, 0].clone(), float(1.0 / (w * w).sum())

    # ------------------------------------------------------------------ main entry
    @torch.inference_mode()
    def plan(
        self, p0, v0, a0, goal, warm_start=None, seed: int | None = None, generator: torch.Generator | None = None
    ) -> PlanResult:
        """Plan from state (p0, v0, a0) toward ``goal`` (all ``(3,)``).

        Args:
            warm_start: initial waypoints ``R_0 (P, 3)`` (e.g. along the next lap goals, or
                ``previous.shifted(dt)``), a previous :class:`PlanResult` (its waypoints), or
                ``None`` (evenly spaced on the straight line to the goal). With
                ``warm_start_candidates`` it is one candidate among several.
            seed: seed of the sampling noise (a fresh ``torch.Generator``); or pass ``generator``.
                With neither, seed 0 is used: ``plan`` is deterministic.

        Raises:
            ValueError: bad input, or (geodesic metric, candidates or recovery on) a goal that
                lies inside an inflated obstacle or cannot be reached from ``p0``.
        """
        t_start = time.perf_counter()
        c = self.config
        p0, v0, a0, goal, given = self._validate(p0, v0, a0, goal, warm_start)
        if generator is None:
            generator = torch.Generator().manual_seed(0 if seed is None else int(seed))
        field = None
        if self._needs_field:
            try:
                field = self.bind_goal(goal)
            except ValueError as e:
                raise ValueError(f"goal {_fmt(goal)} cannot be planned to: {e}") from None
        start = torch.stack([p0, v0, a0])  # (3, 3)
        self.context(start)
        candidates = [("given", given)] if given is not None else []
        route = None
        if c.warm_start_candidates or not candidates:
            candidates.append(("straight", self._straight(p0, goal)))
        if c.warm_start_candidates:
            route = self._route(field, p0, goal)
            candidates += self._route_candidates(route, self._lookaheads)
            candidates.append(("stop", self._stop(p0, v0, a0)))
        winner, R0 = self._pick(start, goal, candidates)
        R, best, hist, ess = self._mppi(start, R0, goal, generator, c.n_iter, c.N, self._sigma)
        checked = self._check_first([("mean", R), ("best_sample", best)], start, goal, field)
        stage, tried = None, []
        if not checked[-1].feasible and self._ladder:
            if route is None and not c.warm_start_candidates:
                route = self._route(field, p0, goal)
            for name, sigma, N, n_iter, short in self._ladder:
                tried.append(name)
                if short:
                    short_c = self._route_candidates(route, c.recovery_lookaheads) or [(winner, R0)]
                    _, R0 = self._pick(start, goal, short_c)
                R, best, _, _ = self._mppi(start, R0, goal, generator, n_iter, N, sigma)
                checked += self._check_first([(f"{name}:mean", R), (f"{name}:best_sample", best)], start, goal, field)
                if checked[-1].feasible:
                    stage = name
                    break
        chosen = checked[-1] if checked[-1].feasible else max(checked, key=lambda x: x.clearance)
        batch = self.trajectories(chosen.waypoints.unsqueeze(0), start)
        terms = {k: float(v[0]) for k, v in self.cost_breakdown(batch, goal).items()}
        source = chosen.source.split(":")[-1]
        return PlanResult(
            waypoints=chosen.waypoints,
            coefficients=chosen.coefficients,
            T=c.T,
            feasible=chosen.feasible,
            collision_free=chosen.collision_free,
            progress_ok=chosen.progress_ok,
            cost=float(sum(terms.values())),
            cost_terms=terms,
            cost_history=hist,
            ess=ess,
            iterations=c.n_iter,
            wall_time_s=time.perf_counter() - t_start,
            min_clearance=chosen.clearance,
            source=source,
            p0=p0,
            v0=v0,
            a0=a0,
            goal=goal,
            stop_ok=chosen.stop_ok,
            warm_start=winner,
            recovery=stage,
            recovery_tried=tuple(tried),
        )

    def _check(self, source: str, R: Tensor, start: Tensor, goal: Tensor, field=None) -> _Checked:
        """Problem 1 for one candidate: exact collision check, the progress rule (in the goal
        metric) and, if on, the stop-clearance rule."""
        p0, v0, a0 = start
        c = self.config
        coeffs = min_jerk_coefficients(p0, v0, a0, R, c.T)
        t, d, clearance, collision_free = self._exact(coeffs)
        ends = self.goal_distance(torch.stack([R[-1], p0]), goal, field)
        progress_ok = float(ends[0]) <= float(ends[1]) + 1e-6
        stop_ok = True
        if self.stop_bound is not None:
            stop_ok = float(d[t >= c.horizon - c.stop_window - 1e-9].min()) >= self.stop_bound
        return _Checked(source, R, coeffs, clearance, collision_free, progress_ok, stop_ok)

    def _check_first(self, candidates, start, goal, field) -> list[_Checked]:
        """Check candidates in order up to the first feasible one."""
        checked: list[_Checked] = []
        for source, R in candidates:
            checked.append(self._check(source, R, start, goal, field))
            if checked[-1].feasible:
                break
        return checked

    def exact_check(self, coefficients: Tensor) -> tuple[float, bool]:
        """Exact safety check of one trajectory ``(P, 6, 3)`` over its whole horizon.

        The trajectory is sampled every ``check_dt`` (float64) and the vehicle's collision
        sphere is swept along each chord as a capsule. Chords whose end points are farther from
        everything than half their length plus the radius cannot touch anything (the distance
        field is 1-Lipschitz); the rest go to python-fcl. The chord deviates from the spline by
        at most ``a_max dt^2 / 8`` (0.03 mm at 27 m/s^2, dt = 0.01 s); the swept sphere is
        inflated by that bound (``a_max`` the largest sampled acceleration plus the jerk bound
        over one step), so the verdict is conservative for any ``check_dt <= MAX_CHECK_DT``.

        Returns:
            ``(min_clearance, collision_free)``: the exact clearance [m] of the sphere at the
            sample points (analytic signed distance) and the swept-capsule verdict.
        """
        return self._exact(coefficients)[2:]

    def _exact(self, coefficients: Tensor):
        """:meth:`exact_check` plus the sample times ``t`` and clearances ``d`` (float64)."""
        c = self.config
        n = max(2, int(math.ceil(c.horizon / c.check_dt)) + 1)
        t = torch.linspace(0.0, c.horizon, n, dtype=torch.float64)
        pos, _, acc, jerk = evaluate(coefficients.double(), c.T, t, derivatives=3)
        dt = c.horizon / (n - 1)
        a_max = float(acc.norm(dim=-1).max()) + float(jerk.norm(dim=-1).max()) * dt
        swept = c.vehicle_radius + a_max * dt * dt / 8  # the chord's deviation bound
        d = self.world.signed_distance(pos, radius=c.vehicle_radius)
        clearance = float(d.min())
        half = (pos[1:] - pos[:-1]).norm(dim=-1) / 2 + (swept - c.vehicle_radius)
        suspect = torch.minimum(d[1:], d[:-1]) <= half + 1e-9
        if not bool(suspect.any()):
            return t, d, clearance, True
        idx = torch.nonzero(suspect).flatten().numpy()
        p = pos.numpy()
        hits = self.world.collides_segments(p[idx], p[idx + 1], swept)
        return t, d, clearance, not bool(hits.any())

    def __repr__(self) -> str:
        return f"MPPIPlanner({self.world!r}, terms={[t.name for t in self.terms]})"
