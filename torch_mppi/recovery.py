"""The recovery ladder (``PlannerConfig.recovery``): an infeasible plan escalates through a
bounded series of re-runs, each ``recovery_iters`` MPPI iterations from the best warm start.

1. ``"sigma"``: sigma x ``recovery_sigma_scale``;
2. ``"samples"``: also N x ``recovery_samples_scale``;
3. ``"lookahead"``: the same, started from the best of the short route candidates
   (``recovery_lookaheads``).

``PlanResult.recovery`` names the stage that produced the returned plan (``None``: the base run);
a plan still infeasible after the last stage is a stall for the caller.

With a CPU-time budget (``PlannerConfig.recovery_budget_ms``, issue #27) the ladder is bounded by
time as well: no stage starts once the plan's thread CPU time has passed the budget, and a
running stage ends its iterations early at it (:func:`torch_mppi.mppi.mppi`'s ``deadline``);
where the clock stops it then depends on timing, so reproducible runs leave it off.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

from torch import Tensor

from .mppi import mppi
from .safety import Checked
from .warm_start import pick

__all__ = ["Stage", "ladder", "recover"]


@dataclass(frozen=True)
class Stage:
    """One rung of the ladder: MPPI with ``N`` samples of noise ``sigma (3,)`` for ``n_iter``
    iterations, from the best warm start or (``short_route``) the best short route candidate."""

    name: str
    sigma: Tensor
    N: int
    n_iter: int
    short_route: bool = False


def ladder(settings, N: int, sigma: Tensor) -> tuple[Stage, ...]:
    """The stages of ``settings`` (its section, :class:`~torch_mppi.config.RecoveryConfig`) from
    the base run's ``N`` samples and noise ``sigma``; empty without recovery."""
    c = settings
    if not c.recovery:
        return ()
    up, n_up, it = sigma * c.recovery_sigma_scale, N * c.recovery_samples_scale, c.recovery_iters
    return (Stage("sigma", up, N, it), Stage("samples", up, n_up, it), Stage("lookahead", up, n_up, it, True))


def recover(
    stages: tuple[Stage, ...],
    cost,
    start_from: tuple[str, Tensor],
    short_candidates: Callable[[], list[tuple[str, Tensor]]],
    check: Callable[[list[tuple[str, Tensor]]], list[Checked]],
    generator,
    temperature: float,
    deadline: float | None = None,
) -> tuple[str | None, tuple[str, ...], list[Checked], int]:
    """Run ``stages`` until one gives a feasible plan.

    Args:
        cost: the plan's cost (:class:`~torch_mppi.cost_model.PlanCost`).
        start_from: the warm start ``(name, R)`` of the base run.
        short_candidates: the short route candidates (called at the first stage that needs them).
        check: the safety check of ``(source, R)`` candidates up to the first feasible one.
        deadline: the thread CPU time (``time.thread_time()``) past which no stage starts and a
            running one stops (``None``: bounded by iterations only).

    Returns:
        ``(stage, tried, checked, evaluations)``: the stage that produced a feasible plan (or
        None), the names of the stages run, every checked candidate in order, and the
        trajectories the stages evaluated.
    """
    R0, checked, tried, evaluations = start_from[1], [], [], 0
    for st in stages:
        if deadline is not None and time.thread_time() >= deadline:
            break
        tried.append(st.name)
        if st.short_route:
            _, R0 = pick(cost, short_candidates() or [start_from])
        run = mppi(cost, R0, generator, st.n_iter, st.N, st.sigma, temperature, deadline=deadline)
        evaluations += run.evaluations
        checked += check([(f"{st.name}:mean", run.mean), (f"{st.name}:best_sample", run.best)])
        if checked[-1].feasible:
            return st.name, tuple(tried), checked, evaluations
    return None, tuple(tried), checked, evaluations
