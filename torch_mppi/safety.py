"""The safety check of a plan (the paper's Problem 1), exact: python-fcl on the swept sphere.

A candidate plan is *feasible* when it is collision-free over its whole horizon (stopping
segment included), ends no farther from the goal than it started (in the planner's goal metric)
and, where the stop-clearance rule is on, its stop keeps the clearance the risk term wants at
hover (:attr:`torch_mppi.planner.MPPIPlanner.stop_bound`); where the bound-clearance rule is on
(``PlannerConfig.bound_clearance``), its sphere also keeps a clearance of at least the plan's own
bound ``d_hat`` everywhere along the path, or, from a start already closer than that, never gets
closer than it starts: ``min_t d(t) >= min(d_hat, d(0))``. That is the half of the guarantee the
planner owns: a flown window within ``d_hat`` of a path that keeps ``d_hat`` from every obstacle
(radius included) is collision-free (``risk_models`` doc, ``tests/test_label.py``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from .trajectory import min_jerk_coefficients, sample_basis

__all__ = ["Checked", "SafetyCheck", "MAX_CHECK_DT", "interpolation_matrix"]

#: [s] largest time step of the exact check: the chord between two samples deviates from the
#: spline by at most a_max dt^2 / 8 (1.4 mm at 27 m/s^2), and the check inflates the swept sphere
#: by that bound, so a coarse step can only make the check more conservative, never blind
MAX_CHECK_DT = 0.02


@dataclass(frozen=True)
class Checked:
    """One candidate plan after the exact check (:meth:`SafetyCheck.check`)."""

    source: str
    waypoints: Tensor
    coefficients: Tensor
    clearance: float
    collision_free: bool
    progress_ok: bool
    stop_ok: bool = True
    bound_ok: bool = True

    @property
    def feasible(self) -> bool:
        return self.collision_free and self.progress_ok and self.stop_ok and self.bound_ok


class SafetyCheck:
    """The exact check of candidate plans for one world and planner configuration.

    Args:
        world: the :class:`~torch_mppi.world.World`.
        P, T: segments and segment duration [s]; ``radius``: the collision sphere [m];
        check_dt: time step [s] of the check (``<= MAX_CHECK_DT``); stop_window: the stop's
        duration [s] at the end of the horizon that the stop-clearance rule reads.
    """

    def __init__(
        self, world, P: int, T: float, radius: float, check_dt: float, stop_window: float, bound_t: Tensor | None = None
    ):
        self.world, self.T, self.radius, self.stop_window = world, T, radius, stop_window
        self.horizon = P * T
        n = max(2, int(math.ceil(self.horizon / check_dt)) + 1)
        self._t = torch.linspace(0.0, self.horizon, n, dtype=torch.float64)
        self._dt = self.horizon / (n - 1)
        self._basis = sample_basis(P, T, self._t, 3, torch.float64)  # (4, n, 6P): built once, not per check
        self._stop = self._t >= self.horizon - stop_window - 1e-9
        # a tube's bound, given at the times bound_t, linearly interpolated to the check's times
        self._bound_map = None if bound_t is None else interpolation_matrix(bound_t.double(), self._t)

    def exact(self, coefficients: Tensor) -> tuple[Tensor, float, bool]:
        """Clearances ``d`` at the check's sample times (float64), their minimum [m] and the
        swept-capsule verdict of one trajectory ``(P, 6, 3)`` (see
        :meth:`torch_mppi.planner.MPPIPlanner.exact_check`)."""
        pos, _, acc, jerk = (self._basis @ coefficients.double().reshape(1, -1, 3)).unbind(0)
        dt, r = self._dt, self.radius
        d = self.world.signed_distance(pos, radius=r)
        clearance = float(d.min())
        if clearance < 0.0:  # a sample point's sphere already overlaps: python-fcl could only agree
            return d, clearance, False
        a_max = float(acc.norm(dim=-1).max()) + float(jerk.norm(dim=-1).max()) * dt
        inflate = a_max * dt * dt / 8  # the chord's deviation bound
        # the distance field is 1-Lipschitz, so along a chord of length L between clearances d_a
        # and d_b the clearance is at least (d_a + d_b - L) / 2: only chords whose bound comes
        # within the inflation can touch anything
        low = (d[1:] + d[:-1] - (pos[1:] - pos[:-1]).norm(dim=-1)) / 2
        suspect = low <= inflate + 1e-9
        if not bool(suspect.any()):
            return d, clearance, True
        swept = r + inflate
        idx = torch.nonzero(suspect).flatten().numpy()
        p = pos.numpy()
        hits = self.world.collides_segments(p[idx], p[idx + 1], swept)
        return d, clearance, not bool(hits.any())

    def check(
        self,
        source: str,
        R: Tensor,
        start: Tensor,
        goal_distance: Callable[[Tensor], Tensor],
        stop_bound,
        bound_of: Callable[[Tensor], float] | None = None,
    ) -> Checked:
        """Problem 1 for one candidate ``R (P, 3)`` from ``start (3, 3)``: the exact collision
        check, the progress rule (``goal_distance`` of points ``(2, 3)``: the planner's metric),
        with a ``stop_bound`` [m] (``None``: off) the stop-clearance rule, and with ``bound_of``
        (the candidate's bound ``d_hat`` [m] from its waypoints; ``None``: off) the
        bound-clearance rule (module doc)."""
        p0, v0, a0 = start
        coeffs = min_jerk_coefficients(p0, v0, a0, R, self.T)
        d, clearance, collision_free = self.exact(coeffs)
        ends = goal_distance(torch.stack([R[-1], p0]))
        progress_ok = float(ends[0]) <= float(ends[1]) + 1e-6
        stop_ok = True if stop_bound is None else float(d[self._stop].min()) >= stop_bound
        bound_ok = True
        if bound_of is not None and collision_free:
            b = bound_of(R)
            if torch.is_tensor(b):  # a tube: min_t d(t) - min(d_hat(t), d(0)) >= 0
                if self._bound_map is None or b.shape != (self._bound_map.shape[1],):
                    raise ValueError(f"a tube bound needs SafetyCheck(bound_t=...) of its {tuple(b.shape)} times")
                need = (self._bound_map @ b.double()).clamp_(max=float(d[0]))
                bound_ok = bool((d - need).min() >= -1e-9)
            else:
                bound_ok = clearance >= min(b, float(d[0])) - 1e-9
        return Checked(source, R, coeffs, clearance, collision_free, progress_ok, stop_ok, bound_ok)

    def first_feasible(
        self, candidates: Sequence[tuple[str, Tensor]], start: Tensor, goal_distance, stop_bound, bound_of=None
    ) -> list[Checked]:
        """Check ``(source, R)`` candidates in order, up to the first feasible one."""
        checked: list[Checked] = []
        for source, R in candidates:
            checked.append(self.check(source, R, start, goal_distance, stop_bound, bound_of))
            if checked[-1].feasible:
                break
        return checked


def interpolation_matrix(src: Tensor, dst: Tensor) -> Tensor:
    """``(len(dst), len(src))`` float64 weights of linear interpolation from values at the
    increasing times ``src`` to the times ``dst`` (held beyond the ends)."""
    t = dst.clamp(float(src[0]), float(src[-1]))
    i = torch.searchsorted(src, t, right=True).clamp(1, len(src) - 1)
    lo, hi = src[i - 1], src[i]
    w = ((t - lo) / (hi - lo)).clamp(0.0, 1.0)
    W = torch.zeros(len(dst), len(src), dtype=torch.float64)
    rows = torch.arange(len(dst))
    W[rows, i - 1] = 1.0 - w
    W[rows, i] += w
    return W
