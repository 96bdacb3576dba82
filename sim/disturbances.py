"""Disturbances of the simulated flight: wind (mean + Dryden turbulence), payload, weak motor,
noisy odometry. Parameters in ``sim/params/disturbances.toml``, one table per name.

``QuadrotorBatch(..., disturbance=load_disturbance("wind-light"))`` (or ``fly(...)``) flies the
disturbed vehicles; the controller always keeps the nominal parameters (that is the shift), and
``disturbance=None`` flies exactly as without this module.

* **Wind** enters through the existing body-frame linear drag, ``F = -R diag(drag) R^T (v - w)``
  with ``w = wind_mean + turbulence`` (world frame), updated once per control step.
* **Dryden turbulence** (MIL-F-8785C, low-altitude model, h < 1000 ft; h in ft):
  ``sigma_w = 0.1 W20``, ``sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4``,
  ``L_w = h``, ``L_u = L_v = h / (0.177 + 0.000823 h)^1.2`` (converted to metres).

  - *Altitude clamp*: the low-altitude relations are specified for h >= 10 ft; a small UAV flies at
    1-3 m, so ``h = max(altitude, 10 ft = 3.048 m)`` (the MATLAB Dryden block does the same).
    At the clamp: ``sigma_u / sigma_w = 1.96``, ``L_u = L_v = 23.0 m``, ``L_w = 3.05 m``.
  - *Intensity*: the aircraft values W20 = 15 knots (light) / 30 knots (moderate) -- 7.7 / 15.4
    m/s at 20 ft -- exceed what a 27 g Crazyflie can fly in (its airspeed is ~3 m/s at most).
    We keep the 1 : 2 ratio and scale to a small-UAV regime: ``W20 = 1.0 m/s`` light,
    ``2.0 m/s`` moderate (:data:`DRYDEN_W20`), i.e. ``sigma_w = 0.1 / 0.2 m/s`` and
    ``sigma_u = sigma_v = 0.20 / 0.39 m/s``.
  - *Time scales*: frozen turbulence advected past the vehicle at the airspeed
    ``V = max(|wind_mean|, 1 m/s)`` (:data:`DRYDEN_MIN_AIRSPEED`; the vehicle's own speed is
    ignored), so the correlation time of component i is ``tau_i = L_i / V``.
  - *Shaping filters*: first-order forms for u, v and w (the spec's u form; v and w use their
    own sigma and L in the same first-order form instead of the second-order spec forms):
    ``Phi_i(omega) = sigma_i^2 (2 L_i / (pi V)) / (1 + (L_i omega / V)^2)``, i.e. a Gauss-Markov
    process with variance ``sigma_i^2`` and autocorrelation ``exp(-|dt| / tau_i)``, discretised
    exactly: ``x_{k+1} = a x_k + sigma sqrt(1 - a^2) n_k``, ``a = exp(-dt / tau)``, started from the
    stationary distribution. Horizontal u and v have equal sigma and L, so the horizontal
    turbulence is isotropic and u, v are taken along world x, y (no rotation to the wind
    direction needed); w is vertical.
  - *Seeding*: each vehicle i has its own generator ``SeedSequence([seed, 0x70757262, i])``:
    its gusts depend only on (seed, i), not on the batch size, and are independent of the
    odometry noise stream.
* **Payload** (``mass_scale >= 1``, ``com_offset``): the added mass ``(mass_scale - 1) m`` is a
  point mass placed so that the total centre of mass is at ``com_offset`` (body frame); the MJCF
  body gets the true mass, centre of mass and full inertia about it
  (:meth:`Disturbance.inertial`). Thrust still acts at the body origin (the geometric centre that
  odometry measures), so an offset centre of mass feels a gravity torque.
* **Weak motor** (``motor_scale (4,)``): motor i achieves ``motor_scale[i]`` times the lagged,
  saturated commanded thrust (and reaction torque); the controller does not know.
* **Noisy odometry** (``odometry_noise_scale``): the standard deviations of the odometry noise
  are multiplied (rates and delays unchanged; perfect odometry stays perfect).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from torch_mppi import validate

from .tomlio import check_keys, read_toml

__all__ = [
    "Disturbance",
    "DrydenScales",
    "DrydenTurbulence",
    "Wind",
    "load_disturbance",
    "disturbance_names",
    "DISTURBANCES",
    "DISTURBANCES_FILE",
    "DRYDEN_W20",
    "DRYDEN_MIN_ALTITUDE",
    "DRYDEN_MIN_AIRSPEED",
    "TURBULENCE_LEVELS",
]

DISTURBANCES_FILE = Path(__file__).resolve().parent / "params" / "disturbances.toml"
FT = 0.3048  # m
#: Wind speed at 20 ft [m/s] per turbulence level, scaled to a small UAV (module doc).
DRYDEN_W20 = {"none": 0.0, "light": 1.0, "moderate": 2.0}
TURBULENCE_LEVELS = tuple(DRYDEN_W20)
DRYDEN_MIN_ALTITUDE = 10.0 * FT  # m: lower end of the MIL-F-8785C low-altitude model
DRYDEN_MIN_AIRSPEED = 1.0  # m/s: advection speed floor of the frozen turbulence
_SEED_KEY = 0x70757262


@dataclass(frozen=True)
class DrydenScales:
    """Standard deviations ``sigma (3,)`` [m/s], length scales ``length (3,)`` [m] and
    correlation times ``tau (3,)`` [s] of the (u, v, w) = (world x, y, z) turbulence, at the
    (clamped) altitude ``altitude`` [m] and advection speed ``airspeed`` [m/s]."""

    sigma: tuple[float, float, float]
    length: tuple[float, float, float]
    tau: tuple[float, float, float]
    altitude: float
    airspeed: float

    @classmethod
    def mil_f_8785c(cls, w20: float, altitude: float, airspeed: float) -> DrydenScales:
        """Low-altitude MIL-F-8785C scales for wind speed ``w20`` [m/s] at 20 ft (module doc)."""
        w20 = validate.number(w20, "w20", nonneg=True)
        h = max(validate.number(altitude, "altitude", positive=True), DRYDEN_MIN_ALTITUDE)
        V = max(validate.number(airspeed, "airspeed", nonneg=True), DRYDEN_MIN_AIRSPEED)
        h_ft = h / FT
        base = 0.177 + 0.000823 * h_ft
        sigma_w = 0.1 * w20
        sigma_uv = sigma_w / base**0.4
        L_uv, L_w = h_ft / base**1.2 * FT, h_ft * FT
        return cls((sigma_uv, sigma_uv, sigma_w), (L_uv, L_uv, L_w), (L_uv / V, L_uv / V, L_w / V), h, V)


@dataclass(frozen=True)
class Disturbance:
    """One disturbance (module doc); the defaults are no disturbance.

    Attributes:
        name: table name. wind_mean: (3,) constant wind, world frame [m/s].
        turbulence: ``"none"``, ``"light"`` or ``"moderate"`` (Dryden, :data:`DRYDEN_W20`).
        mass_scale: true / nominal mass (>= 1). com_offset: (3,) true centre of mass, body frame [m].
        motor_scale: (4,) achieved / commanded thrust per motor (in [0, 1.5]).
        odometry_noise_scale: factor on the odometry noise standard deviations (>= 0).
        altitude: flight altitude for the Dryden scales [m]. description: free text.
    """

    name: str = "none"
    wind_mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    turbulence: str = "none"
    mass_scale: float = 1.0
    com_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    motor_scale: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    odometry_noise_scale: float = 1.0
    altitude: float = 2.0
    description: str = ""

    def __post_init__(self):
        n = lambda f: f"Disturbance.{f}"  # noqa: E731
        if not isinstance(self.name, str):
            validate.fail(n("name"), "a string", self.name)
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        set_("wind_mean", validate.vec3(self.wind_mean, n("wind_mean")))
        set_("turbulence", validate.one_of(self.turbulence, n("turbulence"), TURBULENCE_LEVELS))
        set_("mass_scale", validate.number(self.mass_scale, n("mass_scale"), min=1.0, max=3.0))
        set_("com_offset", validate.vec3(self.com_offset, n("com_offset"), min=-0.05, max=0.05))
        set_("motor_scale", validate.vector(self.motor_scale, n("motor_scale"), 4, min=0.0, max=1.5))
        set_("odometry_noise_scale", validate.number(self.odometry_noise_scale, n("odometry_noise_scale"), nonneg=True))
        set_("altitude", validate.number(self.altitude, n("altitude"), positive=True))
        set_("description", str(self.description))

    # ---------------------------------------------------------------- what it changes
    @property
    def has_wind(self) -> bool:
        return any(self.wind_mean) or self.turbulence != "none"

    @property
    def has_payload(self) -> bool:
        return self.mass_scale != 1.0 or any(self.com_offset)

    @property
    def has_motor_fault(self) -> bool:
        return any(s != 1.0 for s in self.motor_scale)

    def dryden(self) -> DrydenScales:
        """The turbulence scales of this disturbance (``sigma = 0`` without turbulence)."""
        return DrydenScales.mil_f_8785c(
            DRYDEN_W20[self.turbulence], self.altitude, float(np.linalg.norm(self.wind_mean))
        )

    def inertial(self, params):
        """True ``(mass [kg], com (3,) [m], J (3, 3) [kg m^2] about the com)`` of a vehicle with
        nominal ``params`` (``sim.vehicle.VehicleParams``), or ``None`` without a payload.

        The added mass ``m_p = (mass_scale - 1) m`` is a point mass at ``r_p = com M / m_p``
        (so the total centre of mass is ``com``); ``J = J_0 + m_p (|r_p|^2 I - r_p r_p^T)
        - M (|c|^2 I - c c^T)`` (parallel axes). With ``mass_scale = 1`` the vehicle's own
        inertia sits at ``com``."""
        if not self.has_payload:
            return None
        m, M = float(params.mass), float(params.mass) * self.mass_scale
        c = np.asarray(self.com_offset)
        J = np.diag(np.asarray(params.inertia, dtype=float))
        m_p = M - m
        if m_p > 0.0:
            r = c * M / m_p
            J = J + m_p * (r @ r * np.eye(3) - np.outer(r, r)) - M * (c @ c * np.eye(3) - np.outer(c, c))
        return M, tuple(c), J

    def scaled_noise(self, noise):
        """``noise`` (``sim.sensors.OdometryNoise`` or ``None``) with its standard deviations
        scaled by ``odometry_noise_scale`` (``None`` stays ``None``: perfect odometry)."""
        s = self.odometry_noise_scale
        if noise is None or s == 1.0:
            return noise
        return replace(
            noise,
            position=noise.position * s,
            velocity=noise.velocity * s,
            attitude=noise.attitude * s,
            body_rate=noise.body_rate * s,
        )


# ---------------------------------------------------------------------------- processes
class DrydenTurbulence:
    """First-order Dryden turbulence ``(3, B)`` [m/s] of B vehicles, exact discretisation at
    step ``dt`` [s] (module doc). ``seed``: vehicle i draws from ``SeedSequence([seed, key, i])``;
    ``streams`` (one seed per vehicle) instead: vehicle i draws what vehicle 0 of a batch seeded
    ``streams[i]`` draws (:class:`sim.lanes.LaneBatch`: each lane its one-vehicle stream).

    :meth:`reset` draws a stationary state, :meth:`step` advances one ``dt``; ``velocity``
    (3, B) is the current value (component-major, read-only)."""

    def __init__(
        self, scales: DrydenScales, B: int, dt: float, seed: int = 0, block: int = 256, streams: Sequence | None = None
    ):
        self.scales, self.B = scales, validate.integer(B, "B", min=1)
        dt = validate.number(dt, "dt", positive=True)
        seed = validate.integer(seed, "seed", min=0)
        if streams is not None:
            streams = [validate.integer(x, "streams", min=0) for x in streams]
            if len(streams) != B:
                validate.fail("streams", f"None or {B} seeds (one per vehicle)", len(streams))
        tau = np.asarray(scales.tau, dtype=float)
        self.sigma = np.asarray(scales.sigma, dtype=float)[:, None]
        self.a = np.exp(-dt / tau)[:, None]
        self.b = self.sigma * np.sqrt(-np.expm1(-2.0 * dt / tau))[:, None]
        keys = [(seed, i) for i in range(B)] if streams is None else [(x, 0) for x in streams]
        self._rngs = [np.random.default_rng(np.random.SeedSequence([k, _SEED_KEY, i])) for k, i in keys]
        self._block = int(block)
        self._buf, self._i = None, 0
        self.velocity = np.zeros((3, B))
        self.reset()

    def _normal(self) -> np.ndarray:
        """(3, B) standard normals: the next draw of every vehicle's own stream."""
        if self._buf is None or self._i == self._block:
            self._buf = np.stack([r.standard_normal((self._block, 3)) for r in self._rngs], axis=-1)
            self._i = 0
        self._i += 1
        return self._buf[self._i - 1]

    def state_dict(self) -> dict:
        """The generators' states, the drawn block and the current value (copies)."""
        buf = None if self._buf is None else self._buf.copy()
        rngs = [r.bit_generator.state for r in self._rngs]
        return {"rngs": rngs, "buf": buf, "i": self._i, "velocity": self.velocity.copy()}

    def load_state_dict(self, state: dict) -> None:
        if len(state["rngs"]) != len(self._rngs):
            raise ValueError(f"a turbulence state of {len(state['rngs'])} vehicles does not fit {self.B}")
        for r, s in zip(self._rngs, state["rngs"]):
            r.bit_generator.state = s
        self._buf = None if state["buf"] is None else np.array(state["buf"], float)
        self._i, self.velocity = int(state["i"]), np.array(state["velocity"], float)

    def reset(self) -> None:
        """A new state from the stationary distribution ``N(0, sigma^2)``."""
        self.velocity = self.sigma * self._normal()

    def step(self) -> np.ndarray:
        """Advance one ``dt``; returns ``velocity (3, B)``."""
        v = self.velocity * self.a
        v += self.b * self._normal()
        self.velocity = v
        return v


class Wind:
    """Wind velocity ``(3, B)`` [m/s] (world frame) of a disturbance: mean plus turbulence, one
    value per control step of length ``dt`` (``seed``, ``streams``: :class:`DrydenTurbulence`'s)."""

    def __init__(self, disturbance: Disturbance, B: int, dt: float, seed: int = 0, streams: Sequence | None = None):
        self.mean = np.asarray(disturbance.wind_mean, dtype=float)[:, None]
        self.turbulence = (
            DrydenTurbulence(disturbance.dryden(), B, dt, seed, streams=streams)
            if disturbance.turbulence != "none"
            else None
        )
        self.B = B
        self.velocity_cm = np.repeat(self.mean, B, axis=1)
        self.reset()

    def reset(self) -> None:
        if self.turbulence is not None:
            self.turbulence.reset()
            self.velocity_cm = self.mean + self.turbulence.velocity

    def state_dict(self) -> dict:
        turbulence = None if self.turbulence is None else self.turbulence.state_dict()
        return {"velocity_cm": self.velocity_cm.copy(), "turbulence": turbulence}

    def load_state_dict(self, state: dict) -> None:
        self.velocity_cm = np.array(state["velocity_cm"], float)
        if self.turbulence is not None:
            self.turbulence.load_state_dict(state["turbulence"])

    def step(self) -> np.ndarray:
        """Advance one control step; returns ``velocity_cm (3, B)``."""
        if self.turbulence is not None:
            self.velocity_cm = self.mean + self.turbulence.step()
        return self.velocity_cm


# ---------------------------------------------------------------------------- TOML
_KNOWN = tuple(f.name for f in fields(Disturbance) if f.name != "name")


def _document(path=None) -> tuple[Path, dict]:
    path = DISTURBANCES_FILE if path is None else Path(path)
    return path, read_toml(path)


def disturbance_names(path=None) -> tuple[str, ...]:
    """The disturbance names (tables) of ``path`` (default ``sim/params/disturbances.toml``)."""
    _, doc = _document(path)
    return tuple(k for k, v in doc.items() if isinstance(v, dict))


def load_disturbance(name, path=None) -> Disturbance:
    """The disturbance ``name`` of ``sim/params/disturbances.toml`` (or the TOML file ``path``).

    A :class:`Disturbance` passes through. Raises ValueError for an unknown name (listing the
    available ones) or a bad key/value (naming the file and key)."""
    if isinstance(name, Disturbance):
        return name
    path, doc = _document(path)
    names = tuple(k for k, v in doc.items() if isinstance(v, dict))
    if not isinstance(name, str) or name not in names:
        validate.fail("disturbance", f"one of {', '.join(names)}", name)
    raw = doc[name]
    check_keys(raw, path, name, _KNOWN)
    try:
        return Disturbance(name=name, **raw)
    except ValueError as e:
        raise ValueError(f"{path}: [{name}]: {e}") from None


DISTURBANCES: tuple[str, ...] = disturbance_names()
