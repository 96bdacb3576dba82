"""Issue #12, evaluate/CLI side: errors are not hidden, input faults are exit 2 naming the file or
field before anything is flown, internal errors are exit 1, --out is checked first, and an
interrupted run keeps (and says truthfully) what finished. In-process (``main(argv)``)."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

import risk_mppi_cli as cli
import sim.experiments.evaluate as ev
from sim.courses import load
from sim.experiments import outdir
from sim.loop.closed_loop import ClosedLoopConfig
from torch_mppi.planner import MPPIPlanner, PlannerConfig, StartStateError

ROOT = Path(__file__).resolve().parents[1]
SMALL = str(ROOT / "tests" / "data" / "small_loop.toml")
FAST = PlannerConfig.paper(n_iter=5)


def run_main(capsys, *argv):
    code = cli.main(list(argv))
    err = capsys.readouterr().err
    lines = [l for l in err.splitlines() if l.strip() and "lap/s" not in l and "%|" not in l]
    return code, lines


@pytest.fixture
def flights(monkeypatch):
    """Counts closed-loop runs started by evaluate."""
    calls = []
    real = ev.run_closed_loop

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(ev, "run_closed_loop", counting)
    return calls


def evaluate_args(out, *extra):
    return [
        "evaluate",
        "--course",
        SMALL,
        "--laps",
        "1",
        "--planners",
        "no-risk",
        "--lap-timeout",
        "2",
        "--no-progress",
        "--no-figures",
        "--out",
        str(out),
        *extra,
    ]


# ---------------------------------------------------------------- 7: --out checked before flying
def test_out_that_is_a_file_exits_2_before_flying(tmp_path, capsys, flights):
    f = tmp_path / "taken"
    f.write_text("x")
    code, lines = run_main(capsys, *evaluate_args(f))
    assert code == 2 and len(lines) == 1 and "is not a folder" in lines[0] and str(f) in lines[0]
    assert flights == [] and f.read_text() == "x"
    code, lines = run_main(capsys, "benchmark", "--suite", "dev", "--out", str(f))
    assert code == 2 and "is not a folder" in lines[0]


def test_check_output_dir_reports_unwritable_folders(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="is not a folder"):
        outdir.check_output_dir(Path(__file__))
    d = outdir.check_output_dir(tmp_path / "a" / "b")
    assert d.is_dir() and list(d.iterdir()) == []  # created, the probe removed

    def denied(*a, **k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(outdir.tempfile, "mkstemp", denied)
    with pytest.raises(ValueError, match=r"--out .* is not writable \(Permission denied\)"):
        outdir.check_output_dir(tmp_path)


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root may write into read-only folders")
def test_read_only_out_folder_exits_2(tmp_path, capsys, flights):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        code, lines = run_main(capsys, *evaluate_args(ro))
    finally:
        ro.chmod(0o755)
    assert code == 2 and "not writable" in lines[0] and flights == []


# ---------------------------------------------------------------- 7: partial results, SIGINT
def test_older_results_are_replaced_and_laps_are_written_as_they_end(tmp_path):
    course = load(SMALL)
    out = tmp_path / "out"
    out.mkdir()
    (out / "results.json").write_text(json.dumps({"course": "old", "complete": True, "planners": {"risk": {}}}))
    seen = []

    def on_lap(name, lap):
        doc = json.loads((out / "results.json").read_text())
        seen.append(
            (
                name,
                doc["complete"],
                doc["requested"],
                sorted(doc["planners"]),
                len(doc["in_progress"][name]["laps"]) if name in doc.get("in_progress", {}) else 0,
            )
        )
        if name == "risk" and lap.lap == 0:
            raise KeyboardInterrupt

    with pytest.raises(ev.EvaluationInterrupted) as e:
        ev.evaluate(
            course,
            2,
            ["no-risk", "risk"],
            seed=1,
            out=out,
            config=FAST,
            loop=ClosedLoopConfig(lap_timeout=1.5),
            figures=False,
            on_lap=on_lap,
        )
    # every lap was on disk when on_lap saw it; the old file never looked current
    assert seen == [
        ("no-risk", False, ["no-risk", "risk"], [], 1),
        ("no-risk", False, ["no-risk", "risk"], [], 2),
        ("risk", False, ["no-risk", "risk"], ["no-risk"], 1),
    ]
    doc = json.loads((out / "results.json").read_text())
    assert doc["course"] == "small_loop" and doc["complete"] is False and doc["requested"] == ["no-risk", "risk"]
    assert list(doc["planners"]) == ["no-risk"] and len(doc["planners"]["no-risk"]["laps"]) == 2
    assert len(doc["in_progress"]["risk"]["laps"]) == 1
    assert (out / "series_no-risk.npz").is_file() and not (out / "series_risk.npz").exists()
    msg = str(e.value)
    assert "finished planner(s) no-risk" in msg and "1 of 2 lap(s) of risk" in msg and "1 of 2 planners" in msg
    assert str(out) in msg and "rerun the same command to resume" in msg and "risk goes on from lap 2" in msg
    assert (out / "flight_risk.safetensors").is_file() and not (out / "flight_no-risk.safetensors").exists()


def test_sigint_in_the_cli_says_what_was_kept(tmp_path, capsys, monkeypatch):
    real = ev.run_closed_loop

    def interrupted(course, planner, loop, seed=0, on_lap=None, **kw):
        def cb(m):
            on_lap(m)
            raise KeyboardInterrupt

        return real(course, planner, loop, seed=seed, on_lap=cb, **kw)

    monkeypatch.setattr(ev, "run_closed_loop", interrupted)
    code, lines = run_main(capsys, *evaluate_args(tmp_path / "o"))
    assert code == 130 and len(lines) == 1
    assert "kept 1 of 1 lap(s) of no-risk" in lines[0] and '"complete": false' in lines[0]
    assert "rerun the same command to resume" in lines[0]
    assert json.loads((tmp_path / "o" / "results.json").read_text())["complete"] is False


def test_a_finished_run_is_marked_complete(tmp_path, capsys):
    code, _ = run_main(capsys, *evaluate_args(tmp_path / "o"))
    doc = json.loads((tmp_path / "o" / "results.json").read_text())
    assert code == 0 and doc["complete"] is True and doc["requested"] == ["no-risk"] and "in_progress" not in doc
    assert doc["loop"]["realtime"] is False and doc["loop"]["replan_from"] == "commanded"


# ---------------------------------------------------------------- 1, 9: errors are not hidden
@pytest.mark.parametrize(
    "exc, code, needle",
    [
        (TypeError("inner bug"), 1, "internal error: TypeError: inner bug"),
        (RuntimeError("cuda gone"), 1, "internal error: RuntimeError: cuda gone"),
        (ZeroDivisionError("division by zero"), 1, "internal error: ZeroDivisionError"),
        (ValueError("goal must be finite, got nan"), 2, "error: goal must be finite"),
    ],
)
def test_planner_errors_stop_the_run(tmp_path, capsys, monkeypatch, exc, code, needle):
    def plan(self, *a, **k):
        raise exc

    monkeypatch.setattr(MPPIPlanner, "plan", plan)
    got, lines = run_main(capsys, *evaluate_args(tmp_path / "o"))
    assert got == code and len(lines) == 1 and needle in lines[0], lines
    assert "Traceback" not in "\n".join(lines)
    assert json.loads((tmp_path / "o" / "results.json").read_text())["complete"] is False


def test_only_the_documented_start_state_rejection_is_unplannable():
    """StartStateError is a ValueError: the closed loop must not read other ValueErrors as
    'unplannable' (they stop the run, previous test), and evaluate catches none of them."""
    assert issubclass(StartStateError, ValueError)
    import inspect

    import sim.loop.closed_loop as cl

    src = inspect.getsource(cl.plan_or_none) + inspect.getsource(ev)
    assert "except ValueError" not in src and "except Exception" not in src


def test_corrupt_risk_checkpoint_exits_2_before_any_flight(tmp_path, capsys, flights):
    ck = tmp_path / "ck"
    (tmp_path / "ck.json").write_text('{"format": "risk-mppi/risk-model", ')
    (tmp_path / "ck.safetensors").write_bytes(b"garbage")
    code, lines = run_main(capsys, *evaluate_args(tmp_path / "o", "--planners", "risk", "--checkpoint-mlp", str(ck)))
    assert code == 2 and len(lines) == 1 and str(tmp_path / "ck.json") in lines[0]
    assert flights == []
    (tmp_path / "ck.json").write_text("[1, 2]")  # metadata that is a list
    code, lines = run_main(capsys, *evaluate_args(tmp_path / "o", "--planners", "risk", "--checkpoint-mlp", str(ck)))
    assert code == 2 and str(tmp_path / "ck.json") in lines[0] and flights == []


def test_non_utf8_course_file_names_the_file(tmp_path, capsys):
    bad = tmp_path / "latin.toml"
    bad.write_bytes('name = "caf\xe9"\n'.encode("latin-1"))
    code, lines = run_main(capsys, "evaluate", "--course", str(bad), "--laps", "1", "--out", str(tmp_path / "o"))
    assert code == 2 and len(lines) == 1 and str(bad) in lines[0] and "UTF-8" in lines[0]


def test_npy_instead_of_npz_dataset_is_bad_input(tmp_path, capsys):
    np.save(tmp_path / "data.npy", np.zeros(3))
    code, lines = run_main(capsys, "train", "--data", str(tmp_path / "data.npy"), "--out", str(tmp_path / "t"))
    assert code == 2 and str(tmp_path / "data.npy") in lines[0]


# ---------------------------------------------------------------- 10: sizes have upper bounds
def test_replan_period_above_the_horizon_is_bad_input(tmp_path, capsys, flights):
    code, lines = run_main(capsys, *evaluate_args(tmp_path / "o", "--replan-period", "1e308"))
    assert code == 2 and len(lines) == 1 and "--replan-period must be <= the planner horizon 5 s" in lines[0], lines
    assert flights == []
    # (hostile pass) refused before the folder is made or a progress bar drawn
    code, lines = run_main(capsys, *evaluate_args(tmp_path / "o", "--replan-period", "99"))
    assert code == 2 and lines == [lines[0]] and lines[0].endswith("got 99") and not (tmp_path / "o").exists()
    with pytest.raises(ValueError, match="replan_period must be <= the planner horizon"):
        ev.evaluate(load(SMALL), 1, ["no-risk"], replan_period=5.5, config=FAST)


def test_latency_needs_realtime(tmp_path, capsys):
    code, lines = run_main(capsys, *evaluate_args(tmp_path / "o", "--latency-ms", "20"))
    assert code == 2 and "--latency-ms needs --realtime" in lines[0]


def test_goal_radius_above_the_bounds_diagonal_is_bad_input(tmp_path, capsys, flights):
    text = Path(SMALL).read_text().replace("goal_radius = 0.25", "goal_radius = 1e308")
    course = tmp_path / "huge.toml"
    course.write_text(text)
    code, lines = run_main(capsys, "evaluate", "--course", str(course), "--laps", "1", "--out", str(tmp_path / "o"))
    assert code == 2 and len(lines) == 1 and str(course) in lines[0] and "goal_radius" in lines[0]
    assert "diagonal" in lines[0] and flights == []


# ================================================================ issue 20
import subprocess  # noqa: E402
import sys  # noqa: E402

from sim.loop.closed_loop import run_closed_loop  # noqa: E402
from sim.loop.planners import make_planner  # noqa: E402


@pytest.fixture
def no_flight(monkeypatch):
    """evaluate must not fly: a flight fails the test at once (instead of flying 1e9 laps)."""

    def refused(*a, **k):
        raise AssertionError("flown, but the input should have been refused first")

    monkeypatch.setattr(ev, "run_closed_loop", refused)


def cli_subprocess(*argv, timeout=120, cwd=None):
    """The CLI in a fresh process (hang guard: ``timeout``); (exit code, stderr lines)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    p = subprocess.run(
        [sys.executable, "-m", "risk_mppi_cli", *argv],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=cwd or ROOT,
    )
    lines = [l for l in p.stderr.splitlines() if l.strip() and "lap/s" not in l and "%|" not in l]
    return p.returncode, lines


# ---------------------------------------------------------------- 20.1: an upper bound on every input
@pytest.mark.slow
def test_huge_latency_is_refused_at_once_and_writes_nothing(tmp_path):
    out = tmp_path / "o5x"
    code, lines = cli_subprocess(
        *evaluate_args(out, "--realtime", "--latency-ms", "1e9"), timeout=60
    )  # v0.3: still at lap 0 after 400 s
    assert code == 2 and len(lines) == 1 and "--latency-ms" in lines[0] and "1e9" in lines[0], lines
    assert not (out / "results.json").exists()
    # within the flag's range but above the planner horizon: refused by the library, before flying
    code, lines = cli_subprocess(*evaluate_args(out, "--realtime", "--latency-ms", "6000"), timeout=60)
    assert code == 2 and len(lines) == 1 and "latency_s must be <= the planner horizon" in lines[0], lines
    assert not (out / "results.json").exists()


def test_lap_timeout_holds_in_simulated_time_whatever_the_latency():
    course = load(SMALL)
    planner = make_planner("no-risk", course, FAST)
    loop = ClosedLoopConfig(lap_timeout=0.5, realtime=True, latency_s=4.0, laps=2)  # latency > timeout
    r = run_closed_loop(course, planner, loop)
    assert [l.completed for l in r.laps] == [False, False]
    assert all(l.lap_time_s <= 0.5 + 1e-6 for l in r.laps), [l.lap_time_s for l in r.laps]
    assert r.series["t"].max() <= 1.0 + 1e-6
    with pytest.raises(ValueError, match="latency_s must be <= the planner horizon"):
        run_closed_loop(course, planner, ClosedLoopConfig(realtime=True, latency_s=1e6))


@pytest.mark.parametrize(
    "flag, value",
    [
        ("--laps", "1000000000"),
        ("--lap-timeout", "1e308"),
        ("--workers", "100000"),
        ("--seed", "-3"),
        ("--seed", str(2**64)),
    ],
)
def test_numeric_flags_have_bounds_named_in_one_line(tmp_path, capsys, no_flight, flag, value):
    out = tmp_path / "o"
    code, lines = run_main(capsys, *evaluate_args(out, "--realtime", flag, value))
    assert code == 2 and len(lines) == 1 and flag in lines[0] and value in lines[0], lines
    assert not (out / "results.json").exists()


@pytest.mark.parametrize(
    "flag, value",
    [("--noise-scale", "1e308"), ("--vehicle-radius", "1e308")],
)
def test_benchmark_numeric_flags_have_bounds(tmp_path, capsys, flag, value):
    code, lines = run_main(capsys, "benchmark", "--suite", "dev", "--out", str(tmp_path / "b"), flag, value)
    assert code == 2 and len(lines) == 1 and flag in lines[0] and value in lines[0], lines
    assert not (tmp_path / "b").exists()


# ---------------------------------------------------------------- 20.2: a rerun keeps finished results
def test_rerun_with_fewer_or_other_planners_keeps_the_finished_ones(tmp_path, capsys, flights):
    out = tmp_path / "p1"
    assert run_main(capsys, *evaluate_args(out, "--planners", "risk,no-risk"))[0] == 0
    assert len(flights) == 2
    first = json.loads((out / "results.json").read_text())
    code, _ = run_main(capsys, *evaluate_args(out, "--planners", "risk"))
    doc = json.loads((out / "results.json").read_text())
    assert code == 0 and len(flights) == 2  # nothing flown again
    assert list(doc["planners"]) == ["risk", "no-risk"] and doc["requested"] == ["risk"] and doc["complete"]
    assert doc["planners"]["no-risk"] == first["planners"]["no-risk"]
    assert (out / "series_no-risk.npz").is_file()
    # a new planner is added to the finished ones; only it is flown
    code, _ = run_main(capsys, *evaluate_args(out, "--planners", "vmax-linear"))
    doc = json.loads((out / "results.json").read_text())
    assert code == 0 and len(flights) == 3 and list(doc["planners"]) == ["risk", "no-risk", "vmax-linear"]


# ---------------------------------------------------------------- 20.6: a bad --seed writes nothing
def test_bad_seed_names_the_flag_and_leaves_nothing_that_blocks_the_rerun(tmp_path, capsys, flights):
    out = tmp_path / "p12"
    code, lines = run_main(capsys, *evaluate_args(out, "--seed", "-3"))
    assert code == 2 and len(lines) == 1 and "--seed" in lines[0] and "-3" in lines[0], lines
    assert not (out / "results.json").exists() and flights == []
    with pytest.raises(ValueError, match="seed must be an integer >= 0"):
        ev.evaluate(load(SMALL), 1, ["no-risk"], seed=-3, out=out, config=FAST, figures=False)
    assert not (out / "results.json").exists() and flights == []
    code, _ = run_main(capsys, *evaluate_args(out, "--seed", "3"))
    assert code == 0 and json.loads((out / "results.json").read_text())["seed"] == 3
    # likewise a replan period that is no multiple of the control period: refused before writing
    out = tmp_path / "p13"
    code, lines = run_main(capsys, *evaluate_args(out, "--replan-period", "0.0053"))
    assert code == 2 and len(lines) == 1 and "--replan-period must be a multiple of the control period" in lines[0]
    assert not (out / "results.json").exists()
    assert run_main(capsys, *evaluate_args(out, "--replan-period", "0.5"))[0] == 0


# ---------------------------------------------------------------- 20.4: one process per --out
HOLD = """
import fcntl, os, sys, time
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT, 0o644)
fcntl.flock(fd, fcntl.LOCK_EX)
os.ftruncate(fd, 0)
os.write(fd, (sys.argv[2] if len(sys.argv) > 2 else str(os.getpid())).encode())
print("locked", flush=True)
time.sleep(60)
"""


def hold_lock(path, pid_text=None):
    """A process that holds ``path``'s flock (as another risk-mppi would), writing ``pid_text``
    (default: its PID) into it."""
    p = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(path), *([pid_text] if pid_text else [])], stdout=subprocess.PIPE, text=True
    )
    assert p.stdout.readline().strip() == "locked"
    return p


def test_second_process_on_the_same_out_is_refused_at_once_naming_the_pid(tmp_path, capsys, flights):
    out = tmp_path / "o"
    out.mkdir()
    holder = hold_lock(out / outdir.LOCK_NAME)
    try:
        code, lines = run_main(capsys, *evaluate_args(out))
        assert code == 2 and len(lines) == 1 and f"PID {holder.pid}" in lines[0] and str(out) in lines[0], lines
        assert flights == [] and not (out / "results.json").exists()
        code, lines = run_main(capsys, "benchmark", "--suite", "dev", "--out", str(out), "--no-progress")
        assert code == 2 and f"PID {holder.pid}" in lines[0]
        code, lines = run_main(capsys, "train", "--data", str(tmp_path / "none.npz"), "--out", str(out))
        assert code == 2 and len(lines) == 1 and f"PID {holder.pid}" in lines[0], lines
    finally:
        holder.kill()
        holder.wait()
    # the holder is gone (the system dropped its lock; its file is left): taken over, and released on exit
    code, _ = run_main(capsys, *evaluate_args(out))
    assert code == 0 and flights == [1] and not (out / outdir.LOCK_NAME).exists()


def test_lock_writes_the_pid_and_takes_over_a_stale_lock(tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    with outdir.lock_output_dir(out):
        assert (out / outdir.LOCK_NAME).read_text().strip() == str(os.getpid())
    assert not (out / outdir.LOCK_NAME).exists()
    # still locked by a stray process, but the PID it records is dead: stale, taken over
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stray = hold_lock(out / outdir.LOCK_NAME, str(dead.pid))
    try:
        with outdir.lock_output_dir(out):
            assert (out / outdir.LOCK_NAME).read_text().strip() == str(os.getpid())
    finally:
        stray.kill()
        stray.wait()


# ---------------------------------------------------------------- 20.3, 20.10: import-log
@pytest.fixture()
def log_csv(tmp_path):
    from test_logs import synthetic_log, write_csv

    t, pos, vel, acc, meas, _ = synthetic_log(n_pieces=1, seconds=6.0, rate=50.0)
    return write_csv(tmp_path / "f.csv", t, pos, vel, acc, meas, extra=False, fmt="%.10g")


def test_import_log_does_not_overwrite_a_dataset_without_force(log_csv, tmp_path, capsys):
    out = tmp_path / "data.npz"
    out.write_bytes(b"a collected dataset")
    code, lines = run_main(capsys, "import-log", "--in", str(log_csv), "--out", str(out))
    assert code == 2 and len(lines) == 1 and str(out) in lines[0] and "--force" in lines[0], lines
    assert out.read_bytes() == b"a collected dataset"
    assert run_main(capsys, "import-log", "--in", str(log_csv), "--out", str(out), "--force")[0] == 0
    with np.load(out) as z:
        assert z["d_hausdorff"].shape == (1,)


def test_csv_trailing_blank_lines_are_accepted_but_not_inner_ones(log_csv, tmp_path):
    from train import logs

    text = log_csv.read_text()
    log_csv.write_text(text + "\n\n")
    assert logs.import_log(log_csv, tmp_path / "a.npz").is_file()
    lines = text.splitlines()
    log_csv.write_text("\n".join(lines[:10] + [""] + lines[10:]) + "\n")
    with pytest.raises(ValueError, match=r"f\.csv: row 11: empty row"):
        logs.import_log(log_csv, tmp_path / "b.npz")


def test_csv_duplicated_column_is_refused(log_csv, tmp_path):
    from train import logs

    lines = log_csv.read_text().splitlines()
    log_csv.write_text("\n".join([lines[0] + ",x"] + [l + ",0" for l in lines[1:]]) + "\n")
    with pytest.raises(ValueError, match=r"f\.csv: row 1, column x: appears twice in the header \(fields 11 and 14\)"):
        logs.import_log(log_csv, tmp_path / "b.npz")
    assert not (tmp_path / "b.npz").exists()


def test_csv_errors_print_plain_numbers(log_csv, tmp_path):
    from train import logs

    lines = log_csv.read_text().splitlines()
    f = lines[29].split(",")
    f[0] = lines[27].split(",")[0]
    lines[29] = ",".join(f)
    log_csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError) as e:
        logs.import_log(log_csv, tmp_path / "b.npz")
    assert "np.float64" not in str(e.value) and f"time {float(f[0])!r} s" in str(e.value)


@pytest.mark.parametrize(
    "stem, name", [("my flight", "my_flight"), ("vol_été", "vol_ete"), ("飛行", None), ("2024 log", "_2024_log")]
)
def test_csv_stem_that_is_no_name_is_made_one_not_flightlog(log_csv, tmp_path, capsys, stem, name):
    p = log_csv.rename(tmp_path / f"{stem}.csv")
    code, lines = run_main(capsys, "import-log", "--in", str(p), "--out", str(tmp_path / "o.npz"))
    if name is None:  # nothing left of the stem: asked for --vehicle, nothing written
        assert code == 2 and len(lines) == 1 and "--vehicle" in lines[0] and not (tmp_path / "o.npz").exists()
        return
    assert code == 0 and any(repr(name) in l for l in lines), lines
    with np.load(tmp_path / "o.npz") as z:
        assert json.loads(str(z["metadata"]))["vehicle"] == name


# ---------------------------------------------------------------- 20.3b: demo resumes, refuses, or --force
def test_demo_with_other_arguments_is_refused_without_force(tmp_path, capsys, flights):
    out = tmp_path / "demo"
    demo = lambda *extra: ["demo", *evaluate_args(out, "--workers", "1", *extra)[1:]]
    assert run_main(capsys, *demo())[0] == 0 and len(flights) == 1
    before = (out / "results.json").read_text()
    assert run_main(capsys, *demo())[0] == 0 and len(flights) == 1  # the same arguments: resumed, nothing flown
    code, lines = run_main(capsys, *demo("--seed", "3"))
    assert code == 2 and len(lines) == 1 and "differs in: seed" in lines[0] and "--force" in lines[0], lines
    assert "overwrite=True" not in lines[0] and (out / "results.json").read_text() == before and len(flights) == 1
    assert run_main(capsys, *demo("--seed", "3", "--force"))[0] == 0 and len(flights) == 2
    assert json.loads((out / "results.json").read_text())["seed"] == 3
    # made by an older version of the code (another planner preset): replaced without --force
    doc = json.loads((out / "results.json").read_text())
    doc["run_key"]["planner_config"]["n_iter"] = 1
    (out / "results.json").write_text(json.dumps(doc))
    assert run_main(capsys, *demo("--seed", "3"))[0] == 0 and len(flights) == 3


# ---------------------------------------------------------------- 20.5: the checkpoint's kind is checked
@pytest.mark.parametrize(
    "planner, flag, given, kinds",
    [
        ("risk", "--checkpoint-mlp", "crazyflie2_vmax_linear", ("vmax_linear", "mlp or mlp_tube")),
        ("vmax-linear", "--checkpoint-linear", "crazyflie2_mlp", ("mlp_tube", "vmax_linear")),
        ("speed-tube", "--checkpoint-speed-tube", "crazyflie2_mlp_scalar", ("mlp", "speed_tube")),
    ],
)
def test_checkpoint_of_the_wrong_kind_is_refused_before_flying(tmp_path, capsys, flights, planner, flag, given, kinds):
    ck = str(ROOT / "checkpoints" / given)
    code, lines = run_main(capsys, *evaluate_args(tmp_path / "o", "--planners", planner, flag, ck))
    assert code == 2 and len(lines) == 1 and flag in lines[0] and ck in lines[0], lines
    assert f"a {kinds[0]} checkpoint, expected a {kinds[1]} one" in lines[0]
    assert flights == [] and not (tmp_path / "o" / "results.json").exists()


# ---------------------------------------------------------------- 20.7: one line, naming the file
def test_too_long_out_is_one_line_exit_2(tmp_path, capsys, flights):
    long = tmp_path / ("a" * 300)
    code, lines = run_main(capsys, *evaluate_args(long))
    assert code == 2 and len(lines) == 1 and "--out" in lines[0] and "too long" in lines[0], lines
    assert flights == []


def test_courses_generate_out_errors_name_the_users_path(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    long = "b" * 300 + ".toml"
    code, lines = run_main(capsys, "courses", "generate", "--family", "gates", "--seed", "1", "--out", long)
    assert code == 2 and len(lines) == 1 and long in lines[0] and ".tmp" not in lines[0], lines
    code, lines = run_main(capsys, "courses", "generate", "--family", "gates", "--seed", "1", "--out", ".")
    assert code == 2 and len(lines) == 1 and "is a folder" in lines[0] and ".tmp" not in lines[0], lines
    assert "busy" not in lines[0] and sorted(p.name for p in tmp_path.iterdir()) == []


def make_results(capsys, out):
    assert run_main(capsys, *evaluate_args(out))[0] == 0
    return json.loads((out / "results.json").read_text())


def test_plot_on_broken_results_names_the_file(tmp_path, capsys):
    out = tmp_path / "r"
    doc = make_results(capsys, out)
    path = out / "results.json"
    path.write_text(json.dumps({k: v for k, v in doc.items() if k != "planners"}))
    code, lines = run_main(capsys, "plot", "--results", str(out))
    assert code == 2 and len(lines) == 1 and str(path) in lines[0] and "'planners'" in lines[0], lines
    assert "internal error" not in lines[0]
    path.write_text(json.dumps(doc)[:40])  # truncated
    code, lines = run_main(capsys, "plot", "--results", str(out))
    assert code == 2 and len(lines) == 1 and str(path) in lines[0] and "JSON" in lines[0], lines
    empty = tmp_path / "emptyres"
    empty.mkdir()
    code, lines = run_main(capsys, "plot", "--results", str(empty))
    assert code == 2 and lines == [
        f"risk-mppi: error: {empty}: no results.json (an output folder of `risk-mppi evaluate`)"
    ]


def test_huge_box_size_names_the_file_and_the_field(tmp_path, capsys):
    course = tmp_path / "big.toml"
    course.write_text(Path(SMALL).read_text().replace("size = [1.0, 1.0, 1.2]", "size = [1e308, 1.0, 1.2]"))
    code, lines = run_main(capsys, "plan", "--course", str(course))
    assert code == 2 and len(lines) == 1 and str(course) in lines[0] and "'obstacles[0].size[0]'" in lines[0], lines


def test_ray_init_logs_are_kept_off_the_terminal(capfd, monkeypatch):
    import sim.loop.backends as be

    class FakeRay:
        def is_initialized(self):
            return False

        def init(self, **kw):
            for i in range(20):
                os.write(2, f"[W rpc_client.h:153] Failed to connect to GCS ({i})\n".encode())
            raise ConnectionError("GCS did not answer")

    monkeypatch.setattr(be, "_import_ray", lambda: FakeRay())
    monkeypatch.setattr(be, "_probe", lambda *a: None)
    code = cli.main(evaluate_args("unused", "--ray", "10.0.0.1:6379"))
    err = [l for l in capfd.readouterr().err.splitlines() if l.strip()]
    assert code == 2 and len(err) == 1 and "--ray 10.0.0.1:6379: cannot connect" in err[0], err


def test_warnings_are_one_line(capsys, monkeypatch):
    import warnings

    def warn(args):
        warnings.warn(
            "d.npz.shards/shard_00001.npz: bad shard, corrupt;\nflying shard 1 again", RuntimeWarning, stacklevel=2
        )
        return 0

    monkeypatch.setattr("risk_mppi_cli.plan.run", warn)  # the module that runs `risk-mppi plan`
    code, lines = run_main(capsys, "plan")
    assert code == 0 and lines == [
        "risk-mppi: warning: d.npz.shards/shard_00001.npz: bad shard, corrupt; flying shard 1 again"
    ], lines


# ---------------------------------------------------------------- 20.9: plot a course given by path
def test_plot_redraws_a_course_given_by_path_from_the_folder(tmp_path, capsys):
    course = tmp_path / "gates_2_d050.toml"
    course.write_text(Path(SMALL).read_text().replace('name = "small_loop"', 'name = "gates_2_d050"'))
    out = tmp_path / "r"
    assert run_main(capsys, *evaluate_args(out, "--course", str(course)))[0] == 0
    course.unlink()  # gone, or run from elsewhere: the folder has what is needed
    assert (out / "course.toml").is_file()
    code, lines = run_main(capsys, "plot", "--results", str(out))
    assert code == 0, lines
    assert (out / "trajectories.png").is_file() and (out / "speed.png").is_file()
    # an older folder without the copy: the message says how to give the course
    (out / "course.toml").unlink()
    code, lines = run_main(capsys, "plot", "--results", str(out))
    assert code == 2 and len(lines) == 1 and "'gates_2_d050'" in lines[0] and "--course" in lines[0], lines


# ---------------------------------------------------------------- 20.11: help and exit codes
def test_top_level_help_describes_every_command(capsys):
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    out = capsys.readouterr().out
    assert "see python -m" not in out
    for name in ("collect", "train", "courses", "import-log"):
        line = next(l for l in out.splitlines() if l.strip().startswith(name + " "))
        assert len(line.split(None, 1)[1]) > 20, line


def test_plan_help_describes_its_options(capsys):
    with pytest.raises(SystemExit):
        cli.main(["plan", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "a path to a course TOML" in out and "seed" in out and "v_max-linear bound" in out


def test_noise_scale_zero_is_accepted():
    args = cli.build_parser().parse_args(["benchmark", "--suite", "dev", "--out", "x", "--noise-scale", "0"])
    assert args.noise_scale == 0.0
    from sim.experiments.suite import scaled_noise
    from sim.sensors import OdometryNoise

    n = scaled_noise(OdometryNoise(), 0.0)
    assert (n.position, n.velocity, n.attitude, n.body_rate) == (0.0, 0.0, 0.0, 0.0)


def test_benchmark_with_every_course_excluded_exits_2_with_the_reason(tmp_path, capsys):
    out = tmp_path / "b"
    code, lines = run_main(
        capsys, "benchmark", "--suite", "dev", "--families", "gates", "--vehicle-radius", "1.0", "--out", str(out)
    )
    assert code == 2 and len(lines) == 1 and "every course of the suite is excluded" in lines[0], lines
    assert "gates-0" in lines[0] and "inside an obstacle" in lines[0]
    assert json.loads((out / "suite.json").read_text())["courses"] == []  # the record of the exclusions


def test_a_dataset_that_is_no_npz_gets_no_allow_pickle_hint(tmp_path, capsys):
    bad = tmp_path / "data.npz"
    bad.write_text("t,x\n0,1\n")
    code, lines = run_main(capsys, "train", "--data", str(bad), "--out", str(tmp_path / "t"))
    assert code == 2 and len(lines) == 1 and str(bad) in lines[0] and "not an .npz dataset" in lines[0], lines
    assert "allow_pickle" not in lines[0] and "pickle" not in lines[0]


# ---------------------------------------------------------------- 20.8: train's limits, all at once
def test_train_names_all_its_data_limits_together(log_csv, tmp_path, capsys):
    data = tmp_path / "few.npz"
    code, _ = run_main(capsys, "import-log", "--in", str(log_csv), "--out", str(data), "--stride", "0.25")
    assert code == 0  # 5 segments of one contiguous piece: one group
    out = tmp_path / "ck"
    code, lines = run_main(capsys, "train", "--data", str(data), "--out", str(out))
    assert code == 2 and len(lines) == 1 and str(data) in lines[0], lines
    line = lines[0]
    assert "M = 5 segments < 50 (a longer log or a shorter --stride)" in line
    assert "1 group(s) are too few for the 60/20/20 split by group" in line
    assert not out.exists() or list(out.iterdir()) == []


def test_train_limits_report_calibration_resplits_and_constant_speed():
    from train import limits

    group = np.repeat(np.arange(80), 1)  # 80 pieces of one segment each
    v = np.linspace(0.5, 2.0, 80)
    found = limits.problems(group, v, alpha=0.05, seed=0, resplits=5, imported=True)
    assert len(found) == 2, found
    assert "calibration split holds 16 segments, alpha = 0.05 needs at least n = 19" in found[0]
    assert "resplit" in found[1] and "--resplits 0" in found[1]
    assert limits.problems(np.arange(200), np.linspace(0.5, 2.0, 200), 0.05, 0, 5) == []
    flat = limits.problems(np.arange(200), np.full(200, 0.5), 0.05, 0, 5)
    assert len(flat) == 1 and "v_max spans only 0 m/s" in flat[0] and "degenerate" in flat[0]


def test_collect_and_config_fields_have_upper_bounds(tmp_path, capsys, monkeypatch):
    import train.collect as tc

    def refused(*a, **k):
        raise AssertionError("flown, but the input should have been refused first")

    monkeypatch.setattr(tc, "_fly_shards", refused)
    code, lines = run_main(
        capsys, "collect", "--out", str(tmp_path / "d.npz"), "--trajectories", "1000000000", "--seed", "0"
    )
    assert code == 2 and len(lines) == 1 and "trajectories must be an integer <= 10000000" in lines[0], lines
    assert not (tmp_path / "d.npz").exists() and not (tmp_path / "d.npz.shards").exists()
    with pytest.raises(ValueError, match="laps must be an integer <= 10000"):
        ClosedLoopConfig(laps=10**9)
    with pytest.raises(ValueError, match="lap_timeout must be <= 3600 s"):
        ClosedLoopConfig(lap_timeout=1e308)


def test_import_log_stride_below_the_sample_period_is_refused(log_csv, tmp_path, capsys):
    # (v0.3: a billion segments per second of log, until memory runs out)
    out = tmp_path / "o.npz"
    code, lines = run_main(capsys, "import-log", "--in", str(log_csv), "--out", str(out), "--stride", "1e-9")
    assert code == 2 and len(lines) == 1 and "--stride must be >= the sample period 0.02 s" in lines[0], lines
    assert not out.exists()
