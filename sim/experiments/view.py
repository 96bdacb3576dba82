"""The closed loop live in a browser: ``risk-mppi view`` (viser, the ``view`` extra).

    risk-mppi view --course C [--planner risk] [--port 8080] [--host 127.0.0.1] [--speed 1.0]
                   [--samples 96] [--laps K] [--seed S] [--replan-period 1] [--lighting full|simple]

serves a 3-D view of :func:`sim.loop.closed_loop.run_closed_loop` flying a course, lap
after lap, at ``http://HOST:PORT``. It shows, in the world frame (z up, metres):

* the course: obstacles (boxes, cylinders, spheres), the flight volume (wireframe), the lap
  goals (small green spheres) and the floor grid;
* the vehicle: its body frame (axes: x red, y green, z blue) at the simulated attitude, its
  collision sphere, and the last ``TRAIL_S`` seconds of the flown path;
* the current plan (the trajectory being flown, white) and the bound tube around it: the
  space the collision sphere may sweep when the flown path stays within the plan's tracking
  error bound ``d_hat`` (radius ``d_hat + vehicle radius``; translucent blue; not drawn for a
  planner without a bound, ``no-risk`` and ``inflate``);
* the sampled trajectories of the last MPPI iteration of each plan (``--samples`` of the ``N``,
  chosen at evenly spaced cost ranks), coloured by cost rank from green (cheapest) to red;
* collisions: a red sphere where a contact began;
* a live table: planner, lap, simulated time, speed, clearance of the collision sphere, plan
  latency (last and median of the lap), the bound, collisions (this lap and in all).

Controls (the panel on the right): **Pause** / **Resume**, **Step** (pauses, then plays the rest
of the current replanning period, or the next period when the current one has been played), the
planner of the *next* lap (a dropdown of :data:`sim.loop.planners.PLANNERS`) and the
playback speed. ``--lighting simple`` replaces viser's environment map and shadows by a
hemisphere light (a software-rendered browser draws it many times faster).

How it runs: a background thread (:class:`Flyer`) flies one lap at a time with
``run_closed_loop(..., on_period=...)`` (each lap a run of its own, from the course start, with
seed ``seed + lap``; a lap starts once the previous lap's periods have all been taken by the
playback, with the planner chosen by then) and queues what every replanning
period flew and planned (:class:`~sim.loop.closed_loop.Period`, made a :class:`Frame`);
the main thread (:class:`Player`, :class:`Scene`) plays
the queued periods back in simulated time paced to the wall clock times ``--speed``, at up to
``FPS`` frames per second. The queue holds ``QUEUE_PERIODS`` periods, so a plan made while the
previous period plays costs no visible time; while paused the simulation waits too. The loop is
the real one (default: the paused-time loop of ``risk-mppi evaluate``, replanning every
``--replan-period`` seconds of simulated time); the planner latency in the table is the measured
wall time of each plan.

Safety: the server binds to 127.0.0.1 unless ``--host`` says otherwise; any other address prints
a warning (whoever reaches it sees and controls the view). Errors: an unknown course or planner,
a port in use or an address that cannot be bound: one line, exit 2; Ctrl-C: a clean stop, exit 0.
"""

from __future__ import annotations

import contextlib
import ipaddress
import math
import os
import queue
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, replace

import numpy as np

__all__ = [
    "run",
    "Frame",
    "make_frame",
    "Controls",
    "Flyer",
    "Player",
    "Scene",
    "table_rows",
    "table_markdown",
    "tube_mesh",
    "check_bind",
    "is_loopback",
    "serve",
    "EXTRA_HINT",
]

#: the one-line hint when viser is missing
EXTRA_HINT = "risk-mppi view needs the 'view' extra: pip install 'risk-mppi[view]' (viser)"
FPS = 30.0  # playback frames per second (at most)
QUEUE_PERIODS = 2  # replanning periods flown ahead of the playback
TRAIL_S = 10.0  # [s] of flown path shown behind the vehicle
PATH_DT = 0.05  # [s] spacing of the drawn plan and tube
TUBE_SIDES = 16  # vertices around the tube
MAX_SAMPLES_SHOWN = 1000
TABLE_PERIOD_S = 0.1  # [s] wall time between table updates
#: ``full``: viser's (an environment map and shadows); ``simple``: a hemisphere light, no
#: shadows (a software-rendered browser draws it many times faster)
LIGHTING = ("full", "simple")


# ---------------------------------------------------------------------------- pure helpers
def is_loopback(host: str) -> bool:
    """``host`` (a name or an address) is a loopback address (127.0.0.0/8, ::1, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_bind(host: str, port: int) -> None:
    """``ValueError`` naming ``--host`` / ``--port`` unless a TCP server can listen there now
    (viser itself would move on to the next free port, or wait forever for an address it cannot
    bind). Port 0: any free port."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as e:
        raise ValueError(f"--host {host!r}: cannot be resolved ({e.strerror})") from None
    family, _, _, _, addr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server will
        try:
            s.bind(addr)
            s.listen(1)
        except OSError as e:
            if e.errno == 98 or "in use" in str(e):  # EADDRINUSE
                raise ValueError(f"--port {port}: already in use on {host} (choose another --port)") from None
            raise ValueError(f"--host {host!r} --port {port}: cannot listen there ({e.strerror or e})") from None


def _yaw_wxyz(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def tube_mesh(path: np.ndarray, radius: float, sides: int = TUBE_SIDES) -> tuple[np.ndarray, np.ndarray]:
    """A closed-sided tube of ``radius`` [m] around the polyline ``path (L, 3)``: vertices
    ``(L * sides, 3)`` (rings perpendicular to the path, frames carried along it without
    twisting) and triangles ``(2 * (L - 1) * sides, 3)``. Repeated points are dropped first."""
    path = np.asarray(path, float)
    keep = np.r_[True, np.linalg.norm(np.diff(path, axis=0), axis=1) > 1e-6]
    path = path[keep]
    if len(path) < 2:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int32)
    tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    ref = np.array([0.0, 0.0, 1.0]) if abs(tangent[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    n = np.cross(tangent[0], ref)
    n /= np.linalg.norm(n)
    normals = np.empty_like(path)
    for i, t in enumerate(tangent):  # parallel transport: project the previous normal
        n = n - (n @ t) * t
        norm = np.linalg.norm(n)
        n = n / norm if norm > 1e-9 else normals[i - 1]
        normals[i] = n
    binormals = np.cross(tangent, normals)
    phi = np.linspace(0.0, 2 * np.pi, sides, endpoint=False)
    ring = np.cos(phi)[None, :, None] * normals[:, None] + np.sin(phi)[None, :, None] * binormals[:, None]
    vertices = (path[:, None] + radius * ring).reshape(-1, 3)
    L = len(path)
    i = np.arange(L - 1)[:, None] * sides
    j = np.arange(sides)[None, :]
    a, b = i + j, i + (j + 1) % sides
    c, d = a + sides, b + sides
    faces = np.concatenate([np.stack([a, b, c], -1), np.stack([b, d, c], -1)], axis=1).reshape(-1, 3)
    return vertices, faces.astype(np.int32)


def _cost_colors(rank: np.ndarray) -> np.ndarray:
    """``(n, 3)`` uint8 colours of cost ranks in [0, 1]: green (cheapest) -> yellow -> red."""
    r = np.clip(2.0 * rank, 0.0, 1.0)
    g = np.clip(2.0 * (1.0 - rank), 0.0, 1.0)
    return (np.stack([r, g, np.full_like(rank, 0.15)], -1) * 255).astype(np.uint8)


@dataclass
class Frame:
    """One replanning period ready to draw (world frame, metres, the run's clock in seconds).

    ``t, pos, quat, vel, clearance``: the flown samples (as :class:`~sim.loop.closed_loop.Period`);
    ``plan (L, 3)``: the trajectory being flown at the period's end from its takeover, every
    ``PATH_DT`` (``None`` before the first plan); ``tube``: its bound tube (vertices, faces) or
    ``None``; ``samples (n, 2, 3)`` line segments of the shown sampled trajectories and
    ``sample_colors (n, 2, 3)`` uint8 (``None`` when the period made no plan); ``contacts (c, 3)``:
    where contacts began; the rest as in the Period.
    """

    t: np.ndarray
    pos: np.ndarray
    quat: np.ndarray
    vel: np.ndarray
    clearance: np.ndarray
    lap: int
    planner: str
    plan: np.ndarray | None
    tube: tuple[np.ndarray, np.ndarray] | None
    samples: np.ndarray | None
    sample_colors: np.ndarray | None
    contacts: np.ndarray
    latency_ms: float | None
    taken_over: bool
    d_hat: float | None
    collisions: int
    goal: int


def make_frame(period, planner, name: str, lap: int, shown: int, radius: float, in_contact: bool) -> Frame:
    """The :class:`Frame` of a :class:`~sim.loop.closed_loop.Period` flown by ``planner``
    (named ``name``, lap ``lap``): ``shown`` sampled trajectories, the tube of the collision
    sphere's ``radius`` plus the bound; ``in_contact``: the previous period ended in contact."""
    import torch

    from torch_mppi.trajectory import evaluate

    plan = tube = None
    if period.active is not None:
        a = period.active
        t = torch.arange(0.0, a.horizon + 1e-9, PATH_DT, dtype=torch.float64)
        plan = evaluate(a.coefficients.double(), a.T, t, derivatives=0)[0].numpy()
        if period.d_hat is not None:
            tube = tube_mesh(plan, radius + float(period.d_hat))
    segs = colors = None
    p = period.plan
    if p is not None and p.samples is not None:
        costs = p.sample_costs.double().numpy()
        order = np.argsort(costs, kind="stable")
        n = min(shown, len(order))
        pick = order[np.unique(np.linspace(0, len(order) - 1, n).round().astype(int))]
        with torch.inference_mode():
            batch = planner.trajectories(p.samples[pick], torch.stack([p.p0, p.v0, p.a0]))
        pts = batch.pos.double().numpy()  # (n, K, 3)
        segs = np.stack([pts[:, :-1], pts[:, 1:]], axis=2).reshape(-1, 2, 3)
        rank = np.linspace(0.0, 1.0, len(pick)) if len(pick) > 1 else np.zeros(1)
        c = _cost_colors(rank)  # pick is in cost order
        colors = np.repeat(c[:, None, None, :], pts.shape[1] - 1, axis=1).repeat(2, axis=2).reshape(-1, 2, 3)
    inside = period.clearance < 0
    before = np.r_[in_contact, inside[:-1]] if len(inside) else inside
    return Frame(
        t=period.t,
        pos=period.pos,
        quat=period.quat,
        vel=period.vel,
        clearance=period.clearance,
        lap=lap,
        planner=name,
        plan=plan,
        tube=tube,
        samples=segs,
        sample_colors=colors,
        contacts=period.pos[inside & ~before],
        latency_ms=period.latency_ms,
        taken_over=period.taken_over,
        d_hat=period.d_hat,
        collisions=period.collisions,
        goal=period.goal,
    )


# ---------------------------------------------------------------------------- the controls
class Controls:
    """What the panel sets and the playback and flying threads read.

    ``planner``: the planner of the next lap; ``speed``: simulated seconds per wall second;
    ``paused``; a count of **Step** presses not yet played (:meth:`request_step`,
    :meth:`take_step`, under a lock: the panel's thread adds, the playback takes); ``stop``: set
    when the view closes."""

    def __init__(self, planner: str, speed: float = 1.0):
        self.planner, self.speed, self.paused = planner, float(speed), False
        self.stop = threading.Event()
        self._steps = 0
        self._lock = threading.Lock()

    @property
    def steps(self) -> int:
        """Step presses not yet played."""
        return self._steps

    def toggle_pause(self) -> bool:
        """Pause, or resume (forgetting unplayed steps); returns ``paused``."""
        with self._lock:
            self.paused = not self.paused
            self._steps = 0
            return self.paused

    def request_step(self) -> None:
        """Play one more replanning period (and pause, if playing)."""
        with self._lock:
            self.paused = True
            self._steps += 1

    def take_step(self) -> bool:
        """One unplayed step, if any, is taken (True)."""
        with self._lock:
            if self._steps <= 0:
                return False
            self._steps -= 1
            return True


# ---------------------------------------------------------------------------- the flying thread
class _Stopped(Exception):
    """The view is closing: ends the run from inside ``on_period``."""


class Flyer(threading.Thread):
    """Flies lap after lap, one ``run_closed_loop`` per lap, and queues their frames, each lap's
    after a ``("lap", index, planner name)`` marker, and ``("end", laps, None)`` after the last.

    A lap starts once the playback has taken every frame of the one before (so the planner chosen
    while a lap plays flies the next one); lap ``k`` is flown with seed ``seed + k``. ``build(name)``
    makes a planner (each once; ``planners`` may hold some already built). An error ends the
    thread, sets ``controls.stop`` and is kept in :attr:`error`."""

    def __init__(
        self,
        course,
        build,
        loop,
        controls: Controls,
        frames: queue.Queue,
        seed: int,
        shown: int,
        laps: int | None,
        planners: dict | None = None,
    ):
        super().__init__(name="risk-mppi-view-flyer", daemon=True)
        self.course, self.build, self.loop, self.controls = course, build, loop, controls
        self.frames, self.seed, self.shown, self.laps = frames, seed, shown, laps
        self.error: BaseException | None = None
        self.planners: dict = dict(planners or {})

    def _put(self, item) -> None:
        while not self.controls.stop.is_set():
            try:
                self.frames.put(item, timeout=0.1)
                return
            except queue.Full:
                continue
        raise _Stopped

    def _drained(self) -> None:
        while not self.frames.empty():
            if self.controls.stop.wait(0.02):
                raise _Stopped

    def run(self) -> None:
        from ..loop.closed_loop import run_closed_loop

        try:
            lap = 0
            while not self.controls.stop.is_set() and (self.laps is None or lap < self.laps):
                self._drained()
                name = self.controls.planner
                if name not in self.planners:
                    self.planners[name] = self.build(name)
                planner = self.planners[name]
                radius = planner.config.vehicle_radius
                self._put(("lap", lap, name))
                state = {"contact": False}

                def on_period(period, lap=lap, name=name, planner=planner, radius=radius, state=state):
                    frame = make_frame(period, planner, name, lap, self.shown, radius, state["contact"])
                    if len(period.clearance):
                        state["contact"] = bool(period.clearance[-1] < 0)
                    self._put(frame)

                run_closed_loop(self.course, planner, self.loop, seed=self.seed + lap, on_period=on_period)
                lap += 1
            self._put(("end", lap, None))
        except _Stopped:
            pass
        except BaseException as e:  # noqa: BLE001 - reported by the main thread as one line
            self.error = e
            self.controls.stop.set()


# ---------------------------------------------------------------------------- the playback
def table_rows(player: Player) -> dict[str, str]:
    """The live table of what ``player`` shows now (name -> text)."""
    c, f, k = player.controls, player.frame, player.k
    rows = {"planner": player.name + ("" if c.planner == player.name else f" (next lap: {c.planner})")}
    if f is None:  # a lap's first period is on its way
        return {**rows, "lap": f"{player.lap + 1}", "status": player.status}
    lat = player.latencies
    return {
        **rows,
        "lap": f"{player.lap + 1}, goal {f.goal + 1}",
        "sim time": f"{player.clock:.2f} s",
        "speed": f"{float(np.linalg.norm(f.vel[k])):.2f} m/s",
        "clearance": f"{float(f.clearance[k]):.3f} m",
        "plan latency": f"{lat[-1]:.0f} ms (median {float(np.median(lat)):.0f})" if lat else "-",
        "bound d_hat": "-" if f.d_hat is None else f"{f.d_hat * 100:.1f} cm",
        "collisions": f"{player.lap_collisions} this lap, {player.earlier_collisions + player.lap_collisions} in all",
        "status": player.status,
    }


def table_markdown(rows: dict[str, str]) -> str:
    """``rows`` as a two-column markdown table."""
    return "| | |\n|---|---|\n" + "\n".join(f"| {k} | {v} |" for k, v in rows.items())


class Player:
    """Plays the queued frames back in simulated time, paced by the wall time it is given.

    ``scene`` takes ``new_lap()``, ``show_frame(frame)`` (once per period: plan, tube, samples,
    contacts) and ``show_state(pos, quat, trail)`` (every tick: the vehicle and its trail);
    :func:`table_rows` reads what it shows. :meth:`tick` moves the shown time (``clock`` [s],
    the lap's clock) on by the wall time times ``controls.speed`` within the current period and
    takes the next frame at its end; while paused it stands still, except that a **Step** plays
    the rest of the current period, or the next one from the current period's end."""

    def __init__(self, scene, controls: Controls, frames: queue.Queue):
        self.scene, self.controls, self.frames = scene, controls, frames
        self.frame: Frame | None = None
        self.clock = 0.0
        self.k = 0  # the sample of ``frame`` shown
        self.lap, self.name = 0, controls.planner
        self.latencies: list[float] = []
        self.lap_collisions = 0
        self.earlier_collisions = 0  # of the laps before
        self.status = "starting"
        self.ended = False
        self._step_until: float | None = None
        self._trail_t, self._trail_p = np.zeros(0), np.zeros((0, 3))

    def _at_end(self) -> bool:
        return self.frame is None or self.clock >= self.frame.t[-1]

    def _take(self, wait: float) -> bool:
        """The next queued item (waiting up to ``wait`` s for it); False if none came."""
        try:
            item = self.frames.get(timeout=wait) if wait > 0 else self.frames.get_nowait()
        except queue.Empty:
            return False
        if isinstance(item, tuple):
            kind, lap, name = item
            if kind == "end":
                self.ended = True
                return True
            self.earlier_collisions += self.lap_collisions
            self.lap, self.name = lap, name
            self.clock, self.frame, self.k, self.latencies, self.lap_collisions = 0.0, None, 0, [], 0
            self._trail_t, self._trail_p = np.zeros(0), np.zeros((0, 3))
            self.scene.new_lap()
            return True
        self.scene.show_frame(item)
        if item.latency_ms is not None:
            self.latencies.append(item.latency_ms)
        self.lap_collisions = item.collisions
        if len(item.t):
            self.frame = item
            self._trail_t, self._trail_p = np.r_[self._trail_t, item.t], np.r_[self._trail_p, item.pos]
        return True

    def tick(self, dt: float, wait: float = 0.0) -> bool:
        """Play ``dt`` wall seconds; False once the flyer's last lap has been played."""
        c = self.controls
        while not self.ended and self._at_end():
            if c.paused and c.steps <= 0 and self.frame is not None:
                break
            if not self._take(wait):
                self.status = "waiting for the planner"
                break
        f = self.frame
        if self.ended:
            self.status = "done"
            return False
        if f is None:
            return True
        end = float(f.t[-1])
        if c.paused and self.clock < end and (self._step_until is None or self.clock >= self._step_until):
            self._step_until = end if c.take_step() else None
        stepping = c.paused and self._step_until is not None and self.clock < self._step_until
        if not c.paused or stepping:
            start = float(f.t[0])
            self.clock = min(self.clock + dt * c.speed, end) if self.clock >= start else start
            self.status = "stepping" if stepping else "flying"
        elif c.paused:
            self.status = "paused"
        self.k = int(np.clip(np.searchsorted(f.t, self.clock), 0, len(f.t) - 1))
        keep = (self._trail_t <= self.clock + 1e-12) & (self._trail_t >= self.clock - TRAIL_S)
        trail = self._trail_p[keep] if keep.any() else f.pos[self.k : self.k + 1]
        self.scene.show_state(f.pos[self.k], f.quat[self.k], trail)
        return True


# ---------------------------------------------------------------------------- the scene
_OBSTACLE_COLOR = (120, 130, 150)
_PLAN_COLOR = (255, 255, 255)
_TRAIL_COLOR = (255, 170, 40)
_TUBE_COLOR = (80, 160, 255)
_CONTACT_COLOR = (255, 0, 0)


def _segments(points: np.ndarray) -> np.ndarray:
    """``(L - 1, 2, 3)`` the segments of a polyline ``(L, 3)`` (one degenerate segment if L = 1)."""
    points = np.asarray(points, float)
    return np.stack([points[:-1], points[1:]], axis=1) if len(points) > 1 else np.repeat(points[:1, None], 2, 1)


class Scene:
    """The viser scene and panel of one course (``server``: a ``viser.ViserServer``); the panel's
    controls write into ``controls``; ``planners``: the names the next-lap dropdown offers;
    ``radius``: the vehicle's collision sphere [m]; ``lighting``: one of :data:`LIGHTING`."""

    def __init__(self, server, course, controls: Controls, planners, radius: float, lighting: str = "full"):
        self.server, self.course, self.controls = server, course, controls
        s = server.scene
        s.set_up_direction("+z")
        if lighting == "simple":  # no environment map, no shadows: cheap for software WebGL
            s.configure_environment_map(None)
            s.configure_default_lights(cast_shadow=False)
            s.add_light_hemisphere("/light/sky", sky_color=(255, 255, 255), ground_color=(150, 150, 160), intensity=1.5)
        elif lighting != "full":
            raise ValueError(f"lighting must be one of {LIGHTING}, got {lighting!r}")
        lo, hi = (np.asarray(b, float) for b in course.bounds)
        centre, span = (lo + hi) / 2, float(np.max(hi - lo))
        s.add_grid(
            "/course/floor",
            width=float(hi[0] - lo[0]),
            height=float(hi[1] - lo[1]),
            position=(float(centre[0]), float(centre[1]), float(lo[2])),
            cell_size=0.5,
        )
        s.add_box(
            "/course/volume", color=(90, 90, 110), dimensions=tuple(hi - lo), wireframe=True, position=tuple(centre)
        )
        for i, o in enumerate(course.obstacles):
            name = f"/course/obstacle_{i}"
            if o.kind == "box":
                s.add_box(name, color=_OBSTACLE_COLOR, dimensions=o.size, position=o.center, wxyz=_yaw_wxyz(o.yaw))
            elif o.kind == "cylinder":
                s.add_cylinder(name, radius=o.radius, height=o.height, color=_OBSTACLE_COLOR, position=o.center)
            else:
                s.add_icosphere(name, radius=o.radius, color=_OBSTACLE_COLOR, position=o.center)
        for i, g in enumerate(np.asarray(course.goals, float)):
            s.add_icosphere(f"/course/goal_{i}", radius=0.05, color=(40, 200, 90), position=tuple(g))
        start = np.asarray(course.start.position, float)
        self.vehicle = s.add_frame("/vehicle", axes_length=0.25, axes_radius=0.012, position=tuple(start))
        s.add_icosphere("/vehicle/sphere", radius=radius, color=(255, 200, 60), opacity=0.35)
        one = np.zeros((1, 2, 3)) + start
        self.trail = s.add_line_segments("/trail", points=one, colors=_TRAIL_COLOR, thickness=0.012)
        self.plan = s.add_line_segments("/plan", points=one, colors=_PLAN_COLOR, thickness=0.015)
        self.samples = s.add_line_segments("/samples", points=one, colors=(0, 255, 0), thickness=0.004)
        self.tube = None
        self.contacts: list = []
        # from above the south side, the course left of the panel (which covers the right third)
        aim = centre + np.array([0.18, 0.05, -0.5 * float(hi[2] - lo[2]) / span]) * span
        server.initial_camera.position = tuple(aim + np.array([0.0, -0.35, 0.85]) * span)
        server.initial_camera.look_at = tuple(aim)

        g = server.gui
        g.set_panel_label(f"risk-mppi: {course.name}")
        self.table = g.add_markdown("starting ...")
        self.pause = g.add_button("Pause", hint="pause / resume the simulation")
        self.step = g.add_button("Step", hint="fly one replanning period (pauses)")
        self.choice = g.add_dropdown("Next lap's planner", tuple(planners), initial_value=controls.planner)
        self.speed = g.add_slider("Speed", min=0.1, max=4.0, step=0.1, initial_value=min(controls.speed, 4.0))

        @self.pause.on_click
        def _(_event):
            self.pause.label = "Resume" if controls.toggle_pause() else "Pause"

        @self.step.on_click
        def _(_event):
            controls.request_step()
            self.pause.label = "Resume"

        @self.choice.on_update
        def _(_event):
            controls.planner = self.choice.value

        @self.speed.on_update
        def _(_event):
            controls.speed = float(self.speed.value)

    def new_lap(self) -> None:
        """A new lap: the last lap's contact markers go."""
        for h in self.contacts:
            h.remove()
        self.contacts = []

    def show_frame(self, f: Frame) -> None:
        """What changes once per period: the plan, the tube, the samples, the contacts."""
        s = self.server.scene
        with self.server.atomic():
            if f.plan is not None:
                self.plan.points = _segments(f.plan)
            if f.samples is not None:
                self.samples.points, self.samples.colors = f.samples, f.sample_colors
            if self.tube is not None and (f.tube is None or not len(f.tube[0])):
                self.tube.remove()
                self.tube = None
            elif f.tube is not None and len(f.tube[0]):
                if self.tube is None:
                    self.tube = s.add_mesh_simple(
                        "/tube", f.tube[0], f.tube[1], color=_TUBE_COLOR, opacity=0.3, side="double"
                    )
                else:
                    self.tube.vertices, self.tube.faces = f.tube[0], f.tube[1]
            for p in f.contacts:
                name = f"/contacts/{len(self.contacts)}"
                self.contacts.append(s.add_icosphere(name, radius=0.05, color=_CONTACT_COLOR, position=tuple(p)))

    def show_state(self, pos, quat, trail: np.ndarray) -> None:
        """The vehicle at ``pos`` with attitude ``quat`` (w, x, y, z) and its flown ``trail (L, 3)``."""
        self.vehicle.position, self.vehicle.wxyz = tuple(map(float, pos)), tuple(map(float, quat))
        self.trail.points = _segments(trail)


# ---------------------------------------------------------------------------- serving
def serve(
    course,
    build,
    planners,
    first: str,
    loop,
    *,
    host: str,
    port: int,
    speed: float = 1.0,
    seed: int = 0,
    shown: int = 96,
    laps: int | None = None,
    lighting: str = "full",
    ready=None,
) -> int:
    """Serve the live view of ``course`` until Ctrl-C (or ``laps`` laps); returns the exit code 0.

    ``build(name)`` makes the planner ``name`` (one of ``planners``; ``first`` flies the first lap);
    ``loop``: the :class:`~sim.loop.closed_loop.ClosedLoopConfig` of each lap (its
    ``laps`` is set to 1). ``ready(url)`` is called once the server listens. An error of the
    flying thread is raised here, after the server has stopped."""
    try:
        import viser
    except ImportError:
        raise ValueError(EXTRA_HINT) from None
    if lighting not in LIGHTING:
        raise ValueError(f"lighting must be one of {LIGHTING}, got {lighting!r}")
    check_bind(host, port)
    first_planner = build(first)  # before the server: a planner that cannot be built fails at once
    server = viser.ViserServer(host=host, port=port, verbose=False)
    try:
        if port and server.get_port() != port:  # taken between the check and now
            raise ValueError(f"--port {port}: already in use on {host} (choose another --port)")
        controls = Controls(planner=first, speed=speed)
        scene = Scene(server, course, controls, planners, first_planner.config.vehicle_radius, lighting)
        frames: queue.Queue = queue.Queue(maxsize=QUEUE_PERIODS)
        flyer = Flyer(
            course, build, replace(loop, laps=1), controls, frames, seed, shown, laps, planners={first: first_planner}
        )
        url = f"http://{host if ':' not in host else f'[{host}]'}:{server.get_port()}"
        if ready is not None:
            ready(url)
        flyer.start()
        try:
            _play(Player(scene, controls, frames), scene)
        finally:
            controls.stop.set()
            flyer.join(timeout=10.0)
    finally:
        server.stop()
    if flyer.error is not None:
        raise flyer.error
    return 0


def _play(player: Player, scene: Scene) -> None:
    """The playback loop: ``FPS`` ticks a second, the table every ``TABLE_PERIOD_S``."""
    last_wall = last_table = time.perf_counter()
    while not player.controls.stop.is_set():
        now = time.perf_counter()
        going = player.tick(now - last_wall, wait=0.02)
        last_wall = now
        if now - last_table >= TABLE_PERIOD_S or not going:
            last_table = now
            scene.table.content = table_markdown(table_rows(player))
        if not going:
            return
        time.sleep(max(0.0, 1.0 / FPS - (time.perf_counter() - now)))


# ---------------------------------------------------------------------------- the command
#: [s] after Ctrl-C, the most ``risk-mppi view`` waits for its threads and the web server before
#: the process exits anyway
SHUTDOWN_GRACE_S = 10.0


def _force_exit(code: int) -> None:
    print("risk-mppi view: stopped", file=sys.stderr, flush=True)
    sys.stdout.flush()
    os._exit(code)


@contextlib.contextmanager
def bounded_ctrl_c(grace_s: float):
    """Ctrl-C raises KeyboardInterrupt as usual (``serve`` stops its threads and the server in its
    ``finally``), and arms a deadline: if the process has not exited ``grace_s`` later -- a thread
    of the web server still busy with a connected browser -- it exits anyway (code 0); a second
    Ctrl-C exits at once (130). The view keeps nothing that needs saving. The previous handler is
    restored on the way out; an armed deadline stays (the command is ending the process)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    armed = []

    def handler(signum, frame):
        if armed:
            _force_exit(130)
        timer = threading.Timer(grace_s, _force_exit, args=(0,))
        timer.daemon = True
        timer.start()
        armed.append(timer)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def run(
    course,
    planner: str = "risk",
    *,
    host: str = "127.0.0.1",
    port: int = 8080,
    speed: float = 1.0,
    seed: int = 0,
    planner_config: str | None = None,
    replan_period: float = 1.0,
    samples: int = 96,
    laps: int | None = None,
    lighting: str = "full",
) -> int:
    """``risk-mppi view``: serve the live view of ``course`` (a name from sim/courses/ or a path to
    a course TOML), ``planner`` flying the first lap, until Ctrl-C (exit 0, the process within
    ``SHUTDOWN_GRACE_S``) or ``laps`` laps. ``planner_config``: a preset name
    (:data:`sim.loop.planners.PLANNER_PRESETS`, default ``DEFAULT_PRESET``); ``samples``:
    sampled trajectories drawn per plan; the other arguments as :func:`serve`'s. Bad input raises
    ValueError (the CLI: one line, exit 2). With planners of your own, use :func:`serve`."""
    with bounded_ctrl_c(SHUTDOWN_GRACE_S):
        try:
            return _run(
                course,
                planner,
                host=host,
                port=port,
                speed=speed,
                seed=seed,
                planner_config=planner_config,
                replan_period=replan_period,
                shown=samples,
                laps=laps,
                lighting=lighting,
            )
        except KeyboardInterrupt:
            print("risk-mppi view: stopped", file=sys.stderr)
            return 0


def _run(course, planner: str, *, host, port, speed, seed, planner_config, replan_period, shown, laps, lighting) -> int:
    try:
        import viser  # noqa: F401 - checked before anything is built
    except ImportError:
        raise ValueError(EXTRA_HINT) from None
    import torch

    from ..courses import load
    from ..loop.closed_loop import ClosedLoopConfig, check_timing
    from ..loop.planners import DEFAULT_PRESET, PLANNERS, make_planner, planner_preset
    from ..vehicle import load_vehicle

    torch.set_num_threads(1)
    course = load(course)
    config = planner_preset(DEFAULT_PRESET if planner_config is None else planner_config).for_vehicle(load_vehicle())
    build = lambda name: make_planner(name, course, config)  # noqa: E731
    loop = ClosedLoopConfig(replan_period=replan_period)
    # the loop's timing rules, before the server starts
    check_timing(
        loop.replan_period,
        None,
        1.0 / load_vehicle().control_rate,
        config.horizon,
        {"replan_period": "--replan-period"},
    )
    if not is_loopback(host):
        print(
            f"risk-mppi: warning: --host {host} is not a loopback address: anyone who can reach it "
            "can watch and control this view",
            file=sys.stderr,
        )

    def ready(url):
        print(f"risk-mppi view: {course.name} at {url} (Ctrl-C to stop)", flush=True)

    return serve(
        course,
        build,
        PLANNERS,
        planner,
        loop,
        host=host,
        port=port,
        speed=speed,
        seed=seed,
        shown=shown,
        laps=laps,
        lighting=lighting,
        ready=ready,
    )
