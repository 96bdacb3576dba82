"""Smoke tests of the benchmark scripts: their imports, the scene builders and the peer's cost
adapter (no timing).

``benchmarks/`` is a folder of scripts, not a package: ``python benchmarks/x.py`` puts the
script's folder first on ``sys.path``, so the scripts import each other by bare module name
(``from _machine import machine_info``) and the library by its installed names. The pytest
configuration (``pythonpath = ["benchmarks"]`` in pyproject.toml) gives the tests the same view.
"""

from __future__ import annotations

import importlib
import importlib.machinery
import subprocess
import sys
from pathlib import Path

import numpy as np
import peer_mppi as pm
import planner_quality as pq
import pytest
import torch

from torch_mppi.costs import ConstantRisk
from torch_mppi.planner import MPPIPlanner, PlannerConfig

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
SCRIPTS = sorted(p.stem for p in BENCH.glob("*.py"))
FIRST_PARTY = ("torch_mppi", "risk_models", "sim", "train", "risk_mppi_cli")


@pytest.mark.parametrize("name", SCRIPTS)
def test_script_names_hide_no_other_module(name):
    # the script's folder is first on sys.path: a benchmarks/sim.py would hide the sim package
    assert name not in FIRST_PARTY and name not in sys.stdlib_module_names
    elsewhere = [p for p in sys.path if Path(p or ".").resolve() != BENCH]
    assert importlib.machinery.PathFinder.find_spec(name, elsewhere) is None, name


@pytest.mark.parametrize("name", SCRIPTS)
def test_every_benchmark_imports(name):
    mod = importlib.import_module(name)
    assert Path(mod.__file__).resolve() == BENCH / f"{name}.py"


@pytest.mark.slow
@pytest.mark.parametrize("script", ["planner.py", "completion.py", "sim_speed.py"])
def test_scripts_run_as_the_readme_runs_them(script):
    # `python benchmarks/X.py` from any folder: siblings and the installed library resolve
    r = subprocess.run(
        [sys.executable, str(BENCH / script), "--help"], cwd="/", capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stderr
    assert "usage:" in r.stdout


def _valid(scene: pq.Scene):
    w = scene.world
    assert float(w.signed_distance(torch.tensor(scene.p0, dtype=torch.float64))) > 0.06, scene.name
    assert float(w.signed_distance(torch.tensor(scene.goal, dtype=torch.float64))) > 0.06, scene.name
    assert np.linalg.norm(scene.v0) > 0.3, f"{scene.name} must start in motion"
    assert np.linalg.norm(np.subtract(scene.goal, scene.p0)) > 0.3, scene.name
    # the goal is reachable from the start through the inflated free space
    route = w.cost_to_go(scene.goal).route(scene.p0)
    assert np.allclose(route[-1][:2], scene.goal[:2], atol=1e-6)


@pytest.mark.parametrize("make", [lambda: pq.random_scene(1), pq.gap_after_turn, pq.narrow_slot])
def test_handmade_scenes_are_valid(make):
    _valid(make())


@pytest.mark.slow
def test_course_cut_starts_on_the_route_moving_toward_the_goal():
    sc = pq.course_cut("forest", 0)
    _valid(sc)
    assert sc.world is not None and len(sc.world.obstacles) > 10
    # velocity points along the route toward the goal: moving a little along v0 lowers the cost-to-go
    f = sc.world.cost_to_go(sc.goal)
    p0 = torch.tensor(sc.p0)
    step = torch.tensor(sc.v0) / np.linalg.norm(sc.v0) * 0.05
    assert float(f.distance((p0 + step)[None])[0]) < float(f.distance(p0[None])[0])
    again = pq.course_cut("forest", 0)  # seeded: the same scene every time
    assert (again.p0, again.v0, again.goal) == (sc.p0, sc.v0, sc.goal)


def test_gap_scene_straight_line_collides_and_slot_is_narrow():
    g = pq.gap_after_turn()
    line = torch.linspace(0, 1, 50, dtype=torch.float64)[:, None] * (torch.tensor(g.goal) - torch.tensor(g.p0)).double()
    assert float(g.world.signed_distance(torch.tensor(g.p0).double() + line).min()) < 0  # must turn into the gap
    s = pq.narrow_slot()
    assert float(s.world.signed_distance(torch.tensor([2.5, 1.3, 0.75], dtype=torch.float64))) < 0.14


def test_reference_cost_matches_the_paper_planner_cost():
    sc = pq.narrow_slot()
    risk = ConstantRisk(0.03)
    ref = pq.Reference(PlannerConfig.paper, risk)
    r = MPPIPlanner(sc.world, PlannerConfig.paper(N=20, n_iter=3), risk=risk).plan(sc.p0, sc.v0, sc.a0, sc.goal, seed=0)
    assert ref.cost(sc, r.waypoints) == pytest.approx(r.cost, rel=1e-4)
    # with another K the plan's own cost differs, the reference cost does not depend on it
    r26 = MPPIPlanner(sc.world, PlannerConfig.paper(N=20, n_iter=3, K=26), risk=risk).plan(
        sc.p0, sc.v0, sc.a0, sc.goal, seed=0
    )
    assert np.isfinite(ref.cost(sc, r26.waypoints))


def test_double_integrator_batch_is_exact_for_constant_acceleration():
    sc = pq.narrow_slot()
    planner = MPPIPlanner(sc.world, PlannerConfig.paper(), risk=ConstantRisk(0.03))
    goal = torch.tensor(sc.goal)
    cost = pm.DoubleIntegratorCost(planner, 25, sc.start, goal)
    a = torch.tensor([0.3, -0.2])
    states, actions = cost.rollout(a.expand(25, 2))
    b = cost.batch(states, actions)  # (N=1, H, 6), (N=1, H, 3)
    t = planner.sample_times.view(-1, 1)
    p0, v0 = torch.tensor(sc.p0), torch.tensor(sc.v0)
    a3 = torch.tensor([0.3, -0.2, 0.0])
    torch.testing.assert_close(b.pos[0], p0 + v0 * t + 0.5 * a3 * t * t, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(b.vel[0], v0 + a3 * t, atol=1e-4, rtol=1e-4)
    # jerk: the step from the start's a0 = 0 to a, on the samples of the first step; zero afterwards
    first = cost.j == 0
    assert int(first.sum()) == 2  # dt = 0.2 s, samples every 0.1 s
    assert float(b.jerk[0, ~first].abs().max()) == 0.0
    torch.testing.assert_close(b.jerk[0, first], (a3 / cost.dt).expand(2, 3))
    S = cost(states.unsqueeze(0), actions.unsqueeze(0))  # pytorch_mppi's (M=1, N, H, nx)
    assert S.shape == (1,) and torch.isfinite(S).all()
    assert float(S[0]) == pytest.approx(cost.score(a.expand(25, 2)), rel=1e-6)


def test_time_to_target_reads_the_first_point_under_the_target():
    curve = [(0.1, 0.2, 5.0), (0.2, 0.4, 2.0), (0.3, 0.6, 1.0)]
    assert pm.time_to(curve, 2.2) == 0.2 and pm.time_to(curve, 2.2, col=1) == 0.4
    assert pm.time_to(curve, 0.5) is None


def test_paired_suites_compares_the_same_courses(tmp_path):
    import json

    import paired_suites as ps

    def lap(c, t=10.0):
        return {"collisions": c, "lap_time_s": t, "completed": True}

    def write(d, laps_by_course):
        d.mkdir()
        courses = [
            {"dir": k, "results": {"planners": {"risk": {"laps": v, "coverage_in_flight": 0.5}}}}
            for k, v in laps_by_course.items()
        ]
        (d / "suite.json").write_text(json.dumps({"courses": courses}))

    write(tmp_path / "a", {"c0": [lap(1), lap(0)], "c1": [lap(2, 20.0)]})
    write(tmp_path / "b", {"c0": [lap(0, 11.0), lap(0, 11.0)], "c1": [lap(1, 22.0)]})
    r = ps.compare(tmp_path / "a", tmp_path / "b", ["risk"])["planners"]["risk"]
    assert r["collisions"] == {"a": 3, "b": 1} and r["laps"] == {"a": 3, "b": 3}
    assert r["per_course_collision_difference_b_minus_a"] == [-1, -1]
    assert r["rate_ratio_b_over_a"]["estimate"] == pytest.approx(1 / 3)
    assert r["lap_time_ratio_b_over_a"]["estimate"] == pytest.approx(1.1)
    write(tmp_path / "c", {"c0": [lap(0)]})
    with pytest.raises(ValueError, match="different courses"):
        ps.compare(tmp_path / "a", tmp_path / "c", ["risk"])
