"""Issue #9: recovery of infeasible plans, and a closed lap where the straight line is blocked."""

from pathlib import Path

import pytest
import torch

from sim.courses import load
from sim.loop.closed_loop import ClosedLoopConfig, run_closed_loop
from torch_mppi.planner import MPPIPlanner, PlannerConfig

BLOCKED = Path(__file__).parent / "data" / "blocked_line.toml"  # a wall across the line to goal 0
ZERO = (0.0, 0.0, 0.0)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Small batches: one torch thread is fastest (and fair on a shared machine)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def course():
    return load(BLOCKED)


def test_the_straight_line_to_the_first_goal_is_blocked(course):
    p0, g = (torch.tensor(x, dtype=torch.float64) for x in (course.start.position, course.goals[0]))
    line = p0 + torch.linspace(0, 1, 101, dtype=torch.float64)[:, None] * (g - p0)
    assert float(course.world.signed_distance(line).min()) < 0


def test_recovery_ladder_rescues_a_plan_the_base_run_fails(course):
    """The ladder's mechanism, on plans the base run fails: those of the blind cost (the ESDF at
    the sample times only, as before issue 27). The default interval cost plans the same starts
    feasibly without the ladder (below)."""
    args = (course.start.position, ZERO, ZERO, course.goals[0])
    blind = dict(w_risk=0.0, clearance="samples")
    base = MPPIPlanner(course.world, PlannerConfig(recovery=False, **blind))
    ladder = MPPIPlanner(course.world, PlannerConfig(**blind))
    rescued = 0
    for seed in (1, 2):
        a, b = base.plan(*args, seed=seed), ladder.plan(*args, seed=seed)
        assert not a.feasible and a.recovery is None and a.recovery_tried == ()
        assert b.feasible and b.recovery in ("sigma", "samples", "lookahead")
        assert b.recovery_tried[-1] == b.recovery and b.warm_start == a.warm_start
        rescued += 1
        # the rescued plan really is collision-free and ends nearer the goal (cost-to-go)
        assert b.min_clearance > 0
        f = ladder.cost_to_go(b.goal)
        assert float(f.distance(b.waypoints[-1])) < float(f.distance(b.p0))
    assert rescued == 2
    # a feasible base run does not enter the ladder
    ok = ladder.plan(*args, seed=0)
    assert ok.feasible and ok.recovery is None and ok.recovery_tried == ()
    # the interval cost (the default) sees the wall between its samples: no ladder needed
    default = MPPIPlanner(course.world, PlannerConfig(w_risk=0.0, recovery=False))
    for seed in (1, 2):
        r = default.plan(*args, seed=seed)
        assert r.feasible and r.min_clearance > 0


@pytest.mark.slow
def test_blocked_line_lap_completes_with_the_default_planner_and_not_with_the_paper_one(course):
    loop = ClosedLoopConfig(laps=1, lap_timeout=30.0)
    ours = run_closed_loop(course, MPPIPlanner(course.world, PlannerConfig(n_iter=60, w_risk=0.0)), loop, seed=3)
    assert ours.laps_completed == 1
    lap = ours.laps[0]
    # a risk-agnostic planner plans to within its sphere of the wall and may graze it by its
    # tracking error (this seed: once, 1.9 mm, with issue 27's cost; the blind cost stalled twice
    # here and did not): a graze, never a plan through the wall
    assert all(e["depth"] < 0.005 for e in lap.events)
    assert lap.infeasible_plans <= 3 and lap.stalls == lap.infeasible_plans
    # the closed loop counts which warm start won every plan, and what recovery did
    assert sum(lap.warm_start_wins.values()) == lap.plans
    assert any(k.startswith("route") for k in lap.warm_start_wins)
    assert sum(lap.recovery_rescued.values()) <= sum(lap.recovery_entered.get(s, 0) for s in ("sigma",))
    assert ours.summary()["warm_start_wins"] == lap.warm_start_wins
    paper = run_closed_loop(course, MPPIPlanner(course.world, PlannerConfig.paper(n_iter=60, w_risk=0.0)), loop, seed=3)
    assert paper.laps_completed == 0  # the Euclidean goal term stalls in front of the wall
