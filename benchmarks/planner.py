"""Planner speed benchmark (JSON output; never a timed test).

Measures, on a course-sized world (6 x 4 x 1.5 m) with 20 obstacles and the full cost:

* ``plan()`` latency (median, p95) at the paper's configuration (N = 50 samples x 200
  iterations), with a ``ConstantRisk`` and with a 2 x 64 MLP risk estimator (a stand-in with
  random weights, or a real checkpoint via ``--risk-checkpoint``);
* the same for a world in which 2 of the 20 obstacles do not span the flight height (the ESDF
  then needs its 3-D layer);
* trajectory evaluations per second (build the batch + total cost) at N in {50, 1000, 10000}.

Usage::

    python benchmarks/planner.py [--out benchmarks/results/planner.json] [--repeats 20] [--threads 2]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from risk_models.files import write_json_atomic  # noqa: E402
from torch_mppi.costs import ConstantRisk  # noqa: E402
from torch_mppi.planner import MPPIPlanner, PlannerConfig  # noqa: E402
from torch_mppi.trajectory import TrajectoryBatch  # noqa: E402
from torch_mppi.world import Box, Cylinder, World  # noqa: E402

BOUNDS = ((0.0, 0.0, 0.0), (6.0, 4.0, 1.5))


def random_world(seed: int, n: int = 20, partial: int = 0) -> World:
    """``n`` obstacles (boxes with yaw and cylinders) away from the start (0.5, 0.5) and the
    goal (5.5, 3.5); the first ``partial`` of them stop below the ceiling."""
    rng = np.random.default_rng(seed)
    obstacles = []
    while len(obstacles) < n:
        c = rng.uniform((0.8, 0.4), (5.2, 3.6))
        if min(np.linalg.norm(c - (0.5, 0.5)), np.linalg.norm(c - (5.5, 3.5))) < 0.6:
            continue
        h = 0.9 if len(obstacles) < partial else 1.5
        if rng.random() < 0.6:
            obstacles.append(Box(center=(c[0], c[1], h / 2), size=(*rng.uniform(0.1, 0.5, 2), h), yaw=rng.uniform(0, np.pi)))
        else:
            obstacles.append(Cylinder(center=(c[0], c[1], h / 2), radius=rng.uniform(0.05, 0.2), height=h))
    return World(obstacles, BOUNDS)


class MLPStandIn(torch.nn.Module):
    """A 2 x 64 MLP on 33 trajectory features (speed, thrust and jerk norms at 11 times): the
    cost of a learned risk estimator, with random weights."""

    def __init__(self, n_points: int = 11):
        super().__init__()
        self.n_points = n_points
        self.net = torch.nn.Sequential(torch.nn.Linear(3 * n_points, 64), torch.nn.ReLU(),
                                       torch.nn.Linear(64, 64), torch.nn.ReLU(),
                                       torch.nn.Linear(64, 1), torch.nn.Softplus())
        self._idx = None

    @torch.inference_mode()
    def forward(self, batch: TrajectoryBatch) -> torch.Tensor:
        if self._idx is None or self._idx[-1] != batch.t.shape[0] - 1:
            self._idx = torch.linspace(0, batch.t.shape[0] - 1, self.n_points).round().long()
        f = torch.cat([batch.speed[:, self._idx], batch.thrust_norm[:, self._idx], batch.jerk_norm[:, self._idx]], dim=1)
        return self.net(f).squeeze(-1) * 0.02


def time_plans(planner: MPPIPlanner, repeats: int) -> dict:
    p0, goal = (0.5, 0.5, 0.75), (5.5, 3.5, 0.75)
    planner.plan(p0, (0, 0, 0), (0, 0, 0), goal, seed=0)  # warm-up
    times, feasible = [], 0
    for s in range(repeats):
        r = planner.plan(p0, (0, 0, 0), (0, 0, 0), goal, seed=s)
        times.append(r.wall_time_s * 1e3)
        feasible += r.feasible
    times.sort()
    return {"median_ms": statistics.median(times), "p95_ms": times[min(len(times) - 1, int(0.95 * len(times)))],
            "min_ms": times[0], "repeats": repeats, "feasible_fraction": feasible / repeats,
            "per_iteration_us": statistics.median(times) * 1e3 / planner.config.n_iter}


def evals_per_second(world: World, N: int, risk, repeats: int) -> dict:
    planner = MPPIPlanner(world, PlannerConfig.paper(N=N), risk=risk)
    start = torch.tensor([[0.5, 0.5, 0.75], [0.5, 0.0, 0.0], [0.0, 0.0, 0.0]])
    goal = torch.tensor([5.5, 3.5, 0.75])
    g = torch.Generator().manual_seed(0)
    R = torch.tensor([[2.5, 1.5, 0.75], [5.0, 3.0, 0.75]])
    samples = R + torch.randn(N, 2, 3, generator=g) * torch.tensor([0.15, 0.15, 0.0])
    X0 = planner._start_term(start)
    with torch.inference_mode():
        planner.total_cost(planner._batch(X0, samples), goal)
        t = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            planner.total_cost(planner._batch(X0, samples), goal)
            t.append(time.perf_counter() - t0)
    med = statistics.median(t)
    return {"N": N, "median_s": med, "trajectories_per_s": N / med}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/planner.json"))
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's choice)")
    ap.add_argument("--risk-checkpoint", default=None, help="use a real risk_models checkpoint instead of the stand-in")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.risk_checkpoint:
        import risk_models

        mlp = risk_models.load(args.risk_checkpoint)
    else:
        mlp = MLPStandIn()
    world = random_world(0)
    mixed = random_world(0, partial=2)
    results = {
        "benchmark": "planner",
        "config": "PlannerConfig.paper(): P=2, T=2.5 s, N=50, n_iter=200, K=51",
        "world": "6 x 4 x 1.5 m, 20 obstacles (benchmarks/planner.py:random_world(seed=0))",
        "machine": {"python": platform.python_version(), "torch": torch.__version__, "threads": torch.get_num_threads(),
                    "cpu_count": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                    "load_average_1min": os.getloadavg()[0]},
        "plan": {
            "constant_risk": time_plans(MPPIPlanner(world, PlannerConfig.paper(), risk=ConstantRisk(0.03)), args.repeats),
            "mlp_risk": time_plans(MPPIPlanner(world, PlannerConfig.paper(), risk=mlp), args.repeats),
            "no_risk": time_plans(MPPIPlanner(world, PlannerConfig.paper(w_risk=0.0)), args.repeats),
            "constant_risk_3d_layer": time_plans(MPPIPlanner(mixed, PlannerConfig.paper(), risk=ConstantRisk(0.03)), args.repeats),
        },
        "evaluations": [evals_per_second(world, N, ConstantRisk(0.03), max(5, args.repeats)) for N in (50, 1000, 10000)],
        "target": {"plan_median_ms": 50.0},
    }
    results["target"]["met"] = results["plan"]["constant_risk"]["median_ms"] <= 50.0
    write_json_atomic(Path(args.out), results)
    print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
