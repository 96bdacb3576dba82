"""Batched flight of commanded min-jerk trajectories in MuJoCo.

:class:`QuadrotorBatch` is the reusable, stateful simulator (the closed loop drives it):
B vehicles in one ``MjModel`` (:func:`sim.vehicle.build_mjcf`), each step

1. odometry (:class:`sim.sensors.Odometry`) measures the true state (noise, divisor, delay);
2. the Lee controller (:class:`sim.controller.LeeKernel`) turns measurement + reference into
   saturated motor thrust commands (4, B);
3. per physics step the lagged motor thrusts (:class:`sim.vehicle.MotorModel`) give thrust along
   body z and body torque, plus body-frame linear drag, written into ``qfrc_applied``; ``mj_step``.

:class:`QuadrotorBatch` runs the step loop and composes parts with one job each:
:class:`sim.mjbatch.MjBatch` (the ``MjModel``/``MjData`` and the arrays the steps share),
:class:`sim.reference.SplineReference` (the commanded splines at control steps),
:class:`ContactMonitor` (collision events), :class:`DivergenceGuard` (freezing diverged
vehicles) and :class:`_Recorder` (the samples of one :meth:`QuadrotorBatch.advance`, with
:class:`ClearanceWindow` for the exact clearance).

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
contacts); its ``depth`` is the deepest penetration until the contact ends. Ghost obstacles
(default) never touch the dynamics; ``physical=True`` makes them real MuJoCo contacts (the same
detector counts the events).

Disturbances (:mod:`sim.disturbances`, ``disturbance=``): wind (mean + Dryden turbulence)
enters the drag as ``v - v_wind``; a payload changes the MJCF body's true mass, inertia and
centre of mass; a weak motor scales the achieved thrust of one motor; noisy odometry scales the
noise. The controller keeps the nominal parameters. ``None`` leaves every code path as without.

Divergence: a vehicle whose tilt exceeds ``tilt_limit`` or whose state is not finite is frozen
at its last valid state (zero velocity), flagged, and a message is recorded; outputs never
contain NaN.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from risk_models.hausdorff import symmetric_hausdorff
from torch_mppi import validate

from .controller import LeeGains, LeeKernel, load_gains
from .disturbances import Disturbance, Wind, load_disturbance
from .mjbatch import MjBatch
from .reference import SplineReference
from .sensors import Odometry, OdometryNoise
from .vehicle import GRAVITY, MotorModel, VehicleParams, load_vehicle

__all__ = [
    "VehicleState",
    "ReferenceState",
    "CollisionEvent",
    "Recording",
    "FlightResult",
    "QuadrotorBatch",
    "ContactMonitor",
    "DivergenceGuard",
    "ClearanceWindow",
    "fly",
    "symmetric_hausdorff",
    "random_min_jerk",
]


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
    with ``obstacle`` (a ``World.names`` entry or ``"bounds"`` for the flight volume).

    ``depth`` [m]: the deepest penetration (``-min`` signed clearance) of that contact, from
    entering it until it ends (clear by more than the release hysteresis) or the flight ends;
    the simulator's event list is updated as the contact deepens (a :class:`Recording` holds the
    events as they stood at the end of its :meth:`QuadrotorBatch.advance`)."""

    vehicle: int
    time: float
    position: tuple[float, float, float]
    obstacle: str
    depth: float = 0.0


@dataclass(frozen=True)
class Recording:
    """What one :meth:`QuadrotorBatch.advance` recorded at the record rate.

    ``t (K,)`` simulated times [s] (on the record grid, in ``(t_start, t_end]``); true
    ``pos, vel (B, K, 3)``, ``quat (B, K, 4)``; ``commanded_pos, commanded_vel (B, K, 3)``;
    ``events``: collision events in time order; ``diverged (B,)`` at the end.

    ``distance (B, K)``: the *minimum* signed clearance [m] of the collision sphere over every
    control step of the record interval ending at sample k (the steps after the previous record
    sample, possibly in an earlier ``advance``, up to and including this one), not the value at
    the sample instant. So the minimum of any recorded series equals the minimum over all
    control steps, and a contact (clearance < 0 at some control step) always shows as a
    negative entry. ``inf`` without a world.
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
        """(B,) symmetric Hausdorff distance between commanded and flown positions [m]
        (:func:`risk_models.hausdorff.symmetric_hausdorff`)."""
        return symmetric_hausdorff(self.commanded_pos, self.flown_pos)


def _yaw_quat(yaw: np.ndarray) -> np.ndarray:
    q = np.zeros((len(yaw), 4))
    q[:, 0], q[:, 3] = np.cos(yaw / 2), np.sin(yaw / 2)
    return q


def _checked_start(B: int, dt: float, hover_thrust: float, state: VehicleState, motor_thrust, time, heading):
    """:meth:`QuadrotorBatch.set_state`'s arguments checked: ``(pos, vel, unit quat, omega, motor
    thrusts (B, 4), control steps of time, heading or None)``; ValueError naming the field."""
    time = validate.number(time, "time", nonneg=True)
    if heading is not None:
        heading = validate.array(heading, "heading", (B,)).copy()
    steps = int(round(time / dt))
    if abs(steps * dt - time) > 1e-6 * max(1.0, time):
        validate.fail("time", f"a multiple of the control period {dt:g} s", time)
    pos = validate.array(state.pos, "state.pos", (B, 3))
    vel = validate.array(state.vel, "state.vel", (B, 3))
    quat = validate.array(state.quat, "state.quat", (B, 4))
    omega = validate.array(state.omega, "state.omega", (B, 3))
    norm = np.linalg.norm(quat, axis=1, keepdims=True)
    if (norm < 1e-9).any():
        validate.fail("state.quat", "non-zero quaternions (w, x, y, z)", quat)
    hover = np.full((B, 4), hover_thrust / 4.0)
    thrust = hover if motor_thrust is None else validate.array(motor_thrust, "motor_thrust", (B, 4))
    if (thrust < 0).any():
        validate.fail("motor_thrust", "non-negative thrusts [N]", thrust)
    return pos, vel, quat / norm, omega, thrust, steps, heading


# ---------------------------------------------------------------------------- small parts
class ContactMonitor:
    """Collision events of B vehicles from signed clearances, with release hysteresis.

    A vehicle is *in contact* from the step its clearance drops below 0 until it exceeds
    ``release`` [m]. Entering contact appends a :class:`CollisionEvent` (obstacle from
    ``world.nearest_obstacle``); while the contact lasts the event's ``depth`` follows the
    deepest penetration. A vehicle that starts inside an obstacle is in contact without an event.

    State: ``events`` (list, time order), ``collided (B,)``, ``in_contact (B,)``.
    """

    def __init__(self, world, B: int, release: float, dt: float):
        self.world, self.B, self.release, self.dt = world, B, release, dt
        self.reset(np.full(B, np.inf))

    def reset(self, distance: np.ndarray) -> None:
        """Forget all events; vehicles with ``distance (B,) < 0`` start in contact (no event)."""
        self.events: list[CollisionEvent] = []
        self.collided = np.zeros(self.B, bool)
        self.in_contact = distance < 0
        self._open = np.full(self.B, -1)  # index into events of each vehicle's ongoing contact
        self._depth = np.zeros(self.B)  # its deepest penetration so far

    def state_dict(self) -> dict:
        """The monitor's state (copies): the events as dicts, the contact flags and open contacts."""
        events = [dataclasses.asdict(e) for e in self.events]
        flags = {"collided": self.collided.copy(), "in_contact": self.in_contact.copy()}
        return {"events": events, **flags, "open": self._open.copy(), "depth": self._depth.copy()}

    def load_state_dict(self, state: dict) -> None:
        self.events = [CollisionEvent(**e) for e in state["events"]]
        self.collided, self.in_contact = np.array(state["collided"], bool), np.array(state["in_contact"], bool)
        self._open, self._depth = np.array(state["open"]), np.array(state["depth"], float)

    def update(self, first_step: int, trail: np.ndarray, d: np.ndarray) -> None:
        """Clearances ``d (m, B)`` at true positions ``trail (m, B, 3)`` after the control steps
        ``first_step .. first_step + m - 1``."""
        inside = d < 0.0
        contact = self.in_contact
        if not (contact.any() or inside.any()):
            return
        clear, depth, open_ = d > self.release, self._depth, self._open
        for j in range(len(d)):
            new = inside[j] & ~contact
            if new.any():
                self._open_events(first_step + j, trail[j], new, -d[j])
            tracked = open_ >= 0
            if tracked.any():
                np.maximum(depth, np.where(tracked, -d[j], 0.0), out=depth)
            contact = (contact | inside[j]) & ~clear[j]
            ended = tracked & ~contact
            if ended.any():
                self._write_depths(ended)
                open_[ended] = -1
        self._write_depths(open_ >= 0)
        self.in_contact = contact

    def _open_events(self, step: int, pos: np.ndarray, new: np.ndarray, depth: np.ndarray) -> None:
        idx = np.flatnonzero(new)
        which, _ = self.world.nearest_obstacle(torch.from_numpy(pos[idx]))
        for i, w in zip(idx, which.tolist()):
            name = "bounds" if w < 0 else self.world.names[w]
            self._open[i], self._depth[i] = len(self.events), float(depth[i])
            self.events.append(
                CollisionEvent(int(i), step * self.dt, tuple(float(c) for c in pos[i]), name, float(depth[i]))
            )
            self.collided[i] = True

    def _write_depths(self, which: np.ndarray) -> None:
        for i in np.flatnonzero(which):
            k, depth = int(self._open[i]), float(self._depth[i])
            if self.events[k].depth != depth:
                self.events[k] = dataclasses.replace(self.events[k], depth=depth)


class DivergenceGuard:
    """Freezes vehicles whose tilt exceeds ``tilt_limit`` [rad] or whose state is not finite.

    State: ``diverged (B,)``, ``any`` (``diverged.any()``), ``messages`` (one line per vehicle),
    the frozen poses; ``hold_wrench`` is the applied wrench that keeps a frozen vehicle still.
    """

    def __init__(self, B: int, tilt_limit: float, weight: float):
        self.B = B
        self.cos_tilt_limit = math.cos(tilt_limit)
        self._tilt_s = (1.0 - self.cos_tilt_limit) / 2.0  # tilt ok  <=>  qx^2 + qy^2 < _tilt_s
        self.hold_wrench = np.array([0.0, 0.0, weight, 0.0, 0.0, 0.0])
        self.reset(np.zeros((B, 7)))

    def reset(self, qpos: np.ndarray) -> None:
        """No vehicle diverged; messages cleared."""
        self.diverged = np.zeros(self.B, bool)
        self.any = False
        self.messages: list[str] = []
        self._frozen_qpos = qpos.copy()

    def state_dict(self) -> dict:
        """The guard's state (copies)."""
        return {"diverged": self.diverged.copy(), "messages": list(self.messages), "frozen": self._frozen_qpos.copy()}

    def load_state_dict(self, state: dict) -> None:
        self.diverged = np.array(state["diverged"], bool)
        self.any, self.messages = bool(self.diverged.any()), list(state["messages"])
        self._frozen_qpos = np.array(state["frozen"], float)

    def check(self, qpos: np.ndarray, qvel: np.ndarray, prev_qpos: np.ndarray, time: float) -> None:
        """After a control step: hold frozen vehicles, freeze newly diverged ones at ``prev_qpos``
        (their state before the step); ``qpos (B, 7)``, ``qvel (B, 6)`` are changed in place."""
        s = qpos[:, 4] * qpos[:, 4]
        s += qpos[:, 5] * qpos[:, 5]
        if self.any:
            qpos[self.diverged] = self._frozen_qpos[self.diverged]
            qvel[self.diverged] = 0.0
            ok = (s < self._tilt_s) | self.diverged
        else:
            ok = s < self._tilt_s
        if not ok.all():
            cos_tilt = 1.0 - 2.0 * s
            bad = ~(cos_tilt > self.cos_tilt_limit) & ~self.diverged
            self._freeze(bad, cos_tilt, qpos, qvel, prev_qpos, time)

    def _freeze(self, bad, cos_tilt, qpos, qvel, prev_qpos, time: float) -> None:
        for i in np.flatnonzero(bad):
            if np.isfinite(cos_tilt[i]):
                why = (
                    f"tilt {math.degrees(math.acos(max(-1.0, min(1.0, cos_tilt[i])))):.0f} deg exceeds "
                    f"tilt_limit {math.degrees(math.acos(self.cos_tilt_limit)):.0f} deg"
                )
            else:
                why = "non-finite state"
            self.messages.append(f"vehicle {i}: diverged at t = {time:.3f} s ({why}); stopped at its last valid state")
        self._frozen_qpos[bad] = prev_qpos[bad]
        self.diverged = self.diverged | bad
        self.any = bool(self.diverged.any())
        qpos[bad] = self._frozen_qpos[bad]
        qvel[bad] = 0.0


class ClearanceWindow:
    """Minimum clearance per record interval: the record sample at control step ``r * div``
    covers the steps ``(r - 1) * div + 1 .. r * div``. The running minimum of an interval that is
    not finished yet carries over to the next :meth:`take` (and so across ``advance`` calls)."""

    def __init__(self, B: int, record_div: int):
        self.record_div = record_div
        self.pending = np.full(B, np.inf)

    def reset(self) -> None:
        self.pending[:] = np.inf

    def state_dict(self) -> dict:
        return {"pending": self.pending.copy()}

    def load_state_dict(self, state: dict) -> None:
        self.pending = np.array(state["pending"], float)

    def take(self, first_step: int, d: np.ndarray) -> np.ndarray:
        """Clearances ``d (m, B)`` after the control steps ``first_step .. first_step + m - 1`` ->
        the minima ``(n, B)`` of the n record intervals that end among these steps."""
        m = len(d)
        ends = np.flatnonzero((np.arange(first_step, first_step + m) % self.record_div) == 0) + 1
        starts = np.r_[0, ends]
        if starts[-1] == m:
            starts = starts[:-1]
        seg = np.minimum.reduceat(d, starts, axis=0)
        seg[0] = np.minimum(seg[0], self.pending)
        n = len(ends)
        if n < len(seg):  # steps after the last record sample: carried over
            self.pending = seg[n].copy()
        else:
            self.pending = np.full(d.shape[1], np.inf)
        return seg[:n]


class _Recorder:
    """The K record samples of one :meth:`QuadrotorBatch.advance`, filled in time order."""

    def __init__(self, K: int, B: int):
        self.pos, self.vel, self.quat = np.empty((K, B, 3)), np.empty((K, B, 3)), np.empty((K, B, 4))
        self.cpos, self.cvel = np.empty((K, B, 3)), np.empty((K, B, 3))
        self.distance = np.full((K, B), np.inf)
        self.k = self.kd = 0

    def sample(self, qpos: np.ndarray, qvel: np.ndarray, ref_pos: np.ndarray, ref_vel: np.ndarray) -> None:
        """True ``qpos (B, 7)``, ``qvel (B, 6)`` and the commanded ``ref_pos, ref_vel (3, B)``."""
        k = self.k
        self.pos[k], self.vel[k], self.quat[k] = qpos[:, :3], qvel[:, :3], qpos[:, 3:]
        self.cpos[k], self.cvel[k] = ref_pos.T, ref_vel.T
        self.k = k + 1

    def clearance(self, minima: np.ndarray) -> None:
        """The next ``n`` samples' clearance minima ``(n, B)``."""
        self.distance[self.kd : self.kd + len(minima)] = minima
        self.kd += len(minima)

    def recording(self, t: np.ndarray, events, diverged: np.ndarray) -> Recording:
        sw = lambda a: np.ascontiguousarray(a.transpose(1, 0, 2))  # (K, B, d) -> (B, K, d)
        return Recording(
            t,
            sw(self.pos),
            sw(self.vel),
            sw(self.quat),
            sw(self.cpos),
            sw(self.cvel),
            np.ascontiguousarray(self.distance.T),
            tuple(events),
            diverged.copy(),
        )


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
        disturbance: a :class:`sim.disturbances.Disturbance` (or its name in
            ``sim/params/disturbances.toml``) acting on every vehicle: wind through the drag,
            true mass/inertia/centre of mass, motor thrust scale, odometry noise scale; the
            controller keeps the nominal parameters. ``None`` (default): undisturbed (exactly
            the flight without this argument). Turbulence is seeded by ``seed`` per vehicle.

    After construction the vehicles hover at the origin; call :meth:`reset`.
    """

    def __init__(
        self,
        B: int,
        vehicle="crazyflie2",
        noise: OdometryNoise | None = None,
        seed: int = 0,
        world=None,
        physical: bool = False,
        gains=None,
        tilt_limit: float = math.radians(80.0),
        record_rate: float = 100.0,
        site_motors: bool = False,
        release: float = 0.002,
        disturbance: Disturbance | str | None = None,
    ):
        self.B = B = validate.integer(B, "B", min=1)
        self.params: VehicleParams = load_vehicle(vehicle)
        p = self.params
        self.gains: LeeGains = load_gains(p.name if gains is None else gains)
        tilt_limit = validate.number(tilt_limit, "tilt_limit", positive=True, max=math.pi)
        record_rate = validate.number(record_rate, "record_rate", positive=True)
        ratio = p.control_rate / record_rate
        if ratio < 1 or abs(ratio - round(ratio)) > 1e-6:
            validate.fail("record_rate", f"a divisor of control_rate {p.control_rate:g} Hz", record_rate)
        self.record_div = int(round(ratio))
        if site_motors and B != 1:
            validate.fail("site_motors", f"False for B = {B} (site motors need B = 1)", site_motors)
        seed = validate.integer(seed, "seed", min=0)
        release = validate.number(release, "release", nonneg=True)
        self.world, self.physical, self.site_motors = world, bool(physical), bool(site_motors)
        self.dt = 1.0 / p.control_rate
        dist = self.disturbance = None if disturbance is None else load_disturbance(disturbance)
        inertial = dist.inertial(p) if dist is not None else None
        motor_scale = dist.motor_scale if dist is not None and dist.has_motor_fault else None
        if dist is not None:
            noise = dist.scaled_noise(noise)
        self._mj = MjBatch(p, B, world, self.physical, self.site_motors, inertial, motor_scale)
        self.model, self.data = self._mj.model, self._mj.data
        self._ref = SplineReference(B, self.dt)
        self._neg_drag_cm = -np.asarray(p.drag)[:, None]
        self.kernel = LeeKernel(p, self.gains, B)
        self.motors = MotorModel(p, B, motor_scale)
        self.odometry = Odometry(noise, B, p.control_rate, np.random.default_rng(seed))
        self.wind = Wind(dist, B, self.dt, seed) if dist is not None and dist.has_wind else None
        self.guard = DivergenceGuard(B, tilt_limit, (p.mass if inertial is None else inertial[0]) * GRAVITY)
        self.contacts = ContactMonitor(world, B, release, self.dt)
        self.clearance = ClearanceWindow(B, self.record_div)
        self.reset(np.zeros((B, 3)))

    @property
    def release(self) -> float:
        """Collision-event release hysteresis [m]."""
        return self.contacts.release

    @property
    def diverged(self) -> np.ndarray:
        """(B,) bool: vehicles stopped after diverging."""
        return self.guard.diverged

    @property
    def messages(self) -> list[str]:
        """One line per diverged vehicle since the last reset."""
        return self.guard.messages

    @property
    def events(self) -> list[CollisionEvent]:
        """Collision events since the last reset, in time order."""
        return self.contacts.events

    @property
    def collided(self) -> np.ndarray:
        """(B,) bool: vehicles with a collision event since the last reset."""
        return self.contacts.collided

    # ------------------------------------------------------------------ state handling
    def reset(self, position, yaw=None) -> None:
        """Hover at ``position (B, 3)`` [m] with heading ``yaw (B,)`` [rad] (default 0): zero
        velocity, motors at hover thrust, time 0, reference = hold ``position``; clears flags."""
        pos = validate.array(position, "position", (self.B, 3))
        yaw = np.zeros(self.B) if yaw is None else validate.array(yaw, "yaw", (self.B,))
        self.set_state(VehicleState(pos, np.zeros((self.B, 3)), _yaw_quat(yaw), np.zeros((self.B, 3))))

    def set_state(self, state: VehicleState, motor_thrust=None, time: float = 0.0, heading=None) -> None:
        """Start from an arbitrary true ``state``; reference = hold the state's position with its
        heading; flags, events and messages cleared. ``motor_thrust (B, 4)`` [N]: the motors'
        lagged thrusts (:attr:`motor_thrust` of another simulator, to continue its flight
        exactly); default hover thrust. ``time`` [s]: the clock's start (a whole number of control
        periods; default 0): it sets the phase of the record grid and of the odometry's
        decimation, so a flight continued from another simulator's :attr:`time` samples at the
        same instants. ``heading (B,)`` [rad]: the commanded heading the controller holds (another
        simulator's ``reference.yaw``); default the state's own yaw."""
        B = self.B
        pos, vel, quat, omega, thrust, steps, heading = _checked_start(
            B, self.dt, self.params.hover_thrust, state, motor_thrust, time, heading
        )
        mj = self._mj  # everything checked: only now is any state changed
        mj.place(pos, quat, vel, omega)
        self.motors.thrust = thrust
        self._command_cm = np.ascontiguousarray(thrust.T)
        if self.site_motors:
            self.data.act[:] = thrust.reshape(-1)
        self.step_count = steps
        self.guard.reset(mj.qpos)
        mj.prev_qpos[:] = mj.qpos
        self.contacts.reset(self._distance(pos[None])[0] if self.world is not None else np.full(B, np.inf))
        self.clearance.reset()
        if heading is None:
            heading = np.arctan2(
                2 * (quat[:, 0] * quat[:, 3] + quat[:, 1] * quat[:, 2]), 1 - 2 * (quat[:, 2] ** 2 + quat[:, 3] ** 2)
            )
        self.yaw = heading
        self.kernel.set_heading(heading)
        hold = np.zeros((B, 1, 6, 3))
        hold[:, 0, 0] = pos
        self._ref.set(hold, 1.0, self.step_count)
        self.odometry.reset(pos.copy(), vel.copy(), quat.copy(), omega.copy())
        if self.wind is not None:
            self.wind.reset()

    def state_dict(self) -> dict:
        """The flight's whole state as copies, every stateful part's ``state_dict`` (MuJoCo, the
        reference, motors, odometry and its noise generator, wind, divergence, contacts): with
        :meth:`load_state_dict` a simulator built with the same arguments continues it bit for bit."""
        clock = {"steps": self.step_count, "yaw": self.yaw.copy(), "command_cm": self._command_cm.copy()}
        return {**{name: part.state_dict() for name, part in _parts(self).items()}, "clock": clock}

    def load_state_dict(self, state: dict) -> None:
        """Continue the flight of a :meth:`state_dict`."""
        for name, part in _parts(self).items():
            part.load_state_dict(state[name])
        clock = state["clock"]
        self.step_count, self.yaw = int(clock["steps"]), np.array(clock["yaw"], float)
        self.kernel.set_heading(self.yaw)
        self._command_cm = np.array(clock["command_cm"], float)

    @property
    def wind_velocity(self) -> np.ndarray:
        """(B, 3) wind velocity [m/s] (world frame) acting now (zeros without wind)."""
        if self.wind is None:
            return np.zeros((self.B, 3))
        return self.wind.velocity_cm.T.copy()

    @property
    def time(self) -> float:
        """Simulated time [s]: since :meth:`reset`, or from :meth:`set_state`'s ``time``."""
        return self.step_count * self.dt

    @property
    def state(self) -> VehicleState:
        """Copy of the true state (B, ...) now."""
        qpos, qvel = self._mj.qpos, self._mj.qvel
        return VehicleState(qpos[:, :3].copy(), qvel[:, :3].copy(), qpos[:, 3:].copy(), qvel[:, 3:].copy())

    @property
    def motor_thrust(self) -> np.ndarray:
        """Copy of the motors' current (lagged) thrusts ``(B, 4)`` [N]: with :attr:`state`, what
        :meth:`set_state` needs to continue a flight."""
        return self.motors.thrust.copy()

    @property
    def measurement(self) -> VehicleState:
        """Copy of the odometry's current measurement (B, ...): what the controller sees now
        (noisy, decimated, delayed; after :meth:`reset` a measurement of the reset state)."""
        odo = self.odometry
        return VehicleState(odo.pos.copy(), odo.vel.copy(), odo.quat.copy(), odo.omega.copy())

    # ------------------------------------------------------------------ reference
    def set_reference(self, coefficients, T: float) -> None:
        """Command new trajectories: ``coefficients (B, P, 6, 3)`` (paper convention, float64
        internally) with segment duration ``T`` [s]. Reference time restarts at 0 now; after
        ``P*T`` the end position is held (zero velocity and higher derivatives)."""
        c = validate.array(coefficients, "coefficients", (self.B, None, 6, 3))
        self._ref.set(c, validate.number(T, "T", positive=True), self.step_count)

    @property
    def reference(self) -> ReferenceState:
        """The commanded state at the current time."""
        r = self._ref.at(self.step_count)  # (5, 3, B)
        return ReferenceState(*(np.ascontiguousarray(r[i].T) for i in range(5)), yaw=self.yaw.copy())

    # ------------------------------------------------------------------ stepping
    def _apply_forces(self) -> None:
        """qfrc_applied from motor thrusts (fast variant) and body-frame drag; kinematics current
        and the component-major copies refreshed (:meth:`sim.mjbatch.MjBatch.refresh_cm`):
        force = R (-diag(drag) R^T (v - v_wind) + f e3), torque = body M (force at the body
        origin: the free joint's translational dofs)."""
        mj = self._mj
        R, v = mj.R_cm, mj.qvel_cm[:3]
        if self.wind is not None:
            v = v - self.wind.velocity_cm
        vb = (R * v[:, None]).sum(0)  # R^T v
        vb *= self._neg_drag_cm
        if self.site_motors:
            (R * vb).sum(1, out=mj.qfrc_lin_cm)
        else:
            w = self.motors.wrench_cm()
            vb[2] += w[0]
            (R * vb).sum(1, out=mj.qfrc_lin_cm)
            mj.qfrc[:, 3:] = w[1:].T
            self.motors.update_cm(self._command_cm)
        if self.guard.any:
            mj.qfrc[self.guard.diverged] = self.guard.hold_wrench

    def _control_step(self, A: np.ndarray, Wdd: np.ndarray) -> None:
        """One control step with the prepared reference terms ``A (3, B)``, ``Wdd (3, 2, B)``
        (:meth:`LeeKernel.prepare`)."""
        m, d, odo, mj = self.model, self.data, self.odometry, self._mj
        mujoco.mj_step1(m, d)  # kinematics of the current state: xmat = true attitude
        mj.refresh_cm()
        q, qv = mj.qpos_cm, mj.qvel_cm
        odo.update_cm(self.step_count, q[:3], qv[:3], q[3:], mj.R_cm, qv[3:])
        self._command_cm = self.kernel.commands(odo.pos_cm, odo.vel_cm, odo.R_cm, odo.omega_cm, A, Wdd)
        if self.site_motors:
            d.ctrl[:] = self._command_cm[:, 0]
        if self.wind is not None:
            self.wind.step()
        for sub in range(self.params.substeps):
            if sub:
                mujoco.mj_step1(m, d)
                mj.refresh_motion_cm()
            self._apply_forces()
            mujoco.mj_step2(m, d)
        self.step_count += 1
        self.guard.check(mj.qpos, mj.qvel, mj.prev_qpos, self.step_count * self.dt)

    def advance(self, duration: float) -> Recording:
        """Fly ``duration`` [s] (a whole number of control periods) and record at the record rate.

        Returns the :class:`Recording` of the samples whose times lie in ``(t_start, t_end]``.
        """
        duration = validate.number(duration, "duration", nonneg=True)
        n = int(round(duration / self.dt))
        if abs(n * self.dt - duration) > 1e-6 * max(1.0, duration):
            validate.fail("duration", f"a multiple of the control period {self.dt:g} s", duration)
        start, n_events = self.step_count, len(self.events)
        rec_steps = [s for s in range(start + 1, start + n + 1) if s % self.record_div == 0]
        rec = _Recorder(len(rec_steps), self.B)
        chunk = _chunk_steps(self.B)
        basis_steps = chunk * max(1, 500 // chunk)
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            for c0 in range(start, start + n, chunk):
                m = min(chunk, start + n - c0)
                if (c0 - start) % basis_steps == 0:  # one spline-basis evaluation per ~500 steps
                    b0 = c0
                    basis = self._ref.basis(np.arange(c0, min(c0 + basis_steps, start + n) + 1))
                self._fly_chunk(c0, self._ref.derivatives_cm(basis[:, c0 - b0 : c0 - b0 + m + 1]), rec)
        t = np.asarray(rec_steps, dtype=float) * self.dt
        return rec.recording(t, self.events[n_events:], self.diverged)

    def _fly_chunk(self, c0: int, ref: np.ndarray, rec: _Recorder) -> None:
        """The m control steps after step ``c0``, given the reference ``ref (5, 3, m + 1, B)`` at
        steps ``c0 .. c0 + m``: the controller's reference terms for all of them at once, then
        step by step control, physics and the record samples, then the chunk's clearances
        (collision events and recorded minima) in one batched call."""
        m = ref.shape[2] - 1
        qpos, qvel = self._mj.qpos, self._mj.qvel
        r = ref[:, :, :m]
        W, dW = self.kernel.feedforward(r[2], r[3], r[4])
        A, Wdd = self.kernel.prepare(r[0], r[1], r[2], W, dW)
        trail = np.empty((m, self.B, 3)) if self.world is not None else None
        for j in range(m):
            self._control_step(A[j], Wdd[j])
            if trail is not None:
                trail[j] = qpos[:, :3]
            if self.step_count % self.record_div == 0:
                rec.sample(qpos, qvel, ref[0, :, j + 1], ref[1, :, j + 1])
        if trail is not None:
            d = self._distance(trail)  # (m, B) after steps c0+1 .. c0+m
            self.contacts.update(c0 + 1, trail, d)
            rec.clearance(self.clearance.take(c0 + 1, d))

    # ------------------------------------------------------------------ collisions
    def _distance(self, points: np.ndarray) -> np.ndarray:
        d = self.world.signed_distance(torch.from_numpy(points), self.params.collision_radius)
        return d.numpy()


def _chunk_steps(B: int) -> int:
    """Control steps per chunk of :meth:`QuadrotorBatch.advance`: ~16k vehicle-steps, so that the
    chunk's reference arrays (3, n, B) stay cache-sized."""
    return int(min(500, max(4, 16384 // B)))


def _parts(sim: QuadrotorBatch) -> dict:
    """The parts of ``sim`` that hold state of the flight (:meth:`QuadrotorBatch.state_dict`)."""
    parts = {"mujoco": sim._mj, "reference": sim._ref, "motors": sim.motors, "odometry": sim.odometry}
    parts.update(guard=sim.guard, contacts=sim.contacts, clearance=sim.clearance)
    return parts if sim.wind is None else {**parts, "wind": sim.wind}


# ---------------------------------------------------------------------------- one-shot API
def fly(
    coefficients,
    T: float,
    initial_state: VehicleState | None = None,
    noise: OdometryNoise | None = None,
    seed: int = 0,
    vehicle="crazyflie2",
    world=None,
    record_rate: float = 100.0,
    hold_time: float = 0.0,
    physical: bool = False,
    gains=None,
    tilt_limit: float = math.radians(80.0),
    disturbance: Disturbance | str | None = None,
) -> FlightResult:
    """Fly B commanded trajectories at once and record commanded vs flown paths.

    Args:
        coefficients: (B, P, 6, 3) min-jerk coefficients (``torch_mppi.trajectory`` convention).
        T: segment duration [s]. initial_state: true start state (default: hover at each
            trajectory's start point, yaw 0). noise: odometry noise (``None``: perfect).
        seed: noise (and turbulence) seed. vehicle, world, physical, gains, tilt_limit,
            disturbance: see :class:`QuadrotorBatch`.
        record_rate: [Hz]. hold_time: extra time [s] flown after ``P*T`` holding the end point.

    Returns:
        :class:`FlightResult` with ``K = round((P*T + hold_time) * record_rate) + 1`` samples from
        ``t = 0``.
    """
    c = validate.array(coefficients, "coefficients", (None, None, 6, 3))
    if c.shape[0] < 1 or c.shape[1] < 1:
        validate.fail("coefficients", "of shape (B, P, 6, 3) with B, P >= 1", c.shape)
    sim = QuadrotorBatch(
        c.shape[0],
        vehicle=vehicle,
        noise=noise,
        seed=seed,
        world=world,
        physical=physical,
        gains=gains,
        tilt_limit=tilt_limit,
        record_rate=record_rate,
        disturbance=disturbance,
    )
    if initial_state is None:
        sim.reset(c[:, 0, 0])
    else:
        sim.set_state(initial_state)
    sim.set_reference(c, T)
    duration = sim.dt * round((c.shape[1] * float(T) + float(hold_time)) / sim.dt)
    r0, s0 = sim.reference, sim.state
    rec = sim.advance(duration)
    cat = lambda a, b: np.concatenate([a[:, None], b], axis=1)
    return FlightResult(
        t=np.r_[0.0, rec.t],
        commanded_pos=cat(r0.pos, rec.commanded_pos),
        commanded_vel=cat(r0.vel, rec.commanded_vel),
        flown_pos=cat(s0.pos, rec.pos),
        flown_vel=cat(s0.vel, rec.vel),
        diverged=sim.diverged.copy(),
        collided=sim.collided.copy(),
        events=tuple(sim.events),
        messages=tuple(sim.messages),
    )


def random_min_jerk(
    B: int, v_max: float, T: float = 2.5, P: int = 2, seed: int = 0, start=(0.0, 0.0, 1.0), vertical_scale: float = 0.3
) -> np.ndarray:
    """Random P-waypoint min-jerk trajectories from rest at ``start`` stopping at the last
    waypoint, scaled so each one's peak commanded speed is exactly ``v_max`` [m/s].

    Waypoint steps are Gaussian with the vertical component scaled by ``vertical_scale``. Since
    the spline is linear in the displacements, scaling them scales the speed exactly.

    Returns:
        (B, P, 6, 3) float64 coefficients.
    """
    from torch_mppi.trajectory import evaluate, min_jerk_coefficients

    B, P = validate.integer(B, "B", min=1), validate.integer(P, "P", min=1)
    v_max = validate.number(v_max, "v_max", positive=True)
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
