"""``risk-mppi render``: a flown lap replayed in MuJoCo's offscreen renderer, as MP4 or GIF.

    risk-mppi render --results DIR [--planner risk] [--lap K] [--out flight.mp4|flight.gif]
                     [--camera follow|top|free] [--fps 30] [--width 640 --height 480]

It reads an output folder of ``risk-mppi evaluate`` / ``risk-mppi demo``: ``results.json`` (the
planners flown, the vehicle), ``course.toml`` (the course) and the planner's replay file
``replay_<planner>.npz`` (:mod:`sim.experiments.replay`: positions, attitude, the commanded plans
with their bounds, the collisions). Nothing is flown again. Each frame shows

* the course's obstacles (grey) on a checkered floor at the bottom of the flight volume;
* the vehicle's body at its recorded position and attitude (magenta X frame, yellow front rotors;
  drawn enlarged in the overview cameras, :func:`vehicle_scale`), and its trail this lap (orange);
* the commanded plan being flown (blue line: the whole horizon of the last plan taken over) and,
  where the planner had a risk model, the bound ``d_hat`` as a translucent tube of that radius
  around it;
* every collision of the lap, from the moment it happened, as a red sphere where it happened.

Frames are at ``--fps`` on the run's clock (one video second = one simulated second): positions
are interpolated linearly and attitudes by normalised quaternion interpolation between record
samples. ``--lap`` is the lap index as in ``results.json`` (default: the last lap flown).

Cameras: ``follow`` (default) trails the vehicle, looking along its direction of flight from above
and behind; ``top`` looks straight down on the whole course (orthographic); ``free`` is a fixed oblique view of
the whole course.

Rendering back end: MuJoCo's :class:`mujoco.Renderer` on the OpenGL context that ``MUJOCO_GL``
names; when it is unset, a renderer is made with ``MUJOCO_GL=egl`` (headless, no display needed:
set before MuJoCo's EGL back end is loaded, unset again after; importing this module changes
nothing, and MuJoCo's own choice of context class at its first import is not relied on). Where no OpenGL
context can be made: :class:`NoOpenGLError` (one line, saying what to install). Video: MP4
(H.264) through ``imageio-ffmpeg``, whose wheel brings its own ffmpeg; GIF through ``imageio``'s
Pillow plugin (the ``render`` extra: ``pip install 'risk-mppi[render]'``). Files are written
atomically (temporary file + rename).
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from risk_models import files

from ..courses import Course
from .outdir import read_json_object, rerun_command
from .plots import saved_course
from .replay import load_replay, plan_at, replay_path

__all__ = [
    "CAMERAS",
    "VIDEO_SUFFIXES",
    "NoOpenGLError",
    "Flight",
    "load_flight",
    "FlightRenderer",
    "project",
    "render_video",
    "vehicle_scale",
    "VEHICLE_RGBA",
    "MARKER_RGBA",
]

CAMERAS = ("follow", "top", "free")
VIDEO_SUFFIXES = (".mp4", ".gif")
MAX_SIZE = 4096  # [px] width / height
MAX_FPS = 120.0
MIN_FPS = 1.0  # below, ffmpeg's frame-rate fraction degenerates (-r 0) and a GIF's delay overflows
DEFAULT_FPS = {".mp4": 30.0, ".gif": 25.0}  # a GIF's frame delay is whole centiseconds: 100 / fps
#: [bytes] the raw frames a GIF may hold (Pillow writes a GIF's frames at the end; MP4 is streamed)
MAX_GIF_BYTES = 2**30

#: colours (RGBA in [0, 1]); the tests find the vehicle and the collision markers by them
VEHICLE_RGBA = (1.0, 0.0, 1.0, 1.0)
FRONT_RGBA = (1.0, 0.85, 0.0, 1.0)
MARKER_RGBA = (1.0, 0.0, 0.0, 0.9)
TRAIL_RGBA = (1.0, 0.55, 0.0, 1.0)
PATH_RGBA = (0.1, 0.35, 1.0, 1.0)
TUBE_RGBA = (0.25, 0.65, 1.0, 0.15)
OBSTACLE_RGBA = (0.55, 0.58, 0.62, 1.0)

INSTALL = "pip install 'risk-mppi[render]'"


class NoOpenGLError(RuntimeError):
    """No OpenGL context for offscreen rendering could be made (the message is one line)."""


# ---------------------------------------------------------------------------- input
@dataclass
class Flight:
    """One lap of a replay file, ready to render: ``t (M,)`` [s], ``pos (M, 3)``, ``quat (M, 4)``
    (w, x, y, z; body -> world), the lap's ``plans`` as ``(takeover time, d_hat or NaN, path (n,
    3))``, its collisions ``collision_t (E,)``, ``collision_pos (E, 3)``; ``course``; the vehicle's
    ``arm_length``, ``layout`` ("x" or "+") and ``collision_radius`` [m]; ``lap`` its index."""

    t: np.ndarray
    pos: np.ndarray
    quat: np.ndarray
    plans: list
    collision_t: np.ndarray
    collision_pos: np.ndarray
    course: Course
    lap: int = 0
    arm_length: float = 0.0397
    layout: str = "x"
    collision_radius: float = 0.06

    @classmethod
    def from_replay(cls, replay: dict, course: Course, lap: int | None = None, vehicle: dict | None = None) -> Flight:
        """Lap ``lap`` (default: the last one) of the checked arrays of
        :func:`~sim.experiments.replay.load_replay`; ``vehicle``: the ``run_key`` entry of
        ``results.json`` (arm length, layout, collision radius; default: the Crazyflie's)."""
        laps = np.unique(replay["lap"])
        if len(laps) == 0:
            raise ValueError("the replay holds no recorded sample")
        if lap is None:
            lap = int(laps[-1])
        if isinstance(lap, bool) or not isinstance(lap, (int, np.integer)) or lap not in laps:
            raise ValueError(f"lap must be one of the laps flown ({', '.join(str(int(k)) for k in laps)}), got {lap!r}")
        lap = int(lap)
        sel = replay["lap"] == lap
        t = replay["t"][sel].astype(float)
        # the collisions of this lap: those whose next record sample belongs to it
        k = np.minimum(np.searchsorted(replay["t"], replay["collision_t"], side="left"), len(replay["t"]) - 1)
        mine = replay["lap"][k] == lap if len(k) else np.zeros(0, bool)
        # the plans flown during this lap: the one active at its first sample and those taken over in it
        first = max(int(plan_at(replay, t[0])), 0) if len(replay["plan_t"]) else 0
        plans = []
        off = replay["plan_offsets"]
        for q in range(first, len(replay["plan_t"])):
            if replay["plan_t"][q] > t[-1]:
                break
            plans.append(
                (
                    float(replay["plan_t"][q]),
                    float(replay["plan_d_hat"][q]),
                    replay["plan_path"][off[q] : off[q + 1]].astype(float),
                )
            )
        v = vehicle if isinstance(vehicle, dict) else {}
        size = {}
        for key in ("arm_length", "collision_radius"):
            x = v.get(key, getattr(cls, key))
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not 0 < x < 10:
                raise ValueError(f"run_key.vehicle.{key} must be a length in (0, 10) m, got {x!r}")
            size[key] = float(x)
        layout = v.get("layout", cls.layout)
        if layout not in ("x", "+"):
            raise ValueError(f"run_key.vehicle.layout must be 'x' or '+', got {layout!r}")
        return cls(
            t=t,
            pos=replay["pos"][sel].astype(float),
            quat=replay["quat"][sel].astype(float),
            plans=plans,
            collision_t=replay["collision_t"][mine].astype(float),
            collision_pos=replay["collision_pos"][mine].astype(float).reshape(-1, 3),
            course=course,
            lap=lap,
            layout=layout,
            **size,
        )

    def state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Position (3,) and unit quaternion (4,) at time ``t`` (clamped to the lap): linear and
        normalised-quaternion interpolation between record samples."""
        ts = self.t
        if len(ts) == 1 or t <= ts[0]:
            return self.pos[0].copy(), _unit(self.quat[0])
        if t >= ts[-1]:
            return self.pos[-1].copy(), _unit(self.quat[-1])
        i = int(np.searchsorted(ts, t, side="right")) - 1
        w = (t - ts[i]) / max(ts[i + 1] - ts[i], 1e-12)
        p = (1 - w) * self.pos[i] + w * self.pos[i + 1]
        q0, q1 = self.quat[i], self.quat[i + 1]
        if float(q0 @ q1) < 0:  # the shorter way round
            q1 = -q1
        return p, _unit((1 - w) * q0 + w * q1)

    def plan(self, t: float):
        """The plan commanded at ``t`` (the last taken over at or before it), or ``None``."""
        best = None
        for p in self.plans:
            if p[0] <= t + 1e-9:
                best = p
            else:
                break
        return best

    def frame_times(self, fps: float) -> np.ndarray:
        """Frame times [s] at ``fps`` over the lap (at least one frame)."""
        n = int(math.floor((self.t[-1] - self.t[0]) * fps + 1e-9)) + 1
        return self.t[0] + np.arange(n) / fps


def _unit(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    n = float(np.linalg.norm(q))
    return q / n if n > 0 else np.array([1.0, 0.0, 0.0, 0.0])


def load_flight(results, planner: str = "risk", lap: int | None = None, force: bool = False) -> Flight:
    """Lap ``lap`` (default: the last) of ``planner`` in the evaluation folder ``results``;
    ``ValueError`` naming the folder, planner or file when something is missing -- a missing
    replay file says the command that writes it again. The course is the folder's
    (:func:`~sim.experiments.plots.saved_course`: refused when it is not the course flown, unless
    ``force``)."""
    d = Path(results)
    if not (d / "results.json").is_file():
        raise ValueError(f"{d}: no results.json (an output folder of `risk-mppi evaluate` or `risk-mppi demo`)")
    doc = read_json_object(d / "results.json")
    flown = doc.get("planners") if isinstance(doc.get("planners"), dict) else {}
    if planner not in flown:
        have = ", ".join(flown) or "none"
        raise ValueError(f"planner {planner!r} is not in {d / 'results.json'} (it has: {have})")
    path = replay_path(d, planner)
    if not path.is_file() and (d.parent / "suite.json").is_file():
        raise ValueError(
            f"{path}: missing -- a course folder of `risk-mppi benchmark` keeps no replay files; fly the course "
            f"with `risk-mppi evaluate --course {d / 'course.toml'} --planners {planner} --out DIR` and render DIR"
        )
    if not path.is_file():
        raise ValueError(
            f"{path}: missing (the replay file of planner {planner!r}, which render draws); write it again with "
            f"`{rerun_command(d, doc, [planner])}` (with the run's --planner-config and --checkpoint-* options, "
            f"if not the defaults: it flies {planner!r} again and keeps the other planners)"
        )
    replay = load_replay(path)
    course = saved_course(d, doc, force=force, course_flag=False)
    vehicle = (doc.get("run_key") or {}).get("vehicle") if isinstance(doc.get("run_key"), dict) else None
    return Flight.from_replay(replay, course, lap, vehicle)


# ---------------------------------------------------------------------------- scene
def _fmt(v) -> str:
    return " ".join(f"{float(c):.9g}" for c in np.atleast_1d(v))


def vehicle_scale(flight: Flight, camera: str) -> float:
    """How much the vehicle body is enlarged when drawn: 1 (true size) for the ``follow``
    camera; in the overview cameras enough for its rotor span to be about 6 % of the course's
    size (never smaller than true size)."""
    if camera == "follow":
        return 1.0
    lo, hi = (np.asarray(b, float) for b in flight.course.world.bounds)
    extent = float(np.max(hi[:2] - lo[:2]))
    span = 2.0 * (flight.arm_length + 0.5 * flight.arm_length)
    return max(1.0, 0.06 * extent / span)


def _scene_xml(flight: Flight, width: int, height: int, scale: float) -> str:
    world = flight.course.world
    lo, hi = (np.asarray(b, float) for b in world.bounds)
    c, half = (lo + hi) / 2, (hi - lo) / 2
    obstacles = []
    for name, o in zip(world.names, world.obstacles):
        if o.kind == "box":
            g = f'type="box" size="{_fmt(np.asarray(o.size) / 2)}" euler="0 0 {o.yaw:.9g}"'
        elif o.kind == "cylinder":
            g = f'type="cylinder" size="{o.radius:.9g} {o.height / 2:.9g}"'
        else:
            g = f'type="sphere" size="{o.radius:.9g}"'
        obstacles.append(f'    <geom name="obs_{len(obstacles)}" {g} pos="{_fmt(o.center)}" material="obstacle"/>')
        del name
    arm = flight.arm_length * scale
    rotor = 0.5 * flight.arm_length * scale
    t = 0.15 * rotor
    angles = [45, 135, 225, 315] if flight.layout == "x" else [0, 90, 180, 270]
    parts = [f'      <geom type="box" size="{_fmt([0.35 * arm, 0.35 * arm, 0.12 * arm])}" material="vehicle"/>']
    for a in angles:
        x, y = arm * math.cos(math.radians(a)), arm * math.sin(math.radians(a))
        parts.append(
            f'      <geom type="capsule" fromto="0 0 0 {x:.9g} {y:.9g} 0" size="{0.08 * arm:.9g}" material="vehicle"/>'
        )
        mat = "front" if x > 1e-9 or (flight.layout != "x" and a == 0) else "vehicle"
        parts.append(
            f'      <geom type="cylinder" pos="{x:.9g} {y:.9g} {t:.9g}" size="{rotor:.9g} {t / 2:.9g}" '
            f'material="{mat}"/>'
        )
    return f"""<mujoco model="replay">
  <visual>
    <global offwidth="{width}" offheight="{height}" fovy="45"/>
    <quality shadowsize="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
    <map znear="0.01" zfar="200"/>
  </visual>
  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.75 0.85 0.95" rgb2="0.98 0.98 1" width="64" height="64"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.93 0.93 0.93" rgb2="0.82 0.82 0.82"
             width="64" height="64"/>
    <material name="floor" texture="grid" texrepeat="{_fmt(np.maximum(1.0, 2 * half[:2]))}" specular="0"/>
    <material name="obstacle" rgba="{_fmt(OBSTACLE_RGBA)}" specular="0.1"/>
    <material name="vehicle" rgba="{_fmt(VEHICLE_RGBA)}" emission="1" specular="0"/>
    <material name="front" rgba="{_fmt(FRONT_RGBA)}" emission="1" specular="0"/>
  </asset>
  <worldbody>
    <light pos="{_fmt([c[0], c[1], hi[2] + 2 * max(half)])}" dir="0 0 -1" directional="true" diffuse="0.4 0.4 0.4"/>
    <geom name="floor" type="plane" size="{_fmt([half[0], half[1], 0.1])}" pos="{_fmt([c[0], c[1], lo[2]])}"
          material="floor"/>
{chr(10).join(obstacles)}
    <body name="vehicle" mocap="true">
{chr(10).join(parts)}
    </body>
  </worldbody>
</mujoco>
"""


@contextlib.contextmanager
def _gl_backend():
    """MuJoCo's :class:`mujoco.Renderer` made on the context ``MUJOCO_GL`` names (``egl`` when
    unset: set for the context's making, so that MuJoCo's EGL module and PyOpenGL load for it,
    then unset again, so that processes started later do not inherit it). MuJoCo picks its own
    context class once, when first imported -- maybe before anyone set ``MUJOCO_GL`` -- so the
    class is chosen here. Any failure to make the context becomes one :class:`NoOpenGLError`."""
    unset = not os.environ.get("MUJOCO_GL", "").strip()
    if unset:
        os.environ["MUJOCO_GL"] = "egl"
    backend = os.environ["MUJOCO_GL"].strip().lower()
    try:
        try:
            from mujoco.rendering.classic import gl_context

            if backend == "egl":
                from mujoco.egl import GLContext
            elif backend == "osmesa":
                from mujoco.osmesa import GLContext
            else:
                GLContext = gl_context.GLContext
        except Exception as e:  # noqa: BLE001 - a missing libEGL / libOSMesa / PyOpenGL: one line
            raise NoOpenGLError(_no_gl(backend, e)) from None
        saved = gl_context.GLContext
        gl_context.GLContext = GLContext
        try:
            yield
        except (NoOpenGLError, ValueError):
            raise
        except Exception as e:  # noqa: BLE001 - no display, no EGL device, no GL driver
            raise NoOpenGLError(_no_gl(backend, e)) from None
        finally:
            gl_context.GLContext = saved
    finally:
        if unset:
            os.environ.pop("MUJOCO_GL", None)


def _no_gl(backend: str, e: BaseException) -> str:
    msg = " ".join(str(e).split()) or type(e).__name__
    headless = "" if backend == "egl" else "use MUJOCO_GL=egl (headless, the default when unset) or "
    return (
        f"no OpenGL for offscreen rendering (MUJOCO_GL={backend}: {type(e).__name__}: {msg}); "
        f"{headless}install an EGL driver (Debian: apt-get install libegl1 libgl1-mesa-dri) or OSMesa "
        f"(libosmesa6, then MUJOCO_GL=osmesa)"
    )


class FlightRenderer:
    """Frames of one :class:`Flight` (``render(t)``: ``(height, width, 3)`` uint8 RGB).

    The scene is MuJoCo's: a model with the obstacles, the floor and the vehicle body (a mocap
    body placed at the recorded pose), plus per-frame user geoms appended to the
    :class:`mujoco.MjvScene` (``mjv_initGeom`` / ``mjv_connector``): trail, commanded path, bound
    tube, collision markers. ``camera`` is one of :data:`CAMERAS`. After :meth:`render`,
    :attr:`scene` holds the camera it was drawn with (:func:`project`)."""

    def __init__(self, flight: Flight, width: int = 640, height: int = 480, camera: str = "follow"):
        self.width = _size(width, "width")
        self.height = _size(height, "height")
        if camera not in CAMERAS:
            raise ValueError(f"camera must be one of {', '.join(CAMERAS)}, got {camera!r}")
        self.flight, self.camera_mode = flight, camera
        self.scale = vehicle_scale(flight, camera)
        self.model = mujoco.MjModel.from_xml_string(_scene_xml(flight, self.width, self.height, self.scale))
        self.data = mujoco.MjData(self.model)
        with _gl_backend():
            self.renderer = mujoco.Renderer(self.model, self.height, self.width, max_geom=4000)
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        lo, hi = (np.asarray(b, float) for b in flight.course.world.bounds)
        self._lo, self._hi = lo, hi
        self.extent = float(np.linalg.norm(hi - lo))
        self._azimuth = None
        dt = float(np.median(np.diff(flight.t))) if len(flight.t) > 1 else 0.1
        self._trail_step = max(1, int(round(0.1 / max(dt, 1e-6))))  # a trail point every ~0.1 s
        self._tubes: dict[float, np.ndarray] = {}  # each plan's simplified tube, by takeover time

    @property
    def scene(self) -> mujoco.MjvScene:
        return self.renderer.scene

    def close(self) -> None:
        self.renderer.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -------------------------------------------------------------- camera
    def _place_camera(self, t: float, pos: np.ndarray) -> None:
        cam, lo, hi = self.camera, self._lo, self._hi
        centre = (lo + hi) / 2
        fovy = math.radians(float(self.model.vis.global_.fovy))
        aspect = self.width / self.height
        if self.camera_mode == "follow":
            f = self.flight
            i0, i1 = np.searchsorted(f.t, [t - 0.3, t + 0.9])  # where it is heading
            i1 = min(max(i1, i0 + 1), len(f.t) - 1)
            i0 = min(i0, i1)
            d = f.pos[i1, :2] - f.pos[i0, :2]
            if float(np.hypot(*d)) > 1e-3:
                self._azimuth = math.degrees(math.atan2(d[1], d[0]))
            elif self._azimuth is None:
                self._azimuth = 45.0
            cam.lookat[:] = pos
            cam.distance = max(1.5, 30 * f.arm_length * self.scale)
            cam.azimuth, cam.elevation = self._azimuth, -35.0
        elif self.camera_mode == "top":
            half = (hi - lo) / 2
            cam.lookat[:] = [centre[0], centre[1], lo[2]]  # the floor fills the frame
            cam.distance = max(half[1], half[0] / aspect) * 1.05 / math.tan(fovy / 2)
            cam.azimuth, cam.elevation = 90.0, -89.9
            cam.orthographic = 1  # a map: walls seen from above, not leaning outwards
        else:  # free: a fixed oblique view of the whole volume
            cam.lookat[:] = centre
            cam.distance = 0.5 * float(np.linalg.norm(hi - lo)) / math.sin(fovy / 2) * 0.7
            cam.azimuth, cam.elevation = 60.0, -35.0

    # -------------------------------------------------------------- user geoms
    def _add(self, type_, size, pos, rgba, mat=None) -> mujoco.MjvGeom | None:
        scn = self.scene
        if scn.ngeom >= scn.maxgeom:
            return None
        g = scn.geoms[scn.ngeom]
        mujoco.mjv_initGeom(
            g,
            int(type_),
            np.asarray(size, float),
            np.asarray(pos, float),
            np.eye(3).ravel() if mat is None else np.asarray(mat, float).ravel(),
            np.asarray(rgba, np.float32),
        )
        g.category = mujoco.mjtCatBit.mjCAT_DECOR
        scn.ngeom += 1
        return g

    def _connector(self, type_, width: float, a, b, rgba, emission: float = 0.0) -> None:
        a, b = np.asarray(a, float), np.asarray(b, float)
        if float(np.linalg.norm(b - a)) < 1e-9:
            return
        g = self._add(type_, np.zeros(3), np.zeros(3), rgba)
        if g is None:
            return
        mujoco.mjv_connector(g, int(type_), float(width), a, b)
        g.emission = emission

    def _polyline(self, pts: np.ndarray, rgba, width: float, line: bool = False, emission: float = 0.0) -> None:
        """Segments between consecutive ``pts``: cylinders of radius ``width`` [m] (butted, so a
        translucent tube does not darken where pieces would overlap), or with ``line`` GL lines
        ``width`` pixels wide (the same on screen at any distance)."""
        kind = mujoco.mjtGeom.mjGEOM_LINE if line else mujoco.mjtGeom.mjGEOM_CYLINDER
        for a, b in zip(pts[:-1], pts[1:]):
            self._connector(kind, width, a, b, rgba, emission)

    def _decorate(self, t: float) -> None:
        f = self.flight
        px = max(1.0, self.height / 240.0)  # line widths [px] grow with the frame
        # trail: the lap's flown path so far, every ~0.1 s
        k = int(np.searchsorted(f.t, t, side="right"))
        trail = f.pos[: k : self._trail_step]
        if k > 0:
            trail = np.vstack([trail, f.state(t)[0]])
        self._polyline(trail, TRAIL_RGBA, 2 * px, line=True, emission=1.0)
        # the commanded plan and its bound tube
        plan = f.plan(t)
        if plan is not None:
            t0, d_hat, path = plan
            self._polyline(path, PATH_RGBA, 2 * px, line=True, emission=1.0)
            if np.isfinite(d_hat) and d_hat > 0:
                if t0 not in self._tubes:  # simplified once per plan, not per frame
                    self._tubes[t0] = _simplify(path, 0.25 * float(d_hat))
                self._polyline(self._tubes[t0], TUBE_RGBA, float(d_hat))
        # collisions so far this lap, where they happened
        # (the collision sphere where it touched; at least 1.2 % of the course in the overviews)
        r = f.collision_radius if self.camera_mode == "follow" else max(f.collision_radius, 0.012 * self.extent)
        for ct, cp in zip(f.collision_t, f.collision_pos):
            if ct <= t + 1e-9:
                g = self._add(mujoco.mjtGeom.mjGEOM_SPHERE, [r, r, r], cp, MARKER_RGBA)
                if g is not None:
                    g.emission = 1.0

    def render(self, t: float) -> np.ndarray:
        """The frame at run time ``t`` [s], ``(height, width, 3)`` uint8."""
        pos, quat = self.flight.state(float(t))
        self.data.mocap_pos[0], self.data.mocap_quat[0] = pos, quat
        mujoco.mj_kinematics(self.model, self.data)
        self._place_camera(float(t), pos)
        self.renderer.update_scene(self.data, self.camera)
        self._decorate(float(t))
        return self.renderer.render().copy()


def _simplify(pts: np.ndarray, tol: float) -> np.ndarray:
    """The points of the polyline ``pts`` that keep every dropped point within ``tol`` [m] of
    the chord that replaces it (greedy): fewer, longer tube pieces, fewer overlapping caps."""
    keep, i, n = [0], 0, len(pts)
    while i < n - 1:
        j = i + 1
        while j + 1 < n:
            a, b = pts[i], pts[j + 1]
            ab = b - a
            L2 = float(ab @ ab)
            mid = pts[i + 1 : j + 1] - a
            w = np.clip(mid @ ab / L2, 0.0, 1.0) if L2 > 0 else np.zeros(len(mid))
            if float(np.max(np.linalg.norm(mid - w[:, None] * ab, axis=1))) > tol:
                break
            j += 1
        keep.append(j)
        i = j
    return pts[keep]


def project(scene: mujoco.MjvScene, points, width: int, height: int) -> np.ndarray:
    """Pixel coordinates ``(N, 2)`` (column, row; row 0 at the top, as in the rendered image)
    of world ``points (N, 3)`` in a ``width x height`` frame drawn from ``scene``'s camera (the
    camera :meth:`FlightRenderer.render` used): extrinsics from ``scene.camera[0]``'s position,
    forward and up axes (the average of the scene's two stereo cameras, as ``mjr_render`` uses for a
    mono image), intrinsics from its frustum (as ``mjr_render`` sets up OpenGL's)."""
    cam = mujoco.mjv_averageCamera(scene.camera[0], scene.camera[1])  # the mono view mjr_render draws
    pos, fwd, up = (np.asarray(v, float) for v in (cam.pos, cam.forward, cam.up))
    right = np.cross(fwd, up)
    d = np.atleast_2d(np.asarray(points, float)) - pos
    x, y, z = d @ right, d @ up, d @ fwd
    top, bottom, near = float(cam.frustum_top), float(cam.frustum_bottom), float(cam.frustum_near)
    halfh = 0.5 * (top - bottom)
    halfw = 0.5 * float(cam.frustum_width) if cam.frustum_width > 0 else halfh * width / height
    if cam.orthographic:
        xs, ys = x, y
    else:
        xs, ys = near * x / z, near * y / z
    xn = (xs - float(cam.frustum_center)) / halfw
    yn = (ys - 0.5 * (top + bottom)) / halfh
    return np.stack([(xn + 1) / 2 * width, (1 - yn) / 2 * height], axis=1)


# ---------------------------------------------------------------------------- video
def _size(v, name: str) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 16 <= v <= MAX_SIZE:
        raise ValueError(f"{name} must be an integer number of pixels in [16, {MAX_SIZE}], got {v!r}")
    return int(v)


def _fps(v, suffix: str) -> float:
    """``v`` as frames per second for a ``suffix`` video: in [MIN_FPS, MAX_FPS]; for a GIF also
    100 / k for a whole k >= 2 (its frame delay is stored in centiseconds, and players stretch
    delays under 2 cs), so that one video second stays one simulated second."""
    try:
        fps = float(v)
    except (TypeError, ValueError):
        fps = float("nan")
    if isinstance(v, bool) or not (math.isfinite(fps) and MIN_FPS <= fps <= MAX_FPS):
        raise ValueError(f"fps must be a number in [{MIN_FPS:g}, {MAX_FPS:g}], got {v!r}")
    if suffix == ".gif":
        k = 100.0 / fps
        if round(k) < 2 or abs(k - round(k)) > 1e-6 * k:
            raise ValueError(
                f"fps of a GIF must be 100 / k for a whole k >= 2 (50, 25, 20, 12.5, 10, 5, ...: its frame "
                f"delay is whole centiseconds), got {v!r}"
            )
    return fps


def _imageio():
    try:
        import imageio.v3 as iio
        import imageio_ffmpeg
    except ImportError as e:
        raise ValueError(f"rendering a video needs imageio and imageio-ffmpeg ({e}); {INSTALL}") from None
    return iio, imageio_ffmpeg


#: ffmpeg's words for the write errors that are the machine's state (no space, quota, read-only,
#: permission, file too large): reported as that ``OSError`` naming the video, not as ffmpeg's log
_FFMPEG_OS_ERRORS = tuple(
    (getattr(errno, n), os.strerror(getattr(errno, n)))
    for n in ("ENOSPC", "EDQUOT", "EROFS", "EACCES", "EFBIG")
    if hasattr(errno, n)
)
#: lines of ffmpeg's log that say nothing of their own (the summary after the real error)
_FFMPEG_NOISE = ("conversion failed", "exiting normally", "error while filtering", "error closing file")


def ffmpeg_last_line(log: str) -> str:
    """The last meaningful line of an ffmpeg log ``log`` (never the whole log: its banner and
    configuration run to kilobytes): the last line that is not empty, not indented (stream
    details) and not a generic summary such as ``Conversion failed!``; at most 200 characters."""
    lines = [l.strip() for l in log.splitlines() if l.strip() and not l[:1].isspace()]
    useful = [l for l in lines if not l.lower().startswith(_FFMPEG_NOISE)]
    line = (useful or lines or ["(no output)"])[-1]
    return line if len(line) <= 200 else line[:197] + "..."


def _ffmpeg_failed(log: str, returncode, out: Path) -> OSError | RuntimeError:
    """The error of an ffmpeg that failed writing ``out``: an ``OSError`` (ENOSPC, ...) naming
    ``out`` when its log names one of :data:`_FFMPEG_OS_ERRORS`, else a one-line RuntimeError
    with the last meaningful line of the log."""
    low = log.lower()
    for code, text in _FFMPEG_OS_ERRORS:
        if text.lower() in low:
            return OSError(code, text, str(out))
    return RuntimeError(f"ffmpeg failed writing {out} (exit {returncode}): {ffmpeg_last_line(log)}")


def _ffmpeg_mp4(tmp: str, out: Path, frames, width: int, height: int, fps: float, exe: str) -> None:
    """``frames`` (RGB uint8 ``(height, width, 3)``) as an H.264 MP4 in ``tmp``, through the
    ``ffmpeg`` at ``exe`` fed raw frames on its stdin (the command of imageio-ffmpeg's
    ``write_frames``). Its log goes to a temporary file, never to the terminal; a failure is
    :func:`_ffmpeg_failed` (its log is read only then). ffmpeg is killed if this is interrupted."""
    import subprocess
    import tempfile
    from fractions import Fraction

    cmd = [exe, "-y", "-hide_banner", "-f", "rawvideo", "-vcodec", "rawvideo", "-s", f"{width}x{height}"]
    cmd += ["-pix_fmt", "rgb24", "-r", str(Fraction(fps).limit_denominator()), "-i", "-", "-an"]
    cmd += ["-vcodec", "libx264", "-pix_fmt", "yuv420p", "-crf", "15", "-v", "error", "-f", "mp4", tmp]
    with tempfile.TemporaryFile() as log:
        p = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=log)
        try:
            try:
                for frame in frames:
                    p.stdin.write(np.ascontiguousarray(frame, dtype=np.uint8).tobytes())
                p.stdin.close()
            except BrokenPipeError:  # ffmpeg has exited: its log says why
                pass
            code = p.wait()
        finally:
            if p.poll() is None:  # interrupted (Ctrl-C, an error rendering a frame)
                p.kill()
                p.wait()
            with contextlib.suppress(OSError):
                p.stdin.close()
        if code != 0:
            log.seek(0)
            raise _ffmpeg_failed(log.read().decode("utf-8", "replace"), code, out)


def render_video(
    flight: Flight, out, fps: float | None = None, camera: str = "follow", width: int = 640, height: int = 480
) -> dict:
    """Every frame of ``flight`` at ``fps`` (default: 30 for an ``.mp4``, 25 for a ``.gif``) as
    ``out`` (``.mp4``: H.264, or ``.gif``), written atomically; an ``.mp4`` is read back (its
    frame count) before it replaces ``out``. ffmpeg's log is never shown whole: a full disk (or
    quota, read-only folder) is that ``OSError`` naming ``out``, another failure one line with
    the log's last meaningful line (:func:`ffmpeg_last_line`). Returns
    ``{"path", "frames", "seconds", "width", "height", "fps"}``."""
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise ValueError(f"out must end in {' or '.join(VIDEO_SUFFIXES)}, got {str(out)!r}")
    fps = _fps(DEFAULT_FPS[suffix] if fps is None else fps, suffix)
    width, height = _size(width, "width"), _size(height, "height")
    if suffix == ".mp4" and (width % 2 or height % 2):
        raise ValueError(f"width and height must be even for an .mp4 (H.264), got {width} x {height}")
    iio, imageio_ffmpeg = _imageio()
    times = flight.frame_times(fps)
    if suffix == ".gif" and len(times) * width * height * 3 > MAX_GIF_BYTES:
        raise ValueError(
            f"a GIF of {len(times)} frames of {width} x {height} would hold more than "
            f"{MAX_GIF_BYTES / 2**30:g} GiB in memory while it is written; lower --fps, --width / --height, or "
            f"write an .mp4 (streamed)"
        )
    with FlightRenderer(flight, width, height, camera) as r:

        def write(tmp: str) -> None:
            if suffix == ".gif":
                frames = np.stack([r.render(t) for t in times])
                iio.imwrite(tmp, frames, extension=".gif", plugin="pillow", duration=round(1000.0 / fps), loop=0)
                return
            _ffmpeg_mp4(tmp, out, (r.render(t) for t in times), width, height, fps, imageio_ffmpeg.get_ffmpeg_exe())
            try:
                written = imageio_ffmpeg.count_frames_and_secs(tmp)[0] if os.path.getsize(tmp) else 0
            except RuntimeError as e:  # its message is ffmpeg's whole output
                raise RuntimeError(f"ffmpeg cannot read back {out} ({ffmpeg_last_line(str(e))})") from None
            if written != len(times):
                raise RuntimeError(
                    f"ffmpeg wrote {written} of {len(times)} frames to {out} (the file was not replaced)"
                )

        files.atomic_write(out, write)
    return {
        "path": out,
        "frames": len(times),
        "seconds": float(times[-1] - times[0]),
        "width": width,
        "height": height,
        "fps": fps,
    }


if __name__ == "__main__":  # pragma: no cover - the command line lives in risk_mppi_cli
    from risk_mppi_cli.render import main

    sys.exit(main())
