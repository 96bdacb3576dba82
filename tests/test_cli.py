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
