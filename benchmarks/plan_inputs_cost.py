"""Cost of the plan-time inputs in the hot path (issue 19 §3: at most 5 % slower).

    python benchmarks/plan_inputs_cost.py [--N 1000] [--repeats 300] [--out docs/results/issue19/plan_inputs_cost.json]

One plan's cost of N waypoint sets (``PlanCost``, the MPPI hot path: samples, every term, the
fused MLP) with v0.3's MLP (``crazyflie2_mlp_paper``, no plan inputs) and the shipped one
(``crazyflie2_mlp``, plan inputs folded into the first layer's bias), one thread, the two
evaluations interleaved so that machine load hits both alike; medians and their ratio.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

import risk_models
from risk_models.features import PlanInputs
from risk_models.files import write_json_atomic
from sim.courses import load
from torch_mppi import tune_allocator
from torch_mppi.planner import MPPIPlanner, PlannerConfig

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--N", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=300)
    ap.add_argument("--out", default=str(ROOT / "docs/results/issue19/plan_inputs_cost.json"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    tune_allocator()
    course = load("paper_sim")
    start = torch.tensor([[0.5, 0.5, 1.0], [0.6, 0.2, 0.0], [0.0, 0.0, 0.0]])
    goal = torch.tensor(course.goals[0], dtype=torch.float32)
    inputs = PlanInputs((0.01, -0.004, 0.002), (0.03, 0.01, 0.0), 1.0)
    costs, times = {}, {}
    for name in ("crazyflie2_mlp_paper", "crazyflie2_mlp"):
        planner = MPPIPlanner(
            course.world, PlannerConfig.paper(N=args.N), risk=risk_models.load(ROOT / "checkpoints" / name)
        )
        costs[name] = planner.plan_cost(planner.context(start, goal, inputs))
        times[name] = []
    g = torch.Generator().manual_seed(0)
    R = goal + 0.8 * torch.randn(args.N, 2, 3, generator=g)
    out = torch.empty(args.N)
    with torch.inference_mode():
        for _ in range(20):  # warm-up
            for c in costs.values():
                c(R, out=out)
        for k in range(args.repeats):
            for name, c in list(costs.items())[:: 1 if k % 2 else -1]:  # alternate the order
                t0 = time.perf_counter()
                c(R, out=out)
                times[name].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) * 1e3 for k, v in times.items()}
    doc = {
        "N": args.N,
        "repeats": args.repeats,
        "threads": 1,
        "median_ms": med,
        "ratio_new_over_v03": med["crazyflie2_mlp"] / med["crazyflie2_mlp_paper"],
        "command": "python benchmarks/plan_inputs_cost.py " + " ".join(argv if argv is not None else sys.argv[1:]),
    }
    write_json_atomic(Path(args.out), doc)
    print(doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
