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
end no farther from the goal than it started.  If the final mean fails, the lowest-cost sample
seen over all iterations is tried; if both fail, the result is flagged ``feasible=False`` and
holds the safer of the two (larger exact clearance) -- never NaN.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor

from .costs import CostTerm, FlatnessConstraints, GoalCost, ObstacleCost, ProgressCost, RiskCost, RiskEstimator
from .trajectory import (GRAVITY, TrajectoryBatch, boundary_map, evaluate, min_jerk_coefficients, sample_basis,
                         trapezoid_weights)
from . import validate
from .world import World

__all__ = ["PlannerConfig", "PlanResult", "MPPIPlanner", "StartStateError"]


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
        v_max [m/s], thrust_max [m/s^2, mass-normalised], tilt_max [rad], body_rate_max [rad/s]:
            flatness limits for a Crazyflie 2 (thrust-to-weight 2.25 -> 22 m/s^2 at full thrust;
            we leave the controller 20 % authority).
        vehicle_radius: the collision sphere [m] (Crazyflie 2 with props: 0.06 m).
        obstacle_margin: extra inflation [m] of obstacles in the obstacle term (the ``inflate``
            baseline sets it to the tracking-error bound at top speed).
        check_dt: time step [s] of the exact python-fcl check of the returned plan.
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

    def __post_init__(self):
        name = lambda f: f"PlannerConfig.{f}"  # noqa: E731
        for f, lo in (("P", 1), ("N", 2), ("n_iter", 1), ("K", 2)):
            object.__setattr__(self, f, validate.integer(getattr(self, f), name(f), min=lo))
        for f in ("T", "temperature", "v_max", "thrust_max", "tilt_max", "body_rate_max", "check_dt"):
            object.__setattr__(self, f, validate.number(getattr(self, f), name(f), positive=True))
        for f in ("w_goal", "w_progress", "w_obstacle", "w_risk", "w_constraint", "vehicle_radius",
                  "obstacle_margin"):
            object.__setattr__(self, f, validate.number(getattr(self, f), name(f), nonneg=True))
        sigma = validate.vec3(self.sigma, name("sigma"), nonneg=True)
        if not any(sigma):
            validate.fail(name("sigma"), "3 standard deviations >= 0, not all zero", self.sigma)
        object.__setattr__(self, "sigma", sigma)

    @classmethod
    def paper(cls, **overrides) -> "PlannerConfig":
        """The paper's setting: P=2, T=2.5 s, N=50, n_iter=200, Sigma=diag(0.15, 0.15, 0) m."""
        return cls(**{**dict(P=2, T=2.5, N=50, n_iter=200, sigma=(0.15, 0.15, 0.0)), **overrides})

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

    @property
    def horizon(self) -> float:
        return self.coefficients.shape[0] * self.T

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
        t = torch.clamp(float(dt) + self.T * torch.arange(1, P + 1, dtype=self.coefficients.dtype),
                        max=self.horizon)
        return self.sample(t, derivatives=0)[0]


def _vec3(x, name: str, dtype) -> Tensor:
    return torch.as_tensor(validate.array(x, name, (3,)), dtype=dtype)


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

    @property
    def feasible(self) -> bool:
        return self.collision_free and self.progress_ok


class MPPIPlanner:
    """Waypoint-space MPPI planner (paper Sec. IV-C).

    Args:
        world: obstacles and flight volume. Its ESDF is built here (once).
        config: :class:`PlannerConfig` (weights, limits, sampling).
        risk: a :class:`~torch_mppi.costs.RiskEstimator` (e.g. ``ConstantRisk(0.03)`` or a
            checkpoint from ``risk_models.load``); ``None`` or ``w_risk = 0`` disables the risk
            term (the paper's risk-agnostic baseline).
        extra_terms: further :class:`~torch_mppi.costs.CostTerm` objects added to the cost.
        dtype: planner dtype (float32 by default).
    """

    def __init__(self, world: World, config: PlannerConfig | None = None, risk: RiskEstimator | None = None,
                 extra_terms: Sequence[CostTerm] = (), dtype=torch.float32):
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
        A = (basis @ M).reshape(4 * c.K, c.P + 5)  # (4K, P+5): boundary values -> samples
        # transposed maps for the component-major layout X (N, 3, 4K) = R^T (N, 3, P) @ A_wp^T
        self._A_start_T = A[:, :3].T.to(dtype).contiguous()  # (3, 4K): p0, v0, a0 rows
        self._A_wp_T = A[:, 3:3 + c.P].T.to(dtype).contiguous()  # (P, 4K): waypoints
        # (v_end = a_end = 0, the stop of Sec. IV-D, so their columns never contribute)
        self._t = self._t.to(dtype)
        self._wq = trapezoid_weights(self._t)
        self._gravity = torch.zeros(3, 4 * c.K, dtype=dtype)
        self._gravity[2, 2 * c.K:3 * c.K] = GRAVITY
        self._sigma = torch.tensor(c.sigma, dtype=dtype)
        r = c.vehicle_radius
        terms: list[CostTerm] = [
            GoalCost(c.w_goal),
            ProgressCost(c.w_progress),
            FlatnessConstraints(c.w_constraint, c.v_max, c.thrust_max, c.tilt_max, c.body_rate_max),
            ObstacleCost(c.w_obstacle, r, c.obstacle_margin),
        ]
        if risk is not None and c.w_risk > 0:
            terms.append(RiskCost(c.w_risk, risk, r))
        for i, t in enumerate(extra_terms):
            if not isinstance(t, CostTerm):
                raise TypeError(f"extra_terms[{i}] must be a torch_mppi.costs.CostTerm, got {type(t).__name__}")
            terms.append(t)
        # zero-weight terms are dropped at construction: no work for them in the loop
        self.terms: tuple[CostTerm, ...] = tuple(t for t in terms if t.weight > 0)
        if not self.terms:
            raise ValueError("the planner needs at least one cost term with a positive weight")
        # terms sharing an integrand (equal key) are computed once; all integrals then come out
        # of one product: S = stack(integrands) (N, n*K) @ W (n*K,)
        groups: dict = {}
        for t in self.terms:
            w = t.weight * t.quadrature(self._wq)
            groups[t.key] = (groups[t.key][0], groups[t.key][1] + w) if t.key in groups else (t, w)
        self._integrands = tuple(t.integrand for t, _ in groups.values())
        self._W = torch.stack([w for _, w in groups.values()]).reshape(-1).contiguous()

    # ------------------------------------------------------------------ helpers
    def trajectories(self, waypoints: Tensor, start: Tensor) -> TrajectoryBatch:
        """Sample the trajectories of waypoint sets ``(N, P, 3)`` from start state ``start``
        ``(3, 3)`` = rows (p0, v0, a0): one matrix product, plus the ESDF distance."""
        return self._batch(self._start_term(start), waypoints)

    def _start_term(self, start: Tensor) -> Tensor:
        """Contribution ``(1, 3, 4K)`` of the start state, fixed during a plan() call."""
        return (start.T @ self._A_start_T).unsqueeze(0)

    def _batch(self, X0: Tensor, waypoints: Tensor) -> TrajectoryBatch:
        X = torch.baddbmm(X0, waypoints.transpose(1, 2), self._A_wp_T.expand(waypoints.shape[0], -1, -1))
        K = self.config.K
        return TrajectoryBatch.from_stacked(X, self._t, self._wq, self._gravity,
                                            distance=self._esdf.component_major(X[:, :, :K]))

    def total_cost(self, batch: TrajectoryBatch, goal: Tensor, out: Tensor | None = None) -> Tensor:
        """Total cost ``S (N,)`` of a batch: the MPPI hot path (each distinct integrand once,
        then one matrix-vector product for all the integrals)."""
        I = torch.stack([f(batch, goal) for f in self._integrands], dim=1)  # (N, n, K)
        return torch.mv(I.view(I.shape[0], -1), self._W, out=out)

    def cost_breakdown(self, batch: TrajectoryBatch, goal: Tensor) -> dict[str, Tensor]:
        """Per-term costs ``name -> (N,)`` of a batch (terms with equal names are summed)."""
        out: dict[str, Tensor] = {}
        for term in self.terms:
            cost = term(batch, goal)
            out[term.name] = out[term.name] + cost if term.name in out else cost
        return out

    def _validate(self, p0, v0, a0, goal, warm_start):
        dt = self.dtype
        p0, v0, a0, goal = (_vec3(x, n, dt) for x, n in ((p0, "p0"), (v0, "v0"), (a0, "a0"), (goal, "goal")))
        if float(self.world.signed_distance(p0.double())) < 0:
            raise StartStateError(f"p0 {p0.tolist()} lies inside an obstacle or outside the flight volume")
        lo, hi = self.world.bounds
        if any(g < l or g > h for g, l, h in zip(goal.tolist(), lo, hi)):
            raise ValueError(f"goal {goal.tolist()} lies outside the flight volume {self.world.bounds}")
        P = self.config.P
        if warm_start is None:
            frac = torch.arange(1, P + 1, dtype=dt).unsqueeze(-1) / P
            R0 = p0 + frac * (goal - p0)
        else:
            if isinstance(warm_start, PlanResult):
                warm_start = warm_start.waypoints
            try:
                R0 = torch.as_tensor(warm_start, dtype=dt).detach().cpu().clone()
            except (TypeError, ValueError, RuntimeError):
                raise TypeError(f"warm_start must be a (P, 3) tensor, a PlanResult or None, got {warm_start!r}") from None
            if R0.shape != (P, 3):
                raise ValueError(f"warm_start must have shape (P, 3) = ({P}, 3), got {tuple(R0.shape)}")
            if not bool(torch.isfinite(R0).all()):
                raise ValueError("warm_start must be finite")
        return p0, v0, a0, goal, R0

    # ------------------------------------------------------------------ main entry
    @torch.inference_mode()
    def plan(self, p0, v0, a0, goal, warm_start=None, seed: int | None = None,
             generator: torch.Generator | None = None) -> PlanResult:
        """Plan from state (p0, v0, a0) toward ``goal`` (all ``(3,)``).

        Args:
            warm_start: initial waypoints ``R_0 (P, 3)`` (e.g. along the next lap goals, or
                ``previous.shifted(dt)``), a previous :class:`PlanResult` (its waypoints), or
                ``None`` (evenly spaced on the straight line to the goal).
            seed: seed of the sampling noise (a fresh ``torch.Generator``); or pass ``generator``.
                With neither, seed 0 is used: ``plan`` is deterministic.
        """
        t_start = time.perf_counter()
        c = self.config
        p0, v0, a0, goal, R = self._validate(p0, v0, a0, goal, warm_start)
        if generator is None:
            generator = torch.Generator().manual_seed(0 if seed is None else int(seed))
        start = torch.stack([p0, v0, a0])  # (3, 3)
        X0 = self._start_term(start)  # (1, 3, 4K)
        # all the noise of this call at once; sample 0 of every iteration is the current mean
        eps = torch.randn(c.n_iter, c.N, c.P, 3, generator=generator, dtype=self.dtype).mul_(self._sigma)
        eps[:, 0] = 0.0
        samples = torch.empty_like(eps)  # every sample evaluated, kept for the fallback
        S = torch.empty(c.n_iter, c.N, dtype=self.dtype)
        inv_lam = -1.0 / c.temperature
        total_cost, make_batch, NP3 = self.total_cost, self._batch, c.P * 3
        for k in range(c.n_iter):
            torch.add(R, eps[k], out=samples[k])
            total_cost(make_batch(X0, samples[k]), goal, out=S[k])  # all N trajectories at once
            w = torch.softmax(S[k] * inv_lam, dim=0)  # exp(-(S - min S)/lambda), normalised
            R = R + (w @ eps[k].view(c.N, NP3)).view(c.P, 3)
        hist = S[:, 0].clone()  # cost of the mean R_k at every iteration
        ess = float(1.0 / (w * w).sum())
        best = int(S.argmin())
        candidates = [("mean", R), ("best_sample", samples.view(-1, c.P, 3)[best])]
        return self._finish(candidates, start, goal, hist, ess, t_start)

    def _check(self, source: str, R: Tensor, start: Tensor, goal: Tensor) -> "_Checked":
        """Problem 1 for one candidate: exact collision check and the progress rule."""
        p0, v0, a0 = start
        coeffs = min_jerk_coefficients(p0, v0, a0, R, self.config.T)
        clearance, collision_free = self.exact_check(coeffs)
        progress_ok = float((R[-1] - goal).norm()) <= float((p0 - goal).norm()) + 1e-6
        return _Checked(source, R, coeffs, clearance, collision_free, progress_ok)

    def _finish(self, candidates, start, goal, hist, ess, t_start) -> PlanResult:
        """The first candidate that passes :meth:`_check`, else the one with the largest clearance."""
        checked: list[_Checked] = []
        for source, R in candidates:
            checked.append(self._check(source, R, start, goal))
            if checked[-1].feasible:
                break
        chosen = checked[-1] if checked[-1].feasible else max(checked, key=lambda x: x.clearance)
        batch = self.trajectories(chosen.waypoints.unsqueeze(0), start)
        terms = {k: float(v[0]) for k, v in self.cost_breakdown(batch, goal).items()}
        p0, v0, a0 = start
        return PlanResult(
            waypoints=chosen.waypoints, coefficients=chosen.coefficients, T=self.config.T, feasible=chosen.feasible,
            collision_free=chosen.collision_free, progress_ok=chosen.progress_ok, cost=float(sum(terms.values())),
            cost_terms=terms, cost_history=hist, ess=ess, iterations=self.config.n_iter,
            wall_time_s=time.perf_counter() - t_start, min_clearance=chosen.clearance, source=chosen.source,
            p0=p0, v0=v0, a0=a0, goal=goal)

    def exact_check(self, coefficients: Tensor) -> tuple[float, bool]:
        """Exact safety check of one trajectory ``(P, 6, 3)`` over its whole horizon.

        The trajectory is sampled every ``check_dt`` (float64) and the vehicle's collision
        sphere is swept along each chord as a capsule. Chords whose end points are farther from
        everything than half their length plus the radius cannot touch anything (the distance
        field is 1-Lipschitz); the rest go to python-fcl. The chord deviates from the spline by
        at most ``a_max dt^2 / 8`` (0.02 mm at 17.5 m/s^2, dt = 0.01 s).

        Returns:
            ``(min_clearance, collision_free)``: the exact clearance [m] of the sphere at the
            sample points (analytic signed distance) and the swept-capsule verdict.
        """
        c = self.config
        n = max(2, int(math.ceil(c.horizon / c.check_dt)) + 1)
        t = torch.linspace(0.0, c.horizon, n, dtype=torch.float64)
        pos = evaluate(coefficients.double(), c.T, t, derivatives=0)[0]
        d = self.world.signed_distance(pos, radius=c.vehicle_radius)
        clearance = float(d.min())
        half = (pos[1:] - pos[:-1]).norm(dim=-1) / 2
        suspect = torch.minimum(d[1:], d[:-1]) <= half + 1e-9
        if not bool(suspect.any()):
            return clearance, True
        idx = torch.nonzero(suspect).flatten().numpy()
        p = pos.numpy()
        hits = self.world.collides_segments(p[idx], p[idx + 1], c.vehicle_radius)
        return clearance, not bool(hits.any())

    def __repr__(self) -> str:
        return f"MPPIPlanner({self.world!r}, terms={[t.name for t in self.terms]})"
