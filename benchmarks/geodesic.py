"""Cost-to-go build and route timings (JSON output; never a timed test).

Measures :meth:`World.cost_to_go` (5 cm grid, radius 0.06 m, margin 0.02 m) on an 8 x 5 x 1.5 m
room with 28 full-height cylinders (the 2-D field) and on the same room with 3 boxes that do not
span the height (the 3-D field): build time (median of ``--repeats`` fresh builds), grid size,
reachable nodes, and the latency of ``route_point`` (one route + shortcut) and of a planner-sized
lookup of ``distance`` (N = 50, K = 400 points, float32).

Usage::

    python benchmarks/geodesic.py [--out benchmarks/results/geodesic.json] [--repeats 5] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from risk_models.files import write_json_atomic
from torch_mppi import tune_allocator
from torch_mppi.geodesic import CostToGo
from torch_mppi.world import Box, Cylinder, World

ROOT = Path(__file__).resolve().parents[1]

ROOM = ((0.0, 0.0, 0.0), (8.0, 5.0, 1.5))
START, GOAL = (0.5, 2.5, 1.0), (7.5, 2.5, 1.0)


def forest(seed: int = 0) -> list:
    rng = np.random.default_rng(seed)
    obs: list = []
    while len(obs) < 28:
        c = (rng.uniform(1.0, 7.0), rng.uniform(0.3, 4.7))
        if all(np.hypot(c[0] - o.center[0], c[1] - o.center[1]) > 0.5 for o in obs):
            obs.append(Cylinder(center=(c[0], c[1], 0.75), radius=0.1, height=1.5))
    return obs


def measure(world: World, repeats: int) -> dict:
    builds = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        c = CostToGo(world, GOAL)
        builds.append(time.perf_counter() - t0)
    lat = []
    for _ in range(repeats * 4):
        t0 = time.perf_counter()
        c.route_point(START, 1.0)
        lat.append(time.perf_counter() - t0)
    pos = torch.rand(50, 400, 3) * torch.tensor(ROOM[1], dtype=torch.float32)
    look = []
    for _ in range(50):
        t0 = time.perf_counter()
        c.distance(pos)
        look.append(time.perf_counter() - t0)
    route = c.route(START)
    return {
        "dims": c.dims,
        "shape": list(c.shape),
        "nodes": int(np.prod(c.shape)),
        "reachable_nodes": c.n_reachable,
        "build_s_median": statistics.median(builds),
        "build_s_min": min(builds),
        "route_point_ms_median": 1e3 * statistics.median(lat),
        "lookup_ms_median_N50_K400": 1e3 * statistics.median(look),
        "route_vertices": len(route),
        "route_length_m": float(np.linalg.norm(np.diff(route, axis=0), axis=1).sum()),
        "geodesic_at_start_m": float(c.distance(torch.tensor(START, dtype=torch.float64))),
    }


def main() -> None:
    tune_allocator()  # the CLI's process setting: time what its users get (TORCH_MPPI_KEEP_HEAP=0: off)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/geodesic.json"))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    trees = forest()
    boxes = [
        Box(center=(2.5, 1.0, 0.4), size=(0.6, 0.6, 0.8)),
        Box(center=(4.5, 4.0, 1.2), size=(0.8, 0.6, 0.6)),
        Box(center=(6.0, 2.0, 0.75), size=(0.4, 0.4, 0.5)),
    ]
    results = {
        "platform": platform.platform(),
        "torch": torch.__version__,
        "threads": args.threads,
        "resolution_m": 0.05,
        "radius_m": 0.06,
        "margin_m": 0.02,
        "room_2d_28_cylinders": measure(World(trees, ROOM), args.repeats),
        "room_3d_28_cylinders_3_boxes": measure(World(trees + boxes, ROOM), args.repeats),
    }
    write_json_atomic(Path(args.out), results)
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
