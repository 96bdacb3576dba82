"""The paper's closed-loop table on all three courses (JSON + Markdown + figures).

Flies every planner (``risk``, ``no-risk``, ``vmax-linear``, ``inflate``) for ``--laps`` laps
(default 20, as the paper) on ``paper_sim``, ``rect_loop`` and ``city_block`` with the same noise
seed per course (paired runs), in parallel worker processes (one (course, planner) pair per job).
The outcome never depends on wall-clock timing: simulated time pauses while planning, and
every run is seeded (the same with any number of workers).

Writes ``OUT/<course>/results.json`` (the ``risk-mppi evaluate`` schema), the figures, and
``OUT/campaign.json`` / ``OUT/campaign.md`` with the table and the issue's targets checked.

Usage::

    python benchmarks/campaign.py [--laps 20] [--seed 0] [--workers 2] [--out benchmarks/results/campaign]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from torch_mppi import tune_allocator

ROOT = Path(__file__).resolve().parents[1]

COURSES = ("paper_sim", "rect_loop", "city_block")
PLANNERS = ("risk", "no-risk", "vmax-linear", "inflate")


def _markdown(rows: list[dict], laps: int, seed: int) -> str:
    lines = [
        "| course | planner | laps completed | collisions | mean lap time [s] | mean speed [m/s] "
        "| max speed [m/s] | speed in C [m/s] | min clearance [m] | planner latency median / p95 [ms] "
        "| infeasible plans |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    f = lambda x, fmt: "-" if x is None else format(x, fmt)
    for r in rows:
        lat = r["planner_latency_ms"]
        c = (r.get("region_mean_speed") or {}).get("C")
        lines.append(
            f"| {r['course']} | {r['planner']} | {r['laps_completed']}/{r['laps_flown']} "
            f"| {r['collisions']} | "
            f"{f(r['mean_lap_time_s'], '.2f')} | {r['mean_speed']:.2f} | {r['max_speed']:.2f} | "
            f"{f(c, '.2f')} | {f(r['min_clearance_m'], '.3f')} | "
            f"{f(lat['median'], '.0f')} / {f(lat['p95'], '.0f')} | {r['infeasible_plans']} |"
        )
    return "\n".join(lines) + f"\n\n{laps} laps per planner and course, noise seed {seed} (paired).\n"


def main(argv=None) -> int:
    tune_allocator()  # the CLI's process setting: time what its users get (TORCH_MPPI_KEEP_HEAP=0: off)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--laps", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--courses", default=",".join(COURSES))
    ap.add_argument("--planners", default=",".join(PLANNERS))
    ap.add_argument(
        "--planner-config", default="fast", choices=("fast", "default", "paper"), help="planner preset (as the CLI)"
    )
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/campaign"))
    ap.add_argument("--report-only", action="store_true", help="re-render campaign.md from OUT/campaign.json")
    args = ap.parse_args(argv)
    if args.report_only:
        import json

        summary = json.loads((Path(args.out) / "campaign.json").read_text())
        md = _markdown(summary["rows"], summary["laps"], summary["seed"])
        from risk_models.files import write_text_atomic

        write_text_atomic(Path(args.out) / "campaign.md", md)
        print(md)
        return 0
    from tqdm import tqdm

    from risk_models.files import write_json_atomic, write_text_atomic
    from sim.courses import load
    from sim.experiments.evaluate import evaluate
    from sim.loop.planners import planner_preset

    courses, planners = args.courses.split(","), args.planners.split(",")
    out = Path(args.out)
    reports, rows = {}, []
    t0 = time.time()
    bar = tqdm(total=len(courses) * len(planners), desc="campaign", unit="run")
    for c in courses:
        reports[c] = evaluate(
            load(c),
            args.laps,
            planners,
            seed=args.seed,
            out=out / c,
            workers=args.workers,
            config=planner_preset(args.planner_config),
            on_run=lambda name, r: bar.update(1),
        )
        for p in planners:
            row = reports[c]["planners"][p]
            rows.append({"course": c, "planner": p, **{k: v for k, v in row.items() if k != "laps"}})
    bar.close()
    targets = {}
    for c in courses:
        P = reports[c]["planners"]
        t = {}
        if "risk" in P and "no-risk" in P:
            t["risk_zero_collisions"] = P["risk"]["collisions"] == 0
            t["no_risk_collides_at_least_3"] = P["no-risk"]["collisions"] >= 3
            if P["risk"]["mean_lap_time_s"] and P["no-risk"]["mean_lap_time_s"]:
                t["risk_lap_time_ratio"] = P["risk"]["mean_lap_time_s"] / P["no-risk"]["mean_lap_time_s"]
                t["risk_within_20pct"] = t["risk_lap_time_ratio"] <= 1.2
        if "risk" in P and "inflate" in P and P["risk"]["mean_lap_time_s"] and P["inflate"]["mean_lap_time_s"]:
            t["risk_faster_than_inflate"] = P["risk"]["mean_lap_time_s"] < P["inflate"]["mean_lap_time_s"]
        targets[c] = t
    summary = {
        "benchmark": "campaign",
        "laps": args.laps,
        "seed": args.seed,
        "wall_time_s": time.time() - t0,
        "rows": rows,
        "targets": targets,
        "command": f"python benchmarks/campaign.py --laps {args.laps} --seed {args.seed}",
    }
    write_json_atomic(out / "campaign.json", summary)
    md = _markdown(rows, args.laps, args.seed)
    write_text_atomic(out / "campaign.md", md)
    print(md)
    for c, t in targets.items():
        print(c, t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
