"""The MPPI iteration over waypoints (paper Eq. 15-17).

Each iteration perturbs the current waypoints ``R_k (P, 3)`` with ``N`` Gaussian samples
``eps_i ~ N(0, diag(sigma)^2)``, evaluates all ``N`` trajectories as one batch and updates
``R_{k+1} = R_k + sum_i w_i eps_i`` with ``w_i ∝ exp(-(S_i - min S) / lambda)`` (a softmax,
numerically stable). Sample 0 always has zero noise, so the cost of the current mean is part of
every batch (``PlanResult.cost_history``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor

__all__ = ["MPPIRun", "mppi"]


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
    """

    mean: Tensor
    best: Tensor
    history: Tensor
    ess: float
    last_samples: Tensor | None = None
    last_costs: Tensor | None = None


def mppi(
    cost,
    R: Tensor,
    generator: torch.Generator,
    n_iter: int,
    N: int,
    sigma: Tensor,
    temperature: float,
    keep_last: bool = False,
) -> MPPIRun:
    """``n_iter`` MPPI iterations of ``N`` samples from ``R (P, 3)`` under ``cost`` (waypoint
    sets ``(N, P, 3)`` -> ``(N,)``, e.g. a :class:`~torch_mppi.cost_model.PlanCost`).
    ``keep_last``: also return the last iteration's samples and costs (for a viewer; one copy of
    ``N x P x 3`` numbers after the loop, nothing inside it)."""
    P = R.shape[0]
    # all the noise of this call at once; sample 0 of every iteration is the current mean
    eps = torch.randn(n_iter, N, P, 3, generator=generator, dtype=R.dtype).mul_(sigma)
    eps[:, 0] = 0.0
    samples = torch.empty_like(eps)  # every sample evaluated, kept for the fallback
    S = torch.empty(n_iter, N, dtype=R.dtype)
    inv_lam = -1.0 / temperature
    NP3 = P * 3
    for k in range(n_iter):
        torch.add(R, eps[k], out=samples[k])
        cost(samples[k], out=S[k])  # all N trajectories at once
        w = torch.softmax(S[k] * inv_lam, dim=0)  # exp(-(S - min S)/lambda), normalised
        R = R + (w @ eps[k].view(N, NP3)).view(P, 3)
    best = int(S.argmin())
    run = MPPIRun(R, samples.view(-1, P, 3)[best], S[:, 0].clone(), float(1.0 / (w * w).sum()))
    if keep_last:
        run = replace(run, last_samples=samples[-1].clone(), last_costs=S[-1].clone())
    return run
