"""Lee-Leok-McClamroch SE(3) geometric tracking controller (z-up), vectorized over B vehicles.

T. Lee, M. Leok, N. H. McClamroch, "Geometric tracking control of a quadrotor UAV on SE(3)",
CDC 2010, written for a z-up world frame (thrust along +b3, gravity along -e3):

    F_d   = -kx e_x - kv e_v + m (a_d + g e3)            desired force (world)
    f     = F_d . R e3                                   collective thrust
    b3_d  = F_d / |F_d|,  b2_d = b3_d x b1_c / |.|,  b1_d = b2_d x b3_d,  b1_c = (cos yaw, sin yaw, 0)
    e_R   = 1/2 vee(R_d^T R - R^T R_d),   e_W = W - R^T R_d W_d
    M     = -kR e_R - kW e_W + W x J W - J (hat(W) R^T R_d W_d - R^T R_d dW_d)

The feed-forward body rate ``W_d`` and angular acceleration ``dW_d`` come from the reference's
jerk and snap through differential flatness (:func:`flat_feedforward`, exact derivatives of the
same frame construction applied to ``a_d + g e3``); either can be switched off (RotorS and the
Crazyflie firmware drop ``dW_d``). Everything here is a pure function of arrays ``(B, ...)``;
:class:`LeeController` only caches the constant arrays. The controller does not model drag.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Union

import numpy as np

from .vehicle import GRAVITY, VehicleParams, read_table

__all__ = ["LeeGains", "load_gains", "hat", "quat_to_rotmat", "flat_feedforward", "lee_control", "mix",
           "LeeController", "LeeKernel", "flat_feedforward_cm"]


@dataclass(frozen=True)
class LeeGains:
    """Controller gains in SI units (see ``sim/params/crazyflie2_lee.toml``).

    Attributes:
        kx [N/m], kv [N s/m], kR [N m/rad], kOmega [N m s/rad]: per-axis gains (3,).
        feedforward_rate: use W_d from jerk. feedforward_angular_acceleration: use dW_d from snap.
    """

    kx: tuple[float, float, float]
    kv: tuple[float, float, float]
    kR: tuple[float, float, float]
    kOmega: tuple[float, float, float]
    feedforward_rate: bool = True
    feedforward_angular_acceleration: bool = True
    name: str = ""


def load_gains(name_or_path: Union[str, Path, LeeGains] = "crazyflie2") -> LeeGains:
    """Gains of vehicle ``name`` from ``sim/params/<name>_lee.toml`` (or a TOML path).

    Raises ValueError naming file and key on unknown, missing or non-positive gains."""
    if isinstance(name_or_path, LeeGains):
        return name_or_path
    path, table, raw = read_table(name_or_path, suffix="_lee", what="controller gains for")
    known = {f.name for f in fields(LeeGains)} - {"name"}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ValueError(f"{path}: unknown key(s) {unknown} in [{table}] (known: {sorted(known)})")
    kw: dict = {"name": table}
    for key in ("kx", "kv", "kR", "kOmega"):
        v = raw.get(key)
        if (not isinstance(v, list) or len(v) != 3
                or not all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) and c > 0
                           for c in v)):
            raise ValueError(f"{path}: [{table}].{key} must be a list of 3 positive numbers, got {v!r}")
        kw[key] = tuple(float(c) for c in v)
    for key in ("feedforward_rate", "feedforward_angular_acceleration"):
        if key in raw:
            if not isinstance(raw[key], bool):
                raise ValueError(f"{path}: [{table}].{key} must be true or false, got {raw[key]!r}")
            kw[key] = raw[key]
    return LeeGains(**kw)


# ---------------------------------------------------------------------------- small kernels
def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (..., 3) arrays."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(a.shape if a.shape == b.shape else np.broadcast_shapes(a.shape, b.shape))
    np.subtract(a1 * b2, a2 * b1, out=out[..., 0])
    np.subtract(a2 * b0, a0 * b2, out=out[..., 1])
    np.subtract(a0 * b1, a1 * b0, out=out[..., 2])
    return out


def bmm(A: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Batched ``A @ X`` for A (B, 3, 3) and X (B, 3, n) as three broadcast multiply-adds
    (much faster than ``np.matmul`` or reductions on tiny matrices)."""
    out = A[:, :, 0, None] * X[:, None, 0, :]
    out += A[:, :, 1, None] * X[:, None, 1, :]
    out += A[:, :, 2, None] * X[:, None, 2, :]
    return out


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("...i,...i->...", a, b)


_VEE_ROW, _VEE_COL = np.array([2, 0, 1]), np.array([1, 2, 0])
_HAT_IDX = np.array([[0, 2, 1], [2, 0, 0], [1, 0, 0]])
_HAT_SIGN = np.array([[0.0, -1.0, 1.0], [1.0, 0.0, -1.0], [-1.0, 1.0, 0.0]])


def hat(v: np.ndarray) -> np.ndarray:
    """Skew matrices (..., 3, 3) with ``hat(v) @ u = v x u`` for vectors (..., 3)."""
    return v[..., _HAT_IDX] * _HAT_SIGN


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) (body -> world) of unit quaternions (..., 4) in (w, x, y, z).

    Computed component-major (contiguous rows of length B, the fast layout for numpy) and
    returned as a transposed view."""
    qT = np.ascontiguousarray(np.moveaxis(np.asarray(q, dtype=float), -1, 0))
    w, x, y, z = qT
    R = np.empty((3, 3) + qT.shape[1:])
    xx, yy, zz = x * x, y * y, z * z
    np.subtract(1.0, 2.0 * (yy + zz), out=R[0, 0])
    np.subtract(1.0, 2.0 * (xx + zz), out=R[1, 1])
    np.subtract(1.0, 2.0 * (xx + yy), out=R[2, 2])
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    np.multiply(2.0, xy - wz, out=R[0, 1])
    np.multiply(2.0, xy + wz, out=R[1, 0])
    np.multiply(2.0, xz + wy, out=R[0, 2])
    np.multiply(2.0, xz - wy, out=R[2, 0])
    np.multiply(2.0, yz - wx, out=R[1, 2])
    np.multiply(2.0, yz + wx, out=R[2, 1])
    return np.moveaxis(R, (0, 1), (-2, -1))


def _normalize_d2(v, vd, vdd):
    """Unit vector u = v/|v| and its first two time derivatives, given v, v', v'' (..., 3)."""
    n = np.sqrt(_dot(v, v))[..., None]
    u = v / n
    n1 = _dot(u, vd)[..., None]
    ud = (vd - u * n1) / n
    n2 = (_dot(ud, vd) + _dot(u, vdd))[..., None]
    udd = (vdd - 2.0 * ud * n1 - u * n2) / n
    return u, ud, udd


def flat_feedforward(acc, jerk, snap, yaw) -> tuple[np.ndarray, np.ndarray]:
    """Body rate W_d and angular acceleration dW_d (..., 3) [rad/s, rad/s^2] of the desired
    frame along a reference with acceleration, jerk, snap (..., 3) and constant ``yaw (...)``.

    The frame is Lee's construction applied to the thrust direction ``a + g e3``:
    ``z = (a + g e3)/|.|``, ``y = z x c / |.|`` with ``c = (cos yaw, sin yaw, 0)``, ``x = y x z``.
    Rates follow from ``hat(W) = R^T R'``: ``W = (-z'.y, z'.x, x'.y)``.
    """
    t = np.array(acc, dtype=float, copy=True)
    t[..., 2] += GRAVITY
    c = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(np.asarray(yaw, dtype=float))], axis=-1)
    c = np.broadcast_to(c, t.shape)
    z, zd, zdd = _normalize_d2(t, jerk, snap)
    y, yd, ydd = _normalize_d2(_cross(z, c), _cross(zd, c), _cross(zdd, c))
    x = _cross(y, z)
    xd = _cross(yd, z) + _cross(y, zd)
    xdd = _cross(ydd, z) + 2.0 * _cross(yd, zd) + _cross(y, zdd)
    W = np.stack([-_dot(zd, y), _dot(zd, x), _dot(xd, y)], axis=-1)
    dW = np.stack([-(_dot(zdd, y) + _dot(zd, yd)), _dot(zdd, x) + _dot(zd, xd), _dot(xdd, y) + _dot(xd, yd)],
                  axis=-1)
    return W, dW


def _dot_cm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot product of component-major vectors (3, ...)."""
    out = a[0] * b[0]
    out += a[1] * b[1]
    out += a[2] * b[2]
    return out


def _normalize_d2_cm(v, vd, vdd):
    """:func:`_normalize_d2` for component-major vectors (3, ...)."""
    n = np.sqrt(_dot_cm(v, v))
    u = v / n
    n1 = _dot_cm(u, vd)
    ud = vd - u * n1
    ud /= n
    n2 = _dot_cm(ud, vd)
    n2 += _dot_cm(u, vdd)
    udd = vdd - 2.0 * ud * n1
    udd -= u * n2
    udd /= n
    return u, ud, udd


def _cross_c_cm(a, c, s):
    """a x (c, s, 0) for component-major a (3, ...)."""
    out = np.empty(a.shape)
    np.multiply(a[2], -s, out=out[0])
    np.multiply(a[2], c, out=out[1])
    np.subtract(a[0] * s, a[1] * c, out=out[2])
    return out


def flat_feedforward_cm(acc, jerk, snap, c, s) -> tuple[np.ndarray, np.ndarray]:
    """:func:`flat_feedforward` on component-major arrays: ``acc, jerk, snap (3, ...)`` and the
    heading as ``c = cos(yaw), s = sin(yaw)`` broadcastable to ``(...)``; returns ``W, dW (3, ...)``.
    The same operations in the same order, so it agrees with :func:`flat_feedforward` to rounding."""
    t = np.array(acc, dtype=float, copy=True)
    t[2] += GRAVITY
    z, zd, zdd = _normalize_d2_cm(t, jerk, snap)
    y, yd, ydd = _normalize_d2_cm(_cross_c_cm(z, c, s), _cross_c_cm(zd, c, s), _cross_c_cm(zdd, c, s))
    x = _cross_cm(y, z)
    xd = _cross_cm(yd, z)
    xd += _cross_cm(y, zd)
    xdd = _cross_cm(ydd, z)
    xdd += 2.0 * _cross_cm(yd, zd)
    xdd += _cross_cm(y, zdd)
    W = np.empty(t.shape)
    dW = np.empty(t.shape)
    np.negative(_dot_cm(zd, y), out=W[0])
    W[1] = _dot_cm(zd, x)
    W[2] = _dot_cm(xd, y)
    np.negative(_dot_cm(zdd, y) + _dot_cm(zd, yd), out=dW[0])
    np.add(_dot_cm(zdd, x), _dot_cm(zd, xd), out=dW[1])
    np.add(_dot_cm(xdd, y), _dot_cm(xd, yd), out=dW[2])
    return W, dW


def _cross_cm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of component-major vectors (3, B)."""
    out = np.empty(a.shape)
    np.subtract(a[1] * b[2], a[2] * b[1], out=out[0])
    np.subtract(a[2] * b[0], a[0] * b[2], out=out[1])
    np.subtract(a[0] * b[1], a[1] * b[0], out=out[2])
    return out


def _cm(x: np.ndarray) -> np.ndarray:
    """(B, 3) -> contiguous component-major (3, B)."""
    return np.ascontiguousarray(x.T)


def lee_control(gains: LeeGains, mass: float, inertia, pos, vel, R, omega, ref_pos, ref_vel, ref_acc,
                b1c, omega_d, domega_d) -> tuple[np.ndarray, np.ndarray]:
    """Collective thrust ``f (B,)`` [N] and body torque ``M (B, 3)`` [N m].

    Args:
        pos, vel: measured position, velocity (B, 3) (world). R: measured attitude (B, 3, 3).
        omega: measured body rate (B, 3). ref_pos, ref_vel, ref_acc: reference (B, 3).
        b1c: desired heading direction (B, 3), ``(cos yaw, sin yaw, 0)``.
        omega_d, domega_d: feed-forward body rate / angular acceleration (B, 3) (zeros: off).

    This is the hot path: computed component-major ((3, B) vectors, (3, 3, B) matrices), where
    every numpy operation runs over contiguous rows of length B.
    """
    J = np.asarray(inertia)[:, None]
    kx, kv = np.asarray(gains.kx)[:, None], np.asarray(gains.kv)[:, None]
    kR, kW = np.asarray(gains.kR)[:, None], np.asarray(gains.kOmega)[:, None]
    Rc = np.ascontiguousarray(np.moveaxis(R, 0, -1))  # (3, 3, B)
    W, Wd, dWd = _cm(omega), _cm(omega_d), _cm(domega_d)
    F = mass * _cm(ref_acc) - kx * (_cm(pos) - _cm(ref_pos)) - kv * (_cm(vel) - _cm(ref_vel))
    F[2] += mass * GRAVITY
    f = F[0] * Rc[0, 2] + F[1] * Rc[1, 2] + F[2] * Rc[2, 2]
    Rd = np.empty_like(Rc)  # columns b1, b2, b3
    b3 = np.divide(F, np.sqrt(F[0] * F[0] + F[1] * F[1] + F[2] * F[2]), out=Rd[:, 2])
    c, s_ = b1c[:, 0], b1c[:, 1]
    b2 = Rd[:, 1]
    np.multiply(b3[2], -s_, out=b2[0])  # b3 x (c, s, 0)
    np.multiply(b3[2], c, out=b2[1])
    np.subtract(b3[0] * s_, b3[1] * c, out=b2[2])
    b2 /= np.sqrt(b2[0] * b2[0] + b2[1] * b2[1] + b2[2] * b2[2])
    Rd[:, 0] = _cross_cm(b2, b3)
    # Et = R^T R_d:  Et[i, j] = sum_k R[k, i] Rd[k, j]
    Et = Rc[0][:, None] * Rd[0][None]
    Et += Rc[1][:, None] * Rd[1][None]
    Et += Rc[2][:, None] * Rd[2][None]
    eR = 0.5 * np.stack([Et[1, 2] - Et[2, 1], Et[2, 0] - Et[0, 2], Et[0, 1] - Et[1, 0]])
    Wc = Et[:, 0] * Wd[0] + Et[:, 1] * Wd[1] + Et[:, 2] * Wd[2]  # R^T R_d W_d
    dWc = Et[:, 0] * dWd[0] + Et[:, 1] * dWd[1] + Et[:, 2] * dWd[2]
    M = _cross_cm(W, J * W) - kR * eR - kW * (W - Wc) - J * (_cross_cm(W, Wc) - dWc)
    return f, M.T


def mix(f, M, allocation_inv, max_motor_thrust: float) -> np.ndarray:
    """Motor thrust commands (B, 4) [N] for thrust ``f (B,)`` and torque ``M (B, 3)``, each
    clipped to ``[0, max_motor_thrust]`` (plain per-motor saturation, as in RotorS)."""
    w = np.empty((4, len(f)))
    w[0], w[1:] = f, M.T
    out = (allocation_inv @ w).T
    return np.clip(out, 0.0, max_motor_thrust, out=out)


class LeeController:
    """Caches constants for :func:`lee_control` + :func:`mix` for one vehicle type.

    ``motor_commands(pos, vel, R, omega, ref_pos, ref_vel, ref_acc, b1c, omega_d, domega_d)``
    returns (B, 4) saturated motor thrust commands [N]; ``feedforward(acc, jerk, snap, yaw)``
    returns the (possibly zeroed) feed-forward terms according to the gains' switches.
    """

    def __init__(self, params: VehicleParams, gains: LeeGains):
        self.params, self.gains = params, gains
        self.allocation_inv = np.linalg.inv(params.allocation)
        self.fmax = params.max_motor_thrust

    def feedforward(self, acc, jerk, snap, yaw) -> tuple[np.ndarray, np.ndarray]:
        W, dW = flat_feedforward(acc, jerk, snap, yaw)
        if not self.gains.feedforward_rate:
            W = np.zeros_like(W)
        if not self.gains.feedforward_angular_acceleration:
            dW = np.zeros_like(dW)
        return W, dW

    def motor_commands(self, pos, vel, R, omega, ref_pos, ref_vel, ref_acc, b1c, omega_d, domega_d):
        f, M = lee_control(self.gains, self.params.mass, self.params.inertia, pos, vel, R, omega,
                           ref_pos, ref_vel, ref_acc, b1c, omega_d, domega_d)
        return mix(f, M, self.allocation_inv, self.fmax)


class LeeKernel:
    """:func:`lee_control` + :func:`mix` for the simulator's hot path, with the per-step work cut
    to ~55 numpy operations on component-major arrays (no transposes, no per-call constants).

    The reference enters as two per-step arrays prepared for a whole chunk of steps at once by
    :meth:`prepare`: ``A = m (a_d + g e3) + kx p_d + kv v_d`` (so ``F_d = A - kx p - kv v``) and
    ``Wdd = [W_d, dW_d]``. :meth:`commands` then needs only the measurement. Same equations as
    :func:`lee_control`, so the result agrees with it to rounding (tested).
    """

    _P1, _P2 = np.array([1, 2, 0]), np.array([2, 0, 1])
    _ER_A, _ER_B = np.array([5, 6, 1]), np.array([7, 2, 3])  # eR = (Et12-Et21, Et20-Et02, Et01-Et10)/2

    def __init__(self, params: VehicleParams, gains: LeeGains, B: int):
        self.B, self.mass = B, float(params.mass)
        col = lambda x: np.asarray(x, dtype=float)[:, None]
        self.kx, self.kv, self.J = col(gains.kx), col(gains.kv), col(params.inertia)
        self.half_kR, self.kW = 0.5 * col(gains.kR), col(gains.kOmega)
        self.allocation_inv = np.linalg.inv(params.allocation)
        self.fmax = float(params.max_motor_thrust)
        self._Rd = np.empty((3, 3, B))  # Rd[k, j] = component k of b_j
        self._Q = np.empty((3, 3, B))   # columns J W, W_c, dW_c
        self._w = np.empty((4, B))      # f, M
        self.set_heading(np.zeros(B))

    def set_heading(self, yaw: np.ndarray) -> None:
        """Commanded heading ``yaw (B,)`` [rad] (b1c = (cos, sin, 0))."""
        self._c, self._s = np.cos(yaw), np.sin(yaw)
        self._ms = -self._s
        self._csz = np.stack([self._c, self._s, np.zeros_like(self._c)])

    def prepare(self, ref_pos, ref_vel, ref_acc, omega_d, domega_d):
        """Per-step reference terms for a chunk of n steps from component-major inputs
        ``(3, n, B)`` -> ``A (n, 3, B)``, ``Wdd (n, 3, 2, B)`` (both contiguous)."""
        A = self.mass * ref_acc
        A += self.kx[:, :, None] * ref_pos
        A += self.kv[:, :, None] * ref_vel
        A[2] += self.mass * GRAVITY
        Wdd = np.empty((ref_pos.shape[1], 3, 2, self.B))
        Wdd[:, :, 0] = omega_d.transpose(1, 0, 2)
        Wdd[:, :, 1] = domega_d.transpose(1, 0, 2)
        return np.ascontiguousarray(A.transpose(1, 0, 2)), Wdd

    def commands(self, p, v, R, W, A, Wdd) -> np.ndarray:
        """Saturated motor thrusts ``(4, B)`` [N] (a reused buffer) from the measurement
        ``p, v, W (3, B)``, ``R (3, 3, B)`` and one step's ``A (3, B)``, ``Wdd (3, 2, B)``."""
        sqrt, mul = np.sqrt, np.multiply
        F = A - self.kx * p
        F -= self.kv * v
        w, Rd, Q = self._w, self._Rd, self._Q
        (F * R[:, 2]).sum(0, out=w[0])  # f = F . R e3
        b3 = np.divide(F, sqrt((F * F).sum(0)), out=Rd[:, 2])
        b2 = Rd[:, 1]  # b3 x (c, s, 0)
        mul(b3[2], self._ms, out=b2[0])
        mul(b3[2], self._c, out=b2[1])
        np.subtract(b3[0] * self._s, b3[1] * self._c, out=b2[2])
        n2 = sqrt((b2 * b2).sum(0))
        b2 /= n2
        # b1 = b2 x b3 = (c - b3 (b3 . c)) / |b3 x c|
        b1 = np.subtract(self._csz, b3 * (b3[0] * self._c + b3[1] * self._s), out=Rd[:, 0])
        b1 /= n2
        # Et = R^T Rd: Et[i, j] = sum_k R[k, i] Rd[k, j]
        Et = R[0][:, None] * Rd[0]
        Et += R[1][:, None] * Rd[1]
        Et += R[2][:, None] * Rd[2]
        Etf = Et.reshape(9, -1)
        eR = Etf[self._ER_A] - Etf[self._ER_B]
        # [W_c, dW_c] = Et [W_d, dW_d]
        WcdWc = Q[:, 1:]
        mul(Et[:, 0, None], Wdd[0], out=WcdWc)
        WcdWc += Et[:, 1, None] * Wdd[1]
        WcdWc += Et[:, 2, None] * Wdd[2]
        mul(self.J, W, out=Q[:, 0])
        # W x [J W, W_c]
        P1, P2 = self._P1, self._P2
        X = Q[:, :2]
        cr = W[P1][:, None] * X[P2]
        cr -= W[P2][:, None] * X[P1]
        # M = W x JW - kR eR - kW (W - W_c) - J (W x W_c - dW_c)
        M = np.subtract(Q[:, 2], cr[:, 1], out=w[1:])
        M *= self.J
        M += cr[:, 0]
        M -= self.half_kR * eR
        M += self.kW * (Q[:, 1] - W)
        out = self.allocation_inv @ w
        np.maximum(out, 0.0, out=out)
        return np.minimum(out, self.fmax, out=out)
