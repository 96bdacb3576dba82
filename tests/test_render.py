"""risk-mppi render (issue 21.2): the replay file beside results.json, and frames drawn from it in
MuJoCo's offscreen renderer -- of the requested size, with the vehicle where the series says
(its position projected through the render camera's intrinsics and extrinsics), facing where its
attitude says, and collision markers from the moment of the collision on."""

import json
import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

import risk_mppi_cli as cli
import sim.experiments.evaluate as ev
import sim.experiments.render as rd
from sim.courses import load
from sim.experiments.replay import REPLAY_KEYS, REPLAY_VERSION, load_replay, replay_path, save_replay
from sim.loop.closed_loop import ClosedLoopConfig
from torch_mppi.planner import PlannerConfig

iio = pytest.importorskip("imageio.v3")  # the `render` extra (installed by the test command)
pytest.importorskip("imageio_ffmpeg")

SMALL = Path(__file__).parent / "data" / "small_loop.toml"


def _magenta(img):  # the vehicle body (VEHICLE_RGBA, emissive: unshaded)
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (r > 170) & (b > 170) & (g < 90)


def _yellow(img):  # the front rotors (FRONT_RGBA)
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (r > 170) & (g > 150) & (b < 90)


def _red(img):  # collision markers (MARKER_RGBA)
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (r > 170) & (g < 80) & (b < 80)


def _centroid(mask):
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean(), ys.mean()]) if len(xs) else None


RUN = dict(seed=3, figures=False, config=PlannerConfig.paper(n_iter=3), loop=ClosedLoopConfig(lap_timeout=2.5))


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """A tiny real evaluation folder: the risk planner, one (timed-out) lap of small_loop."""
    out = tmp_path_factory.mktemp("flown")
    ev.evaluate(load(SMALL), 1, ["risk"], out=out, **RUN)
    return out


def _yaw_quat(yaw):
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """An evaluation folder with a written-by-hand replay: 2 s along the small loop's lower
    corridor at yaw 90 deg, one plan with a bound, one collision at t = 1.0 s."""
    d = tmp_path_factory.mktemp("synthetic")
    shutil.copy(SMALL, d / "course.toml")
    t = np.arange(101) * 0.02
    pos = np.stack([0.7 + 0.8 * t, np.full_like(t, 0.5), np.full_like(t, 0.5)], axis=1)
    path = np.stack([np.linspace(0.7, 2.4, 35), np.full(35, 0.75), np.full(35, 0.5)], axis=1)  # 0.25 m aside
    replay = {
        "version": np.int32(REPLAY_VERSION),
        "t": t,
        "pos": pos,
        "quat": np.tile(_yaw_quat(math.pi / 2), (len(t), 1)),
        "cmd_pos": pos,
        "clearance": np.full(len(t), 0.3),
        "lap": np.zeros(len(t), np.int32),
        "plan_t": np.array([0.0]),
        "plan_d_hat": np.array([0.05]),
        "plan_offsets": np.array([0, len(path)]),
        "plan_path": path,
        "path_dt": np.float64(0.05),
        "collision_t": np.array([1.0]),
        "collision_pos": np.array([[1.5, 0.5, 0.5]]),
        "collision_depth": np.array([0.01]),
    }
    save_replay(replay_path(d, "risk"), replay)
    (d / "results.json").write_text(json.dumps({"course": "small_loop", "planners": {"risk": {}}}))
    return d


# ---------------------------------------------------------------------------- the replay file
def test_evaluate_writes_a_replay_file_that_matches_the_series(flown):
    r = load_replay(flown / "replay_risk.npz")
    assert set(r) == set(REPLAY_KEYS)
    with np.load(flown / "series_risk.npz") as s:
        assert np.allclose(r["pos"], s["pos"], atol=1e-6) and np.array_equal(r["t"], s["t"])
        assert np.allclose(r["quat"], s["quat"], atol=1e-6) and np.array_equal(r["lap"], s["lap"])
    assert np.allclose(np.linalg.norm(r["quat"], axis=1), 1.0, atol=1e-5)
    # the vehicle tilts while it flies: the attitude is recorded, not a constant
    assert np.ptp(r["quat"][:, 1:3]) > 1e-3
    # every commanded plan: taken over in time order, its path starting where the reference was
    Q = len(r["plan_t"])
    assert Q >= 2 and np.all(np.diff(r["plan_t"]) > 0) and np.isfinite(r["plan_d_hat"]).all()
    for q in range(Q):
        first = r["plan_path"][r["plan_offsets"][q]]
        k = int(np.argmin(np.abs(r["t"] - r["plan_t"][q])))
        assert np.linalg.norm(first - r["cmd_pos"][k]) < 0.05  # within one record interval of flight
    # results.json does not carry the series: it stays small
    doc = json.loads((flown / "results.json").read_text())
    assert "coefficients" not in (flown / "results.json").read_text() and "plans" in doc["planners"]["risk"]
    assert (flown / "results.json").stat().st_size < 60_000


def test_a_bad_replay_file_is_one_error_naming_it(synthetic, tmp_path):
    good = load_replay(replay_path(synthetic, "risk"))
    bad = tmp_path / "replay_risk.npz"
    save_replay(bad, {**good, "quat": good["quat"][:-1]})
    with pytest.raises(ValueError, match=r"replay_risk.npz: quat has 100 rows, other arrays 101"):
        load_replay(bad)
    bad.write_bytes(b"truncated")
    with pytest.raises(ValueError, match=r"replay_risk.npz: cannot be read as a replay file"):
        load_replay(bad)


def test_a_folder_without_replay_files_says_to_rerun(flown, tmp_path):
    old = tmp_path / "old"
    shutil.copytree(flown, old)
    (old / "replay_risk.npz").unlink()
    with pytest.raises(ValueError, match=r"replay_risk.npz: missing \(the replay file of planner 'risk'.*evaluate"):
        rd.load_flight(old, "risk")
    (tmp_path / "suite.json").write_text("{}")  # a course folder of a benchmark suite
    with pytest.raises(ValueError, match=r"replay_risk.npz: missing -- a course folder of `risk-mppi benchmark`"):
        rd.load_flight(old, "risk")
    (tmp_path / "suite.json").unlink()
    with pytest.raises(ValueError, match=r"planner 'no-risk' is not in .*results.json \(it has: risk\)"):
        rd.load_flight(flown, "no-risk")
    with pytest.raises(ValueError, match=r"lap must be one of the laps flown \(0\), got 4"):
        rd.load_flight(flown, "risk", lap=4)
    with pytest.raises(ValueError, match=r"no results.json"):
        rd.load_flight(tmp_path, "risk")
    # rerunning the same evaluation into it flies the planner again and writes the file
    flew = []
    ev.evaluate(load(SMALL), 1, ["risk"], out=old, on_run=lambda n, r: flew.append(n), **RUN)
    assert flew == ["risk"]
    a, b = load_replay(old / "replay_risk.npz"), load_replay(flown / "replay_risk.npz")
    assert all(np.array_equal(a[k], b[k]) for k in REPLAY_KEYS)  # seeded: the same flight
    ev.evaluate(load(SMALL), 1, ["risk"], out=old, on_run=lambda n, r: flew.append(n), **RUN)
    assert flew == ["risk"]  # now complete: not flown again


# ---------------------------------------------------------------------------- frames
def test_frames_have_the_requested_size_in_both_formats(synthetic, tmp_path):
    f = rd.load_flight(synthetic, "risk")
    n = len(f.frame_times(5))
    assert n == 11  # 2.0 s at 5 fps, both ends
    gif = rd.render_video(f, tmp_path / "a.gif", fps=5, camera="top", width=96, height=64)
    assert gif["frames"] == n and iio.imread(tmp_path / "a.gif", index=None).shape == (n, 64, 96, 3)
    rd.render_video(f, tmp_path / "a.mp4", fps=5, camera="free", width=80, height=48)
    frames = iio.imread(tmp_path / "a.mp4", index=None)
    assert frames.shape[1:] == (48, 80, 3) and abs(len(frames) - n) <= 1
    with rd.FlightRenderer(f, 50, 34, "follow") as r:
        assert r.render(0.3).shape == (34, 50, 3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gif", "a.mp4"]  # no temporary files left
    with pytest.raises(ValueError, match=r"width and height must be even for an .mp4"):
        rd.render_video(f, tmp_path / "b.mp4", width=81, height=48)
    with pytest.raises(ValueError, match=r"out must end in .mp4 or .gif, got '.*b.avi'"):
        rd.render_video(f, tmp_path / "b.avi")
    with pytest.raises(ValueError, match=r"a GIF of 101 frames of 4096 x 4096 would hold more than 1 GiB"):
        rd.render_video(f, tmp_path / "b.gif", fps=50, width=4096, height=4096)
    for bad in (0, 0.5, 1e-9, 121):  # below 1 fps ffmpeg writes "-r 0" and a GIF's delay overflows
        with pytest.raises(ValueError, match=r"fps must be a number in \[1, 120\], got "):
            rd.render_video(f, tmp_path / "b.mp4", fps=bad)
    for bad in (30, 60, 100):  # a GIF's delay is whole centiseconds, >= 2: 3.33 cs or 1 cs would play at another speed
        with pytest.raises(ValueError, match=r"fps of a GIF must be 100 / k for a whole k >= 2"):
            rd.render_video(f, tmp_path / "b.gif", fps=bad)
    with pytest.raises(ValueError, match=r"camera must be one of follow, top, free, got 'side'"):
        rd.FlightRenderer(f, 64, 48, "side")
    with pytest.raises(ValueError, match=r"height must be an integer number of pixels in \[16, 4096\], got 8"):
        rd.FlightRenderer(f, 64, 8)


@pytest.mark.parametrize("camera", ["top", "free"])
def test_the_vehicle_is_where_the_series_says(flown, camera):
    f = rd.load_flight(flown, "risk")
    W, H = 320, 240
    with np.load(flown / "series_risk.npz") as s:
        t_s, pos_s = s["t"], s["pos"]
    seen = []
    with rd.FlightRenderer(f, W, H, camera) as r:
        for k in (10, len(t_s) // 2, len(t_s) - 5):
            img = r.render(float(t_s[k]))
            uv = rd.project(r.scene, pos_s[k], W, H)[0]
            c = _centroid(_magenta(img))
            assert c is not None, f"no vehicle pixels at t={t_s[k]:.2f} s"
            assert np.linalg.norm(c - uv) < 6.0, (c, uv)
            seen.append(c)
    # it moved on screen as it moved in the world (not a fixed spot that happens to match)
    assert np.linalg.norm(seen[0] - seen[-1]) > 20


def test_the_vehicle_faces_where_its_attitude_says(synthetic):
    f = rd.load_flight(synthetic, "risk")
    W, H = 320, 240
    with rd.FlightRenderer(f, W, H, "follow") as r:
        for yaw in (math.pi / 2, 0.0):
            f.quat[:] = _yaw_quat(yaw)
            img = r.render(0.5)
            pos, _ = f.state(0.5)
            body, front = _centroid(_magenta(img)), _centroid(_yellow(img))
            assert body is not None and front is not None
            ahead = rd.project(r.scene, pos + 0.04 * np.array([math.cos(yaw), math.sin(yaw), 0.0]), W, H)[0]
            centre = rd.project(r.scene, pos, W, H)[0]
            # the front rotors lie on the side of the body's x axis, as projected
            assert np.dot(front - body, ahead - centre) > 0.5 * np.linalg.norm(ahead - centre) * np.linalg.norm(
                front - body
            )


def test_a_collision_frame_carries_the_marker(synthetic):
    f = rd.load_flight(synthetic, "risk")
    W, H = 320, 240
    with rd.FlightRenderer(f, W, H, "top") as r:
        before = r.render(0.9)
        after = r.render(1.6)
        uv = rd.project(r.scene, f.collision_pos[0], W, H)[0]
    assert _red(before).sum() == 0
    assert _red(after).sum() > 40  # a disc of the collision sphere's radius (0.06 m, ~4.5 px here)
    assert np.linalg.norm(_centroid(_red(after)) - uv) < 4.0
    # the vehicle has flown on: its pixels are away from the marker
    assert np.linalg.norm(_centroid(_magenta(after)) - uv) > 15


# ---------------------------------------------------------------------------- the command
def test_the_command_writes_the_video(flown, tmp_path, capsys):
    out = tmp_path / "flight.gif"
    code = cli.main(
        ["render", "--results", str(flown), "--out", str(out), "--camera", "top", "--fps", "4"]
        + ["--width", "64", "--height", "48"]
    )
    assert code == 0 and "wrote" in capsys.readouterr().out
    assert iio.imread(out, index=None).shape[1:] == (48, 64, 3)
    assert cli.main(["render", "--results", str(tmp_path), "--out", str(out)]) == 2
    assert "no results.json" in capsys.readouterr().err


def test_no_opengl_is_one_line(synthetic, tmp_path, monkeypatch, capsys):
    import mujoco

    def no_gl(*a, **k):
        raise RuntimeError("eglInitialize failed:\n EGL_NOT_INITIALIZED")

    monkeypatch.setattr(mujoco, "Renderer", no_gl)
    code = cli.main(["render", "--results", str(synthetic), "--out", str(tmp_path / "x.gif")])
    err = capsys.readouterr().err
    assert code == 1 and err.count("\n") == 1
    assert err.startswith("risk-mppi render: error: no OpenGL for offscreen rendering (MUJOCO_GL=")
    assert "EGL_NOT_INITIALIZED" in err and "libegl1" in err
    assert not any(tmp_path.iterdir())


def test_a_lap_takes_its_own_samples_plans_and_collisions(synthetic):
    one = load_replay(replay_path(synthetic, "risk"))
    two = dict(one)
    n = len(one["t"])
    two["t"] = np.concatenate([one["t"], one["t"][-1] + 0.02 + one["t"]])
    two["lap"] = np.repeat(np.array([0, 1], np.int32), n)
    for k in ("pos", "quat", "cmd_pos", "clearance"):
        two[k] = np.concatenate([one[k], one[k]])
    path = one["plan_path"]
    two["plan_t"], two["plan_d_hat"] = np.array([0.0, 1.5, 2.5]), np.array([0.05, 0.06, 0.07])
    two["plan_offsets"], two["plan_path"] = np.array([0, 35, 70, 105]), np.concatenate([path, path, path])
    two["collision_t"], two["collision_depth"] = np.array([1.0, 3.0]), np.array([0.01, 0.02])
    two["collision_pos"] = np.array([[1.5, 0.5, 0.5], [0.9, 0.5, 0.5]])
    d = synthetic.parent / "two_laps"
    d.mkdir(exist_ok=True)
    shutil.copy(synthetic / "course.toml", d / "course.toml")
    shutil.copy(synthetic / "results.json", d / "results.json")
    save_replay(replay_path(d, "risk"), two)
    last = rd.load_flight(d, "risk")  # default: the last lap
    first = rd.load_flight(d, "risk", lap=0)
    assert (last.lap, first.lap) == (1, 0) and len(last.t) == len(first.t) == n
    assert last.t[0] == pytest.approx(2.02) and first.t[-1] == pytest.approx(2.0)
    assert list(first.collision_t) == [1.0] and list(last.collision_t) == [3.0]
    # lap 1 starts under the plan of 1.5 s and takes over the one of 2.5 s
    assert [p[0] for p in first.plans] == [0.0, 1.5] and [p[0] for p in last.plans] == [1.5, 2.5]
    assert last.plan(2.4)[1] == pytest.approx(0.06) and last.plan(2.6)[1] == pytest.approx(0.07)


def test_a_bad_vehicle_entry_names_the_field(synthetic):
    replay = load_replay(replay_path(synthetic, "risk"))
    course = load(SMALL)
    f = rd.Flight.from_replay(replay, course, vehicle={"arm_length": 0.1, "layout": "+", "collision_radius": 0.2})
    assert (f.arm_length, f.layout, f.collision_radius) == (0.1, "+", 0.2)
    with pytest.raises(ValueError, match=r"run_key.vehicle.arm_length must be a length in \(0, 10\) m, got 'big'"):
        rd.Flight.from_replay(replay, course, vehicle={"arm_length": "big"})
    with pytest.raises(ValueError, match=r"run_key.vehicle.layout must be 'x' or '\+', got 'h'"):
        rd.Flight.from_replay(replay, course, vehicle={"layout": "h"})


def test_egl_is_the_default_and_is_not_left_behind(synthetic, monkeypatch):
    import mujoco
    from mujoco.rendering.classic import gl_context

    monkeypatch.delenv("MUJOCO_GL", raising=False)
    seen = []
    make = mujoco.Renderer

    def spy(*a, **k):
        seen.append((os.environ.get("MUJOCO_GL"), gl_context.GLContext.__module__))
        return make(*a, **k)

    monkeypatch.setattr(mujoco, "Renderer", spy)
    with rd.FlightRenderer(rd.load_flight(synthetic, "risk"), 32, 24, "top") as r:
        assert r.render(0.0).shape == (24, 32, 3)
    assert seen == [("egl", "mujoco.egl")] and "MUJOCO_GL" not in os.environ


def test_a_failed_ffmpeg_never_replaces_a_video_and_a_gif_keeps_time(synthetic, tmp_path, monkeypatch):
    """ffmpeg's failures do not raise in imageio-ffmpeg: the written .mp4 is read back, and one
    short of its frames leaves the old file in place. A GIF's frame delay is 100 / fps cs exactly."""
    import imageio_ffmpeg

    f = rd.load_flight(synthetic, "risk")
    good = rd.render_video(f, tmp_path / "v.mp4", fps=5, camera="top", width=32, height=32)
    before = (tmp_path / "v.mp4").read_bytes()
    assert imageio_ffmpeg.count_frames_and_secs(str(tmp_path / "v.mp4"))[0] == good["frames"]
    monkeypatch.setattr(imageio_ffmpeg, "count_frames_and_secs", lambda path: (good["frames"] - 1, 0.0))
    with pytest.raises(RuntimeError, match=rf"ffmpeg wrote {good['frames'] - 1} of {good['frames']} frames"):
        rd.render_video(f, tmp_path / "v.mp4", fps=5, camera="top", width=32, height=32)
    assert (tmp_path / "v.mp4").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.mp4"]  # no temporary file left
    info = rd.render_video(f, tmp_path / "g.gif", camera="top", width=32, height=32)
    assert info["fps"] == 25.0  # the GIF default
    from PIL import Image

    with Image.open(tmp_path / "g.gif") as im:
        im.seek(1)
        assert im.info["duration"] == 40


def test_an_unknown_mujoco_gl_is_one_usage_line(monkeypatch, capsys):
    """Every `import mujoco` raises on an unknown MUJOCO_GL: the CLI says so first, exit 2."""
    monkeypatch.setenv("MUJOCO_GL", "foo")
    assert cli.main(["render", "--results", "nowhere"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("risk-mppi: error: environment variable MUJOCO_GL='foo'") and "\n" not in err
