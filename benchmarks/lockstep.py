"""Flights in lockstep vs one at a time (issue 31; JSON output, never a timed test).

For each F of ``--flights`` flies F flights of one course (planners of ``--planners`` in turn,
seeds 0..F-1) with :func:`sim.loop.lockstep.run_flights` twice, serially (``lockstep=False``)
and in lockstep, each in a fresh process (its peak RSS is the process's), and checks that the
lap records are identical. Records flights per second and peak RSS. Usage::

    PYTHONPATH=. python benchmarks/lockstep.py [--flights 1,2,4,8] [--course tests/data/small_loop.toml]
        [--laps 1] [--lap-timeout 20] [--planners no-risk] [--out benchmarks/results/lockstep.json]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TIMING = ("planner_latency_ms", "plan_latency_ms")


def one(args) -> dict:
    """One measurement in this process: F flights, serial or in lockstep."""
    import torch

    from sim.courses import load
    from sim.loop.closed_loop import ClosedLoopConfig
    from sim.loop.lockstep import run_flights
    from sim.loop.planners import make_planner
    from torch_mppi.planner import PlannerConfig

    torch.set_num_threads(1)
    course = load(args.course)
    names = [p for p in args.planners.split(",") if p]
    config = PlannerConfig.fast()
    planners = [make_planner(names[i % len(names)], course, config) for i in range(args.one)]
    loop = ClosedLoopConfig(laps=args.laps, lap_timeout=args.lap_timeout)
    t0 = time.perf_counter()
    results = run_flights(course, planners, loop, list(range(args.one)), lockstep=args.mode == "lockstep")
    wall = time.perf_counter() - t0
    laps = [[{k: v for k, v in asdict(l).items() if k not in TIMING} for l in r.laps] for r in results]
    return {
        "F": args.one,
        "mode": args.mode,
        "wall_s": wall,
        "flights_per_s": args.one / wall,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "laps_repr": repr(laps),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", default="1,2,4,8")
    ap.add_argument("--course", default=str(ROOT / "tests" / "data" / "small_loop.toml"))
    ap.add_argument("--laps", type=int, default=1)
    ap.add_argument("--lap-timeout", type=float, default=20.0)
    ap.add_argument("--planners", default="no-risk")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "lockstep.json"))
    ap.add_argument("--one", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--mode", default="lockstep", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(one(args)))
        return 0

    from risk_models.files import write_json_atomic

    rows = []
    common = ["--course", args.course, "--laps", str(args.laps), "--lap-timeout", str(args.lap_timeout)]
    common += ["--planners", args.planners]
    for F in [int(f) for f in args.flights.split(",") if f]:
        got = {}
        for mode in ("serial", "lockstep"):
            cmd = [sys.executable, __file__, "--one", str(F), "--mode", mode, *common]
            got[mode] = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
        identical = got["serial"].pop("laps_repr") == got["lockstep"].pop("laps_repr")
        row = {"F": F, "serial": got["serial"], "lockstep": got["lockstep"], "identical_laps": identical}
        row["speedup"] = got["serial"]["wall_s"] / got["lockstep"]["wall_s"]
        rows.append(row)
        s, k = got["serial"], got["lockstep"]
        print(
            f"F={F}: serial {s['wall_s']:.1f} s, lockstep {k['wall_s']:.1f} s ({row['speedup']:.2f}x), "
            f"RSS {s['peak_rss_mb']:.0f} / {k['peak_rss_mb']:.0f} MB, identical laps: {identical}",
            flush=True,
        )
    doc = {
        "command": "PYTHONPATH=. python benchmarks/lockstep.py " + " ".join(argv or sys.argv[1:]),
        "course": args.course,
        "laps": args.laps,
        "planners": args.planners,
        "note": "2 shared cores under load; serial and lockstep of each F run back to back, 1 torch thread",
        "rows": rows,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out, doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
