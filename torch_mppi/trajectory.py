"""Batched minimum-jerk splines through P waypoints (the paper's Sec. IV-A, Eq. 3-7).

A trajectory is P quintic segments of equal duration ``T``.  Per Cartesian axis, segment ``k``
is ``tau_k(s) = sum_j c_jk s**j / j!`` for local time ``s`` in ``[0, T]`` (the paper's
convention, so ``c0, c1, c2`` are position, velocity and acceleration at the segment start).

Boundary conditions (12 equations for P = 2, 6P in general):

* start: ``p0, v0, a0`` (Eq. 4);
* each segment ends at its waypoint ``r_k``; the next one starts there (Eq. 4, 5);
* at interior waypoints velocity and acceleration are *free*: Pontryagin's principle then
  makes the costates ``lambda_v`` (snap) and ``lambda_a`` (jerk) continuous (Eq. 6), and the
  state stays continuous in velocity and acceleration (Eq. 7);
* the last waypoint has prescribed ``v_end, a_end`` (default zero: the safe stop, Sec. IV-D).

The solution is linear in the boundary values ``b = [p0, v0, a0, r_1..r_P, v_end, a_end]``,
so we build the ``(6P, P+5)`` map once per ``(P, T)`` (cached) and apply it as one batched
matrix product: no per-sample linear solves anywhere.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from . import validate

__all__ = [
    "min_jerk_coefficients",
    "evaluate",
    "TrajectoryBatch",
    "boundary_map",
    "sample_basis",
    "trapezoid_weights",
]

_FACT = [math.factorial(j) for j in range(6)]
GRAVITY = 9.81  # m/s^2, world z up


def _as_float(x, name: str, dtype=None, device=None) -> Tensor:
    t = torch.as_tensor(x, dtype=dtype, device=device)
    if not torch.is_floating_point(t):
        t = t.to(torch.get_default_dtype() if dtype is None else dtype)
    if t.ndim == 0 or t.shape[-1] != 3:
        raise ValueError(f"{name} must have a trailing dimension of size 3, got shape {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} must be finite, got {t.tolist() if t.numel() <= 12 else 'non-finite values'}")
    return t


def _check_T(T) -> float:
    return validate.number(T, "T", positive=True)


def _check_P(P) -> int:
    return validate.integer(P, "P", min=1)


@functools.lru_cache(maxsize=64)
def _boundary_map_np(P: int, T: float) -> np.ndarray:
    """Solve the 6P x 6P boundary-value system once, for unit boundary vectors. float64."""
    n = 6 * P
    A = np.zeros((n, n))
    E = np.zeros((n, P + 5))  # right-hand side as a linear function of b

    # row builders: value of derivative d at local time s of segment k, in coefficient space
    def row(k: int, d: int, s: float) -> np.ndarray:
        r = np.zeros(n)
        for j in range(d, 6):
            r[6 * k + j] = s ** (j - d) / _FACT[j - d]
        return r

    eq = 0

    def add(r: np.ndarray, b_index: int | None = None) -> None:
        nonlocal eq
        A[eq] = r
        if b_index is not None:
            E[eq, b_index] = 1.0
        eq += 1

    # start state (Eq. 4)
    add(row(0, 0, 0.0), 0)
    add(row(0, 1, 0.0), 1)
    add(row(0, 2, 0.0), 2)
    for k in range(P):
        add(row(k, 0, T), 3 + k)  # segment k ends at waypoint r_{k+1}
    for k in range(P - 1):
        add(row(k + 1, 0, 0.0), 3 + k)  # next segment starts at the waypoint (Eq. 5)
        for d in (1, 2, 3, 4):
            # d = 1, 2: continuity of v, a (Eq. 7); d = 3, 4: costates lambda_a (jerk) and
            # lambda_v (snap) continuous (Eq. 6)
            add(row(k, d, T) - row(k + 1, d, 0.0))
    add(row(P - 1, 1, T), P + 3)  # v_end
    add(row(P - 1, 2, T), P + 4)  # a_end
    assert eq == n
    M = np.linalg.solve(A, E)
    M.setflags(write=False)
    return M


def boundary_map(P: int, T: float, dtype=torch.float32, device=None) -> Tensor:
    """The ``(6P, P+5)`` linear map from boundary values to stacked segment coefficients.

    Row ``6k + j`` is coefficient ``c_j`` of segment ``k``; column order of the boundary vector
    is ``[p0, v0, a0, r_1, ..., r_P, v_end, a_end]``.  Computed in float64 once per (P, T).
    """
    return torch.tensor(_boundary_map_np(_check_P(P), _check_T(T)), dtype=dtype, device=device)


def trapezoid_weights(t: Tensor) -> Tensor:
    """Quadrature weights ``w (K,)`` with ``sum_k w_k f(t_k) ~ integral of f`` (trapezoid rule)."""
    t = torch.as_tensor(t)
    if t.ndim != 1 or t.numel() < 2:
        raise ValueError(f"t must be a 1-D tensor of at least 2 sample times, got shape {tuple(t.shape)}")
    dt = t[1:] - t[:-1]
    w = torch.zeros_like(t)
    w[:-1] += dt / 2
    w[1:] += dt / 2
    return w


def _check_times(t, P: int, T: float, dtype, device) -> Tensor:
    t = torch.as_tensor(t, dtype=dtype, device=device)
    if t.ndim != 1:
        raise ValueError(f"t must be a 1-D tensor of sample times, got shape {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError("t must be finite")
    horizon = P * T
    tol = 1e-6 * horizon
    if t.numel() and (float(t.min()) < -tol or float(t.max()) > horizon + tol):
        raise ValueError(f"t must lie in [0, P*T] = [0, {horizon:g}] s, got [{float(t.min()):g}, {float(t.max()):g}]")
    return t.clamp(0.0, horizon)


def sample_basis(P: int, T: float, t, order: int = 3, dtype=torch.float32, device=None) -> Tensor:
    """Evaluation basis ``(order+1, K, 6P)``: ``basis[d] @ coeffs.reshape(6P, 3)`` is the d-th
    derivative at times ``t (K,)`` in ``[0, P*T]``.

    A time exactly on a waypoint belongs to the later segment (the last time ``P*T`` to the last
    segment); the spline is C^4 there, so this only matters for the 5th derivative.
    """
    P, T = _check_P(P), _check_T(T)
    if not 0 <= order <= 5:
        raise ValueError(f"derivatives must be between 0 and 5, got {order}")
    t64 = _check_times(t, P, T, torch.float64, device)
    k = torch.clamp(torch.floor(t64 / T), 0, P - 1).long()
    s = t64 - k.to(t64.dtype) * T
    K = t64.numel()
    B = torch.zeros(order + 1, K, 6 * P, dtype=torch.float64, device=device)
    rows = torch.arange(K, device=device)
    for d in range(order + 1):
        for j in range(d, 6):
            B[d, rows, 6 * k + j] = s ** (j - d) / _FACT[j - d]
    return B.to(dtype)


def min_jerk_coefficients(p0, v0, a0, waypoints, T, v_end=None, a_end=None) -> Tensor:
    """Exact minimum-jerk spline through ``waypoints``.

    Args:
        p0, v0, a0: start position, velocity, acceleration, ``(..., 3)``.
        waypoints: ``(..., P, 3)``, the segment end points ``r_1..r_P``.
        T: duration of every segment [s].
        v_end, a_end: velocity / acceleration at the last waypoint, ``(..., 3)``; default zero
            (the stop of the paper's Sec. IV-D).

    Returns:
        Coefficients ``(..., P, 6, 3)`` in the paper's convention ``tau(s) = sum_j c_j s^j / j!``.
        The batch shape is the broadcast of all inputs' batch shapes.
    """
    T = _check_T(T)
    wp = torch.as_tensor(waypoints)
    dtype = wp.dtype if torch.is_floating_point(wp) else None
    for x in (p0, v0, a0, v_end, a_end):
        if isinstance(x, Tensor) and torch.is_floating_point(x):
            dtype = x.dtype if dtype is None else torch.promote_types(dtype, x.dtype)
    dtype = dtype or torch.get_default_dtype()
    device = wp.device
    wp = _as_float(wp, "waypoints", dtype, device)
    if wp.ndim < 2:
        raise ValueError(f"waypoints must have shape (..., P, 3), got {tuple(wp.shape)}")
    P = wp.shape[-2]
    if P < 1:
        raise ValueError("waypoints must hold at least one waypoint (P >= 1)")
    p0 = _as_float(p0, "p0", dtype, device)
    v0 = _as_float(v0, "v0", dtype, device)
    a0 = _as_float(a0, "a0", dtype, device)
    v_end = torch.zeros_like(p0) if v_end is None else _as_float(v_end, "v_end", dtype, device)
    a_end = torch.zeros_like(p0) if a_end is None else _as_float(a_end, "a_end", dtype, device)
    # numpy's shape arithmetic: torch.broadcast_shapes imports sympy on first use
    try:
        batch = tuple(
            np.broadcast_shapes(
                p0.shape[:-1], v0.shape[:-1], a0.shape[:-1], wp.shape[:-2], v_end.shape[:-1], a_end.shape[:-1]
            )
        )
    except ValueError:
        raise ValueError(
            f"the batch shapes of p0 {tuple(p0.shape)}, v0 {tuple(v0.shape)}, a0 {tuple(a0.shape)}, "
            f"waypoints {tuple(wp.shape)}, v_end and a_end do not broadcast"
        ) from None

    def expand1(x: Tensor) -> Tensor:
        return x.expand(*batch, 3).unsqueeze(-2)

    b = torch.cat(
        [expand1(p0), expand1(v0), expand1(a0), wp.expand(*batch, P, 3), expand1(v_end), expand1(a_end)], dim=-2
    )  # (..., P+5, 3)
    M = boundary_map(P, T, dtype, device)
    return (M @ b).reshape(*batch, P, 6, 3)


def evaluate(coeffs: Tensor, T, t, derivatives: int = 3) -> tuple[Tensor, ...]:
    """Evaluate a spline at times ``t (K,)`` in ``[0, P*T]``.

    Returns ``derivatives + 1`` tensors ``(..., K, 3)``: position, velocity, acceleration, jerk
    for the default ``derivatives=3`` (up to snap and crackle for 4, 5).
    """
    coeffs = torch.as_tensor(coeffs)
    if coeffs.ndim < 3 or coeffs.shape[-2:] != (6, 3):
        raise ValueError(f"coeffs must have shape (..., P, 6, 3), got {tuple(coeffs.shape)}")
    if not torch.is_floating_point(coeffs):
        coeffs = coeffs.to(torch.get_default_dtype())
    P = coeffs.shape[-3]
    basis = sample_basis(P, T, t, derivatives, coeffs.dtype, coeffs.device)  # (D, K, 6P)
    flat = coeffs.reshape(*coeffs.shape[:-3], 1, 6 * P, 3)
    out = basis @ flat  # (..., D, K, 3)
    return tuple(out.unbind(-3))


def _norm3(x: Tensor) -> Tensor:
    """Euclidean norm over the last axis (of size 3), for any memory layout."""
    return (x * x).sum(dim=-1).sqrt_()


@dataclass(frozen=True)
class TrajectoryBatch:
    """Sampled trajectories: what every cost term and risk estimator reads.

    Attributes:
        pos, vel, acc, jerk: ``(N, K, 3)`` (any leading batch shape) at sample times ``t``.
        t: ``(K,)`` sample times from the trajectory start [s].
        weights: ``(K,)`` quadrature weights for running-cost integrals (trapezoid rule by
            default), so ``integrand @ weights`` approximates ``integral_0^{PT} integrand dt``.
        distance: optional ``(N, K)`` signed distance of ``pos`` to the world (obstacles and
            flight-volume boundary, negative inside), filled by the planner from its ESDF.

    Derived quantities shared by cost terms and risk estimators are computed once, on first use:
    ``thrust`` (mass-normalised thrust vector ``a + g e3``, ``(N, K, 3)``), ``kinematics``
    ``(N, 4, K)`` and its rows ``speed``, ``thrust_norm``, ``jerk_norm`` ``(N, K)``.
    """

    pos: Tensor
    vel: Tensor
    acc: Tensor
    jerk: Tensor
    t: Tensor
    weights: Tensor | None = None
    distance: Tensor | None = None

    def __post_init__(self):
        shape = self.pos.shape
        if len(shape) < 2 or shape[-1] != 3:
            raise ValueError(f"pos must have shape (..., K, 3), got {tuple(shape)}")
        for name in ("vel", "acc", "jerk"):
            if getattr(self, name).shape != shape:
                raise ValueError(
                    f"{name} must have the shape of pos {tuple(shape)}, got {tuple(getattr(self, name).shape)}"
                )
        if self.t.ndim != 1 or self.t.shape[0] != shape[-2]:
            raise ValueError(f"t must have shape (K,) = ({shape[-2]},), got {tuple(self.t.shape)}")
        if self.weights is None:
            object.__setattr__(self, "weights", trapezoid_weights(self.t))
        elif self.weights.shape != self.t.shape:
            raise ValueError(f"weights must have the shape of t {tuple(self.t.shape)}, got {tuple(self.weights.shape)}")
        if self.distance is not None and self.distance.shape != shape[:-1]:
            raise ValueError(f"distance must have shape {tuple(shape[:-1])}, got {tuple(self.distance.shape)}")

    @classmethod
    def from_coefficients(cls, coeffs: Tensor, T, t) -> TrajectoryBatch:
        pos, vel, acc, jerk = evaluate(coeffs, T, t, derivatives=3)
        t = torch.as_tensor(t, dtype=pos.dtype, device=pos.device)
        return cls(pos=pos, vel=vel, acc=acc, jerk=jerk, t=t)

    @functools.cached_property
    def thrust(self) -> Tensor:
        """Mass-normalised thrust vector ``a + g e3`` (..., K, 3)."""
        f = self.acc.clone()
        f[..., 2] += GRAVITY
        return f

    @functools.cached_property
    def kinematics(self) -> Tensor:
        """``(..., 4, K)``: rows speed ``||v||``, thrust ``||a + g e3||``, jerk ``||j||`` and the
        vertical thrust component ``a_z + g``: what the flatness constraints read."""
        f = self.thrust
        return torch.stack([_norm3(self.vel), _norm3(f), _norm3(self.jerk), f[..., 2]], dim=-2)

    @property
    def speed(self) -> Tensor:
        """``||v||`` (..., K)."""
        return self.kinematics[..., 0, :]

    @property
    def thrust_norm(self) -> Tensor:
        """``||a + g e3||`` (..., K)."""
        return self.kinematics[..., 1, :]

    @property
    def jerk_norm(self) -> Tensor:
        """``||j||`` (..., K)."""
        return self.kinematics[..., 2, :]

    @property
    def horizon(self) -> float:
        return float(self.t[-1] - self.t[0])

    def with_distance(self, distance: Tensor) -> TrajectoryBatch:
        """This batch with ``distance (N, K)`` set (shares all tensors and cached quantities)."""
        if distance.shape != self.pos.shape[:-1]:
            raise ValueError(f"distance must have shape {tuple(self.pos.shape[:-1])}, got {tuple(distance.shape)}")
        b = object.__new__(type(self))
        b.__dict__.update(self.__dict__)
        b.__dict__["distance"] = distance
        return b
