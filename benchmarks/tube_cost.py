"""Cost of a tube in the hot path (issue 28: the fused fold no more than 15 % slower than the scalar MLP's).

    python benchmarks/tube_cost.py [--a checkpoints/crazyflie2_mlp_scalar_issue19] [--b checkpoints/crazyflie2_mlp] \
        [--N 250] [--repeats 200] [--plans 40] [--out docs/results/issue28/tube_cost.json]

Paired A/B on one thread, the two models interleaved (alternating order) so machine load hits both
alike: (1) one plan's cost of ``N`` waypoint sets (``PlanCost``: samples, every term, the fused
estimator), and (2) whole ``plan()`` calls of ``PlannerConfig.fast()`` (paper_sim, a start in motion,
plan-time inputs), each from the same seeds. Reported: medians, their ratio ``b / a`` and a bootstrap
95 % interval of it (over the repeats).
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import risk_models  # noqa: E402
from risk_models.features import PlanInputs  # noqa: E402
from risk_models.files import write_json_atomic  # noqa: E402
from sim.courses import load  # noqa: E402
from torch_mppi import tune_allocator  # noqa: E402
from torch_mppi.planner import MPPIPlanner, PlannerConfig  # noqa: E402


def _ratio(a: list, b: list, seed: int = 0) -> dict:
    a, b = np.asarray(a), np.asarray(b)
    rng = np.random.default_rng(seed)
    boot = []
    for _ in range(2000):
        i = rng.integers(0, len(a), len(a))
        boot.append(np.median(b[i]) / np.median(a[i]))
    return {
        "median_a_ms": float(np.median(a) * 1e3),
        "median_b_ms": float(np.median(b) * 1e3),
        "ratio_b_over_a": float(np.median(b) / np.median(a)),
        "ci95": [float(np.quantile(boot, 0.025)), float(np.quantile(boot, 0.975))],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--a", default=str(ROOT / "checkpoints" / "crazyflie2_mlp_scalar_issue19"))
    ap.add_argument("--b", default=str(ROOT / "checkpoints" / "crazyflie2_mlp"))
    ap.add_argument("--N", type=int, default=250)
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--plans", type=int, default=40)
    ap.add_argument("--out", default=str(ROOT / "docs/results/issue28/tube_cost.json"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    tune_allocator()
    course = load("paper_sim")
    p0, v0, a0 = torch.tensor([0.5, 0.5, 1.0]), torch.tensor([0.6, 0.2, 0.0]), torch.zeros(3)
    start = torch.stack([p0, v0, a0])
    goal = torch.tensor(course.goals[0], dtype=torch.float32)
    inputs = PlanInputs((0.01, -0.004, 0.002), (0.03, 0.01, 0.0), 1.0)
    models = {"a": risk_models.load(args.a), "b": risk_models.load(args.b)}
    planners = {k: MPPIPlanner(course.world, PlannerConfig.fast(N=args.N), risk=m) for k, m in models.items()}
    costs = {k: p.plan_cost(p.context(start, goal, inputs)) for k, p in planners.items()}
    g = torch.Generator().manual_seed(0)
    R = goal + 0.8 * torch.randn(args.N, 2, 3, generator=g)
    out = torch.empty(args.N)
    eval_t = {"a": [], "b": []}
    with torch.inference_mode():
        for _ in range(20):
            for c in costs.values():
                c(R, out=out)
        for k in range(args.repeats):
            for name in ("a", "b") if k % 2 else ("b", "a"):
                t0 = time.perf_counter()
                costs[name](R, out=out)
                eval_t[name].append(time.perf_counter() - t0)
    plan_t = {"a": [], "b": []}
    for k in range(args.plans + 2):
        for name in ("a", "b") if k % 2 else ("b", "a"):
            t0 = time.perf_counter()
            planners[name].plan(p0, v0, a0, goal, seed=k, inputs=inputs)
            if k >= 2:  # two warm-up plans
                plan_t[name].append(time.perf_counter() - t0)
    doc = {
        "a": args.a,
        "b": args.b,
        "N": args.N,
        "threads": 1,
        "cost_evaluation": {"repeats": args.repeats, **_ratio(eval_t["a"], eval_t["b"])},
        "plan_fast": {"plans": args.plans, **_ratio(plan_t["a"], plan_t["b"])},
        "platform": platform.platform(),
        "command": "python benchmarks/tube_cost.py " + " ".join(argv if argv is not None else sys.argv[1:]),
    }
    write_json_atomic(Path(args.out), doc)
    for part in ("cost_evaluation", "plan_fast"):
        r = doc[part]
        print(
            f"{part}: a {r['median_a_ms']:.2f} ms, b {r['median_b_ms']:.2f} ms, b/a {r['ratio_b_over_a']:.3f} "
            f"[{r['ci95'][0]:.3f}, {r['ci95'][1]:.3f}]"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
