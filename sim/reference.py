"""The commanded reference of B vehicles: min-jerk splines evaluated at control steps.

:class:`SplineReference` holds the current trajectories (``torch_mppi.trajectory`` convention)
in the component-major layout of the step loop of :class:`sim.fly.QuadrotorBatch` and evaluates
position, velocity, acceleration, jerk and snap at whole control steps, many at once.
"""

from __future__ import annotations

import numpy as np
import torch

from torch_mppi.trajectory import sample_basis

__all__ = ["SplineReference"]


class SplineReference:
    """Commanded splines of B vehicles at control period ``dt`` [s].

    After :meth:`set` the reference time is 0 at control step ``start``; after ``P*T`` the end
    position is held (zero velocity and higher derivatives).
    """

    def __init__(self, B: int, dt: float):
        self.B, self.dt = B, dt

    def set(self, c: np.ndarray, T: float, start: int) -> None:
        """New trajectories ``c (B, P, 6, 3)`` (float64) with segment duration ``T`` [s], starting
        at control step ``start``."""
        self._coeffs_cm = np.ascontiguousarray(c.reshape(self.B, -1, 3).transpose(2, 1, 0))  # (3, 6P, B)
        self._P, self._T = c.shape[1], T
        self._start = start

    def state_dict(self) -> dict:
        """The current reference (a copy)."""
        return {"coefficients_cm": self._coeffs_cm.copy(), "P": self._P, "T": self._T, "start": self._start}

    def load_state_dict(self, state: dict) -> None:
        self._coeffs_cm = np.ascontiguousarray(state["coefficients_cm"], dtype=np.float64)
        self._P, self._T, self._start = int(state["P"]), float(state["T"]), int(state["start"])

    def basis(self, steps: np.ndarray) -> np.ndarray:
        """Spline basis (5, n, 6P) of the current reference at control ``steps (n,)``."""
        t = (steps - self._start) * self.dt
        horizon = self._P * self._T
        basis = sample_basis(
            self._P, self._T, torch.from_numpy(np.clip(t, 0.0, horizon)), order=4, dtype=torch.float64
        ).numpy()  # (5, n, 6P)
        beyond = t > horizon
        if beyond.any():
            basis[1:, beyond] = 0.0
        return basis

    def derivatives_cm(self, basis: np.ndarray) -> np.ndarray:
        """Reference (5, 3, n, B) (component-major): pos, vel, acc, jerk, snap from the
        :meth:`basis` ``(5, n, 6P)`` of n steps.

        Computed as 15 small matrix products whose size stays below OpenBLAS' threading
        threshold: a threaded BLAS call leaves its worker threads spinning, which on a
        2-core machine slows the whole step loop down."""
        n, k = basis.shape[1], basis.shape[-1]
        out = np.empty((5, 3, n, self.B))
        rows = max(1, int(2e5 // (k * self.B)))
        for d in range(5):
            for i in range(3):
                for r0 in range(0, n, rows):
                    np.matmul(basis[d, r0 : r0 + rows], self._coeffs_cm[i], out=out[d, i, r0 : r0 + rows])
        return out

    def at(self, step: int) -> np.ndarray:
        """pos, vel, acc, jerk, snap (5, 3, B) at control step ``step``."""
        return self.derivatives_cm(self.basis(np.array([step])))[:, :, 0]
