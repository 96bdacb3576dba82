"""Collection rate of ``train.collect`` (trajectories/s) -> JSON.

    .venv/bin/python benchmarks/collect.py [--out benchmarks/results/collect.json] [--trajectories 512]
                                           [--workers 1 2] [--shard-size 256]

Each run collects ``--trajectories`` trajectories from scratch into a temporary directory (default
noise, crazyflie2, 2 x 2.5 s min-jerk, 50 Hz recording) and reports the wall-clock rate, which
includes starting the spawned worker processes, plus the extrapolated wall time for 20,000
trajectories (rate of the largest worker count; start-up amortised).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

from risk_models.files import write_json_atomic
from torch_mppi import tune_allocator
from train.collect import collect, load_dataset


def main(argv=None) -> int:
    tune_allocator()  # the CLI's process setting: time what its users get (TORCH_MPPI_KEEP_HEAP=0: off)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="benchmarks/results/collect.json")
    ap.add_argument("--trajectories", type=int, default=512)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--shard-size", type=int, default=256)
    args = ap.parse_args(argv)
    runs = []
    for w in args.workers:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "bench.npz"
            t0 = time.perf_counter()
            collect(path, args.trajectories, seed=0, workers=w, shard_size=args.shard_size, progress=False)
            wall = time.perf_counter() - t0
            meta = load_dataset(path)["metadata"]
        row = {
            "workers": w,
            "trajectories": args.trajectories,
            "shard_size": args.shard_size,
            "batch_size": meta["batch_size"],
            "wall_s": wall,
            "trajectories_per_s": args.trajectories / wall,
            "n_diverged": meta["n_diverged"],
        }
        runs.append(row)
        print(json.dumps(row), flush=True)
    best = max(runs, key=lambda r: r["trajectories_per_s"])
    result = {
        "benchmark": "collect",
        "runs": runs,
        "extrapolated_20000_s": 20000 / best["trajectories_per_s"],
        "extrapolated_from_workers": best["workers"],
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "load_average_1min": os.getloadavg()[0],
        },
    }
    out = write_json_atomic(args.out, result)
    print(
        f"20,000 trajectories: ~{result['extrapolated_20000_s'] / 60:.1f} min with {best['workers']} workers -> {out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
