"""Readable reference forms of the built-in cost terms, on a plain ``TrajectoryBatch (N, K, 3)``.

The library has one production integrand per term, time-major (:meth:`CostTerm.time_major` on
:class:`torch_mppi.samples.Samples`); these are the same formulas written the direct way, in the
``(N, K)`` layout of the paper's equations, so that the tests can check the production path
against something written independently of it.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torch_mppi.costs import (
    BoundClearanceCost,
    FlatnessConstraints,
    GoalCost,
    ObstacleCost,
    PenetrationCost,
    ProgressCost,
    RiskCost,
)
from torch_mppi.trajectory import TrajectoryBatch


def violations(term: FlatnessConstraints, batch: TrajectoryBatch) -> Tensor:
    """The four flatness excesses ``(N, 4, K)`` (speed, thrust, tilt, body rate) from the
    constraint matrix applied to ``batch.kinematics`` (rows speed, |f|, |j|, f_z)."""
    cos = torch.cos(torch.tensor(term.tilt_max, dtype=torch.float64))
    C = torch.tensor(
        [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, float(cos), 0, -1.0], [0, -term.body_rate_max, 1.0, 0]],
        dtype=batch.pos.dtype,
    )
    b = torch.tensor([[term.v_max], [term.thrust_max], [0.0], [0.0]], dtype=batch.pos.dtype)
    return torch.matmul(C, batch.kinematics).sub_(b).clamp_(min=0)


def integrand(term, batch: TrajectoryBatch, goal) -> Tensor:
    """The unweighted integrand ``(N, K)`` of a built-in term."""
    d = batch.distance
    if isinstance(term, (GoalCost, ProgressCost)):
        if term.metric == "geodesic":
            return term.world.cost_to_go(tuple(goal.tolist()), term.options).distance(batch.pos)
        return (batch.pos - goal).norm(dim=-1)
    if isinstance(term, FlatnessConstraints):
        return violations(term, batch).sum(dim=-2)
    if isinstance(term, ObstacleCost):
        return (d < term.threshold).to(d.dtype)
    if isinstance(term, PenetrationCost):
        return (term.threshold - d).clamp(min=0)
    if isinstance(term, RiskCost):
        d_obs = (d - term.radius).clamp(min=term.min_clearance)
        return (term.estimator(batch).unsqueeze(-1) / d_obs - 1.0).clamp(min=0)
    if isinstance(term, BoundClearanceCost):
        # min(d_hat, the start's exact clearance) as a distance, minus the distance at each time
        c0 = term.world.signed_distance(batch.pos[:, 0].double(), radius=term.radius).to(d.dtype)
        need = torch.minimum(term.estimator(batch), c0) + term.radius
        return (need.unsqueeze(-1) - d).clamp(min=0)
    raise TypeError(f"no reference form for {type(term).__name__}")


def cost(term, batch: TrajectoryBatch, goal) -> Tensor:
    """The weighted cost ``(N,)``: the integrand integrated with the term's quadrature."""
    return (integrand(term, batch, goal) @ term.quadrature(batch.weights)) * term.weight


def total(terms, batch: TrajectoryBatch, goal) -> Tensor:
    """The total cost ``(N,)`` of ``terms``."""
    return sum(cost(t, batch, goal) for t in terms)
