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
from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

from . import validate
from .clearance import CLEARANCE_MODES, make_clearance
from .cost_model import CostModel, PlanCost, build_samples, distance_need
from .costs import (
    GOAL_METRICS,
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
from .estimator import PlanInputs, RiskEstimator, as_estimator, call_estimator
from .fields import FieldOptions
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
            Re-tuned for the closed-loop bound (issue #19) with the bound-clearance rule on, on
            ``dev`` only (16 courses x 2 laps, risk planner, ``fast()``;
            ``docs/results/issue19/dev_tuning.json``): w_risk 5: 0 collisions, 37 stalls, 10
            clean laps; w_risk 20: 0 collisions, 26 stalls, 14 clean laps, the same median lap
            time (30.41 s): **20**, the weight at the lowest collision count with the fewest
            stalls. :meth:`paper` keeps 5.
        v_max [m/s], thrust_max [m/s^2, mass-normalised], tilt_max [rad], body_rate_max [rad/s]:
            flatness limits for a Crazyflie 2 (thrust-to-weight 2.25 -> 22.07 m/s^2 at full thrust;
            we leave the controller 20 % authority: 0.8 x 22.07 = 17.66; the default 17.5 is the
            crazyflie2's, rounded down; :meth:`for_vehicle` sets the exact value from a vehicle's
            parameters, as it does ``vehicle_radius``, and the experiment tools build every run's
            config that way).
        vehicle_radius: the collision sphere [m] (the crazyflie2's 0.06 m with props;
            :meth:`for_vehicle` takes it from the vehicle).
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
        bound_clearance: require the plan to keep a clearance of at least its own bound
            ``d_hat`` along its whole path (or, from a start already closer, never to get closer
            than it starts; :mod:`torch_mppi.safety`); ``None`` = on for planners with a risk
            term, off in :meth:`paper`. Chosen on ``dev`` (issue #19): with the closed-loop
            bound every collision of the soft risk term alone happened in a window the bound
            covered -- the plan had come closer than ``d_hat`` -- so the planner's half of the
            guarantee is enforced, not only priced.
        stop_window: the stop's duration [s] at the end of the horizon that is checked.
        tol: the anytime convergence test (issue #22; ``None``: off, the default; ``plan(tol=)``
            overrides it): stop once the best cost found improved by less than ``tol``
            (relative) over the last ``converge_window`` iterations and their effective sample
            sizes stayed within a factor ``ess_ratio`` (max/min); ``n_iter`` stays the cap.
            Deterministic: it reads costs, not clocks.
        converge_window, ess_ratio: the ``k`` and the ESS stability factor of ``tol``.
        sigma_adapt: the rate of the adaptive sampling spread (:class:`torch_mppi.mppi.Adapt`;
            0 = the fixed ``sigma``, the default): after every iteration the per-waypoint, per-axis
            variance moves by this share toward the weighted second moment of the samples,
            within ``[sigma_floor, sigma_ceiling] x sigma``. A plan warm-started from a
            :class:`PlanResult` (the caller's warm start winning) starts from its final spread.
        sigma_floor, sigma_ceiling: the adaptive spread's bounds, as multiples of ``sigma``.
        sigma_start: with ``sigma_adapt``, the spread a plan starts from when it is not
            warm-started from a :class:`PlanResult`, as a multiple of ``sigma`` (1 = ``sigma``,
            the default; clamped to the bounds): a wide first search that the adaptation narrows.
        elites: the lowest-cost samples of each iteration carried into the next one's weighted
            update with their known costs (0 = off, the default).
        fallback_samples: when neither the final mean nor the best sample passes the exact
            check, up to this many of the last iteration's samples are checked in order of cost
            and the first feasible one is the plan (source ``"ranked_sample"``; 0 = off, the
            default, as in the paper). Work the MPPI run has already done: a feasible plan it
            found instead of an infeasible one (issue #22; before any recovery stage).
        clearance: what the clearance-reading cost terms (obstacle, penetration, risk, bound) see
            as the samples' distance (issue #27, :mod:`torch_mppi.clearance`): ``"interval"``
            (the default: at each sample time a lower bound of the field over the intervals next
            to it, so a sample the cost scores as clear is clear for the exact check) or
            ``"samples"`` (the ESDF at the sample times only, blind between them: :meth:`paper`).
        clearance_dt: the interval bound's refinement step [s] (the exact check's 0.01 s).
        clearance_refine: where no cost term says what it reads of the distance
            (:meth:`~torch_mppi.costs.CostTerm.distance_need`; the built-in terms all do, and
            the interval bound is then refined exactly below it), intervals whose coarse bound of
            the sphere's clearance is below ``obstacle_margin`` plus this [m] are refined; above
            it a term reads a looser (still lower) bound. 0.04 m: above the bounds the risk term
            meets (the v_max-linear model's bound at 3 m/s is 0.035 m, the MLP's 0.005 m).
        w_bound: weight of the bound-clearance term (:class:`~torch_mppi.costs.BoundClearanceCost`,
            the check's bound-clearance rule as a soft constraint; on where the rule is on).
        recovery_budget_ms: the recovery ladder's CPU-time budget [ms] (``None``: bounded by
            its iterations only): a stage is not started once the plan's CPU time has passed it,
            and a running stage stops at it (:mod:`torch_mppi.recovery`).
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
    w_risk: float = 20.0
    w_constraint: float = 100.0
    v_max: float = 3.0
    thrust_max: float = 17.5
    tilt_max: float = 0.75
    body_rate_max: float = 6.0
    vehicle_radius: float = 0.06
    obstacle_margin: float = 0.0
    check_dt: float = 0.01
    goal_metric: str = "geodesic"
    geodesic_resolution: float = FieldOptions.resolution
    geodesic_margin: float = FieldOptions.margin
    w_penetration: float = 1000.0
    warm_start_candidates: bool = True
    route_lookaheads: tuple[float, ...] = (0.5, 1.0, 1.5, 2.5)
    recovery: bool = True
    recovery_iters: int = 60
    recovery_sigma_scale: float = 3.0
    recovery_samples_scale: int = 4
    recovery_lookaheads: tuple[float, ...] = (0.25, 0.5)
    stop_clearance: bool | None = None
    bound_clearance: bool | None = None
    stop_window: float = 0.5
    tol: float | None = None
    converge_window: int = 5
    ess_ratio: float = 2.0
    sigma_adapt: float = 0.0
    sigma_floor: float = 0.2
    sigma_ceiling: float = 2.0
    elites: int = 0
    sigma_start: float = 1.0
    fallback_samples: int = 0
    clearance: str = "interval"
    clearance_dt: float = 0.01
    clearance_refine: float = 0.04
    w_bound: float = 1000.0
    recovery_budget_ms: float | None = None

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
        if self.bound_clearance is not None:
            put("bound_clearance", validate.boolean(self.bound_clearance, name("bound_clearance")))
        put("stop_window", validate.number(self.stop_window, name("stop_window"), nonneg=True))
        if self.tol is not None:
            put("tol", validate.number(self.tol, name("tol"), nonneg=True, max=1.0))
        put("converge_window", validate.integer(self.converge_window, name("converge_window"), min=1))
        put("ess_ratio", validate.number(self.ess_ratio, name("ess_ratio"), min=1.0, max=1e9))
        put("sigma_adapt", validate.number(self.sigma_adapt, name("sigma_adapt"), nonneg=True, max=1.0))
        put("sigma_floor", validate.number(self.sigma_floor, name("sigma_floor"), positive=True, max=1.0))
        put("sigma_ceiling", validate.number(self.sigma_ceiling, name("sigma_ceiling"), min=1.0, max=100.0))
        put("elites", validate.integer(self.elites, name("elites"), min=0, max=self.N))
        put("sigma_start", validate.number(self.sigma_start, name("sigma_start"), positive=True, max=100.0))
        put("fallback_samples", validate.integer(self.fallback_samples, name("fallback_samples"), min=0, max=self.N))
        put("clearance", validate.one_of(self.clearance, name("clearance"), CLEARANCE_MODES))
        put("clearance_dt", validate.number(self.clearance_dt, name("clearance_dt"), positive=True, max=10.0))
        put(
            "clearance_refine", validate.number(self.clearance_refine, name("clearance_refine"), nonneg=True, max=100.0)
        )
        put("w_bound", validate.number(self.w_bound, name("w_bound"), nonneg=True, max=1e9))
        if self.recovery_budget_ms is not None:
            put(
                "recovery_budget_ms",
                validate.number(self.recovery_budget_ms, name("recovery_budget_ms"), positive=True, max=1e9),
            )

    @classmethod
    def paper(cls, **overrides) -> PlannerConfig:
        """The paper's setting: P=2, T=2.5 s, N=50, n_iter=200, Sigma=diag(0.15, 0.15, 0) m, the
        Euclidean goal distance, the indicator obstacle term only, one warm start, no recovery,
        no stop- or bound-clearance rule, and the cost's distance at its sample times only
        (``clearance="samples"``: the paper's cost, blind between samples)."""
        return cls(
            **{
                **dict(
                    P=2,
                    T=2.5,
                    N=50,
                    n_iter=200,
                    sigma=(0.15, 0.15, 0.0),
                    goal_metric="euclidean",
                    w_risk=5.0,
                    w_penetration=0.0,
                    warm_start_candidates=False,
                    recovery=False,
                    stop_clearance=False,
                    bound_clearance=False,
                    clearance="samples",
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

    @classmethod
    def anytime(cls, **overrides) -> PlannerConfig:
        """The anytime preset (issue #22): ``paper()``'s cost definition (Euclidean goal metric,
        no warm-start candidates, no recovery) sampled by the anytime loop
        (:func:`torch_mppi.mppi.anytime_mppi`): N=150 samples per iteration, lambda=0.01, the
        adaptive spread at rate ``sigma_adapt=0.5`` starting at twice ``sigma``
        (``sigma_start=2``), and ``fallback_samples=8`` (the last iteration's 8 cheapest samples
        checked when the mean and the best sample are infeasible). ``n_iter=24`` is only the
        cap -- give ``plan(budget_ms=...)`` or ``plan(max_iters=...)``; 6 iterations reach
        ``paper()``'s median cost. Chosen by ``benchmarks/anytime.py --part sweep`` on its own
        seed block (seeds 100-104, not the ones reported): of the 31 settings, 17 reached
        ``paper()``'s median cost with no more infeasible plans, and timed back to back at their
        own iteration caps four tied within 1 % for the least CPU time; this one has the largest
        cost margin of the four. Without the fallback only one setting reached it with as few
        infeasible plans as ``paper()``. Elites did not pay. Measured against ``paper()`` and
        ``fast()`` in ``docs/results/issue22/``. Not a closed-loop default."""
        return cls.paper(
            **{
                **dict(N=150, n_iter=24, temperature=0.01, sigma_adapt=0.5, sigma_start=2.0, fallback_samples=8),
                **overrides,
            }
        )

    @classmethod
    def fast_anytime(cls, **overrides) -> PlannerConfig:
        """``fast()`` (the closed-loop default: geodesic goal, warm-start candidates, recovery, the
        stop- and bound-clearance rules) sampled by the anytime loop with an adaptive spread:
        N=150 x n_iter=12 (1 800 evaluations a plan instead of fast()'s 4 000), ``sigma_adapt=0.3``
        from ``sigma_start=2``, and ``fallback_samples=8`` before the recovery ladder. The
        closed-loop candidate of issue #22 (the ``fast-anytime`` planner preset); measured against
        ``fast()`` on ``dev`` in the README ("Anytime planning"): no collisions either way, the
        same lap times, more stalls for the risk planner (16 vs 10), so not the default."""
        return cls.fast(**{**dict(N=150, n_iter=12, sigma_adapt=0.3, sigma_start=2.0, fallback_samples=8), **overrides})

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

    @property
    def anytime_loop(self) -> bool:
        """The config uses the anytime loop (:func:`torch_mppi.mppi.anytime_mppi`) even when
        ``plan()`` is given no budget, tolerance or iteration cap: ``tol``, ``sigma_adapt`` or
        ``elites`` set."""
        return self.tol is not None or self.sigma_adapt > 0 or self.elites > 0

    @property
    def field_options(self) -> FieldOptions:
        """The cost-to-go grid of this config: ``geodesic_resolution``, ``geodesic_margin`` and
        ``vehicle_radius`` (the cache key of :meth:`torch_mppi.world.World.cost_to_go`)."""
        return FieldOptions(
            resolution=self.geodesic_resolution, margin=self.geodesic_margin, radius=self.vehicle_radius
        )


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
            Both are computed on first read (one evaluation of the plan's cost, ~0.7 ms), not by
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


_UNSET = object()  # no hover bound computed yet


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


class MPPIPlanner:
    """Waypoint-space MPPI planner (paper Sec. IV-C).

    A plan is assembled from parts with one concept each: the cost (:mod:`torch_mppi.cost_model`,
    the terms of :mod:`torch_mppi.costs`), the warm starts (:mod:`torch_mppi.warm_start`), the MPPI
    iteration (:mod:`torch_mppi.mppi`), the exact safety check (:mod:`torch_mppi.safety`) and the
    recovery ladder (:mod:`torch_mppi.recovery`). Plans do not depend on earlier calls and the
    planner changes nothing of its parts while planning: the per-plan inputs go to them as
    arguments (its one cache, the hover bound of :attr:`stop_bound`, follows the estimator's
    ``state_key``).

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
        # what the cost terms read as the samples' distance (torch_mppi.clearance)
        self._clearance = make_clearance(
            c.clearance,
            self._esdf,
            c.P,
            c.T,
            c.K,
            c.vehicle_radius,
            c.clearance_dt,
            c.obstacle_margin + c.clearance_refine,
            dtype,
            c.check_dt,
        )
        t64 = torch.linspace(0.0, c.horizon, c.K, dtype=torch.float64)
        basis = sample_basis(c.P, c.T, t64, 3, torch.float64)  # (4, K, 6P)
        M = boundary_map(c.P, c.T, torch.float64)  # (6P, P+5)
        # (4K, P+3): boundary values [p0, v0, a0, r_1..r_P] -> samples (rows d*K + k); the
        # columns of v_end = a_end = 0 (the stop of Sec. IV-D) never contribute
        self._A64 = (basis @ M).reshape(4 * c.K, c.P + 5)[:, : c.P + 3].contiguous()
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
        self._warm = WarmStarts(world, c, dtype)
        self._safety = SafetyCheck(world, c.P, c.T, c.vehicle_radius, c.check_dt, c.stop_window, bound_t=t64)
        #: the estimator's bound is time-varying (a tube, ``risk_models.tube``): ``(K,)`` per plan
        self._is_tube = risk is not None and risk.tube
        self._ladder = ladder(c, self._sigma)
        self._adapt = Adapt(c.sigma_adapt, c.sigma_floor, c.sigma_ceiling) if c.sigma_adapt > 0 else None
        # the spread a plan starts from unless carried over from a PlanResult (None: sigma)
        self._sigma_start = None if c.sigma_start == 1.0 else self._sigma.expand(c.P, 3) * c.sigma_start
        # the stop-clearance rule: the bound the risk term wants at hover (0 without a risk term)
        has_risk = any(isinstance(t, RiskCost) for t in self.terms)
        stop_rule = has_risk if c.stop_clearance is None else c.stop_clearance
        self._stop_rule = None if not stop_rule else ("hover" if has_risk else "zero")
        self._hover: tuple = (_UNSET, None)  # (the estimator's state_key, its hover bound)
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
        """``(4K, P+3)`` the map from boundary values ``[p0, v0, a0, r_1..r_P]`` (per axis) to the
        samples (the planner's dtype; :class:`~torch_mppi.samples.PlanContext` holds it in float64)."""
        return self._A

    @property
    def esdf(self):
        """The world's ESDF in the planner's dtype (what the cost terms read)."""
        return self._esdf

    @property
    def risk(self) -> RiskEstimator | None:
        """The risk estimator given at construction (read-only: build a new planner for another,
        :meth:`with_risk`)."""
        return self._risk

    def with_risk(self, risk: RiskEstimator | None) -> MPPIPlanner:
        """A planner like this one (its class, world, config, extra terms, dtype) with the estimator ``risk``:
        e.g. ``planner.with_risk(risk_models.AdaptiveConformal(planner.risk))``."""
        return type(self)(self.world, self.config, risk, self._extra, self.dtype)

    @property
    def stop_bound(self) -> float | None:
        """The clearance [m] the stop must keep (``None``: no stop-clearance rule): the risk
        estimator's bound for a hovering trajectory (:meth:`hover_bound`), as it stands now. An
        estimator whose bounds change in flight exposes ``state_key`` (a value that changes
        whenever its bounds may, e.g. ``AdaptiveConformal``'s offset); the hover bound is
        computed again only then."""
        if self._stop_rule is None:
            return None
        if self._stop_rule == "zero":
            return 0.0
        key = self._risk.state_key
        if self._hover[0] is _UNSET or self._hover[0] != key:
            self._hover = (key, self.hover_bound())
        return self._hover[1]

    # ------------------------------------------------------------------ helpers
    def hover_bound(self) -> float:
        """The risk estimator's bound ``d_hat_H`` [m] for a hovering trajectory (zero velocity,
        acceleration and jerk over the horizon); 0 without a risk estimator."""
        if self._risk is None:
            return 0.0
        zeros = torch.zeros(1, self.config.K, 3, dtype=self.dtype)
        batch = TrajectoryBatch(pos=zeros, vel=zeros, acc=zeros, jerk=zeros, t=self._t, weights=self._wq)
        with torch.inference_mode():
            return float(call_estimator(self._risk, batch).reshape(-1).max())  # a tube: its largest value

    def trajectories(self, waypoints: Tensor, start: Tensor) -> TrajectoryBatch:
        """Sample the trajectories of waypoint sets ``(N, P, 3)`` from start state ``start``
        ``(3, 3)`` = rows (p0, v0, a0), with the distance the cost terms read
        (``PlannerConfig.clearance``): a :class:`TrajectoryBatch` of views of the planner's
        time-major samples (:meth:`samples`)."""
        return self.samples(waypoints, start).batch

    def samples(self, waypoints: Tensor, start: Tensor) -> Samples:
        """The planner's time-major :class:`~torch_mppi.samples.Samples` of waypoint sets
        ``(N, P, 3)`` from ``start (3, 3)``, with the distance the cost terms read
        (``PlannerConfig.clearance``: the interval bound by default, :mod:`torch_mppi.clearance`)."""
        need = None
        if self._clearance.takes_need:  # refined below what the terms read, as in a plan's cost
            need = distance_need(self.terms, self.context(start))
        return build_samples(self._A, self._clearance, start, waypoints, self._t, self._wq, need=need)

    def context(self, start: Tensor | None, goal: Tensor | None = None, inputs=None) -> PlanContext:
        """The :class:`~torch_mppi.samples.PlanContext` of a plan from ``start (3, 3)`` (rows p0,
        v0, a0) toward ``goal (3,)`` with the risk estimator's plan-time ``inputs``
        (``risk_models.PlanInputs`` or ``None``): what every cost term is handed (:meth:`plan_cost`)."""
        goal = None if goal is None else torch.as_tensor(goal, dtype=self.dtype)
        return PlanContext(A=self._A64, t=self._t, weights=self._wq, start=start, goal=goal, inputs=inputs)

    def _bound_of(self, start: Tensor, inputs):
        """``R (P, 3) -> d_hat`` [m] of a candidate from ``start`` with the plan's inputs (the
        bound-clearance rule), as :meth:`bound` computes it for the returned plan: a float, or a
        tube's ``(K,)`` float64 values at the sample times."""

        def bound_of(R: Tensor):
            d = self._d_hat(R.to(self.dtype).unsqueeze(0), start, inputs)
            return d.double() if self._is_tube else float(d[0])

        return bound_of

    def _d_hat(self, waypoints: Tensor, start: Tensor, inputs) -> Tensor:
        """The estimator's bound of one waypoint set ``(1, P, 3)`` from ``start``, flattened: ``(1,)``,
        or a tube's ``(K,)`` values at the sample times. Its samples carry the ESDF at the sample
        times (a bound reads the trajectory, not the clearance bound)."""
        batch = build_samples(self._A, self._esdf, start, waypoints, self._t, self._wq).batch
        return call_estimator(self._risk, batch, inputs).reshape(-1)

    def bound(self, result: PlanResult) -> float | None:
        """``d_hat`` [m] the planner's risk estimator gives the plan ``result`` (its full-horizon
        trajectory, with the plan-time inputs it was made with): for a tube, its largest value
        (:meth:`tube` gives all of them); ``None`` without an estimator."""
        if self._risk is None:
            return None
        start = torch.stack([result.p0, result.v0, result.a0])
        with torch.inference_mode():
            return float(self._d_hat(result.waypoints.unsqueeze(0), start, result.inputs).max())

    def tube(self, result: PlanResult) -> tuple | None:
        """A tube estimator's bound of the plan ``result`` as ``(t, d_hat)``: numpy ``(K,)`` sample
        times [s after the plan's start] and values [m]; ``None`` for a constant bound or without
        an estimator."""
        if self._risk is None or not self._is_tube:
            return None
        start = torch.stack([result.p0, result.v0, result.a0])
        with torch.inference_mode():
            d = self._d_hat(result.waypoints.unsqueeze(0), start, result.inputs)
        return self._t.double().numpy().copy(), d.double().numpy()

    def plan_cost(self, context: PlanContext) -> PlanCost:
        """The cost function of one plan, ``waypoints (N, P, 3) -> S (N,)``: every term prepared
        for ``context`` once (a risk estimator folds its start-dependent work here)."""
        return self.cost_model.bind(context, self._A, self._clearance)

    def total_cost(self, batch: Samples | TrajectoryBatch, goal, out: Tensor | None = None) -> Tensor:
        """Total cost ``S (N,)`` of a batch toward ``goal (3,)`` (or a :class:`PlanContext`).

        On :class:`~torch_mppi.samples.Samples` (:meth:`samples`) the terms are prepared for the
        samples' start; a :class:`TrajectoryBatch` is evaluated as trajectories with no common
        start (a risk estimator is then called on the batch). For many evaluations of one plan,
        build its cost once (:meth:`plan_cost`)."""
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
        """The geodesic cost-to-go of ``goal (3,)`` in the planner's dtype (the world's cache),
        with the planner's grid options; ValueError naming the goal if it lies in an inflated
        obstacle."""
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
            warm_start: initial waypoints ``R_0 (P, 3)`` (e.g. along the next lap goals, or
                ``previous.shifted(dt)``), a previous :class:`PlanResult` (its waypoints), or
                ``None`` (evenly spaced on the straight line to the goal). With
                ``warm_start_candidates`` it is one candidate among several.
            seed: seed of the sampling noise (a fresh ``torch.Generator``); or pass ``generator``.
                With neither, seed 0 is used: ``plan`` is deterministic.
            inputs: what the risk estimator is told at plan time (``risk_models.PlanInputs``:
                the estimated tracking error at takeover and the window length); ``None``: the
                estimator's defaults (no error). Read only by estimators trained with them.
            budget_ms: the anytime CPU-time budget [ms] (issue #22; ``None``: none): the MPPI
                iterations stop once the thread's CPU time since the call began
                (``time.thread_time()``: other processes' load barely moves it) plus one more
                iteration would exceed it; the best plan found so far goes to the exact check,
                which, the result's assembly and any recovery stage come on top of the budget.
                **The stop point then depends on timing**: for reproducible runs give an
                iteration cap (``max_iters``) instead; ``PlanResult.iterations`` and
                ``stop_reason`` say where and why it stopped.
            tol: the convergence tolerance (``PlannerConfig.tol``; ``None``: the config's): stop
                once the best cost improved by less than ``tol`` (relative) over
                ``converge_window`` iterations with a stable effective sample size; ``0`` never
                stops on convergence (switches a config's ``tol`` off for this call).
            max_iters: the iteration cap (``None``: ``n_iter``).

            With none of the three and a config without anytime options
            (:attr:`PlannerConfig.anytime_loop`) the paper's loop runs, unchanged. Otherwise the
            anytime loop (:func:`torch_mppi.mppi.anytime_mppi`) draws the noise iteration by
            iteration: deterministic given the seed and the number of iterations run (a budget
            run that stopped after ``k`` iterations equals ``max_iters=k``).
            keep_samples: also return the last MPPI iteration's sampled waypoints and costs
                (:attr:`PlanResult.samples`, for a live view); off by default: nothing is kept.

        Raises:
            ValueError: bad input, or (geodesic metric, candidates or recovery on) a goal that
                lies inside an inflated obstacle or cannot be reached from ``p0``.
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
        bound_of = self._bound_of(start, inputs) if self._bound_rule else None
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
        result = self._result(chosen, cost, run, winner, stage, tried, t_start, evaluations, keep_samples)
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

    def _result(
        self, chosen, cost: PlanCost, run, winner: str, stage, tried, t_start: float, evaluations: int, keep: bool
    ) -> PlanResult:
        """The :class:`PlanResult` of the chosen candidate (its cost breakdown from the plan's cost,
        on first read; the last iteration's samples only with ``keep``: ``plan(keep_samples=)``)."""
        cost.release()  # the hot path's buffers go; the breakdown below builds its own samples
        wp = chosen.waypoints.unsqueeze(0)
        p0, v0, a0 = cost.context.start
        return PlanResult(
            waypoints=chosen.waypoints,
            coefficients=chosen.coefficients,
            T=self.config.T,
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

    def exact_check(self, coefficients: Tensor) -> tuple[float, bool]:
        """Exact safety check of one trajectory ``(P, 6, 3)`` over its whole horizon.

        The trajectory is sampled every ``check_dt`` (float64) and the vehicle's collision
        sphere is swept along each chord as a capsule. A sample whose sphere already overlaps an
        obstacle (analytic signed distance below zero) decides the verdict at once. Otherwise a
        chord of length ``L`` between clearances ``d_a, d_b`` keeps at least
        ``(d_a + d_b - L) / 2`` everywhere (the distance field is 1-Lipschitz): chords whose
        bound clears the inflation below cannot touch anything, and the rest go to python-fcl.
        The chord deviates from the spline by at most ``a_max dt^2 / 8`` (0.03 mm at 27 m/s^2,
        dt = 0.01 s); the swept sphere is inflated by that bound (``a_max`` the largest sampled
        acceleration plus the jerk bound over one step), so the verdict is conservative for
        any ``check_dt <= MAX_CHECK_DT``.

        Returns:
            ``(min_clearance, collision_free)``: the exact clearance [m] of the sphere at the
            sample points (analytic signed distance) and the swept-capsule verdict.
        """
        return self._safety.exact(coefficients)[1:]

    def __repr__(self) -> str:
        return f"MPPIPlanner({self.world!r}, terms={[t.name for t in self.terms]})"
