"""RotorS-like odometry noise: what the controller sees instead of the true state.

Every ``divisor``-th control step (``divisor = control_rate / rate``) a measurement of the true
state is taken (translational and rotational odometry are two streams with their own rate and
delay, see :class:`OdometryNoise`), corrupted by zero-mean Gaussian noise -- position and velocity (world frame),
attitude as a small-angle rotation ``q_meas = q (x) exp(delta/2)`` with ``delta`` a body-frame
rotation vector, body rates (body frame) -- and published ``delay`` seconds later (rounded to
control steps). Between publications the controller holds the last published measurement.
All noise comes from one seeded ``numpy.random.Generator`` per vehicle batch.
Quaternions are (w, x, y, z).
"""

from __future__ import annotations

import copy
from collections import deque
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from torch_mppi import validate

from .controller import quat_to_rotmat
from .tomlio import table as toml_table
from .vehicle import PARAMS_DIR

__all__ = ["OdometryNoise", "Odometry", "quat_multiply"]


@dataclass(frozen=True)
class OdometryNoise:
    """Odometry noise model; the defaults equal the ``[default]`` table of ``sim/params/noise.toml``.

    Two measurement streams, each with its own divisor and delay: translational odometry
    (position, velocity; e.g. motion capture at 100 Hz with 10 ms latency) and rotational
    odometry (attitude, body rate; on a Crazyflie the onboard IMU-based estimator, available at
    the control rate). :meth:`rotors` puts both on one stream as RotorS' odometry plugin does.

    Attributes:
        position [m], velocity [m/s], attitude [rad], body_rate [rad/s]: per-axis standard
            deviations of the Gaussian noise.
        rate: translational odometry rate [Hz]; must divide the control rate.
        delay: translational measurement latency [s] (rounded to whole control steps).
        attitude_rate: rotational odometry rate [Hz]; ``None``: every control step.
        attitude_delay: rotational measurement latency [s].
    """

    position: float = 0.005
    velocity: float = 0.02
    attitude: float = 0.005
    body_rate: float = 0.02
    rate: float = 100.0
    delay: float = 0.01
    attitude_rate: float | None = None
    attitude_delay: float = 0.0

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "attitude_rate" and v is None:
                continue
            validate.number(v, f"OdometryNoise.{f.name}", positive=f.name in ("rate", "attitude_rate"), nonneg=True)

    @classmethod
    def none(cls) -> OdometryNoise:
        """Perfect odometry: no noise, no delay, at every control step."""
        return cls(0.0, 0.0, 0.0, 0.0, rate=1e12, delay=0.0, attitude_rate=None, attitude_delay=0.0)

    @classmethod
    def rotors(
        cls, position=0.005, velocity=0.02, attitude=0.005, body_rate=0.02, rate=100.0, delay=0.0
    ) -> OdometryNoise:
        """RotorS' structure: the whole odometry at one rate with one delay. Note that with the
        default gains the attitude loop tolerates only ~5 ms of total odometry latency."""
        return cls(position, velocity, attitude, body_rate, rate, delay, attitude_rate=rate, attitude_delay=delay)

    @classmethod
    def from_toml(cls, table: str = "default", path: Path | str | None = None) -> OdometryNoise:
        """Load a table of ``sim/params/noise.toml`` (or another file); ValueError names file/key."""
        path = Path(path) if path is not None else PARAMS_DIR / "noise.toml"
        return cls(**toml_table(path, table, known={f.name for f in fields(cls)}))


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) quaternions in (w, x, y, z)."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


class _Stream:
    """One measurement stream: every ``divisor``-th step, published ``delay_steps`` later."""

    def __init__(self, rate: float | None, delay: float, control_rate: float, name: str):
        ratio = 1.0 if rate is None or rate >= control_rate * (1 + 1e-9) and delay == 0 else control_rate / rate
        self.divisor = int(round(ratio))
        if self.divisor < 1 or abs(ratio - self.divisor) > 1e-6:
            validate.fail(f"noise.{name}", f"a divisor of the control rate {control_rate:g} Hz", rate)
        self.delay_steps = int(round(delay * control_rate))
        self.queue: deque = deque()

    def push_pop(self, step: int, measure):
        """Measure if due (``measure()`` -> value); return the newest due value or None."""
        if step % self.divisor == 0:
            if self.delay_steps == 0:
                self.queue.clear()
                return measure()
            self.queue.append((step + self.delay_steps, measure()))
        out = None
        while self.queue and self.queue[0][0] <= step:
            out = self.queue.popleft()[1]
        return out


class Odometry:
    """Noisy, decimated, delayed odometry for B vehicles.

    Args:
        noise: the noise model (``None``: perfect odometry). B: number of vehicles.
        control_rate: [Hz]. rng: seeded ``numpy.random.Generator``.

    After :meth:`reset` / :meth:`update` the read-only properties ``pos, vel (B, 3)``,
    ``quat (B, 4)``, ``R (B, 3, 3)`` (rotation of ``quat``) and ``omega (B, 3)`` hold the
    measurement the controller sees. They are views of the component-major measurement
    ``pos_cm, vel_cm, omega_cm (3, B)``, ``R_cm (3, 3, B)`` (also read-only properties), which
    the simulator's hot path reads directly; treat all of them as read-only.

    Noise is drawn from ``rng`` in blocks of measurements (one ``standard_normal`` call per block
    and stream), so the stream of draws depends only on the sequence of measurements taken, not
    on how the caller splits its steps. The attitude noise of a whole block is turned into
    rotation matrices at once; a measurement then costs one batched 3x3 product
    ``R_meas = R_true R(dq)`` (the same rotation as ``q (x) dq``, ``dq`` normalised).
    """

    def __init__(
        self,
        noise: OdometryNoise | None,
        B: int,
        control_rate: float,
        rng: np.random.Generator,
        block: int | None = None,
    ):
        self.noise = noise if noise is not None else OdometryNoise.none()
        if not isinstance(self.noise, OdometryNoise):
            validate.fail("noise", "an OdometryNoise or None", noise)
        n = self.noise
        self.translation = _Stream(n.rate, n.delay, control_rate, "rate")
        self.rotation = _Stream(n.attitude_rate, n.attitude_delay, control_rate, "attitude_rate")
        self.perfect = (
            n.position == n.velocity == n.attitude == n.body_rate == 0.0
            and self.translation.divisor == self.rotation.divisor == 1
            and self.translation.delay_steps == self.rotation.delay_steps == 0
        )
        self.B, self.rng = B, rng
        self._sig_t = np.repeat([n.position, n.velocity], 3)[:, None]
        self._sig_r = np.repeat([n.attitude, n.body_rate], 3)[:, None]
        # measurements per noise block (``block``: a subclass that draws each vehicle's own block)
        self._block = int(max(1, min(256, 4096 // max(1, B)))) if block is None else int(block)
        self._tbuf, self._ti = None, 0
        self._rbuf, self._ri = None, 0
        self._qsrc = None

    # ---------------------------------------------------------------- measurement, component-major
    @property
    def pos_cm(self) -> np.ndarray:
        """(3, B) measured position [m]."""
        return self._p

    @property
    def vel_cm(self) -> np.ndarray:
        """(3, B) measured velocity [m/s]."""
        return self._v

    @property
    def R_cm(self) -> np.ndarray:
        """(3, 3, B) measured attitude (body -> world)."""
        return self._R

    @property
    def omega_cm(self) -> np.ndarray:
        """(3, B) measured body rate [rad/s]."""
        return self._w

    # ---------------------------------------------------------------- measurement views (B, ...)
    @property
    def pos(self) -> np.ndarray:
        return self._p.T

    @property
    def vel(self) -> np.ndarray:
        return self._v.T

    @property
    def R(self) -> np.ndarray:
        return np.moveaxis(self._R, -1, 0)

    @property
    def omega(self) -> np.ndarray:
        return self._w.T

    @property
    def quat(self) -> np.ndarray:
        if self._qsrc is not None:  # lazily: q_meas = q (x) dq
            q, dq = self._qsrc
            self._q, self._qsrc = quat_multiply(q.T, dq.T).T, None
        return self._q.T

    # ---------------------------------------------------------------- noise blocks
    def _translation_noise(self) -> np.ndarray:
        """(6, B) scaled noise for the next translational measurement."""
        if self._tbuf is None or self._ti == len(self._tbuf):
            self._tbuf = self.noise_block(self._block)
            self._tbuf *= self._sig_t
            self._ti = 0
        self._ti += 1
        return self._tbuf[self._ti - 1]

    def _rotation_noise(self):
        """(Rdq (3, 3, B), dq (4, B), body-rate noise (3, B)) for the next rotational measurement;
        ``dq = (1, delta/2)/|.|`` and ``Rdq`` its rotation matrix."""
        if self._rbuf is None or self._ri == len(self._rbuf[0]):
            e = self.noise_block(self._block)
            e *= self._sig_r
            dq = np.empty((self._block, 4, self.B))
            dq[:, 0] = 1.0
            np.multiply(e[:, :3], 0.5, out=dq[:, 1:])
            dq /= np.sqrt((dq * dq).sum(1))[:, None]
            w, x, y, z = dq[:, 0], dq[:, 1], dq[:, 2], dq[:, 3]
            Rdq = np.empty((self._block, 3, 3, self.B))
            xx, yy, zz = x * x, y * y, z * z
            np.subtract(1.0, 2.0 * (yy + zz), out=Rdq[:, 0, 0])
            np.subtract(1.0, 2.0 * (xx + zz), out=Rdq[:, 1, 1])
            np.subtract(1.0, 2.0 * (xx + yy), out=Rdq[:, 2, 2])
            xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
            np.multiply(2.0, xy - wz, out=Rdq[:, 0, 1])
            np.multiply(2.0, xy + wz, out=Rdq[:, 1, 0])
            np.multiply(2.0, xz + wy, out=Rdq[:, 0, 2])
            np.multiply(2.0, xz - wy, out=Rdq[:, 2, 0])
            np.multiply(2.0, yz - wx, out=Rdq[:, 1, 2])
            np.multiply(2.0, yz + wx, out=Rdq[:, 2, 1])
            self._rbuf = (Rdq, dq, np.ascontiguousarray(e[:, 3:]))
            self._ri = 0
        i = self._ri
        self._ri += 1
        return self._rbuf[0][i], self._rbuf[1][i], self._rbuf[2][i]

    def noise_block(self, n: int) -> np.ndarray:
        """``(n, 6, B)`` standard normal draws: the next block of one stream."""
        return self.rng.standard_normal((n, 6, self.B))

    def noise_state(self) -> dict:
        """The noise generator's state and the drawn blocks, where they are read (copies): what
        the coming draws depend on, beyond the pending measurements."""
        blocks = {"tbuf": self._tbuf, "ti": self._ti, "rbuf": self._rbuf, "ri": self._ri}
        return copy.deepcopy({"rng": self.rng.bit_generator.state, **blocks})

    def load_noise_state(self, state: dict) -> None:
        """Continue the noise of a :meth:`noise_state` (of odometry with the same noise and B)."""
        s = copy.deepcopy(state)
        self.rng.bit_generator.state = s["rng"]
        self._tbuf, self._ti = s["tbuf"], int(s["ti"])
        self._rbuf, self._ri = None if s["rbuf"] is None else tuple(s["rbuf"]), int(s["ri"])

    def _measure_translation(self, p, v):
        e = self._translation_noise()
        return p + e[:3], v + e[3:]

    def _measure_rotation(self, q, R, w):
        Rdq, dq, ew = self._rotation_noise()
        Rm = R[:, 0, None] * Rdq[0]
        Rm += R[:, 1, None] * Rdq[1]
        Rm += R[:, 2, None] * Rdq[2]
        return (q.copy(), dq), Rm, w + ew

    # ---------------------------------------------------------------- state
    def state_dict(self) -> dict:
        """Everything the coming measurements depend on, as copies: the noise generator's state
        (``bit_generator.state``), the drawn noise blocks and where they are read, the pending
        (delayed) measurements of both streams and the published one."""
        out = {"rng": self.rng.bit_generator.state, "tbuf": self._tbuf, "ti": self._ti, "rbuf": self._rbuf}
        out.update(ri=self._ri, translation=list(self.translation.queue), rotation=list(self.rotation.queue))
        out.update(p=self._p, v=self._v, q=getattr(self, "_q", None), qsrc=self._qsrc, R=self._R, w=self._w)
        return copy.deepcopy(out)

    def load_state_dict(self, state: dict) -> None:
        """Continue from a :meth:`state_dict` (of odometry with the same noise and B)."""
        s = copy.deepcopy(state)
        self.rng.bit_generator.state = s["rng"]
        self._tbuf, self._ti = s["tbuf"], int(s["ti"])
        self._rbuf, self._ri = None if s["rbuf"] is None else tuple(s["rbuf"]), int(s["ri"])
        self.translation.queue = deque(tuple(m) for m in s["translation"])
        self.rotation.queue = deque(tuple(m) for m in s["rotation"])
        self._p, self._v, self._q, self._R, self._w = s["p"], s["v"], s["q"], s["R"], s["w"]
        self._qsrc = None if s["qsrc"] is None else tuple(s["qsrc"])

    # ---------------------------------------------------------------- public interface
    def reset(self, pos, vel, quat, omega) -> None:
        """Forget pending measurements; publish one (noisy) measurement of the given state now."""
        self.translation.queue.clear()
        self.rotation.queue.clear()
        q = np.ascontiguousarray(np.asarray(quat, dtype=float).T)
        R = np.ascontiguousarray(np.moveaxis(quat_to_rotmat(quat), 0, -1))
        p, v, w = (np.ascontiguousarray(np.asarray(a, dtype=float).T) for a in (pos, vel, omega))
        if self.perfect:
            self._p, self._v, self._q, self._qsrc, self._R, self._w = p, v, q, None, R, w
        else:
            self._p, self._v = self._measure_translation(p, v)
            self._qsrc, self._R, self._w = self._measure_rotation(q, R, w)

    def update(self, step: int, pos, vel, quat, R, omega) -> None:
        """Control step ``step`` with the true state ``pos, vel (B, 3)``, ``quat (B, 4)``,
        ``R (B, 3, 3)``, ``omega (B, 3)``: measure if due, publish what is due."""
        cm = lambda a: np.ascontiguousarray(np.asarray(a, dtype=float).T)
        self.update_cm(step, cm(pos), cm(vel), cm(quat), np.ascontiguousarray(np.moveaxis(R, 0, -1)), cm(omega))

    def update_cm(self, step: int, p, v, q, R, w) -> None:
        """:meth:`update` with component-major true state ``p, v (3, B)``, ``q (4, B)``,
        ``R (3, 3, B)``, ``w (3, B)`` (the simulator's hot path; the arrays may be reused by
        the caller after the next update, as perfect odometry keeps references to them)."""
        if self.perfect:
            self._p, self._v, self._q, self._qsrc, self._R, self._w = p, v, q, None, R, w
            return
        tr, rot = self.translation, self.rotation
        if tr.delay_steps == 0 and step % tr.divisor == 0:
            tr.queue.clear()
            self._p, self._v = self._measure_translation(p, v)
        else:
            t = tr.push_pop(step, lambda: self._measure_translation(p, v))
            if t is not None:
                self._p, self._v = t
        if rot.delay_steps == 0 and step % rot.divisor == 0:
            rot.queue.clear()
            self._qsrc, self._R, self._w = self._measure_rotation(q, R, w)
        else:
            r = rot.push_pop(step, lambda: self._measure_rotation(q, R, w))
            if r is not None:
                self._qsrc, self._R, self._w = r
