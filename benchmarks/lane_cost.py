"""What a lockstep batch's simulator costs per vehicle at B lanes (JSON output; never a timed test).

Flies a :class:`sim.lanes.LaneBatch` of B hovering vehicles in a dev gates course's world for one
simulated second, three times after a warm-up, for each B of ``--lanes``, and records the wall
time per simulated second and per vehicle: the simulator share of a lockstep suite, and what
more lanes in one batch (e.g. several courses' flights) could save of it.

Usage::

    PYTHONPATH=. python benchmarks/lane_cost.py [--lanes 1,4,8,16] [--out docs/results/issue31/lane_cost.json]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lanes", default="1,4,8,16")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "docs" / "results" / "issue31" / "lane_cost.json"))
    args = ap.parse_args(argv)

    from _machine import machine_info  # the sibling script (benchmarks/ is on sys.path)

    from risk_models.files import write_json_atomic
    from sim.courses.generate import generate_course
    from sim.lanes import LaneBatch
    from sim.loop.closed_loop import ClosedLoopConfig, simulator_options

    torch.set_num_threads(1)
    course = generate_course("gates", 0, 0.25)
    rows = []
    for B in (int(x) for x in args.lanes.split(",")):
        sim = LaneBatch(list(range(B)), **simulator_options(course, ClosedLoopConfig()))
        sim.reset(np.tile(np.asarray(course.start.position, float), (B, 1)))
        n = int(round(1.0 / sim.dt))

        def second(sim=sim, B=B, n=n):
            for b in range(B):
                sim.set_window(b, sim.step_count, n)
            sim.advance(n * sim.dt)

        second()  # warm-up
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            second()
            times.append(time.perf_counter() - t)
        ms = statistics.median(times) * 1e3
        rows.append({"lanes": B, "ms_per_simulated_s": round(ms, 2), "ms_per_vehicle": round(ms / B, 2)})
        print(rows[-1], file=sys.stderr)
    doc = {
        "command": "PYTHONPATH=. python benchmarks/lane_cost.py " + " ".join(argv or sys.argv[1:]),
        "machine": machine_info(),
        "course": course.name,
        "rows": rows,
    }
    write_json_atomic(args.out, doc)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
