"""Issue #30, the CLI's outputs: a write error is one line naming the file (exit 2), a run is
redrawn only over the course it was flown on, a folder a refused command made is removed again,
``--out`` is checked against what the command writes, advice on grid sizes names a course key that
works, a missing replay file is named with the command that writes it again, a file where a
folder must be is said as such, and SIGTERM ends a run as Ctrl-C does. In-process
(``main(argv)``) except the SIGTERM test."""

import errno
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import risk_mppi_cli as cli
import sim.experiments.evaluate as ev
import torch_mppi.esdf as esdf
import torch_mppi.geodesic as geodesic
from risk_models import files
from sim.courses import load
from sim.loop.closed_loop import ClosedLoopConfig
from torch_mppi.planner import PlannerConfig

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "tests" / "data" / "small_loop.toml"
#: the block of small_loop moved: another course of the same name
MOVED = SMALL.read_text().replace("center = [1.5, 1.5, 0.6]", "center = [1.6, 1.5, 0.6]")


def run_main(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    err = capsys.readouterr().err
    lines = [l for l in err.splitlines() if l.strip() and "lap/s" not in l and "%|" not in l]
    return code, lines


def evaluate_args(out, *extra):
    return ["evaluate", "--course", SMALL, "--laps", "1", "--planners", "no-risk", "--lap-timeout", "1"] + [
        "--no-progress",
        "--no-figures",
        "--out",
        out,
        *extra,
    ]


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """A real evaluation folder (no-risk, one short lap of small_loop, written as the CLI does)."""
    out = tmp_path_factory.mktemp("flown") / "run"
    run = dict(seed=0, figures=False, config=PlannerConfig.paper(n_iter=3), loop=ClosedLoopConfig(lap_timeout=1.0))
    ev.evaluate(load(SMALL), 1, ["no-risk"], out=out, **run)
    return out


@pytest.fixture
def folder(flown, tmp_path):
    """A copy of :func:`flown` to change."""
    return Path(shutil.copytree(flown, tmp_path / "run"))


def fail_on_replace(monkeypatch, code, suffix):
    """``os.replace`` onto a file ending in ``suffix`` raises ``OSError(code)`` with no file name,
    as a full disk (or quota, read-only file system) does when the data reaches it."""
    real = os.replace

    def replace(src, dst, *a, **k):
        if str(dst).endswith(suffix):
            raise OSError(code, os.strerror(code))
        return real(src, dst, *a, **k)

    monkeypatch.setattr(files.os, "replace", replace)


# ---------------------------------------------------------------- 1: write errors are one line
@pytest.mark.parametrize("name", ["ENOSPC", "EDQUOT", "EROFS", "EACCES"])
def test_a_write_error_is_one_line_naming_the_file(tmp_path, capsys, monkeypatch, name):
    code = getattr(errno, name)
    fail_on_replace(monkeypatch, code, ".toml")
    out = tmp_path / "c.toml"
    exit_code, lines = run_main(capsys, "courses", "generate", "--family", "gates", "--seed", "1", "--out", out)
    assert exit_code == 2 and lines == [f"risk-mppi: error: {out}: {os.strerror(code)}"], lines
    assert list(tmp_path.iterdir()) == []  # no temporary file left


@pytest.mark.slow
def test_a_full_disk_under_evaluate_and_plot_is_one_line(folder, tmp_path, capsys, monkeypatch):
    fail_on_replace(monkeypatch, errno.ENOSPC, "results.json")
    out = tmp_path / "new"
    code, lines = run_main(capsys, *evaluate_args(out))
    assert code == 2 and lines == [f"risk-mppi: error: {out / 'results.json'}: No space left on device"], lines
    monkeypatch.undo()
    fail_on_replace(monkeypatch, errno.EDQUOT, ".png")
    code, lines = run_main(capsys, "plot", "--results", folder)
    assert code == 2 and lines == [f"risk-mppi: error: {folder / 'trajectories.png'}: {os.strerror(errno.EDQUOT)}"]


def test_a_write_error_without_a_file_name_is_still_bad_input_not_internal():
    """Raised by a library below us with no file name (a stream, a pipe): the machine's state,
    one line, exit 2 -- not ``internal error ... please report``."""
    for code in (errno.ENOSPC, errno.EDQUOT, errno.EROFS):
        assert cli.describe_error(OSError(code, os.strerror(code))) == (2, f"risk-mppi: error: {os.strerror(code)}")
    assert cli.describe_error(OSError(errno.EIO, "I/O error"))[0] == 1  # not one of them: still reported


FFMPEG_BANNER = "ffmpeg version 7.0 Copyright (c) 2000-2024 the FFmpeg developers\n" + "  configuration: --x" * 300


def fake_ffmpeg(tmp_path, monkeypatch, last: str) -> None:
    """An ``ffmpeg`` that reads its input, prints a multi-kB banner and ``last``, and fails."""
    import imageio_ffmpeg

    exe = tmp_path / "ffmpeg"
    exe.write_text(
        f"#!{sys.executable}\nimport sys\nsys.stdin.buffer.read()\n"
        f"sys.stderr.write({FFMPEG_BANNER!r} + '\\n' + {last!r} + '\\nConversion failed!\\n')\nsys.exit(1)\n"
    )
    exe.chmod(0o755)
    monkeypatch.setattr(imageio_ffmpeg, "get_ffmpeg_exe", lambda: str(exe))


def test_render_on_a_full_disk_is_one_line_without_the_ffmpeg_banner(folder, tmp_path, capsys, monkeypatch):
    pytest.importorskip("imageio_ffmpeg")
    fake_ffmpeg(tmp_path, monkeypatch, "[out#0/mp4] Error writing trailer: No space left on device")
    out = tmp_path / "v" / "flight.mp4"
    args = ["render", "--results", folder, "--planner", "no-risk", "--out", out, "--width", "32", "--height", "24"]
    code, lines = run_main(capsys, *args, "--fps", "2")
    assert code == 2 and lines == [f"risk-mppi: error: {out}: No space left on device"], lines
    assert not (tmp_path / "v").exists()  # the folder it made is gone again, no temporary file
    # another ffmpeg failure: one line with ffmpeg's own last word, never the banner
    fake_ffmpeg(tmp_path, monkeypatch, "Unknown encoder 'libx264'")
    code, lines = run_main(capsys, *args, "--fps", "2")
    assert code == 1 and len(lines) == 1 and "Unknown encoder 'libx264'" in lines[0] and "configuration" not in lines[0]


# ---------------------------------------------------------------- 2: the course flown, or refused
def test_plot_refuses_another_course_than_the_one_flown(folder, tmp_path, capsys):
    other = tmp_path / "other.toml"
    other.write_text(MOVED)
    code, lines = run_main(capsys, "plot", "--results", folder, "--course", other)
    assert code == 2 and len(lines) == 1, lines
    assert f"--course {other}" in lines[0] and "is not the course 'small_loop'" in lines[0] and "--force" in lines[0]
    assert not (folder / "trajectories.png").exists()
    assert run_main(capsys, "plot", "--results", folder, "--course", other, "--force")[0] == 0
    # the same course, reformatted and commented: the same content, accepted
    same = tmp_path / "same.toml"
    same.write_text("# a copy\n" + SMALL.read_text().replace(" = ", "="))
    assert run_main(capsys, "plot", "--results", folder, "--course", same)[0] == 0


def test_an_edited_course_copy_in_the_folder_is_refused_by_plot_and_render(folder, capsys):
    (folder / "course.toml").write_text(MOVED)
    code, lines = run_main(capsys, "plot", "--results", folder)
    assert code == 2 and len(lines) == 1 and f"{folder / 'course.toml'}: course 'small_loop'" in lines[0], lines
    code, lines = run_main(capsys, "render", "--results", folder, "--planner", "no-risk")
    assert code == 2 and len(lines) == 1 and "is not the course 'small_loop'" in lines[0], lines
    assert "--course" not in lines[0]  # render has no --course to offer
    assert not (folder / "flight_no-risk.mp4").exists()


# ---------------------------------------------------------------- 3: a refused run leaves no folder
@pytest.mark.parametrize(
    "flag, value, needle",
    [
        ("--disturbance", "bogus", "disturbance must be one of"),
        ("--checkpoint-mlp", "missing.safetensors", "does not exist"),
        ("--ray", "127.0.0.1:1", "cannot reach the Ray cluster"),
    ],
)
def test_a_run_refused_at_validation_leaves_no_new_folder(tmp_path, capsys, flag, value, needle):
    args = evaluate_args(tmp_path / "new" / "deeper", flag, value)
    if flag == "--checkpoint-mlp":
        args[args.index("no-risk")] = "risk"
    code, lines = run_main(capsys, *args)
    assert code == 2 and needle in lines[-1], lines
    assert list(tmp_path.iterdir()) == []  # both folders it made are gone
    there = tmp_path / "there"  # a folder that existed before is kept, empty or not
    there.mkdir()
    assert run_main(capsys, *evaluate_args(there, "--disturbance", "bogus"))[0] == 2
    assert there.is_dir()


def test_a_refused_run_never_touches_a_folder_holding_results(folder, capsys):
    before = sorted(p.name for p in folder.iterdir())
    code, _ = run_main(capsys, *evaluate_args(folder, "--disturbance", "bogus"))
    assert code == 2 and sorted(p.name for p in folder.iterdir()) == before


def test_new_folders_removed_on_failure_keeps_what_holds_a_file(tmp_path):
    a = tmp_path / "a"
    with pytest.raises(KeyboardInterrupt), files.new_folders_removed_on_failure(a / "b" / "c", None):
        (a / "b" / "c").mkdir(parents=True)
        (a / "b" / "kept.txt").write_text("x")
        raise KeyboardInterrupt
    assert (a / "b" / "kept.txt").is_file() and not (a / "b" / "c").exists()
    with files.new_folders_removed_on_failure(tmp_path / "ok"):  # no failure: nothing removed
        (tmp_path / "ok").mkdir()
    assert (tmp_path / "ok").is_dir()


# ---------------------------------------------------------------- 4: --out says what is written
@pytest.mark.parametrize(
    "argv, needle",
    [
        (["courses", "generate", "--family", "gates", "--seed", "1", "--out", "{d}/x.png"], "must end in .toml"),
        (["courses", "generate", "--family", "gates", "--seed", "1", "--out", "{d}/x.TOML"], "must end in .toml"),
        (["courses", "plot", str(SMALL), "--out", "{d}/x.toml"], "must end in .png, .pdf, .svg"),
        (["courses", "plot", str(SMALL), "--out", "{d}"], "is a folder"),
        (["render", "--results", "{d}", "--out", "{d}/x.avi"], "must end in .mp4 or .gif"),
    ],
)
def test_out_must_end_in_what_the_command_writes(tmp_path, capsys, argv, needle):
    code, lines = run_main(capsys, *[a.format(d=tmp_path) for a in argv])
    assert code == 2 and len(lines) == 1 and needle in lines[0], lines
    assert list(tmp_path.iterdir()) == []


def test_a_generated_course_is_plotted_under_any_image_suffix_case(tmp_path, capsys):
    c = tmp_path / "c.toml"
    assert run_main(capsys, "courses", "generate", "--family", "gates", "--seed", "1", "--out", c)[0] == 0
    assert run_main(capsys, "courses", "plot", c, "--out", tmp_path / "c.PNG")[0] == 0
    assert (tmp_path / "c.PNG").read_bytes()[:4] == b"\x89PNG"


def test_courses_generate_refuses_an_existing_out_without_force(tmp_path, capsys, monkeypatch):
    """Hostile pass #117: ``courses generate --out mine.toml`` replaced a hand-edited course
    silently. It is refused (one line naming the file and --force, before the course is drawn)
    unless ``--force``; a dangling link there counts as a file. Bad input still says what it is."""
    import sim.courses.generate as gen

    mine, link = tmp_path / "mine.toml", tmp_path / "link.toml"
    mine.write_text("# my hand-edited course\n")
    link.symlink_to(tmp_path / "gone.toml")
    real, drawn = gen.generate, []
    monkeypatch.setattr(gen, "generate", lambda *a, **k: drawn.append(a) or real(*a, **k))
    args = ["courses", "generate", "--family", "gates", "--seed", "1", "--out"]
    for out in (mine, link):
        code, lines = run_main(capsys, *args, out)
        assert code == 2 and lines == [f"risk-mppi: error: {out} exists; pass --force to replace it, "
                                       "or choose another --out"], lines  # fmt: skip
    assert drawn == [] and mine.read_text() == "# my hand-edited course\n" and link.is_symlink()
    code, lines = run_main(capsys, *args, mine, "--difficulty", "2")  # the field first, not the file
    assert code == 2 and len(lines) == 1 and "difficulty" in lines[0] and "exists" not in lines[0], lines
    assert run_main(capsys, *args, mine, "--force")[0] == 0 and len(drawn) == 1
    assert mine.read_text() == gen.to_toml(real("gates", 1, 0.5))


# ---------------------------------------------------------------- 5: advice that can be followed
def big_course(path: Path, world: str = "") -> Path:
    path.write_text(
        'name = "big"\n[bounds]\nmin = [0.0, 0.0, 0.0]\nmax = [BX, BY, 3.0]\n[start]\nposition = [5.0, 5.0, 1.0]\n'
        '[[obstacles]]\nkind = "box"\nname = "block"\ncenter = [15.0, 10.0, 1.5]\nsize = [2.0, 2.0, 3.0]\n'
        "[laps]\ngoals = [[8.0, 5.0, 1.0], [5.0, 5.0, 1.0]]\ngoal_radius = 0.5\n" + world
    )
    return path


def test_the_grid_advice_names_the_course_file_and_a_key_that_works(tmp_path, capsys, monkeypatch):
    """Followed literally, the advice of each grid leads to a plan (caps lowered: a 30 x 20 m
    course stands for the 500 x 400 m one, which works the same, test below)."""
    monkeypatch.setattr(esdf, "ESDF_MAX_NODES_2D", 200_000)
    monkeypatch.setattr(geodesic, "MAX_NODES_2D", 20_000)
    text = big_course(tmp_path / "big.toml").read_text().replace("BX", "30.0").replace("BY", "20.0")
    path = tmp_path / "big.toml"
    path.write_text(text)
    world = {}
    for key in ("esdf_resolution", "geodesic_resolution"):
        code, lines = run_main(capsys, "plan", "--course", path)
        lines = [l for l in lines if "warning: ESDF: 2-D layer" not in l]  # coarsened to the value set: said
        assert code == 2 and len(lines) == 1, lines
        m = re.search(rf"\(set `{key} = ([0-9.]+)` in the \[world\] table of {re.escape(str(path))}\)", lines[0])
        assert m, lines
        world[key] = m.group(1)
        path.write_text(text + "[world]\n" + "".join(f"{k} = {v}\n" for k, v in world.items()))
    code, lines = run_main(capsys, "plan", "--course", path)
    assert code == 0 and not [l for l in lines if "error" in l], lines
    assert load(path).esdf_resolution == float(world["esdf_resolution"])


def test_a_500_by_400_m_course_says_which_key_of_which_file(tmp_path, capsys):
    path = big_course(tmp_path / "wide.toml")
    path.write_text(path.read_text().replace("BX", "500.0").replace("BY", "400.0"))
    code, lines = run_main(capsys, "plan", "--course", path)
    assert code == 2 and len(lines) == 1, lines
    assert f"use esdf_resolution >= 0.11 m (set `esdf_resolution = 0.11` in the [world] table of {path})" in lines[0]
    # a bad value there is named as any course field is
    path.write_text(path.read_text() + "[world]\nesdf_resolution = 0\n")
    code, lines = run_main(capsys, "plan", "--course", path)
    assert code == 2 and "world.esdf_resolution" in lines[0] and str(path) in lines[0], lines


def test_round_up_is_enough_where_3g_is_not():
    from torch_mppi.validate import round_up

    assert f"{0.10925:.3g}" == "0.109" and round_up(0.10925) == 0.11
    assert round_up(0.224) == 0.224 and round_up(2236.1) == 2240.0 and round_up(0.5) == 0.5


# ---------------------------------------------------------------- 6: a missing replay file
def test_a_missing_replay_file_is_named_with_the_command_that_writes_it(tmp_path, capsys):
    out = tmp_path / "run"
    assert run_main(capsys, *evaluate_args(out, "--planners", "no-risk,inflate", "--seed", "4"))[0] == 0
    doc = json.loads((out / "results.json").read_text())
    (out / "replay_inflate.npz").unlink()
    code, lines = run_main(capsys, "render", "--results", out, "--planner", "inflate")
    assert code == 2 and len(lines) == 1, lines
    assert f"{out / 'replay_inflate.npz'}: missing (the replay file of planner 'inflate'" in lines[0]
    assert "written before replay files existed" not in lines[0]
    command = re.search(r"`(risk-mppi evaluate [^`]*)`", lines[0]).group(1)
    flew = []
    real = ev.run_closed_loop
    ev.run_closed_loop = lambda course, planner, *a, **k: flew.append(planner) or real(course, planner, *a, **k)
    try:
        code, lines = run_main(capsys, *shlex.split(command)[1:], "--no-progress", "--no-figures")
    finally:
        ev.run_closed_loop = real
    assert code == 0 and len(flew) == 1, lines  # inflate alone flown again, no-risk kept
    assert (out / "replay_inflate.npz").is_file()
    assert json.loads((out / "results.json").read_text())["planners"]["no-risk"] == doc["planners"]["no-risk"]


# ---------------------------------------------------------------- 7: a file where a folder must be
def test_a_parent_that_is_a_file_is_said_so(tmp_path, capsys, flown):
    good = tmp_path / "good.mp4"
    good.write_text("a video")
    for out in (good / "x.mp4", good / "a" / "b" / "x.mp4"):
        code, lines = run_main(capsys, "render", "--results", flown, "--planner", "no-risk", "--out", out)
        assert code == 2 and lines == [f"risk-mppi: error: {out}: the parent {good} is a file, not a folder"], lines
    code, lines = run_main(capsys, "courses", "generate", "--family", "gates", "--seed", "1", "--out", good / "c.toml")
    assert code == 2 and "the parent" in lines[0] and "File exists" not in lines[0], lines
    code, lines = run_main(capsys, *evaluate_args(good / "sub"))
    assert code == 2 and lines == [
        f"risk-mppi: error: --out '{good / 'sub'}': the parent {good} is a file, not a folder"
    ]
    assert good.read_text() == "a video"


# ---------------------------------------------------------------- 8: SIGTERM is Ctrl-C
def test_sigterm_in_process_ends_the_command_as_ctrl_c(tmp_path, capsys, monkeypatch):
    def killed(args):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # interrupted here
        return 0

    monkeypatch.setattr("risk_mppi_cli.plan.run", killed)
    before = signal.getsignal(signal.SIGTERM)
    code, lines = run_main(capsys, "plan")
    assert code == 143 and lines == ["risk-mppi: SIGTERM: interrupted"], lines
    assert signal.getsignal(signal.SIGTERM) == before  # the handler is restored


def test_sigterm_during_evaluate_says_what_was_kept(tmp_path, capsys, monkeypatch):
    """A real SIGTERM to this process after the first lap: evaluate's Ctrl-C path writes the
    report and the lap's flight state, and its line says what it kept, where, and that a rerun
    resumes; exit 143."""
    real = ev.run_closed_loop

    def killed_after_a_lap(course, planner, loop, seed=0, on_lap=None, **kw):
        def lap(m):
            on_lap(m)
            os.kill(os.getpid(), signal.SIGTERM)

        return real(course, planner, loop, seed=seed, on_lap=lap, **kw)

    monkeypatch.setattr(ev, "run_closed_loop", killed_after_a_lap)
    out = tmp_path / "run"
    code, lines = run_main(capsys, *evaluate_args(out, "--laps", "2"))
    assert code == 143 and len(lines) == 1 and lines[0].startswith("risk-mppi: SIGTERM: interrupted; kept "), lines
    assert f"kept 1 of 2 lap(s) of no-risk (flight_no-risk.safetensors) in {out}" in lines[0], lines
    assert "rerun the same command to resume" in lines[0] and (out / "flight_no-risk.safetensors").is_file()
    doc = json.loads((out / "results.json").read_text())
    assert doc["complete"] is False and len(doc["in_progress"]["no-risk"]["laps"]) == 1


#: a real ``risk-mppi`` process whose ``plan`` command says it runs, then waits
STAND_IN = """
import sys, time
import risk_mppi_cli as cli, risk_mppi_cli.plan as plan

def run(args):
    print("ready", flush=True)
    time.sleep(60)
    return 0

plan.run = run
sys.exit(cli.main(["plan"]))
"""


@pytest.mark.slow
def test_sigterm_to_a_real_process_is_exit_143_with_one_line(tmp_path):
    """``kill PID`` on a running command: not a silent death but Ctrl-C's path -- one line,
    exit 143 (the parser builds first: importing torch takes seconds)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-c", STAND_IN]
    p = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline() == "ready\n"
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 143 and err.splitlines() == ["risk-mppi: SIGTERM: interrupted"], err


def test_a_course_that_is_no_regular_file_and_a_checkpoint_that_is_a_course_are_named(tmp_path):
    """Hostile pass: ``--course /dev/null`` said "course file not found" (it exists: a device), and a
    course given as a checkpoint said its ``.toml.json`` did not exist."""
    import risk_models
    from sim.courses import load

    with pytest.raises(ValueError, match=r"^/dev/null: is not a regular file \(a course is a \.toml file\)$"):
        load("/dev/null")
    with pytest.raises(ValueError, match="course file not found"):
        load(tmp_path / "missing.toml")
    course = tmp_path / "c.toml"
    course.write_text("[world]\n")
    with pytest.raises(ValueError, match=rf"^{course} is not a risk-model checkpoint: a checkpoint is a pair"):
        risk_models.load(course)
    with pytest.raises(ValueError, match=r"^/dev/null is not a risk-model checkpoint"):  # (second pass)
        risk_models.load("/dev/null")
    with pytest.raises(ValueError, match="c_missing.json does not exist"):
        risk_models.load(tmp_path / "c_missing")


@pytest.mark.parametrize(
    "argv",
    [
        ["courses", "generate", "--family", "gates", "--out", "OUT.toml"],
        ["collect", "--out", "OUT.npz", "--trajectories", "2"],
        ["evaluate", "--course", str(Path(__file__).parent / "data" / "small_loop.toml"), "--out", "OUT"],
    ],
)
def test_every_seed_flag_has_the_same_range(tmp_path, capsys, argv):
    """Second hostile pass: `courses generate --seed 99999999999999999999` was accepted where
    evaluate and benchmark take [0, 2^32 - 1]: one range, said the same way, before any work."""
    import risk_mppi_cli

    argv = [a.replace("OUT", str(tmp_path / "o")) for a in argv]
    for bad in ("99999999999999999999", "-1"):
        code = risk_mppi_cli.main([*argv, "--seed", bad])
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert code == 2 and err.endswith(f"--seed: expected an integer in [0, 4294967295], got '{bad}'"), err
    assert not any(tmp_path.iterdir())
