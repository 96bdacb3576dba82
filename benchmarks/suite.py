"""Suite benchmark (JSON output; never a timed test): how long ``risk-mppi benchmark`` takes.

Runs :func:`sim.experiments.suite.run_suite` into a temporary folder and records the wall time of the whole
run, of every course (generation + every planner's laps), of the aggregate + figures, and of a
restart with the same arguments (every course skipped: the resume overhead), plus the run's
collisions per lap per planner. Use it to size a suite (courses x planners x laps) before
launching one.

Usage::

    nice python benchmarks/suite.py [--suite dev] [--courses-per-family 1] [--families gates,city]
        [--planners risk,no-risk] [--laps 1] [--workers 1] [--lap-timeout 60]
        [--out benchmarks/results/suite.json]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

from torch_mppi import tune_allocator

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    tune_allocator()  # the CLI's process setting: time what its users get (TORCH_MPPI_KEEP_HEAP=0: off)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="dev", choices=["dev", "test"])
    ap.add_argument("--courses-per-family", type=int, default=1)
    ap.add_argument("--families", default="gates,city")
    ap.add_argument("--planners", default="risk,no-risk")
    ap.add_argument("--laps", type=int, default=1)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--lap-timeout", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "suite.json"))
    args = ap.parse_args(argv)

    import torch

    from risk_models.files import write_json_atomic
    from sim.experiments.suite import run_suite
    from sim.loop.closed_loop import ClosedLoopConfig

    torch.set_num_threads(1)
    families = [f for f in args.families.split(",") if f]
    planners = [p for p in args.planners.split(",") if p]
    loop = ClosedLoopConfig(lap_timeout=args.lap_timeout)
    kw = dict(planners=planners, laps=args.laps, seed=args.seed, workers=args.workers, families=families, loop=loop)
    per_course = []
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        last = [t0]

        def on_course(family, seed, report, skipped):
            now = time.perf_counter()
            per_course.append({"course": f"{family}-{seed}", "wall_s": now - last[0], "skipped": skipped})
            last[0] = now

        doc = run_suite(args.suite, args.courses_per_family, d, on_course=on_course, **kw)
        total = time.perf_counter() - t0
        flights = time.perf_counter() - t0 if not per_course else last[0] - t0
        t1 = time.perf_counter()
        run_suite(args.suite, args.courses_per_family, d, figures=False, **kw)
        resume = time.perf_counter() - t1
    result = {
        "benchmark": "suite",
        "machine": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
        },
        "args": vars(args),
        "courses": len(doc["courses"]),
        "wall_s": {
            "total": total,
            "courses": flights,
            "aggregate_and_figures": total - flights,
            "restart_all_skipped": resume,
            "per_course_mean": (flights / len(per_course)) if per_course else None,
        },
        "per_course": per_course,
        "collisions_per_lap": {n: a["collisions_per_lap"] for n, a in doc["aggregate"]["planners"].items()},
        "laps_completed": {n: a["laps_completed"] for n, a in doc["aggregate"]["planners"].items()},
    }
    write_json_atomic(args.out, result)
    print(
        f"{len(doc['courses'])} courses in {total:.1f} s ({result['wall_s']['per_course_mean']:.1f} s per course, "
        f"aggregate + figures {total - flights:.1f} s, restart {resume:.2f} s); wrote {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
