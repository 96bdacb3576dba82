"""``risk-mppi benchmark`` with ``--lockstep off`` and ``on``, side by side (issue 31; JSON output,
never a timed test).

Runs the same suite command twice, one after the other, each in a fresh process and a fresh
output folder (off first, then on), records each one's wall time, and checks that
the two ``suite.json`` files are identical apart from their timing fields
(:func:`sim.experiments.report.without_timing`). Usage::

    PYTHONPATH=. python benchmarks/lockstep_suite.py [--suite dev] [--families gates,forest] [--planners risk,no-risk]
        [--laps 1] [--workers 1] [--out docs/results/issue31/lockstep_suite.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def command(args, out: Path, mode: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "risk_mppi_cli",
        "benchmark",
        "--suite",
        args.suite,
        "--courses-per-family",
        str(args.courses_per_family),
        "--families",
        args.families,
        "--planners",
        args.planners,
        "--laps",
        str(args.laps),
        "--workers",
        str(args.workers),
        "--no-figures",
        "--no-progress",
        "--out",
        str(out),
        "--lockstep",
        mode,
    ]


def main() -> int:
    from sim.experiments.report import without_timing

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suite", default="dev", help="dev, or test for a measurement on held-out courses")
    p.add_argument("--families", default="gates,forest")
    p.add_argument("--courses-per-family", type=int, default=1)
    p.add_argument("--planners", default="risk,no-risk,vmax-linear,inflate")
    p.add_argument("--laps", type=int, default=1)
    p.add_argument("--workers", type=int, default=1, help="worker processes of each run (the same for both)")
    p.add_argument("--out", default=None, help="JSON file (default: print only)")
    args = p.parse_args()
    runs, docs = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in ("off", "on"):
            out = Path(tmp) / mode
            cmd = command(args, out, mode)
            load0 = os.getloadavg()[0]
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
            wall = time.perf_counter() - t0
            runs[mode] = {"wall_s": round(wall, 2), "load_average_1min_before_after": [load0, os.getloadavg()[0]]}
            docs[mode] = without_timing(json.loads((out / "suite.json").read_text()))
            print(f"--lockstep {mode}: {wall:.1f} s", file=sys.stderr)
    doc = {
        "command": " ".join(command(args, Path("OUT"), "{off,on}")[2:]),
        "machine": f"{platform.machine()}, {platform.python_version()}",
        "runs": runs,
        "ratio_on_over_off": round(runs["on"]["wall_s"] / runs["off"]["wall_s"], 3),
        "suite_json_identical": docs["on"] == docs["off"],
    }
    print(json.dumps(doc, indent=1))
    if args.out:
        Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
    return 0 if doc["suite_json_identical"] else 1


if __name__ == "__main__":
    sys.exit(main())
