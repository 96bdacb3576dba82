"""``risk-mppi plan``: one plan from a course's start toward its first goal, printed
(:meth:`torch_mppi.planner.MPPIPlanner.plan`)."""

from __future__ import annotations

from .options import seed

__all__ = ["add_arguments", "run"]


def add_arguments(p) -> None:
    p.add_argument("--course", default="paper_sim", help="a name from sim/courses/ or a path to a course TOML")
    p.add_argument("--seed", type=seed, default=0, help="the planner's sampling seed, an integer >= 0")
    p.add_argument(
        "--risk",
        choices=["none", "mlp", "vmax-linear"],
        default="none",
        help="the risk term: none (default), the shipped MLP bound, or the v_max-linear bound",
    )


def run(args) -> int:
    import torch

    from sim.courses import load
    from sim.loop.planners import make_planner

    torch.set_num_threads(1)
    course = load(args.course)
    name = {"none": "no-risk", "mlp": "risk", "vmax-linear": "vmax-linear"}[args.risk]
    planner = make_planner(name, course)
    p0 = torch.tensor(course.start.position, dtype=torch.float32)
    goals = torch.tensor(course.goals, dtype=torch.float32)
    r = planner.plan(p0, torch.zeros(3), torch.zeros(3), goals[0], warm_start=goals[: planner.config.P], seed=args.seed)
    print(f"course {course.name}: plan from {p0.tolist()} toward goal {goals[0].tolist()} ({name})")
    for i, w in enumerate(r.waypoints.tolist()):
        print(f"  r{i + 1} = [{w[0]:.3f}, {w[1]:.3f}, {w[2]:.3f}] m")
    print(
        f"  feasible={r.feasible} (collision-free={r.collision_free}, progress={r.progress_ok}), "
        f"min clearance {r.min_clearance:.3f} m"
    )
    print("  cost " + f"{r.cost:.3f} = " + " + ".join(f"{k} {v:.3f}" for k, v in r.cost_terms.items()))
    print(f"  {r.iterations} iterations, ESS {r.ess:.1f}, {r.wall_time_s * 1e3:.0f} ms")
    return 0
