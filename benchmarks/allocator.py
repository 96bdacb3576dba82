"""How much the planner's hot path depends on the process's allocator (issue #18 §4).

For N = 1000 and 10000 samples, the median CPU time of one evaluation of a plan's cost
(:class:`torch_mppi.cost_model.PlanCost`: the samples, the ESDF and cost-to-go lookups and every
cost term with the shipped MLP risk; ``PlannerConfig.paper()`` on ``city_block``, one thread) and
the minor page faults per evaluation, once with glibc's defaults and once after
:func:`torch_mppi.tune_allocator`, each in its own process (the setting is process-wide).

    python benchmarks/allocator.py [--repeats 30] [--out benchmarks/results/allocator.json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

from _machine import machine_info

from risk_models.files import write_json_atomic

ROOT = Path(__file__).resolve().parents[1]


def measure(repeats: int) -> dict:
    """This process's evaluations/s and page faults per evaluation at N = 1000 and 10000."""
    import torch

    import risk_models
    from sim import courses
    from torch_mppi import MPPIPlanner, PlannerConfig

    torch.set_num_threads(1)
    course = courses.load("city_block")
    mlp = risk_models.load(str(ROOT / "checkpoints" / "crazyflie2_mlp"))
    planner = MPPIPlanner(course.world, PlannerConfig.paper(), risk=mlp)
    start = torch.tensor([course.start.position, [0.5, 0.2, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float32)
    cost = planner.plan_cost(planner.context(start, torch.tensor(course.goals[0], dtype=torch.float32)))
    out = {}
    with torch.inference_mode():
        for N in (1000, 10000):
            g = torch.Generator().manual_seed(0)
            R = torch.tensor(course.goals[:2], dtype=torch.float32) + 0.3 * torch.randn(N, 2, 3, generator=g)
            S = torch.empty(N)
            for _ in range(3):
                cost(R, out=S)
            ts = []
            f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            for _ in range(repeats):
                t0 = time.process_time()
                cost(R, out=S)
                ts.append(time.process_time() - t0)
            faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / repeats
            ts.sort()
            out[str(N)] = {"evaluations_per_cpu_s": N / ts[len(ts) // 2], "minor_page_faults_per_evaluation": faults}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "allocator.json")
    ap.add_argument("--child", choices=("default", "tuned"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error(f"--repeats must be >= 1, got {args.repeats}")
    if args.child:
        if args.child == "tuned":
            from torch_mppi import tune_allocator

            tune_allocator()
        print(json.dumps(measure(args.repeats)))
        return 0
    results = {"benchmark": "allocator", "repeats": args.repeats, "machine": machine_info()}
    env = {**os.environ, "TORCH_MPPI_KEEP_HEAP": "1"}
    for mode in ("default", "tuned"):
        cmd = [sys.executable, __file__, "--child", mode, "--repeats", str(args.repeats)]
        r = subprocess.run(cmd, capture_output=True, text=True, env=env, check=True)
        results[mode] = json.loads(r.stdout.strip().splitlines()[-1])
    write_json_atomic(args.out, results)
    print(json.dumps({m: results[m] for m in ("default", "tuned")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
