"""A clearance the cost can trust between its samples (issue #27).

The cost terms that read clearance (the obstacle indicator, the penetration depth, the risk
``rho`` and the bound-clearance term) see the distance field at the planner's ``K`` sample times,
``dt = P*T/(K-1)`` apart (0.1 s by default). The exact check (:mod:`torch_mppi.safety`) looks at
the whole path. Between two samples a fast trajectory moves up to ``v_max dt`` = 30 cm, so a
path can graze an obstacle where the samples see centimetres of room: MPPI then optimises a cost
that cannot see what the check refuses, and the plan is a stall.

:class:`IntervalClearance` gives the terms, at every sample time ``t_k``, a **lower bound of the
field over the two intervals next to it**, ``[t_{k-1}, t_{k+1}]`` (and the field's value at
``t_k`` itself), instead of the value at ``t_k`` alone. It is the planner's distance lookup
(``time_major(samples) -> (K, N)``, like :class:`~torch_mppi.esdf.ESDF`), so every term that reads
``samples.distance`` sees it with no change of its own.

The bound, per interval between samples ``a`` and ``b``:

1. **Ball cover.** The field ``D`` is a distance to a closed set (the obstacles and the outside
   of the flight volume). No obstacle point lies in the open balls ``B(a, D_a)`` and ``B(b, D_b)``;
   where the chord ``a -> b`` (length ``L``) lies inside their union, every chord point is at
   least ``h`` from the rest of space, with ``h`` the distance from the chord to the circle where
   the two spheres meet: ``x = (D_a^2 - D_b^2 + L^2) / (2L)`` clamped to ``[0, L]``,
   ``h = min(sqrt(max(D_a^2 - x^2, 0)), D_b)`` (``0`` when the balls do not cover the chord). It
   is tighter than the Lipschitz bound ``(D_a + D_b - L)/2`` the exact check screens with: flying
   parallel to a wall at centre distance ``D`` it loses ``D - sqrt(D^2 - L^2/4)`` instead of
   ``L/2``.
2. **Spline vs chord.** The trajectory deviates from its chord by at most ``a_max dt^2 / 8``
   (``a_max = max(|a_a|, |a_b|) + dt max(|j_a|, |j_b|)``, the exact check's form, per interval);
   the field is 1-Lipschitz, so the bound is lowered by that much.
3. **Refinement where it matters.** At ``dt = 0.1`` s and 3 m/s the ball cover of a chord
   parallel to a wall 1 cm away proves nothing. Every interval whose bound is below
   ``refine_below`` [m] of clearance (sphere radius included) is re-sampled at ``substeps``
   interior times (``clearance_dt`` apart, 0.01 s by default: the exact check's step), looked
   up in one batched ESDF call, and bounded sub-interval by sub-interval the same way. Intervals
   far from every obstacle keep their coarse bound: the terms read no clearance above
   ``refine_below`` (the risk term's ``d_hat`` and the obstacle margins are centimetres), so a
   loose value there costs nothing. Which intervals are refined depends on the data; the work
   is one gather, one small batched product, one ESDF lookup and one scatter, no Python loop.
4. **Interpolation slack.** The ESDF is trilinear interpolation of a distance to convex
   obstacles, which over-estimates by at most ``dim * h^2 / (8 D)`` (Hessian of a distance to a
   convex set ``<= 1 / D``); at the sphere's surface (``D = radius``) that is 0.4 mm for the 1 cm
   2-D layer and 2.5 mm for a 2 cm 3-D layer. The bound subtracts it, so a clear cost means a clear
   exact check (``tests/test_clearance.py`` tests that on random worlds and plans).

``"samples"`` (:class:`SampledClearance`) is the blind field of the paper and v0.3: the ESDF at
the sample times only (``PlannerConfig.clearance``).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "CLEARANCE_MODES",
    "IntervalClearance",
    "SampledClearance",
    "hermite_weights",
    "interval_bound",
    "make_clearance",
]

#: the values of ``PlannerConfig.clearance``
CLEARANCE_MODES = ("interval", "samples")


def interval_bound(Da: Tensor, Db: Tensor, L2: Tensor) -> Tensor:
    """A lower bound of a distance-to-a-set field along the chord from ``a`` to ``b`` given the
    field at its ends ``Da, Db`` and its squared length ``L2`` (any equal shapes): the ball cover
    of the module doc, never above ``min(Da, Db)``. Where the
    balls do not cover the chord it is 0, and where an end is inside (negative) it is that end's
    value: then the chord *may* touch, and the bound says so, but it is not a bound of the depth
    the chord may reach inside an obstacle (the penetration term reads less than the deepest
    point between samples there; the indicator and every clearance verdict are unaffected)."""
    L = L2.sqrt().clamp_(min=1e-9)
    pa2 = Da * Da
    # 2x: twice the foot of the circle where the spheres meet, along the chord, clamped to [0, 2L]
    x2 = torch.addcmul(pa2, Db, Db, value=-1.0).add_(L2).div_(L)
    x2 = torch.clamp(x2, min=torch.zeros_like(L), max=L.mul_(2.0))
    h = pa2.addcmul_(x2, x2, value=-0.25).clamp_(min=0).sqrt_()
    return torch.minimum(h, torch.minimum(Da, Db))


class SampledClearance:
    """The field at the sample times only (blind between them): the paper's cost."""

    mode = "samples"
    takes_need = False

    def __init__(self, esdf):
        self.esdf = esdf

    def time_major(self, samples) -> Tensor:
        return self.esdf.time_major(samples)


class IntervalClearance:
    """The planner's clearance lookup that bounds the field between samples (module doc).

    Args:
        esdf: the world's :class:`~torch_mppi.esdf.ESDF` in the planner's dtype.
        P, T, K: the planner's segments, segment duration [s] and cost sample times.
        radius: the vehicle's collision sphere [m] (the interpolation slack is taken at it).
        clearance_dt: largest time step [s] of the refinement.
        refine_below: where the caller gives no ``need``, intervals whose coarse bound of the
            sphere's clearance is below this [m] are refined.
        dtype: the planner's dtype.
        check_dt: the exact check's step [s]: its swept sphere is inflated by
            ``a_max check_dt^2 / 8``, and the bound is lowered by as much (per sample).
    """

    mode = "interval"
    #: ``time_major`` takes the plan's ``need`` (:meth:`torch_mppi.cost_model.PlanCost`)
    takes_need = True

    def __init__(
        self,
        esdf,
        P: int,
        T: float,
        K: int,
        radius: float,
        clearance_dt: float,
        refine_below: float,
        dtype,
        check_dt: float = 0.0,
    ):
        self.esdf, self.radius, self.refine_below = esdf, float(radius), float(refine_below)
        # the exact check sweeps a sphere inflated by a_max check_dt^2 / 8 (torch_mppi.safety):
        # a sample the cost calls clear must clear that too
        self._check_dev = float(check_dt) ** 2 / 8
        self.dt = P * T / (K - 1)
        self.substeps = max(1, int(math.ceil(self.dt / clearance_dt - 1e-9)))
        # (m+1, 8): the ends and interior positions of an interval from (p, v, a) at its two ends, the
        # quintic Hermite interpolant -- exact for the min-jerk spline inside a segment (a
        # quintic); across a waypoint it is C^4, so an interval that straddles one differs by
        # the tiny jump of its fifth derivative
        self._hermite = hermite_weights(self.substeps, self.dt).to(dtype) if self.substeps > 1 else None
        self.slack = self._slack(esdf, self.radius)
        self._dev = self.dt * self.dt / 8
        self._fine_dev = (self.dt / self.substeps) ** 2 / 8

    @staticmethod
    def _slack(esdf, radius: float) -> float:
        """[m] the ESDF's largest over-estimate at the sphere's surface (module doc, 4)."""
        D = max(radius, 1e-3)
        s = 2 * esdf.resolution2d**2 / (8 * D)
        if esdf.layer3d is not None:
            s = max(s, 3 * esdf.resolution3d**2 / (8 * D))
        return s + 1e-6  # float32 rounding of the stored values

    def time_major(self, samples, need=None) -> Tensor:
        """``(K, N)``: at each sample time the lower bound of the field over the neighbouring
        intervals (module doc); the samples' raw ESDF values are not kept. ``need`` (a float or
        ``(N,)``): the largest distance any cost term reads, per sample; intervals whose coarse
        bound is above it are not refined (their terms are zero either way). ``None``: refine
        below ``radius + refine_below``."""
        d = self.esdf.time_major(samples)
        K = samples.K
        pos = samples.X[:, :K]  # (3, K, N)
        step = torch.sub(pos[:, 1:], pos[:, :-1]).square_()
        L2 = step[0].add_(step[1]).add_(step[2])  # (K-1, N) squared chord lengths
        a, j = samples.sq[K : 2 * K].sqrt(), samples.kinematics[2]  # |a|, |j| (shared with the flatness term)
        amax = torch.maximum(a[1:], a[:-1]).add_(torch.maximum(j[1:], j[:-1]), alpha=self.dt)
        # the coarse screen: the ball cover of each interval (tighter than the Lipschitz bound
        # (d_a + d_b - L) / 2, so fewer intervals are refined)
        low = interval_bound(d[:-1], d[1:], L2).sub_(amax, alpha=self._dev)
        if self._hermite is not None:
            # the terms compare the bound less the slack (and the check's inflation, <= 1 mm below
            # 80 m/s^2) with their need
            below = self.radius + self.refine_below if need is None else need + (self.slack + 1e-3)
            self._refine(samples, d, low, amax, below)
        out = torch.empty_like(d)
        out[0] = d[0]
        torch.minimum(d[1:], low, out=out[1:])
        torch.minimum(out[:-1], low, out=out[:-1])
        # less the ESDF's slack and, per sample, the exact check's own inflation
        return out.sub_(amax.amax(0).mul_(self._check_dev).add_(self.slack))

    def _refine(self, samples, d: Tensor, low: Tensor, amax: Tensor, below) -> None:
        """Re-bound, in place, the intervals of ``low (K-1, N)`` whose bound is below ``below``
        (a float or per sample ``(N,)``), from ``substeps`` sub-intervals each."""
        # an interval with an end inside the sphere's reach shows the collision at that sample
        # already (its value there is the end's); the intervals of clear ends are refined
        near = (low < below).logical_and_(torch.minimum(d[:-1], d[1:]) > self.radius)
        ia = torch.nonzero(near.view(-1)).squeeze(1)  # flat (k, n) of each interval's first end
        M = ia.numel()
        if M == 0:
            return
        N, K, m = samples.N, samples.K, self.substeps
        # (3, 8, M): per axis the rows p, v, a, j of the samples, at both ends of each interval
        ends = samples.X.view(12, K * N).index_select(1, torch.cat([ia, ia + N])).view(3, 8, M)
        chain = torch.bmm(self._hermite.expand(3, -1, -1), ends)  # (3, m+1, M): the ends and m-1 points between
        D = self.esdf(chain.permute(1, 2, 0)).view(m + 1, M)  # the ends looked up again: fewer ops than a gather
        step = chain[:, 1:] - chain[:, :-1]  # (3, m, M)
        L2 = step[0].square().addcmul_(step[1], step[1]).addcmul_(step[2], step[2])
        fine = interval_bound(D[:-1], D[1:], L2).amin(0).sub_(amax.view(-1).index_select(0, ia), alpha=self._fine_dev)
        # both are lower bounds: the larger one (so an interval left coarse reads no lower than
        # it would refined, and the screen changes no cost)
        flat = low.view(-1)
        flat.index_copy_(0, ia, torch.maximum(fine, flat.index_select(0, ia)))


def hermite_weights(m: int, dt: float) -> Tensor:
    """``(m+1, 8)`` float64: the positions at ``dt * i / m`` (``i = 0..m``: both ends and the
    ``m-1`` points between) of the quintic with values ``p, v, a`` at 0 and at ``dt``, as weights
    of ``[p_0, p_1, v_0, v_1, a_0, a_1, j_0, j_1]`` (the jerk columns are zero; the samples' rows
    gathered at both ends come in that order)."""
    j = torch.arange(6, dtype=torch.float64)
    fact = torch.tensor([math.factorial(int(i)) for i in j], dtype=torch.float64)

    # rows: the value, first and second derivative at s = 0 and s = dt of the monomials t^j / j!
    def rows(s: float):
        return torch.stack(
            [torch.where(j >= d, s ** (j - d).clamp(min=0) / fact[(j - d).clamp(min=0).long()], 0.0) for d in range(3)]
        )

    C = torch.cat([rows(0.0), rows(dt)])  # (6 conditions, 6 coefficients)
    s = torch.arange(0, m + 1, dtype=torch.float64)[:, None] * (dt / m)
    W = (s**j / fact) @ torch.linalg.inv(C)  # the monomials at those times, mapped
    W[0], W[-1] = torch.eye(6, dtype=torch.float64)[0], torch.eye(6, dtype=torch.float64)[3]  # the ends exactly
    # as weights of the samples' rows: derivative-major [p_0, p_1, v_0, v_1, a_0, a_1, j_0, j_1]
    # (the jerk is not needed)
    out = torch.zeros(m + 1, 8, dtype=torch.float64)
    out[:, [0, 2, 4, 1, 3, 5]] = W
    return out


def make_clearance(
    mode: str, esdf, P: int, T: float, K: int, radius: float, clearance_dt, refine_below, dtype, check_dt: float = 0.0
):
    """The planner's clearance lookup for ``PlannerConfig.clearance`` ``mode``."""
    if mode == "samples":
        return SampledClearance(esdf)
    return IntervalClearance(esdf, P, T, K, radius, clearance_dt, refine_below, dtype, check_dt)
