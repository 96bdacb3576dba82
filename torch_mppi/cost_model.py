"""The planner's cost: its terms grouped by integrand (:class:`CostModel`) and, per plan, one cost
function of the waypoints (:class:`PlanCost`).

Terms that share an integrand (equal :attr:`~torch_mppi.costs.CostTerm.key`: the goal and
progress terms both read the distance to the goal) are computed once; all integrals then come out
of one matrix-vector product per group, ``S = sum_g I_g^T W_g`` with ``I_g`` the group's
time-major integrand ``(rows * K, N)`` and ``W_g`` the sum of its terms' weighted quadratures.

Per plan, :meth:`CostModel.bind` hands every group's term the plan's
:class:`~torch_mppi.samples.PlanContext` and keeps the integrands it returns
(:meth:`~torch_mppi.costs.CostTerm.prepare`): the per-plan inputs flow as arguments, and the
terms keep nothing of them. A :class:`PlanCost` builds its own samples from the context's start,
so its integrands (a fused risk estimator among them) always see samples of the start they were
prepared for.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from .costs import CostTerm
from .samples import PlanContext, Samples, Workspace

__all__ = ["CostModel", "PlanCost", "build_samples", "distance_need"]


def build_samples(
    A: Tensor,
    esdf,
    start: Tensor,
    waypoints: Tensor,
    t: Tensor,
    weights: Tensor,
    workspace: Workspace | None = None,
    need=None,
) -> Samples:
    """The time-major samples of ``waypoints (N, P, 3)`` from ``start (3, 3)`` with the distance
    of ``esdf`` (the ESDF, or the planner's clearance, :mod:`torch_mppi.clearance`): one matrix
    product and one distance lookup (into ``workspace``'s buffers if given). ``need``: the
    plan's ``samples -> float | (N,)``, the largest distance any cost term reads
    (:func:`distance_need`), handed to a clearance that refines only below it."""
    s = Samples.build(A, start, waypoints, t, weights, workspace)
    s.distance = esdf.time_major(s) if need is None else esdf.time_major(s, need(s))
    s.__dict__.pop("batch", None)  # a batch view made for the need (an unfused estimator) has no distance
    return s


def distance_need(terms, context: PlanContext):
    """``samples -> float | (N,)``: the largest distance any of ``terms`` reads for the plan
    (:meth:`~torch_mppi.costs.CostTerm.distance_need`); ``None`` when none reads the distance."""
    fs = [f for f in (t.distance_need(context) for t in terms) if f is not None]
    if not fs:
        return None
    if len(fs) == 1:
        return fs[0]

    def need(samples):
        out = fs[0](samples)
        for f in fs[1:]:
            out = _larger(out, f(samples))
        return out

    return need


def _larger(a, b):
    """The elementwise larger of two needs (floats or ``(N,)`` tensors)."""
    if torch.is_tensor(a) and torch.is_tensor(b):
        return torch.maximum(a, b)
    if torch.is_tensor(a):
        return a.clamp(min=float(b))
    if torch.is_tensor(b):
        return b.clamp(min=float(a))
    return max(a, b)


class CostModel:
    """The planner's cost terms, grouped by integrand, with their quadrature weights.

    Args:
        terms: the cost terms (positive weights; zero-weight terms are the caller's to drop).
        weights: ``(K,)`` the trapezoid weights of the sample times.
    """

    def __init__(self, terms: Sequence[CostTerm], weights: Tensor):
        self.terms = tuple(terms)
        groups: dict = {}
        for t in self.terms:
            w = t.weight * t.quadrature(weights)
            if t.key in groups:
                rep, members, acc = groups[t.key]
                groups[t.key] = (rep, members + (t,), acc + w)
            else:
                groups[t.key] = (t, (t,), w)
        #: one representative term per distinct integrand, and the terms that share it
        self.groups = tuple((rep, members) for rep, members, _ in groups.values())
        # a time-major integrand may stack several (K, N) blocks sharing the weights
        # (CostTerm.time_major_rows): their weights are tiled once here
        self.weights = tuple(w.repeat(rep.time_major_rows).contiguous() for rep, _, w in groups.values())
        #: ``(K,)`` the trapezoid weights every term's quadrature derives from
        self.quadrature = weights

    def bind(self, context: PlanContext, A: Tensor, esdf) -> PlanCost:
        """The cost function of one plan (``context``), sampling with the map ``A`` and ``esdf``."""
        return PlanCost(self, context, A, esdf)


class PlanCost:
    """One plan's cost: waypoint sets ``(N, P, 3)`` -> total cost ``S (N,)``, all trajectories
    starting from ``context.start`` (:meth:`CostModel.bind`)."""

    def __init__(self, model: CostModel, context: PlanContext, A: Tensor, esdf):
        self.model, self.context, self._A, self._esdf = model, context, A, esdf
        self._integrands = tuple(rep.prepare(context) for rep, _ in model.groups)
        self._W = model.weights
        self._workspace = Workspace()  # the hot path's buffers, reused across iterations
        self._need = distance_need(model.terms, context) if getattr(esdf, "takes_need", False) else None

    def release(self) -> None:
        """Free the hot path's buffers (a later call allocates them again): a plan's result keeps
        its cost function for the cost breakdown, not the buffers of its iterations."""
        self._workspace = Workspace()

    def samples(self, waypoints: Tensor) -> Samples:
        """The plan's time-major samples of ``waypoints (N, P, 3)``, with the distance the terms
        read (new tensors, the caller's to keep)."""
        c = self.context
        return build_samples(self._A, self._esdf, c.start, waypoints, c.t, c.weights, need=self._need)

    def __call__(self, waypoints: Tensor, out: Tensor | None = None) -> Tensor:
        """Total cost ``S (N,)`` of ``waypoints (N, P, 3)`` (the MPPI hot path: the samples and
        the large intermediate results live in this plan's reused buffers)."""
        c = self.context
        s = build_samples(self._A, self._esdf, c.start, waypoints, c.t, c.weights, self._workspace, self._need)
        return self.total(s, out)

    def total(self, samples: Samples, out: Tensor | None = None) -> Tensor:
        """Total cost ``S (N,)`` of samples of this plan's start: ``S = sum_g I_g^T W_g``,
        accumulated group by group."""
        f0, *rest = self._integrands
        W = self._W
        S = torch.mv(f0(samples).t(), W[0], out=out)
        for i, f in enumerate(rest, 1):
            S.addmv_(f(samples).t(), W[i])
        return S

    def breakdown(self, waypoints: Tensor) -> dict[str, Tensor]:
        """Per-term costs ``name -> (N,)`` of ``waypoints (N, P, 3)`` (terms with equal names are
        summed): each group's integrand once, integrated with each member's weighted quadrature."""
        s = self.samples(waypoints)
        q = self.model.quadrature
        out: dict[str, Tensor] = {}
        for (rep, members), f in zip(self.model.groups, self._integrands):
            I = f(s)
            I = I.reshape(rep.time_major_rows, s.K, s.N).sum(0) if rep.time_major_rows > 1 else I
            for t in members:
                cost = (I.t() @ t.quadrature(q)) * t.weight
                out[t.name] = out[t.name] + cost if t.name in out else cost
        return out
