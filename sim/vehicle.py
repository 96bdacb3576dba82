"""Vehicle parameters (TOML) and MJCF builders for batched quadrotor simulation.

Two MJCF variants share one parameter set:

* :func:`build_mjcf` -- the fast batched model: ``B`` free-joint bodies in one ``MjModel``, no
  actuators. Each vehicle's total thrust and body torque are written into ``qfrc_applied``
  (world-frame force on the linear dofs, body-frame torque on the angular dofs of the free
  joint); the per-motor model (first-order lag, saturation, mixing) lives in vectorized numpy
  (:class:`MotorModel`, :class:`sim.controller.LeeKernel`).
* :func:`build_site_motor_mjcf` -- one vehicle with four site actuators (``dyntype="filterexact"``
  first-order lag, ``ctrlrange`` saturation, yaw torque through ``gear``): the reference the
  fast variant is tested against.

Both accept an optional :class:`torch_mppi.world.World`; its obstacles become geoms named after
``World.names`` and the flight volume becomes six inward-facing planes ``bounds_xmin`` ...
``bounds_zmax``. With ``physical=False`` (ghost obstacles) no geom takes part in contacts (contacts
are disabled in the model; the simulator detects collisions with the exact signed distance);
with ``physical=True`` vehicle spheres collide with obstacles and planes but never with each
other (vehicles ``contype=1, conaffinity=0``; obstacles ``contype=0, conaffinity=1``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Union
from xml.sax.saxutils import quoteattr

import numpy as np

from torch_mppi import validate
from torch_mppi.trajectory import GRAVITY  # the one definition (m/s^2); also written into every MJCF

from .tomlio import table as toml_table

__all__ = [
    "VehicleParams",
    "load_vehicle",
    "PARAMS_DIR",
    "build_mjcf",
    "build_site_motor_mjcf",
    "MotorModel",
    "GRAVITY",
]

PARAMS_DIR = Path(__file__).resolve().parent / "params"


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters of one quadrotor type (SI units); see ``sim/params/crazyflie2.toml``.

    Attributes:
        name: table name in the TOML file.
        mass: [kg]. inertia: principal inertia (Jxx, Jyy, Jzz) [kg m^2].
        arm_length: centre-to-motor distance [m]. layout: ``"x"`` or ``"+"``.
        yaw_sign: (4,) sign of each motor's reaction torque about body z.
        moment_ratio: km / kf [m]: yaw torque per newton of motor thrust.
        thrust_to_weight: total maximum thrust / (mass g).
        motor_time_constant: first-order thrust lag [s].
        drag: body-frame linear drag coefficients (x, y, z) [N s/m].
        collision_radius: vehicle collision sphere [m].
        physics_rate, control_rate: [Hz]; physics_rate is an integer multiple of control_rate.
        description: free text.
    """

    name: str
    mass: float
    inertia: tuple[float, float, float]
    arm_length: float
    layout: str
    yaw_sign: tuple[float, float, float, float]
    moment_ratio: float
    thrust_to_weight: float
    motor_time_constant: float
    drag: tuple[float, float, float]
    collision_radius: float
    physics_rate: float
    control_rate: float
    description: str = ""

    @property
    def hover_thrust(self) -> float:
        """Total thrust at hover [N]."""
        return self.mass * GRAVITY

    @property
    def max_acceleration(self) -> float:
        """Mass-normalised full thrust ``thrust_to_weight * GRAVITY`` [m/s^2]: the largest
        acceleration the rotors can produce along body z (gravity not subtracted)."""
        return self.thrust_to_weight * GRAVITY

    @property
    def max_motor_thrust(self) -> float:
        """Saturation of one motor [N]."""
        return self.thrust_to_weight * self.hover_thrust / 4.0

    @property
    def substeps(self) -> int:
        """Physics steps per control step."""
        return int(round(self.physics_rate / self.control_rate))

    @property
    def motor_positions(self) -> np.ndarray:
        """(4, 3) motor positions in the body frame [m], order front-right, back-right,
        back-left, front-left (``"x"``) or front, right, back, left (``"+"``)."""
        a = self.arm_length
        if self.layout == "x":
            c = a / math.sqrt(2.0)
            xy = [(c, -c), (-c, -c), (-c, c), (c, c)]
        else:
            xy = [(a, 0.0), (0.0, -a), (-a, 0.0), (0.0, a)]
        return np.array([(x, y, 0.0) for x, y in xy])

    @property
    def allocation(self) -> np.ndarray:
        """(4, 4) matrix A with ``[f, Mx, My, Mz] = A @ motor_thrusts``."""
        r = self.motor_positions
        return np.stack([np.ones(4), r[:, 1], -r[:, 0], self.moment_ratio * np.asarray(self.yaw_sign)])


_FLOAT_KEYS = (
    "mass",
    "arm_length",
    "moment_ratio",
    "thrust_to_weight",
    "motor_time_constant",
    "collision_radius",
    "physics_rate",
    "control_rate",
)
_VEC_KEYS = {"inertia": 3, "drag": 3, "yaw_sign": 4}


def _resolve(name_or_path: Union[str, Path], suffix: str = "") -> tuple[Path, str]:
    """(file, table) for a vehicle name in PARAMS_DIR or a path ``file.toml`` / ``file.toml:table``."""
    s = str(name_or_path)
    if s.endswith(".toml") or ".toml:" in s or "/" in s:
        path_s, _, table = s.partition(".toml")
        path = Path(path_s + ".toml")
        table = table.lstrip(":") or path.stem.removesuffix(suffix)
        return path, table
    return PARAMS_DIR / f"{s}{suffix}.toml", s


def read_table(
    name_or_path, suffix: str = "", what: str = "vehicle", known=None, required=()
) -> tuple[Path, str, dict]:
    """Read one TOML table (:func:`sim.tomlio.table`, keys checked against ``known`` /
    ``required`` if given); ValueError naming file and key if the file, table or a key is wrong."""
    path, table = _resolve(name_or_path, suffix)
    if not path.is_file():
        raise ValueError(f"{what} {str(name_or_path)!r}: no parameter file {path}")
    return path, table, toml_table(path, table, known, required)


def load_vehicle(name_or_path: Union[str, Path] = "crazyflie2") -> VehicleParams:
    """Load vehicle parameters.

    Args:
        name_or_path: a vehicle name (table of ``sim/params/<name>.toml``) or a path to a TOML
            file (table = file stem, or ``path.toml:table``).

    Raises:
        ValueError: naming the file and key for a missing file/table, unknown or missing keys,
            or out-of-range values.
    """
    if isinstance(name_or_path, VehicleParams):
        return name_or_path
    known = {f.name for f in fields(VehicleParams)} - {"name"}
    path, table, raw = read_table(name_or_path, known=known, required=known - {"description"})
    key = lambda k: f"{path}: [{table}].{k}"
    kw: dict = {"name": table, "description": str(raw.get("description", ""))}
    for k in _FLOAT_KEYS:
        kw[k] = validate.number(raw[k], key(k), positive=True)
    kw["inertia"] = validate.vector(raw["inertia"], key("inertia"), 3, positive=True)
    kw["drag"] = validate.vector(raw["drag"], key("drag"), 3, nonneg=True)
    kw["yaw_sign"] = validate.vector(raw["yaw_sign"], key("yaw_sign"), 4)
    kw["layout"] = validate.one_of(raw["layout"], key("layout"), ("x", "+"))
    if sorted(kw["yaw_sign"]) != [-1.0, -1.0, 1.0, 1.0]:
        validate.fail(key("yaw_sign"), "two +1 and two -1", raw["yaw_sign"])
    if kw["thrust_to_weight"] <= 1.0:
        validate.fail(key("thrust_to_weight"), "> 1 to hover", raw["thrust_to_weight"])
    ratio = kw["physics_rate"] / kw["control_rate"]
    if kw["physics_rate"] < 500 or abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        validate.fail(
            key("physics_rate"),
            f">= 500 Hz and an integer multiple of control_rate {kw['control_rate']:g} Hz",
            raw["physics_rate"],
        )
    return VehicleParams(**kw)


class MotorModel:
    """First-order lag of B x 4 motor thrusts, discretised exactly at the physics step.

    ``thrust`` (B, 4) [N] is the current thrust; :meth:`step` returns it and then moves it
    toward the (already saturated) command, like MuJoCo's ``filterexact`` actuator dynamics.
    ``motor_scale (4,)`` (default 1, a weak motor: ``sim.disturbances``) scales the thrust each
    motor achieves (and its reaction torque) in :meth:`wrench` / :meth:`wrench_cm`; ``thrust``
    stays the lagged command.
    The thrusts are stored component-major (``thrust_cm (4, B)``; ``thrust`` is a view of it),
    the layout of the simulator's hot path (:meth:`wrench_cm`, :meth:`update_cm`).
    """

    def __init__(self, params: VehicleParams, B: int, motor_scale=None):
        self.alpha = -math.expm1(-1.0 / (params.physics_rate * params.motor_time_constant))
        self.thrust_cm = np.full((4, B), params.hover_thrust / 4.0)
        alloc = params.allocation
        if motor_scale is not None:  # achieved thrust (and reaction torque) of motor i scaled
            alloc = alloc * np.asarray(validate.vector(motor_scale, "motor_scale", 4, nonneg=True))[None, :]
        self._alloc = np.ascontiguousarray(alloc)
        self._alloc_T = np.ascontiguousarray(alloc.T)

    @property
    def allocation(self) -> np.ndarray:
        """(4, 4) achieved thrust and torques of the four motor thrusts (motor scales applied)."""
        return self._alloc

    @property
    def thrust(self) -> np.ndarray:
        """(B, 4) current motor thrusts [N] (a view)."""
        return self.thrust_cm.T

    @thrust.setter
    def thrust(self, value) -> None:
        self.thrust_cm[...] = np.asarray(value).T

    def state_dict(self) -> dict:
        return {"thrust_cm": self.thrust_cm.copy()}

    def load_state_dict(self, state: dict) -> None:
        np.copyto(self.thrust_cm, state["thrust_cm"])

    def wrench(self) -> np.ndarray:
        """(B, 4) total thrust [N] and body torque [N m] of the current motor thrusts."""
        return self.thrust @ self._alloc_T

    def wrench_cm(self) -> np.ndarray:
        """:meth:`wrench` component-major: (4, B)."""
        return self._alloc @ self.thrust_cm

    def update(self, command: np.ndarray) -> None:
        """Advance the lag one physics step toward ``command (B, 4)`` [N]."""
        self.update_cm(np.asarray(command).T)

    def update_cm(self, command_cm: np.ndarray) -> None:
        """:meth:`update` with a component-major ``command (4, B)``."""
        d = command_cm - self.thrust_cm
        d *= self.alpha
        self.thrust_cm += d


# ---------------------------------------------------------------------------- MJCF
def _fmt(v) -> str:
    return " ".join(f"{float(c):.10g}" for c in np.atleast_1d(v))


def _header(params: VehicleParams, physical: bool) -> str:
    flags = '<flag autoreset="disable"' + ("" if physical else ' contact="disable"') + "/>"
    return (
        f'<mujoco model="quadrotors">\n'
        f'  <option timestep="{1.0 / params.physics_rate:.10g}" gravity="0 0 {-GRAVITY}" '
        f'integrator="Euler">{flags}</option>\n'
    )


def _inertial(params: VehicleParams, inertial) -> str:
    """The ``<inertial>`` element: the nominal one, or ``inertial = (mass, com (3,), J (3, 3))``
    (true mass [kg], centre of mass in the body frame [m], inertia about it [kg m^2])."""
    if inertial is None:
        return f'      <inertial pos="0 0 0" mass="{params.mass:.10g}" diaginertia="{_fmt(params.inertia)}"/>'
    mass, com, J = inertial
    mass = validate.number(mass, "inertial mass", positive=True)
    com = validate.vec3(com, "inertial com")
    J = np.asarray(J, dtype=float)
    if J.shape != (3, 3) or not np.isfinite(J).all() or not np.allclose(J, J.T, atol=1e-15):
        raise ValueError(f"inertial J must be a finite symmetric (3, 3) matrix, got {J!r}")
    if (np.linalg.eigvalsh(J) <= 0).any():
        raise ValueError(f"inertial J must be positive definite, got {J!r}")
    full = (J[0, 0], J[1, 1], J[2, 2], J[0, 1], J[0, 2], J[1, 2])
    return f'      <inertial pos="{_fmt(com)}" mass="{mass:.10g}" fullinertia="{_fmt(full)}"/>'


def _vehicle_body(params: VehicleParams, name: str, pos, physical: bool, sites: bool, inertial=None) -> str:
    contype = 1 if physical else 0
    out = [
        f'    <body name={quoteattr(name)} pos="{_fmt(pos)}">',
        "      <freejoint/>",
        _inertial(params, inertial),
        f'      <geom name={quoteattr(name + "_sphere")} type="sphere" size="{params.collision_radius:.10g}" '
        f'mass="0" contype="{contype}" conaffinity="0" condim="3"/>',
    ]
    if sites:
        for i, r in enumerate(params.motor_positions):
            out.append(f'      <site name="{name}_m{i}" pos="{_fmt(r)}" size="0.005"/>')
    out.append("    </body>")
    return "\n".join(out)


def _world_geoms(world, physical: bool) -> str:
    if world is None:
        return ""
    aff = 1 if physical else 0
    common = f'contype="0" conaffinity="{aff}" rgba="0.6 0.6 0.6 0.5"'
    names = list(world.names)
    if len(set(names)) != len(names):
        raise ValueError(f"world.names must be unique to name MuJoCo geoms, got {names}")
    out = []
    for name, o in zip(names, world.obstacles):
        if o.kind == "box":
            g = (
                f'type="box" size="{_fmt(np.asarray(o.size) / 2)}" '
                f'quat="{math.cos(o.yaw / 2):.12g} 0 0 {math.sin(o.yaw / 2):.12g}"'
            )
        elif o.kind == "cylinder":
            g = f'type="cylinder" size="{o.radius:.10g} {o.height / 2:.10g}"'
        else:
            g = f'type="sphere" size="{o.radius:.10g}"'
        out.append(f'    <geom name={quoteattr(name)} {g} pos="{_fmt(o.center)}" {common}/>')
    lo, hi = world.bounds
    # planes: normal = local +z, pointing into the flight volume
    planes = {
        "xmin": ((lo[0], 0, 0), "0.7071068 0 0.7071068 0"),
        "xmax": ((hi[0], 0, 0), "0.7071068 0 -0.7071068 0"),
        "ymin": ((0, lo[1], 0), "0.7071068 -0.7071068 0 0"),
        "ymax": ((0, hi[1], 0), "0.7071068 0.7071068 0 0"),
        "zmin": ((0, 0, lo[2]), "1 0 0 0"),
        "zmax": ((0, 0, hi[2]), "0 1 0 0"),
    }
    for key, (pos, quat) in planes.items():
        out.append(
            f'    <geom name="bounds_{key}" type="plane" size="0 0 1" pos="{_fmt(pos)}" '
            f'quat="{quat}" contype="0" conaffinity="{aff}" rgba="0.8 0.8 0.8 0.1"/>'
        )
    return "\n".join(out) + "\n"


def _check_positions(positions, B=None) -> np.ndarray:
    p = np.asarray(positions, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or (B is not None and p.shape[0] != B):
        raise ValueError(f"positions must have shape (B, 3), got {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("positions must be finite")
    return p


def build_mjcf(params: VehicleParams, positions, world=None, physical: bool = False, inertial=None) -> str:
    """MJCF of B free-flying vehicles (bodies ``q0 .. q{B-1}``, no actuators) plus ``world``.

    Args:
        params: vehicle parameters. positions: (B, 3) initial positions [m].
        world: optional ``torch_mppi.world.World``. physical: real contacts (see module doc).
        inertial: ``None`` (the nominal mass and diagonal inertia at the body origin) or the
            true ``(mass, com (3,), J (3, 3))`` of every vehicle (a payload,
            :meth:`sim.disturbances.Disturbance.inertial`); the body origin, where thrust acts
            and which the odometry measures, stays the geometric centre.
    """
    p = _check_positions(positions)
    bodies = "\n".join(
        _vehicle_body(params, f"q{i}", p[i], physical, sites=False, inertial=inertial) for i in range(len(p))
    )
    return (
        _header(params, physical)
        + "  <worldbody>\n"
        + _world_geoms(world, physical)
        + bodies
        + "\n  </worldbody>\n</mujoco>\n"
    )


def build_site_motor_mjcf(
    params: VehicleParams, position=(0.0, 0.0, 0.0), world=None, physical: bool = False, inertial=None, motor_scale=None
) -> str:
    """MJCF of one vehicle ``q0`` with four thrust actuators ``q0_m0..3`` on the motor sites.

    Each actuator: ``ctrl`` is the commanded motor thrust [N] clipped to [0, max_motor_thrust],
    first-order lag ``dyntype="filterexact"`` with the motor time constant, force along the
    site's z axis and reaction torque ``yaw_sign * moment_ratio`` per newton through ``gear``.
    ``inertial``: as in :func:`build_mjcf`. ``motor_scale (4,)``: achieved / commanded thrust of
    each motor (the actuator gain; default 1).
    """
    p = _check_positions(np.reshape(position, (1, 3)))
    body = _vehicle_body(params, "q0", p[0], physical, sites=True, inertial=inertial)
    gains = (
        ["1"] * 4
        if motor_scale is None
        else [f"{g:.10g}" for g in validate.vector(motor_scale, "motor_scale", 4, nonneg=True)]
    )
    acts = []
    for i, s in enumerate(params.yaw_sign):
        acts.append(
            f'    <general name="q0_m{i}" site="q0_m{i}" dyntype="filterexact" '
            f'dynprm="{params.motor_time_constant:.10g}" gainprm="{gains[i]}" ctrllimited="true" '
            f'ctrlrange="0 {params.max_motor_thrust:.10g}" '
            f'gear="0 0 1 0 0 {s * params.moment_ratio:.10g}"/>'
        )
    return (
        _header(params, physical)
        + "  <worldbody>\n"
        + _world_geoms(world, physical)
        + body
        + "\n  </worldbody>\n  <actuator>\n"
        + "\n".join(acts)
        + "\n  </actuator>\n</mujoco>\n"
    )
