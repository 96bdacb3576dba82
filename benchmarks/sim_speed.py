"""Simulator throughput (and optionally the speed-dependence check) -> JSON.

    .venv/bin/python benchmarks/sim_speed.py [--out benchmarks/results/sim.json] [--sizes 1 64 512 2048]
                                             [--seconds 0.5] [--phenomenon]

Throughput: simulated vehicle-steps per second (physics steps x B / wall time) of
``QuadrotorBatch.advance`` with the Lee controller, odometry noise and recording in the loop,
hovering/flying random min-jerk trajectories, no world. ``--phenomenon`` also measures the p95
symmetric Hausdorff distance between commanded and flown 2-waypoint min-jerk trajectories
(T = 2.5 s) at v_max = 0.5 and 2 m/s with default noise (B = 256, seeds 0, 1, 2).

(Named ``sim_speed``, not ``sim``: a script's folder comes first on ``sys.path``, so a
``benchmarks/sim.py`` would hide the ``sim`` package from every benchmark.)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from sim.fly import QuadrotorBatch, fly, random_min_jerk
from sim.sensors import OdometryNoise
from torch_mppi import tune_allocator


def throughput(B: int, seconds: float, noise, repeats: int = 5) -> dict:
    sim = QuadrotorBatch(B, noise=noise, seed=0)
    c = random_min_jerk(B, 1.0, T=2.5, seed=B, start=(0.0, 0.0, 1.0))
    sim.reset(c[:, 0, 0])
    sim.set_reference(c, 2.5)
    sim.advance(0.05)  # warm-up
    walls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sim.advance(seconds)
        walls.append(time.perf_counter() - t0)
    wall = float(np.median(walls))
    load = os.getloadavg()[0]
    physics_steps = round(seconds * sim.params.physics_rate)
    return {
        "B": B,
        "simulated_s": seconds,
        "wall_s_median": wall,
        "vehicle_steps_per_s": physics_steps * B / wall,
        "control_steps_per_s": round(seconds * sim.params.control_rate) / wall,
        "real_time_factor_per_vehicle": seconds / wall,
        "repeats": repeats,
        "wall_s_min": float(min(walls)),
        "load_average_1min": load,
    }


def phenomenon(B: int = 256, seeds=(0, 1, 2)) -> list[dict]:
    out = []
    for seed in seeds:
        row = {"seed": seed, "B": B}
        for v in (0.5, 2.0):
            res = fly(random_min_jerk(B, v, T=2.5, seed=seed), 2.5, noise=OdometryNoise(), seed=seed)
            row[f"p95_hausdorff_m_at_{v}"] = float(np.percentile(res.hausdorff(), 95))
            row[f"diverged_at_{v}"] = int(res.diverged.sum())
        row["ratio"] = row["p95_hausdorff_m_at_2.0"] / row["p95_hausdorff_m_at_0.5"]
        out.append(row)
        print(json.dumps(row), flush=True)
    return out


def main(argv=None) -> None:
    tune_allocator()  # the CLI's process setting: time what its users get (TORCH_MPPI_KEEP_HEAP=0: off)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/results/sim.json")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 512, 2048])
    ap.add_argument("--seconds", type=float, default=0.5, help="simulated seconds per timing")
    ap.add_argument("--repeats", type=int, default=5, help="timed repeats per size (median reported)")
    ap.add_argument("--no-noise", action="store_true", help="perfect odometry")
    ap.add_argument("--phenomenon", action="store_true", help="also measure the p95 Hausdorff ratio")
    args = ap.parse_args(argv)
    noise = None if args.no_noise else OdometryNoise()
    rows = []
    for B in args.sizes:
        rows.append(throughput(B, args.seconds, noise, args.repeats))
        print(json.dumps(rows[-1]), flush=True)
    result = {
        "benchmark": "sim",
        "noise": "none" if noise is None else "default",
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "load_average_1min": os.getloadavg()[0],
        },
        "throughput": rows,
    }
    if args.phenomenon:
        result["phenomenon"] = phenomenon()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
