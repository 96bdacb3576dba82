"""``risk-mppi view`` (sim.experiments.view): the watched closed loop, the frames, the playback and
the live table, the viser scene, and the page in a real (headless) Chromium."""

from __future__ import annotations

import base64
import io
import json
import os
import queue
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from sim.courses import load
from sim.experiments import view
from sim.loop.closed_loop import ClosedLoopConfig, run_closed_loop
from sim.loop.planners import make_planner
from torch_mppi.planner import PlannerConfig

ROOT = Path(__file__).resolve().parents[1]
SMALL_COURSE = Path(__file__).parent / "data" / "small_loop.toml"
CHROMIUM = Path("/usr/bin/chromium")
SMALL = dict(N=48, n_iter=4)  # a cheap planner: these tests check the plumbing, not plan quality


@pytest.fixture(scope="module")
def course():
    return load(SMALL_COURSE)


@pytest.fixture(scope="module")
def risk_planner(course):
    return make_planner("risk", course, PlannerConfig.fast(**SMALL), vehicle="crazyflie2")


@pytest.fixture(scope="module")
def watched(course, risk_planner):
    """A short watched run (the lap times out after 3 s) and its periods."""
    periods = []
    loop = ClosedLoopConfig(laps=1, lap_timeout=3.0)
    result = run_closed_loop(course, risk_planner, loop, seed=4, on_period=periods.append)
    return result, periods, loop


# ---------------------------------------------------------------------------- the hook and the samples
def test_watching_changes_nothing_and_the_periods_are_the_flight(course, risk_planner, watched):
    result, periods, loop = watched
    plain = run_closed_loop(course, risk_planner, loop, seed=4)
    for k, v in plain.series.items():
        np.testing.assert_array_equal(result.series[k], v, err_msg=k)
    strip = lambda m: {k: v for k, v in asdict(m).items() if "latenc" not in k}  # noqa: E731 - wall times
    assert [strip(m) for m in result.laps] == [strip(m) for m in plain.laps]
    # the periods, end to end, are exactly the flown series (a lap that timed out keeps them all)
    t = np.concatenate([p.t for p in periods])
    np.testing.assert_array_equal(t, result.series["t"])
    np.testing.assert_array_equal(np.concatenate([p.pos for p in periods]), result.series["pos"])
    np.testing.assert_array_equal(np.concatenate([p.clearance for p in periods]), result.series["clearance"])
    assert all(p.quat.shape == (len(p.t), 4) for p in periods)
    np.testing.assert_allclose(np.linalg.norm(np.concatenate([p.quat for p in periods]), axis=1), 1.0, atol=1e-6)
    planned = [p for p in periods if p.plan is not None]
    assert len(planned) == len(result.latencies_ms) == 3  # t = 0, 1, 2 s; the 3 s reset plans nothing
    assert [p.latency_ms for p in planned] == pytest.approx(result.latencies_ms)
    assert periods[-1].plan is None and periods[-1].active is None  # after the timed-out lap's reset
    for p in planned:
        assert p.taken_over == p.plan.feasible
        assert p.d_hat is not None and 0 < p.d_hat < 0.2  # a risk planner's bound [m]


def test_keep_samples_returns_the_last_iteration_without_changing_the_plan(course, risk_planner):
    p0 = torch.tensor(course.start.position, dtype=risk_planner.dtype)
    goal = torch.tensor(course.goals[0], dtype=risk_planner.dtype)
    z = torch.zeros(3, dtype=risk_planner.dtype)
    kept = risk_planner.plan(p0, z, z, goal, seed=5, keep_samples=True)
    plain = risk_planner.plan(p0, z, z, goal, seed=5)
    assert plain.samples is None and plain.sample_costs is None
    torch.testing.assert_close(kept.waypoints, plain.waypoints, rtol=0, atol=0)
    assert kept.cost == plain.cost
    c = risk_planner.config
    assert kept.samples.shape == (c.N, c.P, 3) and kept.sample_costs.shape == (c.N,)
    # they are what the cost function gives those samples
    start = torch.stack([p0, z, z])
    cost = risk_planner.plan_cost(risk_planner.context(start, goal, kept.inputs))
    torch.testing.assert_close(cost(kept.samples), kept.sample_costs)
    with pytest.raises(ValueError, match="keep_samples"):
        risk_planner.plan(p0, z, z, goal, seed=5, keep_samples="yes")


def test_on_period_must_be_callable(course, risk_planner):
    with pytest.raises(ValueError, match="on_period"):
        run_closed_loop(course, risk_planner, ClosedLoopConfig(laps=1), on_period=3)


# ---------------------------------------------------------------------------- frames
def test_frame_of_a_period(risk_planner, watched):
    _, periods, _ = watched
    period = next(p for p in periods if p.plan is not None and p.active is not None)
    radius = risk_planner.config.vehicle_radius
    f = view.make_frame(period, risk_planner, "risk", 0, 10, radius, in_contact=False)
    a = period.active
    # the plan from its takeover: starts at the plan's start state
    np.testing.assert_allclose(f.plan[0], a.p0.double().numpy(), atol=1e-5)
    # the tube: every ring vertex at radius + d_hat from the plan's path
    verts, faces = f.tube
    centre = np.repeat(f.plan, view.TUBE_SIDES, axis=0)
    np.testing.assert_allclose(np.linalg.norm(verts - centre, axis=1), radius + period.d_hat, rtol=1e-9)
    assert faces.max() < len(verts)
    # 10 sampled trajectories (K - 1 segments each), each from the plan's start, cheapest green, dearest red
    K = risk_planner.config.K
    assert f.samples.shape == (10 * (K - 1), 2, 3) and f.sample_colors.shape == f.samples.shape
    firsts = f.samples[:: K - 1, 0]
    np.testing.assert_allclose(firsts, np.repeat(period.plan.p0.double().numpy()[None], 10, 0), atol=1e-5)
    assert tuple(f.sample_colors[0, 0]) == (0, 255, 38) and tuple(f.sample_colors[-1, 0]) == (255, 0, 38)
    # the first shown is the cheapest sample, the last the dearest
    costs = period.plan.sample_costs
    start = torch.stack([period.plan.p0, period.plan.v0, period.plan.a0])
    for i, j in ((0, int(costs.argmin())), (9, int(costs.argmax()))):
        pos = risk_planner.trajectories(period.plan.samples[j : j + 1], start).pos[0].double().numpy()
        np.testing.assert_allclose(f.samples[i * (K - 1) : (i + 1) * (K - 1), 0], pos[:-1], atol=1e-5)


def test_contacts_are_where_a_contact_begins(risk_planner, watched):
    _, periods, _ = watched
    p = periods[1]
    n = len(p.t)
    clearance = np.full(n, 0.2)
    clearance[[1, 2, 5]] = -0.01  # contacts begin at 1 and 5
    f = view.make_frame(replace(p, clearance=clearance), risk_planner, "risk", 0, 4, 0.06, in_contact=False)
    np.testing.assert_array_equal(f.contacts, p.pos[[1, 5]])
    clearance[0] = -0.01  # in contact since the last period: no new contact at 0 (still at 5)
    f = view.make_frame(replace(p, clearance=clearance), risk_planner, "risk", 0, 4, 0.06, in_contact=True)
    np.testing.assert_array_equal(f.contacts, p.pos[[5]])


def test_tube_mesh_of_a_bent_path():
    s = np.linspace(0, np.pi, 30)
    path = np.stack([np.cos(s), np.sin(s), 0.1 * s], 1)
    verts, faces = view.tube_mesh(np.r_[path[:1], path], 0.05, sides=8)  # a repeated point is dropped
    assert verts.shape == (30 * 8, 3) and faces.shape == (2 * 29 * 8, 3)
    rings = verts.reshape(30, 8, 3) - path[:, None]
    np.testing.assert_allclose(np.linalg.norm(rings, axis=2), 0.05)
    tangent = np.gradient(path, axis=0)
    assert np.abs(np.einsum("lsk,lk->ls", rings, tangent)).max() < 1e-9  # rings across the path
    assert view.tube_mesh(np.zeros((3, 3)), 0.1)[0].shape == (0, 3)  # no length, no tube


# ---------------------------------------------------------------------------- playback and the table
class FakeScene:
    """Records what the player shows."""

    def __init__(self):
        self.frames, self.states, self.laps = [], [], 0

    def new_lap(self):
        self.laps += 1

    def show_frame(self, f):
        self.frames.append(f)

    def show_state(self, pos, quat, trail):
        self.states.append((np.array(pos), np.array(quat), np.array(trail)))


def _frame(t0: float, lap=0, collisions=0, latency=20.0, d_hat=0.01, n=11) -> view.Frame:
    """A period of n samples from t0 to t0 + 1 s along x at 1 m/s (speed 1 m/s, clearance 0.5 - t/10)."""
    t = t0 + np.linspace(0.1, 1.0, n - 1)
    t = np.r_[t0 + 1e-3, t]
    pos = np.stack([t, np.zeros(n), np.full(n, 0.5)], 1)
    vel = np.tile([1.0, 0.0, 0.0], (n, 1)) * np.r_[1.0, np.ones(n - 1) * 2.0][:, None]
    return view.Frame(
        t=t, pos=pos, quat=np.tile([1.0, 0, 0, 0], (n, 1)), vel=vel, clearance=0.5 - t / 10, lap=lap,
        planner="risk", plan=pos, tube=None, samples=None, sample_colors=None, contacts=np.zeros((0, 3)),
        latency_ms=latency, taken_over=True, d_hat=d_hat, collisions=collisions, goal=1,
    )  # fmt: skip


def _player(items, planner="risk"):
    q = queue.Queue()
    for item in items:
        q.put(item)
    scene, controls = FakeScene(), view.Controls(planner)
    return view.Player(scene, controls, q), scene, controls


def test_playback_follows_simulated_time_and_the_table_reads_it():
    frames = [_frame(0.0, latency=30.0), _frame(1.0, collisions=1, latency=10.0), _frame(2.0, latency=50.0)]
    player, scene, controls = _player([("lap", 0, "risk"), *frames])
    assert player.tick(0.0)
    assert scene.laps == 1 and len(scene.frames) == 1 and player.clock == pytest.approx(frames[0].t[0])
    player.tick(0.45)  # wall s at speed 1
    assert player.clock == pytest.approx(0.451)
    f = frames[0]
    assert player.k == 5 and f.t[5] == pytest.approx(0.5)  # the first sample at or after the clock
    np.testing.assert_array_equal(scene.states[-1][0], f.pos[5])
    rows = view.table_rows(player)
    assert rows["sim time"] == "0.45 s" and rows["speed"] == "2.00 m/s" and rows["clearance"] == "0.450 m"
    assert rows["plan latency"] == "30 ms (median 30)" and rows["bound d_hat"] == "1.0 cm"
    assert rows["collisions"] == "0 this lap, 0 in all" and rows["status"] == "flying" and rows["lap"] == "1, goal 2"
    controls.speed = 2.0
    player.tick(0.5)  # 1 simulated s: to the end of the period (not beyond it)
    assert player.clock == pytest.approx(1.0)
    player.tick(0.25)  # the next period
    assert len(scene.frames) == 2 and player.clock == pytest.approx(frames[1].t[0])
    player.tick(0.25)
    rows = view.table_rows(player)
    assert rows["plan latency"] == "10 ms (median 20)" and rows["collisions"] == "1 this lap, 1 in all"
    # the trail: what was flown in the last TRAIL_S up to the clock, from both periods
    trail = scene.states[-1][2]
    assert trail[0, 0] == pytest.approx(1e-3) and trail[-1, 0] <= player.clock + 1e-12
    assert "median" in view.table_markdown(rows) and view.table_markdown(rows).startswith("| | |")


def test_pause_and_step():
    frames = [_frame(float(i)) for i in range(4)]
    player, scene, controls = _player([("lap", 0, "risk"), *frames])
    player.tick(0.0)
    player.tick(0.3)
    assert controls.toggle_pause() is True
    clock = player.clock
    for _ in range(3):
        player.tick(0.5)
    assert player.clock == clock and view.table_rows(player)["status"] == "paused"
    controls.request_step()  # the rest of this period, then stop
    for _ in range(6):
        player.tick(0.3)
    assert player.clock == pytest.approx(1.0) and len(scene.frames) == 1 and controls.steps == 0
    assert view.table_rows(player)["status"] == "paused"
    controls.request_step()
    controls.request_step()  # two more periods: to the end of the third
    for _ in range(12):
        player.tick(0.3)
    assert player.clock == pytest.approx(3.0) and len(scene.frames) == 3 and controls.steps == 0
    assert controls.toggle_pause() is False  # resume
    player.tick(0.3)
    player.tick(0.3)
    assert len(scene.frames) == 4 and player.clock > 3.0 and view.table_rows(player)["status"] == "flying"


def test_laps_and_the_next_planner_in_the_table():
    items = [("lap", 0, "risk"), _frame(0.0, collisions=2), ("lap", 1, "no-risk"), _frame(0.0, lap=1, collisions=1)]
    player, scene, controls = _player([*items, ("end", 2, None)])
    player.tick(0.0)
    controls.planner = "no-risk"  # chosen in the panel for the next lap
    assert view.table_rows(player)["planner"] == "risk (next lap: no-risk)"
    while player.clock < 1.0:
        player.tick(0.5)
    assert view.table_rows(player)["collisions"] == "2 this lap, 2 in all"
    player.tick(0.1)
    assert scene.laps == 2 and player.lap == 1 and player.clock == pytest.approx(1e-3)
    rows = view.table_rows(player)
    assert rows["planner"] == "no-risk" and rows["collisions"] == "1 this lap, 3 in all" and rows["lap"] == "2, goal 2"
    player.tick(1.0)
    assert not player.tick(0.1) and view.table_rows(player)["status"] == "done"


def test_flyer_flies_lap_after_lap_with_the_planner_chosen_meanwhile(course, risk_planner):
    built = []

    def build(name):
        built.append(name)
        return make_planner(name, course, PlannerConfig.fast(**SMALL), vehicle="crazyflie2")

    controls = view.Controls("risk")
    frames = queue.Queue(maxsize=2)
    loop = ClosedLoopConfig(laps=1, lap_timeout=2.0)
    flyer = view.Flyer(course, build, loop, controls, frames, 7, 5, laps=2, planners={"risk": risk_planner})
    flyer.start()
    items = []
    while not items or items[-1][0:1] != ("end",):
        item = frames.get(timeout=60)
        items.append(item if isinstance(item, tuple) else (item.lap, item.planner))
        if len(items) == 2:
            controls.planner = "no-risk"  # while lap 0 flies
    flyer.join(10)
    assert flyer.error is None and built == ["no-risk"]
    assert items[0] == ("lap", 0, "risk") and ("lap", 1, "no-risk") in items and items[-1] == ("end", 2, None)
    i = items.index(("lap", 1, "no-risk"))
    assert set(items[1:i]) == {(0, "risk")} and set(items[i + 1 : -1]) == {(1, "no-risk")}
    assert len(items[1:i]) == 3  # plans at 0 and 1 s, and the reset at 2 s


def test_flyer_reports_an_error_and_stops(course):
    def build(name):
        raise ValueError(f"no planner {name}")

    controls = view.Controls("risk")
    flyer = view.Flyer(course, build, ClosedLoopConfig(laps=1), controls, queue.Queue(2), 0, 5, laps=1)
    flyer.start()
    flyer.join(10)
    assert isinstance(flyer.error, ValueError) and controls.stop.is_set()


# ---------------------------------------------------------------------------- the viser scene
def test_scene_updates(course, risk_planner, watched):
    viser = pytest.importorskip("viser")
    _, periods, _ = watched
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        controls = view.Controls("risk")
        scene = view.Scene(server, course, controls, ("risk", "no-risk"), 0.06)
        period = next(p for p in periods if p.plan is not None and p.active is not None)
        clearance = period.clearance.copy()
        clearance[3] = -0.01
        f = view.make_frame(replace(period, clearance=clearance), risk_planner, "risk", 0, 6, 0.06, False)
        scene.show_frame(f)
        np.testing.assert_allclose(scene.plan.points, np.stack([f.plan[:-1], f.plan[1:]], 1), atol=1e-6)
        np.testing.assert_allclose(scene.samples.points, f.samples, atol=1e-6)
        np.testing.assert_array_equal(scene.samples.colors, f.sample_colors)
        np.testing.assert_allclose(scene.tube.vertices, f.tube[0], atol=1e-6)
        assert len(scene.contacts) == 1
        np.testing.assert_allclose(scene.contacts[0].position, period.pos[3], atol=1e-6)
        scene.show_frame(replace(f, tube=None, contacts=np.zeros((0, 3))))  # a planner without a bound
        assert scene.tube is None and len(scene.contacts) == 1
        scene.new_lap()
        assert scene.contacts == []
        scene.show_state(period.pos[2], period.quat[2], period.pos[:3])
        np.testing.assert_allclose(scene.vehicle.position, period.pos[2], atol=1e-6)
        np.testing.assert_allclose(scene.vehicle.wxyz, period.quat[2], atol=1e-6)
        assert scene.trail.points.shape == (2, 2, 3)
        # the panel's controls
        scene.choice.value = "no-risk"
        assert controls.planner == "no-risk"
    finally:
        server.stop()


def test_serve_flies_the_laps_asked_for_and_returns(course, risk_planner):
    pytest.importorskip("viser")
    urls, built = [], []

    def build(name):
        built.append(name)
        return risk_planner

    loop = ClosedLoopConfig(lap_timeout=2.0)
    code = view.serve(course, build, ("risk",), "risk", loop, host="127.0.0.1", port=0, speed=20.0, laps=2,
                      shown=4, lighting="simple", ready=urls.append)  # fmt: skip
    assert code == 0 and built == ["risk"]  # built once, before the server
    assert len(urls) == 1 and urls[0].startswith("http://127.0.0.1:") and not urls[0].endswith(":0")
    with pytest.raises(ValueError, match="lighting"):
        view.serve(course, build, ("risk",), "risk", loop, host="127.0.0.1", port=0, laps=1, lighting="dim")


# ---------------------------------------------------------------------------- the command
def test_binding_is_checked():
    assert view.is_loopback("127.0.0.1") and view.is_loopback("::1") and view.is_loopback("localhost")
    assert not view.is_loopback("0.0.0.0") and not view.is_loopback("192.168.1.7")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        with pytest.raises(ValueError, match=f"--port {port}: already in use"):
            view.check_bind("127.0.0.1", port)
    with pytest.raises(ValueError, match="--host"):
        view.check_bind("no-such-host.invalid", 8080)


def test_cli_defaults_and_errors(capsys):
    import risk_mppi_cli

    args = risk_mppi_cli.build_parser().parse_args(["view", "--course", "rect_loop"])
    assert (args.host, args.port, args.planner, args.speed) == ("127.0.0.1", 8080, "risk", 1.0)
    assert risk_mppi_cli.main(["view", "--course", "rect_loop", "--port", "70000"]) == 2
    assert "--port" in capsys.readouterr().err
    assert risk_mppi_cli.main(["view", "--course", "no_such_course"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("risk-mppi: error:") and "no_such_course" in err and "\n" not in err
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        assert risk_mppi_cli.main(["view", "--course", "rect_loop", "--port", str(port)]) == 2
        assert f"--port {port}: already in use" in capsys.readouterr().err
        # another address only when asked for, and with a warning (the port is in use there too)
        assert risk_mppi_cli.main(["view", "--course", "rect_loop", "--host", "0.0.0.0", "--port", str(port)]) == 2
    err = capsys.readouterr().err
    assert "--host 0.0.0.0 is not a loopback address" in err and f"--port {port}: already in use" in err
    # a replan period off the 2 ms control grid is refused before the server starts
    assert risk_mppi_cli.main(["view", "--course", "rect_loop", "--replan-period", "0.1003", "--port", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--replan-period must be a multiple of the control period 0.002 s, got 0.1003" in err and "\n" not in err
    assert risk_mppi_cli.main(["view", "--course", "rect_loop", "--replan-period", "6", "--port", "1"]) == 2
    err = capsys.readouterr().err
    assert "--replan-period must be <= the planner horizon 5 s" in err and err.rstrip().endswith("got 6")


def test_without_the_extra_one_line_names_it(monkeypatch, capsys):
    import risk_mppi_cli

    monkeypatch.setitem(sys.modules, "viser", None)  # import viser -> ImportError
    assert risk_mppi_cli.main(["view", "--course", "rect_loop"]) == 2
    assert capsys.readouterr().err.strip() == f"risk-mppi: error: {view.EXTRA_HINT}"


# ---------------------------------------------------------------------------- in a real browser
class Chromium:
    """Headless Chromium driven over the DevTools protocol (a websocket: ``websockets``, which
    viser depends on)."""

    def __init__(self, size=(960, 600)):
        from websockets.sync.client import connect

        self.dir = tempfile.TemporaryDirectory(prefix="risk-mppi-chromium-")
        args = [
            str(CHROMIUM), "--headless=new", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader", "--no-first-run", "--no-default-browser-check", "--disable-extensions",
            "--remote-debugging-port=0", f"--user-data-dir={self.dir.name}", f"--window-size={size[0]},{size[1]}",
            "about:blank",
        ]  # fmt: skip
        self.proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = Path(self.dir.name) / "DevToolsActivePort"
        deadline = time.monotonic() + 60
        while not (port_file.exists() and len(port_file.read_text().split()) >= 2):
            if time.monotonic() > deadline or self.proc.poll() is not None:
                self.close()
                raise RuntimeError("chromium did not start")
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=30) as r:
            page = next(t for t in json.load(r) if t["type"] == "page")
        self.ws = connect(page["webSocketDebuggerUrl"], max_size=64 * 2**20, open_timeout=30)
        self.n = 0
        self.send(
            "Emulation.setDeviceMetricsOverride", width=size[0], height=size[1], deviceScaleFactor=1, mobile=False
        )

    def send(self, method: str, timeout: float = 60.0, **params):
        self.n += 1
        self.ws.send(json.dumps({"id": self.n, "method": method, "params": params}))
        deadline = time.monotonic() + timeout
        while True:
            msg = json.loads(self.ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if msg.get("id") == self.n:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg["result"]

    def eval(self, js: str):
        return self.send("Runtime.evaluate", expression=js, returnByValue=True)["result"].get("value")

    def screenshot(self) -> np.ndarray:
        from PIL import Image

        png = base64.b64decode(self.send("Page.captureScreenshot", format="png")["data"])
        self.last_png = png
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))

    def close(self):
        if getattr(self, "ws", None) is not None:
            self.ws.close()
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.dir.cleanup()


_TABLE_JS = "JSON.stringify([...document.querySelectorAll('td')].map(e => e.innerText))"
_HIDE_TOASTS_JS = (
    "document.head.insertAdjacentHTML('beforeend', "
    "'<style>.mantine-Notifications-root{display:none !important}</style>'); true"
)


_CLICK_JS = "[...document.querySelectorAll('button')].find(b => b.innerText.trim() == '%s').click(); true"


def _table(browser) -> dict[str, str]:
    cells = json.loads(browser.eval(_TABLE_JS) or "[]")
    return dict(zip(cells[::2], cells[1::2]))


def _canvas_stats(img: np.ndarray, width: int) -> tuple[float, float]:
    """(std, fraction of pixels away from the background colour) of the 3-D view left of the
    panel, without the corner where the axes gizmo sits (drawn even with an empty scene)."""
    a = img[:, :width].astype(float).copy()
    a[-100:, :100] = np.nan
    px = a.reshape(-1, 3)
    px = px[~np.isnan(px).any(1)]
    bg = np.median(px, axis=0)
    return float(px.std()), float((np.abs(px - bg).sum(1) > 60).mean())


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
@pytest.mark.skipif(not CHROMIUM.exists(), reason="no /usr/bin/chromium (Debian package 'chromium') to load the page")
def test_the_page_in_a_real_browser(tmp_path):
    pytest.importorskip("viser")
    pytest.importorskip("websockets.sync.client")
    port = _free_port()
    cmd = [sys.executable, "-m", "risk_mppi_cli", "view", "--course", "rect_loop", "--port", str(port)]
    cmd += ["--samples", "24", "--speed", "2", "--lighting", "simple"]  # simple: software WebGL here
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    server = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    browser = None
    try:
        deadline = time.monotonic() + 120
        line = ""
        while not line.startswith("risk-mppi view:"):  # "... rect_loop at http://127.0.0.1:PORT (Ctrl-C to stop)"
            line = server.stdout.readline()
            assert line or server.poll() is None, server.stderr.read()
            assert time.monotonic() < deadline, "the server did not start"
        assert f"at http://127.0.0.1:{port}" in line  # localhost by default
        browser = Chromium()
        browser.send("Page.navigate", url=f"http://127.0.0.1:{port}/")
        deadline = time.monotonic() + 120
        while "sim time" not in (first := _table(browser)):  # the page is connected and the loop flies
            assert time.monotonic() < deadline, "the table never came"
            time.sleep(0.2)
        browser.eval(_HIDE_TOASTS_JS)  # "software WebGL" notice: not part of the view
        # the panel's left edge: the canvas left of it is the 3-D view
        left = int(
            browser.eval("Math.min(...[...document.querySelectorAll('td')].map(e => e.getBoundingClientRect().left))")
        )
        deadline = time.monotonic() + 120
        while True:  # the scene: software WebGL on a busy machine takes a while
            std, drawn = _canvas_stats(browser.screenshot(), left - 20)
            if drawn > 0.03 or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        assert std > 10 and drawn > 0.03, f"blank 3-D view: std {std:.1f}, {drawn:.1%} drawn pixels"
        while "sim time" not in (second := _table(browser)):  # (not between two laps)
            time.sleep(0.1)
        assert second["sim time"] != first["sim time"], (first, second)  # the table updates
        assert set(second) >= {"speed", "clearance", "plan latency", "collisions"}
        assert second["planner"].startswith("risk")
        # the panel's Pause: the simulated time stands still, and Step flies one period on
        browser.eval(_CLICK_JS % "Pause")
        deadline = time.monotonic() + 60
        while (paused := _table(browser)).get("status") != "paused":
            assert time.monotonic() < deadline, paused
            time.sleep(0.1)
        time.sleep(1.0)
        assert _table(browser)["sim time"] == paused["sim time"]
        browser.eval(_CLICK_JS % "Step")
        deadline = time.monotonic() + 60
        while (stepped := _table(browser)).get("sim time") == paused["sim time"] or stepped["status"] != "paused":
            assert time.monotonic() < deadline, stepped
            time.sleep(0.1)
        t0, t1 = (float(r["sim time"].split()[0]) for r in (paused, stepped))
        if stepped["lap"].split(",")[0] == paused["lap"].split(",")[0]:
            assert 0 < t1 - t0 <= 1.0 + 1e-9  # the rest of the period (replan period 1 s)
        else:  # the step began the next lap
            assert 0 < t1 <= 1.0 + 1e-9
        (tmp_path / "view.png").write_bytes(browser.last_png)
        shot = os.environ.get("RISK_MPPI_VIEW_SHOT")  # e.g. docs/img/view.png (the README's)
        if shot:
            part = Path(shot).with_suffix(".part.png")
            part.write_bytes(browser.last_png)
            os.replace(part, shot)
        # Ctrl-C: a clean stop
        server.send_signal(signal.SIGINT)
        out, err = server.communicate(timeout=60)
        assert server.returncode == 0, err
        assert "risk-mppi view: stopped" in err
    finally:
        if browser is not None:
            browser.close()
        if server.poll() is None:
            server.kill()
            server.wait()


_HUNG_AFTER_CTRL_C = """
import sys, threading, time
sys.path.insert(0, {root!r})
from sim.experiments import view
threading.Thread(target=lambda: time.sleep(600)).start()  # not a daemon: exit would wait for it
with view.bounded_ctrl_c(0.5):
    try:  # "ready" inside the try: the test's Ctrl-C may come before print returns
        print("ready", flush=True)
        time.sleep(600)
    except KeyboardInterrupt:
        print("interrupted", flush=True)
        time.sleep(600)  # and the clean-up hangs too
"""


@pytest.mark.parametrize("presses, code", [(1, 0), (2, 130)])
def test_ctrl_c_ends_the_process_even_when_a_thread_hangs(presses, code):
    """The view's Ctrl-C: a clean-up or a thread that does not stop cannot keep the process alive
    past the grace period (exit 0); a second Ctrl-C exits at once (130)."""
    proc = subprocess.Popen(
        [sys.executable, "-c", _HUNG_AFTER_CTRL_C.format(root=str(ROOT))],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout.readline().strip() == "ready"
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        if presses == 2:  # once the first one has been taken
            assert proc.stdout.readline().strip() == "interrupted"
            proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
        assert proc.returncode == code and "risk-mppi view: stopped" in err
        assert time.monotonic() - t0 < 20  # not the hung thread's 600 s
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_the_ctrl_c_handler_is_restored():
    from sim.experiments import view

    before = signal.getsignal(signal.SIGINT)
    with view.bounded_ctrl_c(5.0):
        assert signal.getsignal(signal.SIGINT) is not before
    assert signal.getsignal(signal.SIGINT) is before
