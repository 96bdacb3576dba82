"""The command line: error paths exit 2 with one line and no traceback; plan prints a plan.

In process (``risk_mppi_cli.main``: a subprocess costs ~3 s of imports), except one test that
checks the real process's exit code and stderr."""

import contextlib
import io
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

ROOT = Path(__file__).resolve().parents[1]


def cli(*args, timeout=None):
    """``risk-mppi ARGS`` in this process: returncode, stdout, stderr (``timeout`` unused)."""
    import risk_mppi_cli

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = risk_mppi_cli.main([str(a) for a in args])
    return SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())


@pytest.mark.slow
def test_the_real_process_exits_2_with_one_line():
    r = subprocess.run(
        [sys.executable, "-m", "risk_mppi_cli", "evaluate", "--laps", "0"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "--laps" in r.stderr


@pytest.mark.parametrize(
    "args, needle",
    [
        (["evaluate", "--course", "no_such_course", "--laps", "1"], "unknown course 'no_such_course'"),
        (["evaluate", "--laps", "0"], "--laps"),
        (["evaluate", "--laps", "two"], "--laps"),
        (["evaluate", "--replan-period", "-1"], "--replan-period"),
        (["evaluate", "--planners", "risk,warp"], "unknown planner 'warp'"),
        (["evaluate", "--seed", "1.5"], "--seed"),
        (["frobnicate"], "invalid choice"),
    ],
)
def test_bad_input_exits_2_with_one_line(args, needle):
    r = cli(*args)
    assert r.returncode == 2
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_malformed_course_file_is_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(
        'name = "bad"\n[bounds]\nmin = [0, 0, 0]\nmax = [3, 3, 1]\nwarp = 3\n'
        "[start]\nposition = [0.5, 0.5, 0.5]\n[laps]\ngoals = [[2.5, 2.5, 0.5]]\ngoal_radius = 0.25\n"
    )
    r = cli("evaluate", "--course", str(bad), "--laps", "1")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert str(bad) in r.stderr and "warp" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_plan_prints_a_feasible_plan():
    r = cli("plan", "--course", "rect_loop", "--seed", "0")
    assert r.returncode == 0, r.stderr
    assert "feasible=True" in r.stdout and "r1 =" in r.stdout and "r2 =" in r.stdout


KEYS = {
    "laps_completed",
    "collisions",
    "mean_lap_time_s",
    "mean_speed",
    "max_speed",
    "min_clearance_m",
    "planner_latency_ms",
    "infeasible_plans",
    "laps",
}


@pytest.mark.slow
def test_evaluate_one_lap_risk_and_no_risk_writes_results_and_figures(tmp_path):
    import json

    course = ROOT / "tests" / "data" / "small_loop.toml"
    out = tmp_path / "out"
    r = cli(
        "evaluate",
        "--course",
        str(course),
        "--laps",
        "1",
        "--planners",
        "risk,no-risk",
        "--seed",
        "1",
        "--out",
        str(out),
        "--no-progress",
        timeout=600,
    )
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


# ---------------------------------------------------------------- in process (no subprocess start)
def main_lines(capsys, *argv):
    import risk_mppi_cli

    code = risk_mppi_cli.main(list(argv))
    cap = capsys.readouterr()
    return code, cap.out, [l for l in cap.err.splitlines() if l.strip()]


@pytest.mark.parametrize("family", ["forest", "corridor", "gates", "city"])
def test_courses_generate_each_family(tmp_path, capsys, family):
    from sim.courses import load

    path = tmp_path / f"{family}.toml"
    code, out, err = main_lines(capsys, "courses", "generate", "--family", family, "--seed", "3", "--out", str(path))
    assert code == 0, err
    course = load(path)
    assert course.name == f"{family}_3_d050" and len(course.goals) >= 2 and str(path) in out


def test_courses_list_and_plot(tmp_path, capsys):
    code, out, _ = main_lines(capsys, "courses", "list")
    assert code == 0 and "forest" in out and "suite test: seeds 100000..100999" in out
    png = tmp_path / "c.png"
    code, out, err = main_lines(
        capsys, "courses", "plot", str(ROOT / "tests" / "data" / "small_loop.toml"), "--out", str(png)
    )
    assert code == 0, err
    assert png.stat().st_size > 5_000


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--family", "warp", "--seed", "1"], "family must be one of forest, corridor, gates, city, got 'warp'"),
        (["--family", "gates", "--seed", "1", "--difficulty", "1.5"], "difficulty must be <= 1"),
        (["--family", "gates", "--seed", "1", "--difficulty", "-0.1"], "difficulty must be >= 0"),
        (["--family", "gates", "--seed", "-2"], "--seed: expected an integer in [0, 4294967295]"),
        (["--family", "gates", "--seed", "x"], "--seed"),
    ],
)
def test_courses_bad_input_exits_2(tmp_path, capsys, args, needle):
    code, _, err = main_lines(capsys, "courses", "generate", *args, "--out", str(tmp_path / "c.toml"))
    assert code == 2 and len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "c.toml").exists()


def test_courses_seed_without_a_valid_course_exits_2(tmp_path, capsys, monkeypatch):
    import sim.courses.generate as gen

    def never(rng, *a):
        raise gen.InvalidDraw("no room")

    monkeypatch.setitem(gen.BUILDERS, "gates", never)
    code, _, err = main_lines(
        capsys, "courses", "generate", "--family", "gates", "--seed", "7", "--out", str(tmp_path / "c.toml")
    )
    assert code == 2 and len(err) == 1 and "no valid gates course for seed 7" in err[0] and "re-draws" in err[0]


def test_loop_flags_pass_through_to_the_closed_loop():
    import risk_mppi_cli

    ap = risk_mppi_cli.build_parser()
    for cmd in (["evaluate"], ["benchmark", "--suite", "dev", "--out", "x"]):
        loop = risk_mppi_cli.loop_config(
            ap.parse_args(cmd + ["--realtime", "--latency-ms", "40", "--replan-from", "measured", "--lap-timeout", "9"])
        )
        assert (loop.realtime, loop.latency_s, loop.replan_from, loop.lap_timeout) == (True, 0.04, "measured", 9.0)
        loop = risk_mppi_cli.loop_config(ap.parse_args(cmd))
        assert (loop.realtime, loop.latency_s, loop.replan_from) == (False, None, "commanded")
    assert ap.parse_args(["demo"]).workers == 2 and ap.parse_args(["evaluate"]).workers == 1
    assert ap.parse_args(["evaluate", "--ray"]).ray == "auto" and ap.parse_args(["evaluate"]).ray is None


def test_planner_config_presets_reach_the_run(monkeypatch, tmp_path):
    import risk_mppi_cli as c
    import sim.experiments.evaluate
    import sim.experiments.report
    from sim.loop.planners import planner_preset
    from torch_mppi.planner import PlannerConfig

    seen = {}

    def fake_evaluate(course, laps, planners, config=None, **kw):
        seen["config"] = config
        return {"course": course.name, "planners": {}}

    monkeypatch.setattr(sim.experiments.evaluate, "evaluate", fake_evaluate)
    monkeypatch.setattr(sim.experiments.report, "format_table", lambda report: "")
    for name, want in (("paper", PlannerConfig.paper()), ("fast", PlannerConfig.fast()), ("default", PlannerConfig())):
        rc = c.main(
            [
                "evaluate",
                "--course",
                str(ROOT / "tests/data/small_loop.toml"),
                "--laps",
                "1",
                "--planner-config",
                name,
                "--out",
                str(tmp_path / name),
                "--no-progress",
                "--no-figures",
            ]
        )
        assert rc == 0 and seen["config"] == want, name
    # no flag: the fast preset (issue #11 §5), for evaluate, demo and benchmark alike
    ap = c.build_parser()
    for cmd in (["evaluate"], ["demo"], ["benchmark", "--suite", "dev", "--out", "x"]):
        assert planner_preset(ap.parse_args(cmd).planner_config) == PlannerConfig.fast(), cmd
    assert c.main(["evaluate", "--planner-config", "turbo"]) == 2


def test_the_module_doc_lists_every_subcommand():
    import argparse
    import re

    import risk_mppi_cli

    ap = risk_mppi_cli.build_parser()
    (sub,) = [a for a in ap._actions if isinstance(a, argparse._SubParsersAction)]
    listed = re.findall(r"^ {4}risk-mppi ([a-z][a-z-]*)", risk_mppi_cli.__doc__, re.M)
    assert sorted(listed) == sorted(sub.choices) == sorted(risk_mppi_cli.COMMANDS), listed  # each once
