"""The planner's hot-path layout: N trajectories sampled *time-major* (issue #11 §2).

MPPI evaluates one batch of ``N`` trajectories per iteration. On a CPU the cost of that batch is
set by the number of eager tensor ops and by how they walk memory, not by arithmetic: every
trajectory is a linear function of its waypoints, and every cost term is an elementwise function
of a few per-sample quantities followed by one integral over the ``K`` sample times.  So the
planner keeps the samples as

    ``X (3, 4K, N)``: ``X[c, d*K + k, n]`` = component ``c`` (x, y, z) of derivative ``d``
    (position, velocity, acceleration, jerk) of trajectory ``n`` at time ``t[k]``,

built with *one* batched matrix product ``A (4K, P+3) @ B_c (P+3, N)`` per axis (``A`` folds the
min-jerk boundary-value map and the evaluation basis; ``B`` holds the start state and the
waypoints).  Grid lookups (the ESDF, the cost-to-go) get their normalised grid coordinates,
interleaved as ``grid_sample`` reads them, from one more small product (:meth:`Samples.grid_coords`):
an affine map of positions is the same affine map of the boundary values.
Every per-time quantity is then a ``(K, N)`` block whose rows are contiguous: elementwise ops run
at full vector width, reductions over time (maxima, integrals) are reductions over the *outer*
axis (several times faster than over a short inner axis on CPU), and an integral is one
matrix-vector product ``W (K,) @ I (K, N)``.

:class:`Samples` holds ``X`` and derives, on first use, what several terms share (squared norms,
speed / thrust / jerk norms). Terms and risk estimators that know the
layout read it directly (:meth:`torch_mppi.costs.CostTerm.time_major`); anything else reads
:attr:`Samples.batch`, a :class:`~torch_mppi.trajectory.TrajectoryBatch` of ``(N, K, 3)`` *views*
of the same memory (no copy), so every cost term and estimator keeps working unchanged.

:class:`PlanContext` is what is fixed during one ``plan()`` call (the start state and the sample
map); estimators may fold work into it once per plan (:func:`torch_mppi.costs.fused_estimator`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import torch
from torch import Tensor

from .trajectory import GRAVITY, TrajectoryBatch

__all__ = ["PlanContext", "Samples", "Workspace"]


class Workspace:
    """Buffers the hot path reuses from one MPPI iteration to the next (``out=``), so that the
    planner's speed does not depend on how the process's allocator treats freed memory: the
    large per-iteration tensors are allocated once per plan, not once per iteration.

    ``buffer(name, shape, like)`` returns the buffer ``name``, made (uninitialised) on first use
    or when the shape or dtype changes. A buffer is overwritten by the next iteration: a
    :class:`Samples` built on a workspace is valid until the next one is built on it."""

    def __init__(self):
        self._buffers: dict[str, Tensor] = {}

    def buffer(self, name: str, shape: tuple[int, ...], like: Tensor) -> Tensor:
        b = self._buffers.get(name)
        if b is None or b.shape != shape or b.dtype != like.dtype:
            b = self._buffers[name] = like.new_empty(shape)
        return b


@dataclass(frozen=True)
class PlanContext:
    """What stays fixed during one ``plan()`` call, handed to every cost term as an argument
    (:meth:`torch_mppi.costs.CostTerm.prepare`): terms and estimators keep no per-plan state.

    Attributes:
        A: ``(4K, P+3)`` float64 linear map from the boundary values ``[p0, v0, a0, r_1..r_P]``
            (per axis) to the samples' rows ``d*K + k`` (``v_end = a_end = 0``: the stop);
            ``None`` for trajectories that do not come from the planner's sample map.
        t: ``(K,)`` sample times [s] (the planner's dtype); ``weights`` their quadrature weights.
        start: ``(3, 3)`` rows ``p0, v0, a0`` (the planner's dtype); ``None`` when the
            trajectories have no common start (a term then takes its generic path).
        goal: ``(3,)`` the goal of the plan (``None`` for terms that need none).
        inputs: what the risk estimator is told at plan time (``risk_models.PlanInputs``:
            tracking error at takeover, window length); ``None``: nothing (the estimator's
            defaults).
    """

    A: Tensor | None
    t: Tensor
    weights: Tensor
    start: Tensor | None
    goal: Tensor | None = None
    inputs: object | None = None
    #: what the terms of this plan share and fold once (the risk estimator's fold, keyed by the
    #: estimator: the risk and bound-clearance terms read one ``d_hat``); filled on first use
    folds: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def P(self) -> int:
        return self.A.shape[1] - 3

    @property
    def K(self) -> int:
        return self.t.shape[0]


class Samples:
    """``N`` trajectories sampled time-major (module doc). Build with :meth:`build` (from the
    planner's sample map) or :meth:`from_batch` (any batch).

    Attributes:
        X: ``(3, 4K, N)`` samples; ``waypoints``: ``(N, P, 3)`` the waypoints they came from
            (``None`` from a batch).
        start: ``(3, 3)`` rows p0, v0, a0 (``None`` from a batch); t, weights: ``(K,)`` sample
            times and quadrature weights.
        distance: ``(K, N)`` signed distance of the positions to the world (set by the planner).
    """

    def __init__(
        self,
        X: Tensor,
        waypoints: Tensor,
        start: Tensor,
        A: Tensor,
        t: Tensor,
        weights: Tensor,
        workspace: Workspace | None = None,
    ):
        self.X, self.waypoints, self.start, self._A, self.t, self.weights = X, waypoints, start, A, t, weights
        self.K, self.N = t.shape[0], X.shape[2]
        self.distance: Tensor | None = None
        self._ws = workspace
        self._memo: dict = {}

    def memo(self, compute):
        """``compute(self)`` once per samples object and function ``compute``: what several
        terms derive alike (the risk and bound-clearance terms read the same ``d_hat`` of one
        plan's fold, :attr:`PlanContext.folds`). The function is kept with its value, so a
        later function can never take its place."""
        hit = self._memo.get(id(compute))
        if hit is None or hit[0] is not compute:
            hit = self._memo[id(compute)] = (compute, compute(self))
        return hit[1]

    def buffer(self, name: str, shape: tuple[int, ...]) -> Tensor:
        """An uninitialised tensor ``shape`` for a result derived from these samples: a reused
        buffer of the samples' :class:`Workspace` (valid until the next samples are built on
        it), else a new tensor."""
        if self._ws is None:
            return self.X.new_empty(shape)
        return self._ws.buffer(name, shape, self.X)

    @classmethod
    def from_batch(cls, batch: TrajectoryBatch) -> Samples:
        """The trajectories of any :class:`~torch_mppi.trajectory.TrajectoryBatch` ``(N, K, 3)``
        in the time-major layout (a copy): what lets a cost term be evaluated on a batch that did
        not come from the planner. Its grid coordinates are computed from the positions
        (there is no sample map), its ``distance`` is the batch's, transposed."""
        if batch.pos.dim() != 3:
            raise ValueError(f"batch.pos must have shape (N, K, 3), got {tuple(batch.pos.shape)}")
        N, K = batch.pos.shape[:2]
        X = torch.stack([batch.pos, batch.vel, batch.acc, batch.jerk]).permute(3, 0, 2, 1).reshape(3, 4 * K, N)
        s = cls(X.contiguous(), None, None, None, batch.t, batch.weights)
        if batch.distance is not None:
            s.distance = batch.distance.t()
        return s

    @classmethod
    def build(
        cls,
        A: Tensor,
        start: Tensor,
        waypoints: Tensor,
        t: Tensor,
        weights: Tensor,
        workspace: Workspace | None = None,
    ) -> Samples:
        """Samples of ``waypoints (N, P, 3)`` from ``start (3, 3)`` (rows p0, v0, a0), with
        ``A (4K, P+3)`` the planner's sample map in its dtype: one ``(4K, P+3) @ (P+3, N)``
        product per axis (into ``workspace``'s buffers if given)."""
        N, P = waypoints.shape[0], waypoints.shape[1]
        ws = workspace if workspace is not None else Workspace()
        B = ws.buffer("B", (3, P + 3, N), waypoints)
        B[:, :3] = start.t().unsqueeze(-1)  # p0, v0, a0: the same for every sample
        B[:, 3:] = waypoints.permute(2, 1, 0)
        X = torch.bmm(A.expand(3, -1, -1), B, out=ws.buffer("X", (3, A.shape[0], N), waypoints))
        return cls(X, waypoints, start, A, t, weights, workspace)

    def grid_coords(self, scale: Tensor, offset: Tensor) -> Tensor:
        """``(K, N, d)``: ``offset + scale * pos[:d]`` at every sample time (``d = len(scale)``),
        interleaved as ``grid_sample`` reads it: one small product. Exact because every position
        row of the sample map weighs ``p0`` and the waypoints with weights summing to 1 (a
        translated trajectory is the translated spline) and ``v0, a0`` linearly."""
        if self._A is None:  # not from the sample map: from the positions
            return torch.addcmul(offset, self.X[: scale.shape[0], : self.K].permute(1, 2, 0), scale)
        d, P, N = scale.shape[0], self.waypoints.shape[1], self.N
        B = self.buffer(f"coords_in{d}", (P + 3, N, d))
        sp = self.start[:, :d] * scale  # (3, d)
        sp[0] += offset
        B[:3] = sp.unsqueeze(1)
        torch.addcmul(offset, self.waypoints[:, :, :d].transpose(0, 1), scale, out=B[3:])
        out = self.buffer(f"coords{d}", (self.K, N * d))
        return torch.mm(self._A[: self.K], B.view(P + 3, N * d), out=out).view(self.K, N, d)

    # ------------------------------------------------------------------ per-time blocks (K, N)
    @functools.cached_property
    def blocks(self) -> tuple[Tensor, ...]:
        """The 12 ``(K, N)`` views ``X[c, d*K:(d+1)*K]``, index ``4c + d``: made by one op (view
        creation costs about as much as a small kernel here)."""
        return self.X.view(12, self.K, self.N).unbind(0)

    def block(self, d: int, c: int) -> Tensor:
        """Component ``c`` of derivative ``d`` at every sample time, ``(K, N)`` (a view)."""
        return self.blocks[4 * c + d]

    @property
    def x(self) -> Tensor:
        return self.blocks[0]

    @property
    def y(self) -> Tensor:
        return self.blocks[4]

    @property
    def z(self) -> Tensor:
        return self.blocks[8]

    @functools.cached_property
    def sq(self) -> Tensor:
        """``(3K, N)``: ``|v|^2``, ``|a|^2`` (raw acceleration), ``|j|^2`` stacked along time."""
        x, y, z = self.X[:, self.K :].unbind(0)  # (3K, N) each: vel, acc, jerk
        sq = torch.mul(x, x, out=self.buffer("sq", tuple(x.shape)))
        return sq.addcmul_(y, y).addcmul_(z, z)

    @functools.cached_property
    def kinematics(self) -> Tensor:
        """``(4, K, N)``: rows ``|v|``, ``|a + g e3|``, ``|j|``, ``a_z + g`` (the flatness
        constraints' inputs; as :attr:`TrajectoryBatch.kinematics`, time-major)."""
        K, g = self.K, GRAVITY
        sq = self.sq
        kin = self.buffer("kinematics", (4, K, self.N))
        az = self.blocks[10]  # a_z
        torch.add(az, g, out=kin[3])
        # |a + g e3|^2 = |a|^2 + 2 g a_z + g^2
        torch.add(sq[K : 2 * K], az, alpha=2.0 * g, out=kin[1]).add_(g * g).clamp_(min=0.0).sqrt_()
        torch.sqrt(sq[:K], out=kin[0])
        torch.sqrt(sq[2 * K :], out=kin[2])
        return kin

    @functools.cached_property
    def batch(self) -> TrajectoryBatch:
        """The same samples as a :class:`TrajectoryBatch` ``(N, K, 3)`` of views (no copy): what
        terms and estimators without a time-major path read. ``distance`` is included once set."""
        K = self.K
        v = [self.X[:, d * K : (d + 1) * K].permute(2, 1, 0) for d in range(4)]  # (N, K, 3) views
        b = object.__new__(TrajectoryBatch)
        b.__dict__.update(
            pos=v[0],
            vel=v[1],
            acc=v[2],
            jerk=v[3],
            t=self.t,
            weights=self.weights,
            distance=None if self.distance is None else self.distance.t(),
        )
        return b
