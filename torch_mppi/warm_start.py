"""Warm-start candidates of a plan (``PlannerConfig.warm_start_candidates``).

Every plan evaluates, in one batch, the caller's warm start (e.g. the previous plan, shifted), the
straight line, waypoints at arc lengths ``s, 2s, .., P s`` along the cost-to-go route (the
configured lookaheads the speed limit allows, plus the longest one it allows) and a stop near the
current state, and MPPI starts from the cheapest (:func:`pick`; ``PlanResult.warm_start`` names
it).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from .validate import fmt_point

__all__ = ["WarmStarts", "pick"]

#: a rest-to-rest min-jerk segment peaks at 1.875 x its average speed
MIN_JERK_PEAK_RATIO = 1.875


class WarmStarts:
    """The warm-start candidates for one world and planner configuration.

    Args:
        world: the :class:`~torch_mppi.world.World` (its signed distance tells a start in an
            inflation band from one that cannot reach the goal).
        settings: its section of the planner's settings (:class:`~torch_mppi.config.WarmStartConfig`).
        P, T: waypoints and segment duration [s] of a plan; v_max: the speed limit [m/s] (the
            longest route lookahead it allows); inflation: the cost-to-go's obstacle inflation
            [m] (vehicle radius plus margin: a start within it has no route).
        dtype: the planner's dtype.
    """

    def __init__(self, world, settings, P: int, T: float, v_max: float, inflation: float, dtype):
        self.world, self.settings, self.dtype = world, settings, dtype
        self.P, self.T, self.inflation = P, T, inflation
        # the configured lookaheads the speed limit allows, plus the longest
        s_flat = v_max * T / MIN_JERK_PEAK_RATIO
        self.lookaheads = tuple(sorted({*(s for s in settings.route_lookaheads if s <= s_flat), s_flat}))

    def candidates(self, given, start: Tensor, goal: Tensor, field):
        """``([(name, R (P, 3)), ...], route)``: the caller's warm start (``given``, or None),
        then, with candidates on, the straight line, the route lookaheads and the stop (the
        straight line alone without candidates and without ``given``); ``route`` is the
        cost-to-go route when it was needed (else None)."""
        p0, v0, a0 = start
        out = [("given", given)] if given is not None else []
        route = None
        if self.settings.warm_start_candidates or not out:
            out.append(("straight", self.straight(p0, goal)))
        if self.settings.warm_start_candidates:
            route = self.route(field, p0, goal)
            out += self.along(route, self.lookaheads)
            out.append(("stop", self.stop(p0, v0, a0)))
        return out, route

    def straight(self, p0: Tensor, goal: Tensor) -> Tensor:
        """Waypoints evenly spaced on the straight line to the goal."""
        P = self.P
        frac = torch.arange(1, P + 1, dtype=self.dtype).unsqueeze(-1) / P
        return p0 + frac * (goal - p0)

    def route(self, field, p0: Tensor, goal: Tensor):
        """The cost-to-go route from ``p0`` (arc lengths ``(M,)``, points ``(M, 3)``), or None
        when ``p0`` lies in an obstacle's inflation band with no route out. Raises ValueError
        when ``p0`` is in the inflated free space but not connected to the goal."""
        try:
            pts = field.route(p0)
        except ValueError as e:
            rho = self.inflation
            if float(self.world.signed_distance(p0.double())) >= rho:
                raise ValueError(f"goal {fmt_point(goal)} cannot be reached from p0 {fmt_point(p0)}: {e}") from None
            return None
        if getattr(field, "dims", 3) == 2:  # 2-D routes are flown at p0's height: blend to the goal's
            L = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
            cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
            frac = cum / L if L > 0 else np.ones_like(cum)
            pts = pts.copy()
            pts[:, 2] = float(p0[2]) + frac * (float(goal[2]) - float(p0[2]))
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        return cum, pts

    def along(self, route, lookaheads) -> list[tuple[str, Tensor]]:
        """Waypoints at arc lengths ``s, 2s, .., P s`` along the route, for each lookahead."""
        if route is None:
            return []
        cum, pts = route
        P = self.P
        out = []
        for s in lookaheads:
            a = np.minimum(s * np.arange(1, P + 1), cum[-1])
            R = np.stack([np.interp(a, cum, pts[:, i]) for i in range(3)], axis=1)
            out.append((f"route{s:g}", torch.as_tensor(R, dtype=self.dtype)))
        return out

    def stop(self, p0: Tensor, v0: Tensor, a0: Tensor) -> Tensor:
        """Stop near the current state: r1 = ... = r_P at the end point of the smoothest
        (free-end-point min-jerk) stop within one segment, ``p0 + v0 T/2 + a0 T^2/12``."""
        T = self.T
        return (p0 + v0 * (T / 2) + a0 * (T * T / 12)).expand(self.P, 3).clone()


def pick(cost, candidates: list[tuple[str, Tensor]]) -> tuple[str, Tensor]:
    """The cheapest ``(name, R)`` candidate under ``cost`` (a :class:`~torch_mppi.cost_model.PlanCost`):
    all evaluated in one batch."""
    if len(candidates) == 1:
        return candidates[0]
    S = cost(torch.stack([R for _, R in candidates]))
    return candidates[int(S.argmin())]
