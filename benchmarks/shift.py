"""In-flight coverage of the shipped bound under distribution shift, static vs adaptive
calibration (issue #14; JSON output, never a timed test).

For every disturbance in ``--disturbances`` (default: ``none`` and every table of
``sim/params/disturbances.toml``) and every calibration in ``--calibrations`` (default
``static,adaptive``), flies the ``risk`` planner (:func:`sim.loop.planners.make_planner`, shipped
checkpoint, ``PlannerConfig()``; ``--n-iter`` lowers its MPPI iterations for a quick run) on each
course of ``--courses`` (default ``paper_sim``) for ``--laps`` laps in the paused closed loop
(``ClosedLoopConfig(disturbance=..., calibration=...)``), the same ``--seed`` in every cell (paired
odometry noise, turbulence and planner seeds).

``--courses dev:N`` flies the first ``N`` courses per family of the ``dev`` suite; ``pooled`` sums,
per (disturbance, calibration), the plans of laps 2 onward whose flown window stayed inside the
bound they were planned with (the window score the bound is calibrated on) and the collisions.

Per cell: laps flown / completed / clean, collisions, stalls (plans that fell back), mean lap time
of the completed laps, ``coverage_in_flight`` (the share of executed plan segments whose flown
Hausdorff distance stays within the bound the plan was made with), per lap too, the mean bound
``d_hat`` and flown ``d_flown`` over the segments, and for ``adaptive`` the final offset and its
trajectory per lap (``adaptive_offset_m``). Plus, per (course, disturbance), the lap-time cost of
adaptive over static. Writes ``--out`` (default ``benchmarks/results/shift.json``).

Usage::

    nice python benchmarks/shift.py [--courses paper_sim,rect_loop] [--laps 2] [--n-iter N]
        [--disturbances none,wind-light,...] [--calibrations static,adaptive] [--gamma G] [--alpha 0.05]
        [--variant aci|pid|ratio] [--planner-config default|fast|...]
        [--seed 0] [--out benchmarks/results/shift.json]
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from risk_models.adaptive import VARIANTS
from risk_models.files import write_json_atomic
from sim.courses import load
from sim.courses.generate import generate_course, suite_courses
from sim.disturbances import DISTURBANCES
from sim.loop.closed_loop import CALIBRATIONS, ClosedLoopConfig, run_closed_loop
from sim.loop.planners import make_planner, planner_preset
from sim.vehicle import load_vehicle
from torch_mppi import tune_allocator

ROOT = Path(__file__).resolve().parents[1]


def _mean(xs) -> float | None:
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else None


def _inside(segments: list) -> list[int]:
    """``[plans whose window stayed inside its bound, plans]`` (a plan cut by a lap counted once)."""
    from sim.loop.laps import covered_windows

    c = covered_windows(segments, "d_window_directed", True)
    return [int(sum(c)), len(c)]


def _courses(spec: str) -> list:
    """Course names or paths, or ``dev:N`` / ``test:N``: the first N courses per family of a suite."""
    out = []
    for item in (c.strip() for c in spec.split(",") if c.strip()):
        if ":" in item and item.split(":")[0] in ("dev", "test"):
            split, n = item.split(":")
            out += [generate_course(*c) for c in suite_courses(split, int(n))]
        else:
            out.append(load(item))
    return out


def cell(result, wall_s: float) -> dict:
    """One (course, disturbance, calibration) run's row."""
    s = result.summary()
    segs = [g for g in result.segments if g["d_hat"] is not None]
    calib = result.calibration
    return {
        "laps_flown": s["laps_flown"],
        "laps_completed": s["laps_completed"],
        "laps_clean": s["clean"],
        "collisions": s["collisions"],
        "stalls": s["stalls"],
        "plans": s["plans"],
        "mean_lap_time_s": s["mean_lap_time_s"],
        "lap_times_s": [l.lap_time_s for l in result.laps],
        "min_clearance_m": s["min_clearance_m"],
        "max_penetration_m": s["max_penetration_m"],
        "segments": len(segs),
        "coverage_in_flight": s["coverage_in_flight"],
        "coverage_by_lap": [l.coverage_in_flight for l in result.laps],
        # laps 2 onward (the adaptive offset has had a lap to learn): plans inside / plans
        "inside_from_lap_2": _inside([g for l in result.laps[1:] for g in l.segments]),
        "mean_d_hat_m": _mean(g["d_hat"] for g in segs),
        "mean_d_flown_m": _mean(g["d_flown"] for g in segs),
        "final_offset_m": None if calib is None else calib["offset_m"],
        "gamma_m": None if calib is None else calib["gamma_m"],
        "adaptive_offset_m": [l.adaptive_offset_m for l in result.laps] if calib is not None else None,
        "planner_latency_ms": s["planner_latency_ms"],
        "wall_s": wall_s,
    }


def main(argv=None) -> int:
    tune_allocator()  # the CLI's process setting: time what its users get (TORCH_MPPI_KEEP_HEAP=0: off)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--courses", default="paper_sim", help="comma-separated course names or paths, or dev:N (N per family)"
    )
    ap.add_argument("--planner-config", default="default", help="planner preset (fast, default, paper, ...)")
    ap.add_argument("--laps", type=int, default=2)
    ap.add_argument("--n-iter", type=int, default=None, help="MPPI iterations (default: PlannerConfig()'s)")
    ap.add_argument("--disturbances", default=",".join(("none",) + DISTURBANCES))
    ap.add_argument("--calibrations", default=",".join(CALIBRATIONS))
    ap.add_argument("--alpha", type=float, default=0.05, help="adaptive: target miss rate")
    ap.add_argument(
        "--gamma", type=float, default=None, help="adaptive: step size [m] (default: AdaptiveConformal's rule)"
    )
    ap.add_argument("--variant", choices=list(VARIANTS), default="aci", help="adaptive: AdaptiveConformal variant")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lap-timeout", type=float, default=60.0)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "shift.json"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    base = planner_preset(args.planner_config).for_vehicle(load_vehicle())
    config = base if args.n_iter is None else replace(base, n_iter=args.n_iter)
    disturbances = [d.strip() for d in args.disturbances.split(",") if d.strip()]
    calibrations = [c.strip() for c in args.calibrations.split(",") if c.strip()]
    doc = {
        "command": " ".join(["benchmarks/shift.py", *(argv if argv is not None else sys.argv[1:])]),
        "machine": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "cpu": platform.processor(),
            "threads": torch.get_num_threads(),
        },
        "planner": "risk",
        "n_iter": config.n_iter,
        "laps": args.laps,
        "seed": args.seed,
        "alpha": args.alpha,
        "gamma_m": args.gamma,
        "variant": args.variant,
        "results": {},
        "lap_time_cost": {},
    }
    pooled: dict = {}
    for course in _courses(args.courses):
        planner = make_planner("risk", course, config)
        rows = doc["results"][course.name] = {}
        for dist in disturbances:
            rows[dist] = {}
            for calib in calibrations:
                loop = ClosedLoopConfig(
                    laps=args.laps,
                    lap_timeout=args.lap_timeout,
                    disturbance=None if dist == "none" else dist,
                    calibration=calib,
                    calibration_alpha=args.alpha,
                    calibration_gamma=args.gamma,
                    calibration_variant=args.variant,
                )
                t0 = time.perf_counter()
                result = run_closed_loop(course, planner, loop, seed=args.seed)
                rows[dist][calib] = row = cell(result, time.perf_counter() - t0)
                p = pooled.setdefault(dist, {}).setdefault(calib, {"inside": 0, "plans": 0, "collisions": 0})
                p["inside"] += row["inside_from_lap_2"][0]
                p["plans"] += row["inside_from_lap_2"][1]
                p["collisions"] += row["collisions"]
                p["coverage_from_lap_2"] = p["inside"] / p["plans"] if p["plans"] else None
                doc["pooled"] = pooled
                cov = "-" if row["coverage_in_flight"] is None else f"{row['coverage_in_flight']:.3f}"
                print(
                    f"{course.name:10s} {dist:15s} {calib:8s} coverage {cov} "
                    f"collisions {row['collisions']} stalls {row['stalls']} laps {row['laps_completed']}/"
                    f"{row['laps_flown']} lap {row['mean_lap_time_s']} s offset {row['final_offset_m']} "
                    f"({row['wall_s']:.0f} s)",
                    file=sys.stderr,
                    flush=True,
                )
                write_json_atomic(args.out, doc)  # partial results survive an interruption
            s, a = rows[dist].get("static"), rows[dist].get("adaptive")
            if s and a and s["mean_lap_time_s"] and a["mean_lap_time_s"]:
                doc["lap_time_cost"].setdefault(course.name, {})[dist] = {
                    "static_s": s["mean_lap_time_s"],
                    "adaptive_s": a["mean_lap_time_s"],
                    "relative": a["mean_lap_time_s"] / s["mean_lap_time_s"] - 1.0,
                }
            write_json_atomic(args.out, doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
