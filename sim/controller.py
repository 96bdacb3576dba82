"""Lee-Leok-McClamroch SE(3) geometric tracking controller (z-up), vectorized over B vehicles.

T. Lee, M. Leok, N. H. McClamroch, "Geometric tracking control of a quadrotor UAV on SE(3)",
CDC 2010, written for a z-up world frame (thrust along +b3, gravity along -e3):

    F_d   = -kx e_x - kv e_v + m (a_d + g e3)            desired force (world)
    f     = F_d . R e3                                   collective thrust
    b3_d  = F_d / |F_d|,  b2_d = b3_d x b1_c / |.|,  b1_d = b2_d x b3_d,  b1_c = (cos yaw, sin yaw, 0)
    e_R   = 1/2 vee(R_d^T R - R^T R_d),   e_W = W - R^T R_d W_d
    M     = -kR e_R - kW e_W + W x J W - J (hat(W) R^T R_d W_d - R^T R_d dW_d)

followed by mixing: motor thrusts ``= A^-1 [f, M]`` (``A`` = :attr:`VehicleParams.allocation`),
each clipped to ``[0, max_motor_thrust]`` (plain per-motor saturation, as in RotorS).

The feed-forward body rate ``W_d`` and angular acceleration ``dW_d`` come from the reference's
jerk and snap through differential flatness (:func:`flat_feedforward_cm`, exact derivatives of
the same frame construction applied to ``a_d + g e3``); either can be switched off (RotorS and
the Crazyflie firmware drop ``dW_d``). The controller does not model drag.

:class:`LeeKernel` is the one implementation (the simulator's hot path). Everything is
component-major: vectors ``(3, ...)``, matrices ``(3, 3, ...)`` with the batch last, so every
numpy operation runs over contiguous rows of length B. A readable row-major transcription of
the equations lives in ``tests/reference_lee.py``; the tests check that both agree.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Union

import numpy as np

from torch_mppi import validate

from .vehicle import GRAVITY, VehicleParams, read_table

__all__ = ["LeeGains", "load_gains", "quat_to_rotmat", "flat_feedforward_cm", "LeeKernel"]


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
    known = {f.name for f in fields(LeeGains)} - {"name"}
    gain_keys = ("kx", "kv", "kR", "kOmega")
    path, table, raw = read_table(
        name_or_path, suffix="_lee", what="controller gains for", known=known, required=gain_keys
    )
    kw: dict = {"name": table}
    for key in gain_keys:
        kw[key] = validate.vec3(raw[key], f"{path}: [{table}].{key}", positive=True)
    for key in ("feedforward_rate", "feedforward_angular_acceleration"):
        if key in raw:
            kw[key] = validate.boolean(raw[key], f"{path}: [{table}].{key}")
    return LeeGains(**kw)


# ---------------------------------------------------------------------------- small kernels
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


def _dot_cm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot product of component-major vectors (3, ...)."""
    out = a[0] * b[0]
    out += a[1] * b[1]
    out += a[2] * b[2]
    return out


def _cross_cm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of component-major vectors (3, ...)."""
    out = np.empty(a.shape)
    np.subtract(a[1] * b[2], a[2] * b[1], out=out[0])
    np.subtract(a[2] * b[0], a[0] * b[2], out=out[1])
    np.subtract(a[0] * b[1], a[1] * b[0], out=out[2])
    return out


def _cross_c_cm(a, c, s):
    """a x (c, s, 0) for component-major a (3, ...)."""
    out = np.empty(a.shape)
    np.multiply(a[2], -s, out=out[0])
    np.multiply(a[2], c, out=out[1])
    np.subtract(a[0] * s, a[1] * c, out=out[2])
    return out


def _normalize_d2_cm(v, vd, vdd):
    """Unit vector u = v/|v| and its first two time derivatives, given component-major
    v, v', v'' (3, ...)."""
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


def flat_feedforward_cm(acc, jerk, snap, c, s) -> tuple[np.ndarray, np.ndarray]:
    """Body rate W_d and angular acceleration dW_d ``(3, ...)`` [rad/s, rad/s^2] of the desired
    frame along a reference with component-major acceleration, jerk, snap ``(3, ...)`` and a
    constant heading given as ``c = cos(yaw), s = sin(yaw)`` broadcastable to ``(...)``.

    The frame is Lee's construction applied to the thrust direction ``a + g e3``:
    ``z = (a + g e3)/|.|``, ``y = z x b1c / |.|`` with ``b1c = (c, s, 0)``, ``x = y x z``.
    Rates follow from ``hat(W) = R^T R'``: ``W = (-z'.y, z'.x, x'.y)``.
    """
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


class LeeKernel:
    """The Lee controller + mixing for B vehicles (module doc), with the per-step work cut to
    ~55 numpy operations on component-major arrays (no transposes, no per-call constants).

    The reference enters as two per-step arrays prepared for a whole chunk of steps at once by
    :meth:`prepare`: ``A = m (a_d + g e3) + kx p_d + kv v_d`` (so ``F_d = A - kx p - kv v``) and
    ``Wdd = [W_d, dW_d]`` (flatness feed-forward, zeroed where the gains switch it off).
    :meth:`commands` then needs only the measurement. Tested against the readable transcription
    in ``tests/reference_lee.py``.

    Attributes:
        cos_yaw, sin_yaw: (B,) commanded heading (read-only; set with :meth:`set_heading`).
        allocation_inv: (4, 4) inverse of the vehicle's allocation matrix. fmax: motor saturation [N].
    """

    _P1, _P2 = np.array([1, 2, 0]), np.array([2, 0, 1])
    _ER_A, _ER_B = np.array([5, 6, 1]), np.array([7, 2, 3])  # eR = (Et12-Et21, Et20-Et02, Et01-Et10)/2

    def __init__(self, params: VehicleParams, gains: LeeGains, B: int):
        self.B, self.mass, self.gains = B, float(params.mass), gains
        col = lambda x: np.asarray(x, dtype=float)[:, None]
        self.kx, self.kv, self.J = col(gains.kx), col(gains.kv), col(params.inertia)
        self.half_kR, self.kW = 0.5 * col(gains.kR), col(gains.kOmega)
        self.allocation_inv = np.linalg.inv(params.allocation)
        self.fmax = float(params.max_motor_thrust)
        self._Rd = np.empty((3, 3, B))  # Rd[k, j] = component k of b_j
        self._Q = np.empty((3, 3, B))  # columns J W, W_c, dW_c
        self._w = np.empty((4, B))  # f, M
        self.set_heading(np.zeros(B))

    @property
    def cos_yaw(self) -> np.ndarray:
        """(B,) cosine of the commanded heading."""
        return self._c

    @property
    def sin_yaw(self) -> np.ndarray:
        """(B,) sine of the commanded heading."""
        return self._s

    def set_heading(self, yaw: np.ndarray) -> None:
        """Commanded heading ``yaw (B,)`` [rad] (b1c = (cos, sin, 0))."""
        self._c, self._s = np.cos(yaw), np.sin(yaw)
        self._ms = -self._s
        self._csz = np.stack([self._c, self._s, np.zeros_like(self._c)])

    def feedforward(self, acc, jerk, snap) -> tuple[np.ndarray, np.ndarray]:
        """:func:`flat_feedforward_cm` at the commanded heading for component-major
        ``acc, jerk, snap (3, n, B)``, zeroed where the gains switch a term off."""
        W, dW = flat_feedforward_cm(acc, jerk, snap, self._c, self._s)
        if not self.gains.feedforward_rate:
            W[:] = 0.0
        if not self.gains.feedforward_angular_acceleration:
            dW[:] = 0.0
        return W, dW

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
        out = self.mix(w)
        np.maximum(out, 0.0, out=out)
        return np.minimum(out, self.fmax, out=out)

    def mix(self, w: np.ndarray) -> np.ndarray:
        """Motor thrusts ``(4, B)`` (unsaturated) of the total thrust and torques ``w (4, B)``."""
        return self.allocation_inv @ w
