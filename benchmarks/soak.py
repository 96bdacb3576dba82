"""Soak test (issue #12): fly many laps in one process and watch for leaks.

Flies ``--laps`` laps of ``--course`` with one planner (default ``risk``: the shipped MLP risk
checkpoint in the cost), one :func:`sim.loop.closed_loop.run_closed_loop` call per lap (a fresh
simulator each lap, the same planner throughout; each lap's result is dropped), and after every
lap samples the process's resident set size (``VmRSS``) and its open file descriptors
(``/proc/self/fd``), after a ``gc.collect()``. Neither may grow beyond noise: the report gives
the least-squares slope of RSS [MB/lap] and of the open-file count [files/lap] over the laps
after ``--warmup``, each with its 95 % confidence interval (Student t), and the raw samples.

Usage::

    nice -n 10 python benchmarks/soak.py [--laps 200] [--course tests/data/small_loop.toml]
        [--planner risk] [--out benchmarks/results/soak.json]
"""

from __future__ import annotations

import argparse
import gc
import os
import platform
import time
from pathlib import Path

import numpy as np

from torch_mppi import tune_allocator

ROOT = Path(__file__).resolve().parents[1]


def rss_mb() -> float:
    """Current resident set size [MB] (Linux ``/proc``)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def open_files() -> int:
    return len(os.listdir("/proc/self/fd"))


def slope(y: np.ndarray) -> dict:
    """Least-squares slope of ``y`` against its index, with a 95 % confidence interval."""
    from scipy import stats

    y = np.asarray(y, dtype=float)
    n = len(y)
    if n < 3:
        return {"n": n, "slope": None, "ci95": None}
    if np.ptp(y) == 0:  # constant: an exact zero slope (linregress would give a NaN interval)
        return {
            "n": n,
            "slope": 0.0,
            "ci95": [0.0, 0.0],
            "intercept": float(y[0]),
            "first": float(y[0]),
            "last": float(y[-1]),
            "min": float(y[0]),
            "max": float(y[0]),
        }
    x = np.arange(n, dtype=float)
    fit = stats.linregress(x, y)
    half = float(stats.t.ppf(0.975, n - 2) * fit.stderr)
    return {
        "n": n,
        "slope": float(fit.slope),
        "ci95": [float(fit.slope) - half, float(fit.slope) + half],
        "intercept": float(fit.intercept),
        "first": float(y[0]),
        "last": float(y[-1]),
        "min": float(y.min()),
        "max": float(y.max()),
    }


def main(argv=None) -> int:
    tune_allocator()  # the CLI's process setting: time what its users get (TORCH_MPPI_KEEP_HEAP=0: off)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--laps", type=int, default=200)
    ap.add_argument("--course", default=str(ROOT / "tests" / "data" / "small_loop.toml"))
    ap.add_argument("--planner", default="risk")
    ap.add_argument("--warmup", type=int, default=2, help="laps left out of the fits")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "soak.json")
    args = ap.parse_args(argv)
    if args.laps < 1 or args.warmup < 0:
        ap.error("--laps must be >= 1 and --warmup >= 0")

    import torch

    from risk_models.files import write_json_atomic
    from sim import courses
    from sim.loop.closed_loop import ClosedLoopConfig, run_closed_loop
    from sim.loop.planners import make_planner

    torch.set_num_threads(args.threads)
    course = courses.load(args.course)
    planner = make_planner(args.planner, course)
    loop = ClosedLoopConfig(laps=1)
    start_rss, start_files = rss_mb(), open_files()
    rows = []
    t0 = time.perf_counter()
    for lap in range(args.laps):
        t = time.perf_counter()
        r = run_closed_loop(course, planner, loop, seed=args.seed + lap)
        m = r.laps[0]
        del r
        gc.collect()
        rows.append(
            {
                "lap": lap,
                "rss_mb": rss_mb(),
                "open_files": open_files(),
                "completed": bool(m.completed),
                "collisions": m.collisions,
                "lap_time_s": m.lap_time_s,
                "plans": m.plans,
                "wall_s": time.perf_counter() - t,
            }
        )
        print(
            f"lap {lap:4d}  rss {rows[-1]['rss_mb']:8.1f} MB  files {rows[-1]['open_files']:3d}  "
            f"{'ok' if m.completed else 'FAILED'}  {rows[-1]['wall_s']:.1f} s",
            flush=True,
        )
    fit_rows = rows[args.warmup :]
    report = {
        "benchmark": "soak",
        "course": str(args.course),
        "planner": args.planner,
        "laps": args.laps,
        "warmup": args.warmup,
        "seed": args.seed,
        "threads": args.threads,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "machine": platform.machine(),
        "wall_s": time.perf_counter() - t0,
        "rss_before_mb": start_rss,
        "open_files_before": start_files,
        "laps_completed": sum(r["completed"] for r in rows),
        "rss_mb_per_lap": slope([r["rss_mb"] for r in fit_rows]),
        "open_files_per_lap": slope([r["open_files"] for r in fit_rows]),
        "samples": rows,
    }
    write_json_atomic(args.out, report)
    s, f = report["rss_mb_per_lap"], report["open_files_per_lap"]
    if s["slope"] is not None:
        print(
            f"RSS slope {s['slope']:+.4f} MB/lap (95 % CI {s['ci95'][0]:+.4f} .. {s['ci95'][1]:+.4f}); "
            f"open files slope {f['slope']:+.4f}/lap (95 % CI {f['ci95'][0]:+.4f} .. {f['ci95'][1]:+.4f}); "
            f"{report['laps_completed']}/{args.laps} laps completed -> {args.out}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
