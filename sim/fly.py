"""Batched flight of commanded min-jerk trajectories in MuJoCo.

:class:`QuadrotorBatch` is the reusable, stateful simulator (the closed loop drives it):
B vehicles in one ``MjModel`` (:func:`sim.vehicle.build_mjcf`), each step

1. odometry (:class:`sim.sensors.Odometry`) measures the true state (noise, divisor, delay);
2. the Lee controller (:class:`sim.controller.LeeController`) turns measurement + reference into
   saturated motor thrust commands (B, 4);
3. per physics step the lagged motor thrusts (:class:`sim.vehicle.MotorModel`) give thrust along
   body z and body torque, plus body-frame linear drag, written into ``qfrc_applied``; ``mj_step``.

Performance (the hot path, ~100 numpy operations per step independent of B): the reference, its
flatness feed-forward and the controller's reference terms are computed for a chunk of steps
at once (:meth:`sim.controller.LeeKernel.prepare`); per step the true state is copied once into
component-major arrays ``(3, B)`` that odometry, :class:`sim.controller.LeeKernel` and the force
computation share; odometry noise is drawn in blocks; MuJoCo stages that compute nothing for
this model (constraint solver without contacts, damping) are disabled; and no BLAS call is
large enough to start OpenBLAS worker threads (they spin and steal the second core).

Collision detection: exact ``World.signed_distance`` of the vehicle sphere (obstacles and the
flight-volume boundary), evaluated on the true position after every control step (in one
batched call per chunk of steps). A collision *event* is entering contact (distance < 0) after
having been clear by more than ``release`` (default 2 mm; hysteresis against chattering of real
contacts). Ghost obstacles (default) never touch the dynamics; ``physical=True`` makes them real
MuJoCo contacts (the same detector counts the events).

Divergence: a vehicle whose tilt exceeds ``tilt_limit`` or whose state is not finite is frozen
at its last valid state (zero velocity), flagged, and a message is recorded; outputs never
contain NaN.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from torch_mppi.trajectory import sample_basis

from .controller import LeeController, LeeGains, LeeKernel, flat_feedforward_cm, load_gains
from .sensors import Odometry, OdometryNoise
from .vehicle import GRAVITY, MotorModel, VehicleParams, build_mjcf, build_site_motor_mjcf, load_vehicle

__all__ = ["VehicleState", "ReferenceState", "CollisionEvent", "Recording", "FlightResult",
           "QuadrotorBatch", "fly", "symmetric_hausdorff", "random_min_jerk"]


@dataclass(frozen=True)
class VehicleState:
    """True (or initial) state of B vehicles: ``pos, vel (B, 3)`` [m, m/s] world frame,
    ``quat (B, 4)`` (w, x, y, z) body -> world, ``omega (B, 3)`` [rad/s] body frame."""

    pos: np.ndarray
    vel: np.ndarray
    quat: np.ndarray
    omega: np.ndarray


@dataclass(frozen=True)
class ReferenceState:
    """Commanded state at one instant: ``pos, vel, acc, jerk, snap (B, 3)``, ``yaw (B,)``."""

    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    jerk: np.ndarray
    snap: np.ndarray
    yaw: np.ndarray


@dataclass(frozen=True)
class CollisionEvent:
    """Vehicle ``vehicle`` entered contact at simulated ``time`` [s] at true ``position`` (3,)
    with ``obstacle`` (a ``World.names`` entry or ``"bounds"`` for the flight volume)."""

    vehicle: int
    time: float
    position: tuple[float, float, float]
    obstacle: str


@dataclass(frozen=True)
class Recording:
    """What one :meth:`QuadrotorBatch.advance` recorded at the record rate.

    ``t (K,)`` simulated times [s] (on the record grid, in ``(t_start, t_end]``); true
    ``pos, vel (B, K, 3)``, ``quat (B, K, 4)``; ``commanded_pos, commanded_vel (B, K, 3)``;
    ``distance (B, K)`` signed clearance of the collision sphere (inf without a world);
    ``events``: collision events in time order; ``diverged (B,)`` at the end.
    """

    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    quat: np.ndarray
    commanded_pos: np.ndarray
    commanded_vel: np.ndarray
    distance: np.ndarray
    events: tuple[CollisionEvent, ...]
    diverged: np.ndarray


@dataclass(frozen=True)
class FlightResult:
    """Result of :func:`fly`: ``t (K,)``; ``commanded_pos, commanded_vel, flown_pos, flown_vel
    (B, K, 3)``; ``diverged, collided (B,)`` bools; ``events``; ``messages`` (one line each)."""

    t: np.ndarray
    commanded_pos: np.ndarray
    commanded_vel: np.ndarray
    flown_pos: np.ndarray
    flown_vel: np.ndarray
    diverged: np.ndarray
    collided: np.ndarray
    events: tuple[CollisionEvent, ...] = ()
    messages: tuple[str, ...] = ()

    def hausdorff(self) -> np.ndarray:
        """(B,) symmetric Hausdorff distance between commanded and flown positions [m]."""
        return symmetric_hausdorff(self.commanded_pos, self.flown_pos)


def _positive_int(x, name: str) -> int:
    if isinstance(x, bool) or not isinstance(x, (int, np.integer)) or x < 1:
        raise ValueError(f"{name} must be a positive integer, got {x!r}")
    return int(x)


def _array(x, name: str, shape: tuple) -> np.ndarray:
    a = np.asarray(x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else x, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} must be finite")
    return a


def _yaw_quat(yaw: np.ndarray) -> np.ndarray:
    q = np.zeros((len(yaw), 4))
    q[:, 0], q[:, 3] = np.cos(yaw / 2), np.sin(yaw / 2)
    return q


class QuadrotorBatch:
    """B simulated quadrotors flying commanded references (see module doc).

    Args:
        B: number of vehicles. vehicle: name/path for :func:`sim.vehicle.load_vehicle` (or
            ``VehicleParams``). noise: :class:`OdometryNoise` (``None``: perfect odometry).
        seed: seeds the odometry noise generator. world: optional ``torch_mppi.world.World``.
        physical: real contacts with the world's obstacles and boundary planes.
        gains: name/path for :func:`sim.controller.load_gains` or ``LeeGains`` (default: vehicle's).
        tilt_limit: divergence threshold on the angle between body z and world z [rad].
        record_rate: [Hz]; must divide the control rate.
        site_motors: (B = 1 only) use the four-site-actuator MJCF instead of applied forces.
        release: clearance [m] a vehicle must regain before a new collision event counts.

    After construction the vehicles hover at the origin; call :meth:`reset`.
    """

    def __init__(self, B: int, vehicle="crazyflie2", noise: OdometryNoise | None = None, seed: int = 0,
                 world=None, physical: bool = False, gains=None, tilt_limit: float = math.radians(80.0),
                 record_rate: float = 100.0, site_motors: bool = False, release: float = 0.002):
        self.B = _positive_int(B, "B")
        self.params: VehicleParams = load_vehicle(vehicle)
        p = self.params
        self.gains: LeeGains = load_gains(p.name if gains is None else gains)
        if not (0.0 < float(tilt_limit) <= math.pi):
            raise ValueError(f"tilt_limit must be in (0, pi] rad, got {tilt_limit!r}")
        self.cos_tilt_limit = math.cos(float(tilt_limit))
        ratio = p.control_rate / float(record_rate) if record_rate and record_rate > 0 else -1.0
        if ratio < 1 or abs(ratio - round(ratio)) > 1e-6:
            raise ValueError(f"record_rate must be positive and divide control_rate {p.control_rate} Hz, "
                             f"got {record_rate!r}")
        self.record_div = int(round(ratio))
        if site_motors and self.B != 1:
            raise ValueError(f"site_motors=True needs B=1, got B={B}")
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool):
            raise ValueError(f"seed must be an integer, got {seed!r}")
        self.world, self.physical, self.site_motors = world, bool(physical), bool(site_motors)
        self.release = float(release)
        self.dt = 1.0 / p.control_rate
        zeros = np.zeros((self.B, 3))
        xml = (build_site_motor_mjcf(p, zeros[0], world, physical) if site_motors
               else build_mjcf(p, zeros, world, physical))
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        self._qpos = self.data.qpos.reshape(self.B, 7)
        self._qvel = self.data.qvel.reshape(self.B, 6)
        self._qfrc = self.data.qfrc_applied.reshape(self.B, 6)
        self._xmat = self.data.xmat[1:].reshape(self.B, 3, 3)  # vehicle bodies are 1..B
        self._disable_unused_stages()
        # component-major copies of the true state, refreshed after each mj_step1 (hot path)
        self._qpos_cm, self._qvel_cm = np.empty((7, self.B)), np.empty((6, self.B))
        self._R_cm = np.empty((3, 3, self.B))
        self._prev_qpos = self._qpos_cm.T  # state at the start of the current step (a view)
        self._qfrc_lin_cm = self._qfrc[:, :3].T
        self.controller = LeeController(p, self.gains)
        self.kernel = LeeKernel(p, self.gains, self.B)
        self.motors = MotorModel(p, self.B)
        self.rng = np.random.default_rng(int(seed))
        self.odometry = Odometry(noise, self.B, p.control_rate, self.rng)
        self._neg_drag = -np.asarray(p.drag)
        self._neg_drag_cm = self._neg_drag[:, None]
        self._tilt_s = (1.0 - self.cos_tilt_limit) / 2.0  # tilt ok  <=>  qx^2 + qy^2 < _tilt_s
        self._weight = np.array([0.0, 0.0, p.mass * GRAVITY])
        self.reset(zeros)

    def _disable_unused_stages(self) -> None:
        """Skip MuJoCo pipeline stages that compute nothing for this model (same physics): the
        constraint solver without contacts/equalities/limits, and damping terms (passive
        dampers, implicit Euler damping) when no dof is damped."""
        m, bits = self.model, mujoco.mjtDisableBit
        flags = 0
        if (not self.physical and m.neq == 0 and m.ntendon == 0 and not m.jnt_limited.any()
                and (m.opt.disableflags & bits.mjDSBL_CONTACT or m.ngeom == 0)):
            flags |= bits.mjDSBL_CONSTRAINT
        if not m.dof_damping.any() and m.ntendon == 0:
            flags |= bits.mjDSBL_DAMPER | bits.mjDSBL_EULERDAMP
        m.opt.disableflags |= int(flags)

    # ------------------------------------------------------------------ state handling
    def reset(self, position, yaw=None) -> None:
        """Hover at ``position (B, 3)`` [m] with heading ``yaw (B,)`` [rad] (default 0): zero
        velocity, motors at hover thrust, time 0, reference = hold ``position``; clears flags."""
        pos = _array(position, "position", (self.B, 3))
        yaw = np.zeros(self.B) if yaw is None else _array(yaw, "yaw", (self.B,))
        self.set_state(VehicleState(pos, np.zeros((self.B, 3)), _yaw_quat(yaw), np.zeros((self.B, 3))))

    def set_state(self, state: VehicleState) -> None:
        """Start from an arbitrary true ``state`` (motors at hover thrust); time 0; reference =
        hold the state's position with its heading; flags, events and messages cleared."""
        B = self.B
        pos = _array(state.pos, "state.pos", (B, 3))
        vel = _array(state.vel, "state.vel", (B, 3))
        quat = _array(state.quat, "state.quat", (B, 4))
        omega = _array(state.omega, "state.omega", (B, 3))
        norm = np.linalg.norm(quat, axis=1, keepdims=True)
        if (norm < 1e-9).any():
            raise ValueError("state.quat must be non-zero quaternions (w, x, y, z)")
        quat = quat / norm
        mujoco.mj_resetData(self.model, self.data)
        self._qpos[:, :3], self._qpos[:, 3:] = pos, quat
        self._qvel[:, :3], self._qvel[:, 3:] = vel, omega
        mujoco.mj_forward(self.model, self.data)
        self.motors.thrust[:] = self.params.hover_thrust / 4.0
        self._command_cm = np.full((4, B), self.params.hover_thrust / 4.0)
        self._command = self._command_cm.T
        if self.site_motors:
            self.data.act[:] = self.params.hover_thrust / 4.0
        self.step_count = 0
        self.diverged = np.zeros(B, bool)
        self.collided = np.zeros(B, bool)
        self.events: list[CollisionEvent] = []
        self.messages: list[str] = []
        self._frozen_qpos = self._qpos.copy()
        self._prev_qpos[:] = self._qpos
        self._in_contact = self._distance(pos[None])[0] < 0 if self.world is not None else np.zeros(B, bool)
        heading = np.arctan2(2 * (quat[:, 0] * quat[:, 3] + quat[:, 1] * quat[:, 2]),
                             1 - 2 * (quat[:, 2] ** 2 + quat[:, 3] ** 2))
        self.yaw = heading
        self.kernel.set_heading(heading)
        self._b1c = np.stack([np.cos(heading), np.sin(heading), np.zeros(B)], axis=1)
        hold = np.zeros((B, 1, 6, 3))
        hold[:, 0, 0] = pos
        self._set_reference(hold, 1.0)
        self.odometry.reset(pos.copy(), vel.copy(), quat.copy(), omega.copy())

    @property
    def time(self) -> float:
        """Simulated time since the last reset [s]."""
        return self.step_count * self.dt

    @property
    def state(self) -> VehicleState:
        """Copy of the true state (B, ...) now."""
        return VehicleState(self._qpos[:, :3].copy(), self._qvel[:, :3].copy(),
                            self._qpos[:, 3:].copy(), self._qvel[:, 3:].copy())

    # ------------------------------------------------------------------ reference
    def set_reference(self, coefficients, T: float) -> None:
        """Command new trajectories: ``coefficients (B, P, 6, 3)`` (paper convention, float64
        internally) with segment duration ``T`` [s]. Reference time restarts at 0 now; after
        ``P*T`` the end position is held (zero velocity and higher derivatives)."""
        c = coefficients
        if isinstance(c, torch.Tensor):
            c = c.detach().cpu().numpy()
        c = np.asarray(c, dtype=np.float64)
        if c.ndim != 4 or c.shape[0] != self.B or c.shape[2:] != (6, 3):
            raise ValueError(f"coefficients must have shape (B={self.B}, P, 6, 3), got {c.shape}")
        if not np.isfinite(c).all():
            raise ValueError("coefficients must be finite")
        try:
            T = float(T)
        except (TypeError, ValueError):
            raise ValueError(f"T must be a positive number of seconds, got {T!r}") from None
        if not math.isfinite(T) or T <= 0:
            raise ValueError(f"T must be a positive number of seconds, got {T!r}")
        self._set_reference(c, T)

    def _set_reference(self, c: np.ndarray, T: float) -> None:
        self._coeffs = np.ascontiguousarray(c.reshape(self.B, -1, 3).transpose(1, 0, 2)).reshape(-1, 3 * self.B)
        self._coeffs_cm = np.ascontiguousarray(c.reshape(self.B, -1, 3).transpose(2, 1, 0))  # (3, 6P, B)
        self._P, self._T = c.shape[1], T
        self._ref_start = self.step_count

    def _reference_at(self, steps: np.ndarray) -> np.ndarray:
        """Reference (n, 5, B, 3): pos, vel, acc, jerk, snap at absolute control ``steps (n,)``."""
        n = len(steps)
        ref = self._basis(steps).reshape(5 * n, -1) @ self._coeffs  # (5n, 3B)
        return np.ascontiguousarray(ref.reshape(5, n, self.B, 3).transpose(1, 0, 2, 3))

    def _basis(self, steps: np.ndarray) -> np.ndarray:
        """Spline basis (5, n, 6P) of the current reference at control ``steps (n,)``."""
        t = (steps - self._ref_start) * self.dt
        horizon = self._P * self._T
        basis = sample_basis(self._P, self._T, torch.from_numpy(np.clip(t, 0.0, horizon)), order=4,
                             dtype=torch.float64).numpy()  # (5, n, 6P)
        beyond = t > horizon
        if beyond.any():
            basis[1:, beyond] = 0.0
        return basis

    def _reference_cm(self, basis: np.ndarray) -> np.ndarray:
        """Reference (5, 3, n, B) (component-major): pos, vel, acc, jerk, snap from the
        :meth:`_basis` ``(5, n, 6P)`` of n steps.

        Computed as 15 small matrix products whose size stays below OpenBLAS' threading
        threshold: a threaded BLAS call leaves its worker threads spinning, which on a
        2-core machine slows the whole step loop down."""
        n, k = basis.shape[1], basis.shape[-1]
        out = np.empty((5, 3, n, self.B))
        rows = max(1, int(2e5 // (k * self.B)))
        for d in range(5):
            for i in range(3):
                for r0 in range(0, n, rows):
                    np.matmul(basis[d, r0:r0 + rows], self._coeffs_cm[i], out=out[d, i, r0:r0 + rows])
        return out

    @property
    def reference(self) -> ReferenceState:
        """The commanded state at the current time."""
        r = self._reference_at(np.array([self.step_count]))[0]
        return ReferenceState(*(r[i].copy() for i in range(5)), yaw=self.yaw.copy())

    # ------------------------------------------------------------------ stepping
    def _refresh_cm(self) -> None:
        """Component-major copies of qpos, qvel and the true attitude (after mj_step1)."""
        np.copyto(self._qpos_cm, self._qpos.T)
        np.copyto(self._qvel_cm, self._qvel.T)
        np.copyto(self._R_cm, self._xmat.transpose(1, 2, 0))

    def _apply_forces(self) -> None:
        """qfrc_applied from motor thrusts (fast variant) and body-frame drag; kinematics current
        and :meth:`_refresh_cm` done: force = R (-diag(drag) R^T v + f e3), torque = body M."""
        R, v = self._R_cm, self._qvel_cm[:3]
        vb = (R * v[:, None]).sum(0)  # R^T v
        vb *= self._neg_drag_cm
        if self.site_motors:
            (R * vb).sum(1, out=self._qfrc_lin_cm)
        else:
            w = self.motors.wrench_cm()
            vb[2] += w[0]
            (R * vb).sum(1, out=self._qfrc_lin_cm)
            self._qfrc[:, 3:] = w[1:].T
            self.motors.update_cm(self._command_cm)
        if self._any_frozen:
            self._qfrc[self.diverged] = np.r_[self._weight, 0.0, 0.0, 0.0]

    def _control_step(self, A: np.ndarray, Wdd: np.ndarray) -> None:
        """One control step with the prepared reference terms ``A (3, B)``, ``Wdd (3, 2, B)``
        (:meth:`LeeKernel.prepare`)."""
        m, d, odo = self.model, self.data, self.odometry
        mujoco.mj_step1(m, d)  # kinematics of the current state: xmat = true attitude
        self._refresh_cm()
        q, qv = self._qpos_cm, self._qvel_cm
        odo.update_cm(self.step_count, q[:3], qv[:3], q[3:], self._R_cm, qv[3:])
        self._command_cm = self.kernel.commands(odo._p, odo._v, odo._R, odo._w, A, Wdd)
        self._command = self._command_cm.T
        if self.site_motors:
            d.ctrl[:] = self._command[0]
        for sub in range(self.params.substeps):
            if sub:
                mujoco.mj_step1(m, d)
                np.copyto(self._qvel_cm, self._qvel.T)
                np.copyto(self._R_cm, self._xmat.transpose(1, 2, 0))
            self._apply_forces()
            mujoco.mj_step2(m, d)
        self.step_count += 1
        self._check_divergence()

    def _check_divergence(self) -> None:
        q = self._qpos
        s = q[:, 4] * q[:, 4]
        s += q[:, 5] * q[:, 5]
        if self._any_frozen:
            q[self.diverged] = self._frozen_qpos[self.diverged]
            self._qvel[self.diverged] = 0.0
            ok = (s < self._tilt_s) | self.diverged
        else:
            ok = s < self._tilt_s
        if not ok.all():
            cos_tilt = 1.0 - 2.0 * s
            bad = ~(cos_tilt > self.cos_tilt_limit) & ~self.diverged
            self._freeze(bad, cos_tilt)

    def _freeze(self, bad: np.ndarray, cos_tilt: np.ndarray) -> None:
        q = self._qpos
        for i in np.flatnonzero(bad):
            if np.isfinite(cos_tilt[i]):
                why = (f"tilt {math.degrees(math.acos(max(-1.0, min(1.0, cos_tilt[i])))):.0f} deg exceeds "
                       f"tilt_limit {math.degrees(math.acos(self.cos_tilt_limit)):.0f} deg")
            else:
                why = "non-finite state"
            self.messages.append(f"vehicle {i}: diverged at t = {self.time:.3f} s ({why}); "
                                 f"stopped at its last valid state")
        self._frozen_qpos[bad] = self._prev_qpos[bad]
        self.diverged = self.diverged | bad
        q[bad] = self._frozen_qpos[bad]
        self._qvel[bad] = 0.0

    @property
    def _any_frozen(self) -> bool:
        return self._diverged_any

    @property
    def diverged(self) -> np.ndarray:
        """(B,) bool: vehicles stopped after diverging."""
        return self._diverged

    @diverged.setter
    def diverged(self, value: np.ndarray) -> None:
        self._diverged = value
        self._diverged_any = bool(value.any())

    def _chunk_steps(self) -> int:
        # ~16k vehicle-steps per chunk: the chunk's reference arrays (3, n, B) stay cache-sized
        return int(min(500, max(4, 16384 // self.B)))

    def advance(self, duration: float) -> Recording:
        """Fly ``duration`` [s] (a whole number of control periods) and record at the record rate.

        Returns the :class:`Recording` of the samples whose times lie in ``(t_start, t_end]``.
        """
        try:
            duration = float(duration)
        except (TypeError, ValueError):
            raise ValueError(f"duration must be a number of seconds, got {duration!r}") from None
        n = int(round(duration / self.dt)) if math.isfinite(duration) else -1
        if n < 0 or abs(n * self.dt - duration) > 1e-6 * max(1.0, duration):
            raise ValueError(f"duration must be >= 0 and a multiple of the control period {self.dt:g} s, "
                             f"got {duration!r}")
        start, n_events = self.step_count, len(self.events)
        rec_steps = [s for s in range(start + 1, start + n + 1) if s % self.record_div == 0]
        K = len(rec_steps)
        out = {k: np.empty((K, self.B, d)) for k, d in (("pos", 3), ("vel", 3), ("quat", 4),
                                                         ("cpos", 3), ("cvel", 3))}
        dist = np.full((K, self.B), np.inf)
        k_rec, chunk = 0, self._chunk_steps()
        basis_steps = chunk * max(1, 500 // chunk)
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            for c0 in range(start, start + n, chunk):
                m = min(chunk, start + n - c0)
                if (c0 - start) % basis_steps == 0:  # one spline-basis evaluation per ~500 steps
                    b0 = c0
                    basis = self._basis(np.arange(c0, min(c0 + basis_steps, start + n) + 1))
                ref = self._reference_cm(basis[:, c0 - b0:c0 - b0 + m + 1])  # (5, 3, m+1, B)
                r = ref[:, :, :m]
                W, dW = flat_feedforward_cm(r[2], r[3], r[4], self.kernel._c, self.kernel._s)
                if not self.gains.feedforward_rate:
                    W[:] = 0.0
                if not self.gains.feedforward_angular_acceleration:
                    dW[:] = 0.0
                A, Wdd = self.kernel.prepare(r[0], r[1], r[2], W, dW)
                trail = np.empty((m, self.B, 3)) if self.world is not None else None
                for j in range(m):
                    self._control_step(A[j], Wdd[j])
                    if trail is not None:
                        trail[j] = self._qpos[:, :3]
                    if self.step_count % self.record_div == 0:
                        out["pos"][k_rec] = self._qpos[:, :3]
                        out["vel"][k_rec] = self._qvel[:, :3]
                        out["quat"][k_rec] = self._qpos[:, 3:]
                        out["cpos"][k_rec], out["cvel"][k_rec] = ref[0, :, j + 1].T, ref[1, :, j + 1].T
                        k_rec += 1
                if self.world is not None:
                    d = self._detect(c0, trail)
                    rec = [i for i, s in enumerate(range(c0 + 1, c0 + m + 1)) if s % self.record_div == 0]
                    dist[k_rec - len(rec):k_rec] = d[rec]
        t = np.asarray(rec_steps, dtype=float) * self.dt
        sw = lambda a: np.ascontiguousarray(a.transpose(1, 0, 2))  # (K, B, d) -> (B, K, d)
        return Recording(t, sw(out["pos"]), sw(out["vel"]), sw(out["quat"]), sw(out["cpos"]),
                         sw(out["cvel"]), np.ascontiguousarray(dist.T), tuple(self.events[n_events:]),
                         self.diverged.copy())

    # ------------------------------------------------------------------ collisions
    def _distance(self, points: np.ndarray) -> np.ndarray:
        d = self.world.signed_distance(torch.from_numpy(points), self.params.collision_radius)
        return d.numpy()

    def _detect(self, c0: int, trail: np.ndarray) -> np.ndarray:
        """Collision events along ``trail (m, B, 3)`` (true positions after steps c0+1..c0+m)."""
        d = self._distance(trail)  # (m, B)
        inside, clear = d < 0.0, d > self.release
        contact = self._in_contact
        if not (contact.any() or inside.any()):
            return d
        for j in range(len(d)):
            new = inside[j] & ~contact
            if new.any():
                self._record_events(c0 + j + 1, trail[j], new)
            contact = (contact | inside[j]) & ~clear[j]
        self._in_contact = contact
        return d

    def _record_events(self, step: int, pos: np.ndarray, new: np.ndarray) -> None:
        idx = np.flatnonzero(new)
        which, _ = self.world.nearest_obstacle(torch.from_numpy(pos[idx]))
        for i, w in zip(idx, which.tolist()):
            name = "bounds" if w < 0 else self.world.names[w]
            self.events.append(CollisionEvent(int(i), step * self.dt, tuple(float(c) for c in pos[i]), name))
            self.collided[i] = True


# ---------------------------------------------------------------------------- one-shot API
def fly(coefficients, T: float, initial_state: VehicleState | None = None, noise: OdometryNoise | None = None,
        seed: int = 0, vehicle="crazyflie2", world=None, record_rate: float = 100.0, hold_time: float = 0.0,
        physical: bool = False, gains=None, tilt_limit: float = math.radians(80.0)) -> FlightResult:
    """Fly B commanded trajectories at once and record commanded vs flown paths.

    Args:
        coefficients: (B, P, 6, 3) min-jerk coefficients (``torch_mppi.trajectory`` convention).
        T: segment duration [s]. initial_state: true start state (default: hover at each
            trajectory's start point, yaw 0). noise: odometry noise (``None``: perfect).
        seed: noise seed. vehicle, world, physical, gains, tilt_limit: see :class:`QuadrotorBatch`.
        record_rate: [Hz]. hold_time: extra time [s] flown after ``P*T`` holding the end point.

    Returns:
        :class:`FlightResult` with ``K = round((P*T + hold_time) * record_rate) + 1`` samples from
        ``t = 0``.
    """
    c = coefficients.detach().cpu().numpy() if isinstance(coefficients, torch.Tensor) else coefficients
    c = np.asarray(c, dtype=np.float64)
    if c.ndim != 4 or c.shape[2:] != (6, 3) or c.shape[0] < 1:
        raise ValueError(f"coefficients must have shape (B, P, 6, 3), got {c.shape}")
    if not np.isfinite(c).all():
        raise ValueError("coefficients must be finite")
    sim = QuadrotorBatch(c.shape[0], vehicle=vehicle, noise=noise, seed=seed, world=world, physical=physical,
                         gains=gains, tilt_limit=tilt_limit, record_rate=record_rate)
    if initial_state is None:
        sim.reset(c[:, 0, 0])
    else:
        sim.set_state(initial_state)
    sim.set_reference(c, T)
    duration = sim.dt * round((c.shape[1] * float(T) + float(hold_time)) / sim.dt)
    r0, s0 = sim.reference, sim.state
    rec = sim.advance(duration)
    cat = lambda a, b: np.concatenate([a[:, None], b], axis=1)
    return FlightResult(t=np.r_[0.0, rec.t], commanded_pos=cat(r0.pos, rec.commanded_pos),
                        commanded_vel=cat(r0.vel, rec.commanded_vel), flown_pos=cat(s0.pos, rec.pos),
                        flown_vel=cat(s0.vel, rec.vel), diverged=sim.diverged.copy(),
                        collided=sim.collided.copy(), events=tuple(sim.events), messages=tuple(sim.messages))


def symmetric_hausdorff(a, b, chunk: int = 64) -> np.ndarray:
    """Symmetric Hausdorff distance ``max(h(a, b), h(b, a))`` per batch element.

    Args:
        a: (B, K, 3) and b: (B, L, 3) point sequences (numpy or torch). chunk: batch rows per
            distance-matrix evaluation (bounds memory to chunk*K*L floats).

    Returns:
        (B,) float64 distances, equal to scipy's ``directed_hausdorff`` taken both ways.
    """
    a = a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a, dtype=np.float64)
    b = b.detach().cpu().numpy() if isinstance(b, torch.Tensor) else np.asarray(b, dtype=np.float64)
    if a.ndim != 3 or a.shape[-1] != 3 or a.shape[1] < 1:
        raise ValueError(f"a must have shape (B, K, 3), got {a.shape}")
    if b.ndim != 3 or b.shape[-1] != 3 or b.shape[0] != a.shape[0] or b.shape[1] < 1:
        raise ValueError(f"b must have shape (B={a.shape[0]}, L, 3), got {b.shape}")
    out = np.empty(a.shape[0])
    for s in range(0, a.shape[0], chunk):
        ta, tb = torch.from_numpy(np.ascontiguousarray(a[s:s + chunk], dtype=np.float64)), \
            torch.from_numpy(np.ascontiguousarray(b[s:s + chunk], dtype=np.float64))
        d = torch.cdist(ta, tb, compute_mode="donot_use_mm_for_euclid_dist")  # (c, K, L)
        out[s:s + chunk] = torch.maximum(d.amin(2).amax(1), d.amin(1).amax(1)).numpy()
    return out


def random_min_jerk(B: int, v_max: float, T: float = 2.5, P: int = 2, seed: int = 0, start=(0.0, 0.0, 1.0),
                    vertical_scale: float = 0.3) -> np.ndarray:
    """Random P-waypoint min-jerk trajectories from rest at ``start`` stopping at the last
    waypoint, scaled so each one's peak commanded speed is exactly ``v_max`` [m/s].

    Waypoint steps are Gaussian with the vertical component scaled by ``vertical_scale``. Since
    the spline is linear in the displacements, scaling them scales the speed exactly.

    Returns:
        (B, P, 6, 3) float64 coefficients.
    """
    from torch_mppi.trajectory import evaluate, min_jerk_coefficients

    B, P = _positive_int(B, "B"), _positive_int(P, "P")
    if not (math.isfinite(v_max) and v_max > 0):
        raise ValueError(f"v_max must be a positive speed in m/s, got {v_max!r}")
    steps = np.random.default_rng(seed).standard_normal((B, P, 3))
    steps[..., 2] *= vertical_scale
    zero = torch.zeros(B, 3, dtype=torch.float64)
    unit = min_jerk_coefficients(zero, zero, zero, torch.from_numpy(np.cumsum(steps, axis=1)), T)
    _, vel, *_ = evaluate(unit, T, torch.linspace(0.0, P * T, 50 * P + 1, dtype=torch.float64))
    # 50 samples per segment find the peak speed to ~0.05 %
    scale = v_max / vel.norm(dim=-1).amax(dim=-1)
    p0 = torch.as_tensor(start, dtype=torch.float64).expand(B, 3)
    wp = p0[:, None] + torch.from_numpy(np.cumsum(steps, axis=1)) * scale[:, None, None]
    return min_jerk_coefficients(p0, zero, zero, wp, T).numpy()
