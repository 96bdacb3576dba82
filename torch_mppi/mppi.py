"""The MPPI iteration over waypoints (paper Eq. 15-17).

Each iteration perturbs the current waypoints ``R_k (P, 3)`` with ``N`` Gaussian samples
``eps_i ~ N(0, diag(sigma)^2)``, evaluates all ``N`` trajectories as one batch and updates
``R_{k+1} = R_k + sum_i w_i eps_i`` with ``w_i ∝ exp(-(S_i - min S) / lambda)`` (a softmax,
numerically stable). Sample 0 always has zero noise, so the cost of the current mean is part of
every batch (``PlanResult.cost_history``).

:func:`mppi` runs a fixed number of iterations with all the noise drawn at once (the paper's
loop, kept bit for bit). :func:`anytime_mppi` (issue #22) draws the noise iteration by iteration
and stops on an iteration cap, a CPU-time budget or convergence (:class:`Stop`); it can also adapt
the sampling spread across iterations (:class:`Adapt`) and carry the best samples of one iteration
into the next one's weighted update (``elites``). Its first ``k`` iterations do not depend on when
it stops, so a run that stopped on its budget after ``k`` iterations returns exactly what
``max_iters = k`` returns.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["Adapt", "MPPIRun", "Stop", "anytime_mppi", "mppi"]


@dataclass(frozen=True)
class MPPIRun:
    """What :func:`mppi` returns.

    Attributes:
        mean: ``(P, 3)`` the final mean ``R_{n_iter}``.
        best: ``(P, 3)`` the lowest-cost sample seen over all iterations (the fallback).
        history: ``(n_iter,)`` cost of the mean at every iteration.
        ess: effective sample size ``1 / sum w_i^2`` of the last iteration.
        last_samples: ``(N, P, 3)`` the waypoint sets of the last iteration and ``last_costs``
            ``(N,)`` their costs (copies), only with ``keep_last=True``; else ``None``.
        iterations: iterations run; ``evaluations``: trajectories evaluated (``N`` per iteration).
        stop_reason: ``"max_iters"`` (the iteration cap), ``"budget"`` (the CPU-time budget) or
            ``"converged"`` (:class:`Stop`).
        sigma: ``(P, 3)`` the final sampling standard deviation [m] per waypoint and axis.
        best_cost: the cost of ``best``.
    """

    mean: Tensor
    best: Tensor
    history: Tensor
    ess: float
    last_samples: Tensor | None = None
    last_costs: Tensor | None = None
    iterations: int = 0
    evaluations: int = 0
    stop_reason: str = "max_iters"
    sigma: Tensor | None = None
    best_cost: float = float("nan")


def mppi(
    cost,
    R: Tensor,
    generator: torch.Generator,
    n_iter: int,
    N: int,
    sigma: Tensor,
    temperature: float,
    keep_last: bool = False,
    deadline: float | None = None,
) -> MPPIRun:
    """``n_iter`` MPPI iterations of ``N`` samples from ``R (P, 3)`` under ``cost`` (waypoint
    sets ``(N, P, 3)`` -> ``(N,)``, e.g. a :class:`~torch_mppi.cost_model.PlanCost`).
    ``keep_last``: also return the last iteration's samples and costs (for a viewer; one copy of
    ``N x P x 3`` numbers after the loop, nothing inside it). ``deadline``: a thread CPU time
    (``time.thread_time()``) after which no further iteration starts once one more iteration (as
    long as the last) would pass it; at least one runs. The noise is drawn for ``n_iter``
    iterations up front: a run that stopped after ``k`` ran the first ``k`` iterations of that
    draw (deterministic given the seed and ``k``; not the same as a run with ``n_iter=k``, whose
    draw has another shape)."""
    P = R.shape[0]
    # all the noise of this call at once; sample 0 of every iteration is the current mean
    eps = torch.randn(n_iter, N, P, 3, generator=generator, dtype=R.dtype).mul_(sigma)
    eps[:, 0] = 0.0
    samples = torch.empty_like(eps)  # every sample evaluated, kept for the fallback
    S = torch.empty(n_iter, N, dtype=R.dtype)
    inv_lam = -1.0 / temperature
    NP3 = P * 3
    done = n_iter
    if deadline is None:
        for k in range(n_iter):
            torch.add(R, eps[k], out=samples[k])
            cost(samples[k], out=S[k])  # all N trajectories at once
            w = torch.softmax(S[k] * inv_lam, dim=0)  # exp(-(S - min S)/lambda), normalised
            R = R + (w @ eps[k].view(N, NP3)).view(P, 3)
    else:  # the same loop with the clock read between iterations
        t = time.thread_time()
        for k in range(n_iter):
            torch.add(R, eps[k], out=samples[k])
            cost(samples[k], out=S[k])
            w = torch.softmax(S[k] * inv_lam, dim=0)
            R = R + (w @ eps[k].view(N, NP3)).view(P, 3)
            now = time.thread_time()
            if now + (now - t) > deadline and k + 1 < n_iter:
                done = k + 1
                break
            t = now
        samples, S = samples[:done], S[:done]
    best = int(S.argmin())
    return MPPIRun(
        R,
        samples.view(-1, P, 3)[best],
        S[:, 0].clone(),
        float(1.0 / (w * w).sum()),
        last_samples=samples[-1].clone() if keep_last else None,
        last_costs=S[-1].clone() if keep_last else None,
        iterations=done,
        evaluations=done * N,
        sigma=sigma.expand(P, 3).clone(),
        best_cost=float(S.view(-1)[best]),
    )


@dataclass(frozen=True)
class Stop:
    """When :func:`anytime_mppi` stops: after ``max_iters`` iterations; once the thread's CPU
    time since ``t0`` (``time.thread_time()``) plus one more iteration (the mean so far) would
    exceed ``budget_s`` [s] (``None``: no budget); or, with ``tol`` (``None``: off), once the best
    cost found improved by less than ``tol`` (relative) over the last ``window`` iterations and
    the effective sample size of those iterations stayed within a factor ``ess_ratio`` (max/min).
    At least one iteration always runs."""

    max_iters: int
    budget_s: float | None = None
    t0: float = 0.0
    tol: float | None = None
    window: int = 5
    ess_ratio: float = 2.0


@dataclass(frozen=True)
class Adapt:
    """The adaptive sampling spread (MPPI's own weighted covariance update, diagonal per waypoint
    and axis): after every iteration ``var <- (1 - rate) var + rate sum_i w_i eps_i^2``, clamped to
    ``[(floor sigma0)^2, (ceiling sigma0)^2]`` (``sigma0`` the configured sigma: a zero axis stays
    unperturbed)."""

    rate: float
    floor: float = 0.2
    ceiling: float = 2.0


def _initial_spread(
    sig0: Tensor, adapt: Adapt | None, sigma_start: Tensor | None
) -> tuple[Tensor, Tensor | None, Tensor | None, Tensor | None]:
    """The first iteration's sampling spread of :func:`anytime_mppi` from the configured ``sig0
    (P, 3)``: ``(sig, var, lo, hi)``, the standard deviation, its square and the variance bounds
    of ``adapt`` (``sigma_start`` clamped to them); without ``adapt``, ``sig0`` and ``None``."""
    if adapt is None:
        return sig0, None, None, None
    lo, hi = (sig0 * adapt.floor).square(), (sig0 * adapt.ceiling).square()
    var = sig0.square() if sigma_start is None else torch.maximum(torch.minimum(sigma_start.square(), hi), lo)
    return var.sqrt(), var, lo, hi


def _adapted_spread(var: Tensor, w: Tensor, Ek: Tensor, adapt: Adapt, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
    """``(var, sig)`` after one iteration (:class:`Adapt`): the weighted second moment of the
    noise ``Ek (M, 3P)`` about the sampling mean, smoothed, within ``[lo, hi]``."""
    var = torch.lerp(var, (w @ (Ek * Ek)).view(var.shape), adapt.rate)
    var = torch.maximum(torch.minimum(var, hi), lo)
    return var, var.sqrt()


def _carry_elites(Sk: Tensor, Ek: Tensor, R: Tensor, keep: Tensor, S_keep: Tensor, n_keep: int) -> int:
    """Write the ``n_keep`` lowest-cost samples of this iteration (costs ``Sk``, noise ``Ek``
    about ``R``) into ``keep`` as absolute waypoints and their costs into ``S_keep``; returns
    ``n_keep``."""
    top = torch.topk(Sk, n_keep, largest=False).indices
    keep[:n_keep] = torch.index_select(Ek, 0, top).view(n_keep, *R.shape) + R
    S_keep[:n_keep] = Sk[top]
    return n_keep


def _early_stop(stop: Stop, k: int, best_hist: list, ess_hist: list, t_loop: float) -> str | None:
    """``"converged"`` or ``"budget"`` when :func:`anytime_mppi` stops after its iteration ``k``
    before the iteration cap (:class:`Stop`), else ``None``; ``t_loop``: the loop's start."""
    if stop.tol is not None and k > stop.window:
        best_cost = best_hist[-1]
        old, e = best_hist[-1 - stop.window], ess_hist[-stop.window :]
        if old - best_cost < stop.tol * max(abs(best_cost), 1e-12) and max(e) <= stop.ess_ratio * min(e):
            return "converged"
    if stop.budget_s is not None and k < stop.max_iters:
        now = time.thread_time()
        if (now - stop.t0) + (now - t_loop) / k > stop.budget_s:
            return "budget"
    return None


def anytime_mppi(
    cost,
    R: Tensor,
    generator: torch.Generator,
    N: int,
    sigma: Tensor,
    temperature: float,
    stop: Stop,
    adapt: Adapt | None = None,
    elites: int = 0,
    sigma_start: Tensor | None = None,
    keep_last: bool = False,
) -> MPPIRun:
    """MPPI from ``R (P, 3)`` under ``cost`` until ``stop`` (module doc).

    Args:
        sigma: ``(3,)`` the configured standard deviation [m] per axis (the reference of
            ``adapt``'s bounds); ``sigma_start``: ``(P, 3)`` the spread to start from (e.g. the
            previous plan's final one), clamped to ``adapt``'s bounds; ignored without ``adapt``.
        elites: the lowest-cost samples of each iteration that join the next iteration's weighted
            update (and spread update) next to its ``N`` new samples, with their known costs (the
            cost of a waypoint set does not change within a plan): they cost no evaluation.
        keep_last: as for :func:`mppi`: the last iteration's ``N`` new samples and their costs.
    """
    P, dtype = R.shape[0], R.dtype
    sig, var, lo, hi = _initial_spread(sigma.to(dtype).expand(P, 3).clone(), adapt, sigma_start)
    inv_lam = -1.0 / temperature
    NP3, M = P * 3, N + elites
    eps = torch.empty(M, P, 3, dtype=dtype)  # rows N.. hold the carried elites (relative to R)
    pts = torch.empty(N, P, 3, dtype=dtype)
    S = torch.empty(M, dtype=dtype)
    keep = torch.empty(elites, P, 3, dtype=dtype)  # the elites' absolute waypoints
    n_keep = 0
    history, ess_hist, best_hist = [], [], []
    best_cost, best = float("inf"), R
    reason = "max_iters"
    t_loop = time.thread_time()
    k = 0
    while k < stop.max_iters:
        new = eps[:N]
        torch.randn(N, P, 3, generator=generator, dtype=dtype, out=new).mul_(sig)
        new[0] = 0.0
        torch.add(R, new, out=pts)
        cost(pts, out=S[:N])
        m = N + n_keep
        if n_keep:
            torch.sub(keep[:n_keep], R, out=eps[N:m])
        Sk, Ek = S[:m], eps[:m].view(m, NP3)
        w = torch.softmax(Sk * inv_lam, dim=0)
        dR = (w @ Ek).view(P, 3)
        if adapt is not None:
            var, sig = _adapted_spread(var, w, Ek, adapt, lo, hi)
        i = int(S[:N].argmin())
        c_i = float(S[i])
        if c_i < best_cost:
            best_cost, best = c_i, pts[i].clone()
        if elites:
            n_keep = _carry_elites(Sk, Ek, R, keep, S[N:], min(elites, m))
        R = R + dR
        k += 1
        history.append(float(S[0]))
        ess_hist.append(float(1.0 / (w * w).sum()))
        best_hist.append(best_cost)
        early = _early_stop(stop, k, best_hist, ess_hist, t_loop)
        if early is not None:
            reason = early
            break
    return MPPIRun(
        R,
        best,
        torch.tensor(history, dtype=dtype),
        ess_hist[-1],
        iterations=k,
        evaluations=k * N,
        stop_reason=reason,
        sigma=sig.clone(),
        best_cost=best_cost,
        last_samples=pts.clone() if keep_last else None,
        last_costs=S[:N].clone() if keep_last else None,
    )
