"""Collisions and lap time against the replan period in the real-time closed loop (issue #10 §4;
JSON output, never a timed test).

Runs the dev suite with the suite machinery (:func:`sim.experiments.suite.run_suite`: the first
``--per-family`` dev seeds of every family from :func:`sim.courses.generate.suite_courses`,
paired noise seeds per course, ``--planners`` default ``risk,no-risk``) once per replan period in
``--periods`` (default ``1.0,0.5,0.2,0.1`` s), in the real-time loop
(``ClosedLoopConfig(realtime=True, latency_s=--latency-ms / 1000)``: a fixed, simulated planner
latency, so the runs are reproducible; ``--latency-ms measured`` uses each plan's wall time
instead, which is *not* reproducible). ``--replan-from commanded|measured``; ``--planner-config``
the preset (default ``fast``, the closed loop's default); ``--n-iter`` lowers its MPPI iterations
for a quick run.

Writes each period's suite into ``--work/period_<p>/`` (``suite.json``, per-course folders; a
restart with the same arguments skips finished courses) and one JSON ``--out``: per (period,
planner), over all courses, laps flown / completed / clean, collisions (with the suite's exact
Poisson interval per lap), stalls, mean lap time of the completed and of the clean laps, the
deepest penetration, the in-flight coverage of the bound (pooled over executed plan segments)
and the measured planner latency; plus per course.

Usage::

    nice python benchmarks/replan_period.py [--per-family 1] [--laps 1] [--periods 1.0,0.5,0.2,0.1]
        [--planners risk,no-risk] [--latency-ms 50] [--replan-from commanded] [--seed 0]
        [--lap-timeout 60] [--planner-config fast] [--n-iter N] [--workers 1] [--work benchmarks/results/replan_period]
        [--out benchmarks/results/replan_period.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from risk_models.files import write_json_atomic
from sim.experiments.suite import run_suite
from sim.loop.closed_loop import ClosedLoopConfig
from sim.loop.laps import coverage
from sim.loop.planners import planner_preset
from torch_mppi import tune_allocator

ROOT = Path(__file__).resolve().parents[1]


def _total(agg: dict, rows: list[dict]) -> dict:
    """One planner's totals over the period's courses.

    ``agg`` is the planner's block of the suite aggregate (:func:`sim.loop.stats.aggregate`, as
    ``run_suite`` wrote it): laps flown / completed / clean, collisions, stalls, mean lap time of
    the completed and of the clean laps, the deepest penetration. ``rows`` are the planner's
    per-course ``results.json`` summaries, for what the aggregate does not hold: plans and late
    plans (summed), the in-flight coverage pooled over every executed plan (the window label,
    :func:`sim.loop.laps.coverage`; v0.3's per-segment symmetric one as
    ``coverage_window_symmetric``; the aggregate has the means over courses), the segment count
    and the median over courses of the median planner latency.
    """
    laps = [l for r in rows for l in r["laps"]]
    # plan indices count within one run: a course's plans are told apart by the course
    segs = [{**s, "plan": (i, s["plan"])} for i, r in enumerate(rows) for l in r["laps"] for s in l["segments"]]
    segs = [s for s in segs if s["d_hat"] is not None]
    med = [r["planner_latency_ms"]["median"] for r in rows if r["planner_latency_ms"]["median"] is not None]
    lap_time = agg["lap_time_s"]
    return {
        "courses": agg["courses"],
        "laps_flown": agg["laps_flown"],
        "laps_completed": agg["laps_completed"],
        "laps_clean": agg["clean_laps"],
        "collisions": agg["collisions"],
        "collisions_per_lap": agg["collisions_per_lap"]["estimate"],
        "stalls": agg["stalls"],
        "late_plans": sum(r["late_plans"] for r in rows),
        "plans": sum(r["plans"] for r in rows),
        "mean_lap_time_s": lap_time["completed"]["mean"],
        "clean_mean_lap_time_s": lap_time["clean"]["mean"],
        "max_penetration_m": agg["penetration_depth_m"]["max"] or 0.0,
        "coverage_in_flight": coverage(segs),
        "coverage_window_symmetric": coverage(segs, "d_flown", once_per_plan=False),
        "segments": sum(len(l["segments"]) for l in laps),
        "planner_latency_ms_median_of_courses": float(np.median(med)) if med else None,
    }


_COURSE_KEYS = (
    "laps_completed",
    "collisions",
    "stalls",
    "mean_lap_time_s",
    "clean_mean_lap_time_s",
    "max_penetration_m",
    "coverage_in_flight",
    "min_clearance_m",
    "plans",
    "late_plans",
)


def main(argv=None) -> int:
    tune_allocator()  # the CLI's process setting: time what its users get (TORCH_MPPI_KEEP_HEAP=0: off)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--per-family", type=int, default=1, help="dev courses per family")
    ap.add_argument("--families", default="forest,corridor,gates,city")
    ap.add_argument("--laps", type=int, default=1)
    ap.add_argument("--periods", default="1.0,0.5,0.2,0.1")
    ap.add_argument("--planners", default="risk,no-risk")
    ap.add_argument("--latency-ms", default="50", help="fixed simulated latency [ms], or 'measured'")
    ap.add_argument("--replan-from", default="commanded", choices=("commanded", "measured"))
    ap.add_argument("--lap-timeout", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--planner-config", default="fast", choices=("fast", "default", "paper"))
    ap.add_argument(
        "--n-iter", type=int, default=None, help="MPPI iterations (default: the preset's); fewer for a quick run"
    )
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--work", default=str(ROOT / "benchmarks" / "results" / "replan_period"))
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "replan_period.json"))
    a = ap.parse_args(argv)
    periods = [float(p) for p in a.periods.split(",")]
    planners = a.planners.split(",")
    config = planner_preset(a.planner_config)
    if a.n_iter is not None:
        config = replace(config, n_iter=a.n_iter)
    latency_s = None if a.latency_ms == "measured" else float(a.latency_ms) / 1000.0
    report = {
        "command": " ".join(["python", "benchmarks/replan_period.py", *(sys.argv[1:] if argv is None else argv)]),
        "suite": "dev",
        "per_family": a.per_family,
        "families": a.families.split(","),
        "laps": a.laps,
        "seed": a.seed,
        "latency_s": latency_s,
        "reproducible": latency_s is not None,
        "replan_from": a.replan_from,
        "lap_timeout": a.lap_timeout,
        "planner_config": a.planner_config + ("" if a.n_iter is None else f", n_iter={a.n_iter}"),
        "periods": {},
    }
    t_start = time.time()
    for period in periods:
        loop = ClosedLoopConfig(
            lap_timeout=a.lap_timeout, realtime=True, latency_s=latency_s, replan_from=a.replan_from
        )
        t0 = time.time()
        doc = run_suite(
            "dev",
            a.per_family,
            Path(a.work) / f"period_{period:g}",
            planners=planners,
            laps=a.laps,
            seed=a.seed,
            workers=a.workers,
            families=a.families.split(","),
            replan_period=period,
            loop=loop,
            config=config,
            figures=False,
        )
        entry = report["periods"][f"{period:g}"] = {"wall_s": time.time() - t0}
        for name in planners:
            # the per-course results.json (suite.json drops the per-lap plan segments)
            work = Path(a.work) / f"period_{period:g}"
            rows = {
                c["dir"]: json.loads((work / c["dir"] / "results.json").read_text())["planners"][name]
                for c in doc["courses"]
            }
            agg = doc["aggregate"]["planners"][name]
            entry[name] = {
                "total": {**_total(agg, list(rows.values())), "collisions_per_lap_interval": agg["collisions_per_lap"]},
                "per_course": {k: {f: r.get(f) for f in _COURSE_KEYS} for k, r in rows.items()},
            }
            t = entry[name]["total"]
            print(
                f"period {period:g} s {name:8s} laps {t['laps_completed']}/{t['laps_flown']} clean {t['laps_clean']} "
                f"coll {t['collisions']} stalls {t['stalls']} lap {t['mean_lap_time_s']} "
                f"cov {t['coverage_in_flight']}",
                flush=True,
            )
        report["wall_s"] = time.time() - t_start
        write_json_atomic(a.out, report)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
