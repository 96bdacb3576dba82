"""Readable reference of the Lee SE(3) controller, for tests only.

The production path is :class:`sim.controller.LeeKernel` (component-major, ~55 numpy operations
per step). This module keeps a direct, row-major transcription of the same equations (see the
docstring of :mod:`sim.controller`) that the tests compare the kernel against:

* :func:`lee_control` -- collective thrust ``f (B,)`` and body torque ``M (B, 3)``;
* :func:`mix` -- motor thrusts from ``(f, M)`` with per-motor saturation;
* :func:`motor_commands` -- both, for one vehicle's parameters and gains.
"""

from __future__ import annotations

import numpy as np

from sim.controller import LeeGains
from sim.vehicle import GRAVITY, VehicleParams


def lee_control(
    gains: LeeGains, mass: float, inertia, pos, vel, R, omega, ref_pos, ref_vel, ref_acc, b1c, omega_d, domega_d
) -> tuple[np.ndarray, np.ndarray]:
    """Collective thrust ``f (B,)`` [N] and body torque ``M (B, 3)`` [N m].

    Args:
        pos, vel: measured position, velocity (B, 3) (world). R: measured attitude (B, 3, 3).
        omega: measured body rate (B, 3). ref_pos, ref_vel, ref_acc: reference (B, 3).
        b1c: desired heading direction (B, 3), ``(cos yaw, sin yaw, 0)``.
        omega_d, domega_d: feed-forward body rate / angular acceleration (B, 3) (zeros: off).
    """
    J = np.asarray(inertia, dtype=float)
    kx, kv = np.asarray(gains.kx), np.asarray(gains.kv)
    kR, kW = np.asarray(gains.kR), np.asarray(gains.kOmega)
    F = -kx * (pos - ref_pos) - kv * (vel - ref_vel) + mass * (ref_acc + [0.0, 0.0, GRAVITY])
    f = np.einsum("bi,bi->b", F, R[:, :, 2])  # F . R e3
    b3 = F / np.linalg.norm(F, axis=1, keepdims=True)
    b2 = np.cross(b3, b1c)
    b2 /= np.linalg.norm(b2, axis=1, keepdims=True)
    Rd = np.stack([np.cross(b2, b3), b2, b3], axis=-1)  # columns b1, b2, b3
    Et = np.einsum("bki,bkj->bij", R, Rd)  # R^T R_d
    E = np.swapaxes(Et, 1, 2) - Et  # R_d^T R - R^T R_d
    eR = 0.5 * np.stack([E[:, 2, 1], E[:, 0, 2], E[:, 1, 0]], axis=-1)
    Wc = np.einsum("bij,bj->bi", Et, omega_d)  # R^T R_d W_d
    dWc = np.einsum("bij,bj->bi", Et, domega_d)
    M = -kR * eR - kW * (omega - Wc) + np.cross(omega, J * omega) - J * (np.cross(omega, Wc) - dWc)
    return f, M


def mix(f, M, allocation_inv, max_motor_thrust: float) -> np.ndarray:
    """Motor thrust commands (B, 4) [N] for thrust ``f (B,)`` and torque ``M (B, 3)``, each
    clipped to ``[0, max_motor_thrust]`` (plain per-motor saturation, as in RotorS)."""
    w = np.concatenate([np.asarray(f, dtype=float)[:, None], M], axis=1)
    return np.clip(w @ np.asarray(allocation_inv).T, 0.0, max_motor_thrust)


def motor_commands(
    params: VehicleParams, gains: LeeGains, pos, vel, R, omega, ref_pos, ref_vel, ref_acc, b1c, omega_d, domega_d
) -> np.ndarray:
    """(B, 4) saturated motor thrusts of :func:`lee_control` + :func:`mix` for one vehicle type."""
    f, M = lee_control(
        gains, params.mass, params.inertia, pos, vel, R, omega, ref_pos, ref_vel, ref_acc, b1c, omega_d, domega_d
    )
    return mix(f, M, np.linalg.inv(params.allocation), params.max_motor_thrust)
