"""The command line: error paths exit 2 with one line and no traceback; plan prints a plan."""
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def cli(*args, timeout=120):
    return subprocess.run([sys.executable, str(ROOT / "risk_mppi_cli.py"), *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


@pytest.mark.parametrize("args, needle", [
    (["evaluate", "--course", "no_such_course", "--laps", "1"], "unknown course 'no_such_course'"),
    (["evaluate", "--laps", "0"], "--laps"),
    (["evaluate", "--laps", "two"], "--laps"),
    (["evaluate", "--replan-period", "-1"], "--replan-period"),
    (["evaluate", "--planners", "risk,warp"], "unknown planner 'warp'"),
    (["evaluate", "--seed", "1.5"], "--seed"),
    (["frobnicate"], "invalid choice"),
])
def test_bad_input_exits_2_with_one_line(args, needle):
    r = cli(*args)
    assert r.returncode == 2
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_malformed_course_file_is_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[bounds]\nmin = [0, 0, 0]\nmax = [3, 3, 1]\nwarp = 3\n'
                   '[start]\nposition = [0.5, 0.5, 0.5]\n[laps]\ngoals = [[2.5, 2.5, 0.5]]\ngoal_radius = 0.25\n')
    r = cli("evaluate", "--course", str(bad), "--laps", "1")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert str(bad) in r.stderr and "warp" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_plan_prints_a_feasible_plan():
    r = cli("plan", "--course", "rect_loop", "--seed", "0")
    assert r.returncode == 0, r.stderr
    assert "feasible=True" in r.stdout and "r1 =" in r.stdout and "r2 =" in r.stdout


KEYS = {"laps_completed", "collisions", "mean_lap_time_s", "mean_speed", "max_speed", "min_clearance_m",
        "planner_latency_ms", "infeasible_plans", "laps"}


def test_evaluate_one_lap_risk_and_no_risk_writes_results_and_figures(tmp_path):
    import json

    course = ROOT / "tests" / "data" / "small_loop.toml"
    out = tmp_path / "out"
    r = cli("evaluate", "--course", str(course), "--laps", "1", "--planners", "risk,no-risk", "--seed", "1",
            "--out", str(out), "--no-progress", timeout=600)
    assert r.returncode == 0, r.stderr
    assert "risk" in r.stdout and "no-risk" in r.stdout  # the table
    res = json.loads((out / "results.json").read_text())
    assert res["course"] == "small_loop" and res["seed"] == 1
    assert set(res["planners"]) == {"risk", "no-risk"}
    for name, s in res["planners"].items():
        assert KEYS <= set(s), name
        assert set(s["planner_latency_ms"]) >= {"median", "p95", "max"}
        assert s["laps_completed"] == 1 == len(s["laps"])
        lap = s["laps"][0]
        assert lap["collisions"] == len(lap["events"]) and s["collisions"] == lap["collisions"]
        assert s["mean_lap_time_s"] == lap["lap_time_s"] and s["max_speed"] >= s["mean_speed"] > 0
        assert s["planner_latency_ms"]["median"] <= s["planner_latency_ms"]["p95"] <= s["planner_latency_ms"]["max"]
    for fig in ("trajectories.png", "clearance.png", "speed.png"):
        assert (out / fig).stat().st_size > 10_000
    for name in ("risk", "no-risk"):
        assert (out / f"series_{name}.npz").is_file()
    # the figures can be redrawn from the saved series alone
    for fig in ("trajectories.png", "clearance.png", "speed.png"):
        (out / fig).unlink()
    r = cli("plot", "--results", str(out), "--course", str(course))
    assert r.returncode == 0, r.stderr
    assert all((out / fig).stat().st_size > 10_000 for fig in ("trajectories.png", "clearance.png", "speed.png"))
    r = cli("plot", "--results", str(tmp_path / "nowhere"))
    assert r.returncode == 2 and "no results.json" in r.stderr
