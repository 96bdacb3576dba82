"""Sweep of the MPPI temperature lambda (JSON output): the measurement behind the default.

For each lambda, plans on three seeded scenes (open goal, a wall with a 0.4 m gap, the first leg
of ``paper_sim``) from several seeds and reports the final cost of the returned plan (lower is
better: all runs use the same cost weights), the feasible fraction and the effective sample
size. A too-small lambda degenerates to "follow the best sample" (ESS ~ 1, noisy); a too-large
one averages good and bad samples and converges slowly.

Usage::

    python benchmarks/tune_planner.py [--seeds 8] [--out benchmarks/results/tune_planner.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import torch

from risk_models.files import write_json_atomic
from sim.courses import load
from torch_mppi import tune_allocator
from torch_mppi.costs import ConstantRisk
from torch_mppi.planner import MPPIPlanner, PlannerConfig
from torch_mppi.world import Box, World

ROOT = Path(__file__).resolve().parents[1]

BOUNDS = ((-1.0, -2.0, 0.0), (6.0, 3.0, 1.5))


def scenes():
    gap = World(
        [Box(center=(2.0, -0.6, 0.75), size=(0.2, 2.8, 1.5)), Box(center=(2.0, 2.35, 0.75), size=(0.2, 1.3, 1.5))],
        bounds=BOUNDS,
    )
    course = load("paper_sim")
    goals = torch.tensor(course.goals, dtype=torch.float32)
    return {
        "open": (World([], bounds=BOUNDS), (0.0, 0.0, 0.75), (4.0, 0.0, 0.75), None),
        "gap": (gap, (0.5, 0.0, 0.75), (3.5, 1.0, 0.75), None),
        "paper_sim_leg1": (course.world, tuple(course.start.position), tuple(goals[0].tolist()), goals[:2]),
    }


def main(argv=None) -> int:
    tune_allocator()  # the CLI's process setting: time what its users get (TORCH_MPPI_KEEP_HEAP=0: off)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--temperatures", default="0.005,0.02,0.05,0.2,1.0")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/tune_planner.json"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    temps = [float(x) for x in args.temperatures.split(",")]
    rows = []
    for name, (world, p0, goal, warm) in scenes().items():
        for lam in temps:
            planner = MPPIPlanner(world, PlannerConfig.paper(temperature=lam), risk=ConstantRisk(0.03))
            res = [planner.plan(p0, (0, 0, 0), (0, 0, 0), goal, warm_start=warm, seed=s) for s in range(args.seeds)]
            costs = [r.cost for r in res]
            rows.append(
                {
                    "scene": name,
                    "temperature": lam,
                    "median_cost": statistics.median(costs),
                    "mean_cost": statistics.fmean(costs),
                    "worst_cost": max(costs),
                    "feasible_fraction": sum(r.feasible for r in res) / len(res),
                    "median_ess": statistics.median(r.ess for r in res),
                }
            )
            print(json.dumps(rows[-1]))
    write_json_atomic(Path(args.out), {"benchmark": "tune_planner", "seeds": args.seeds, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
