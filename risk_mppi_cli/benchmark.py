"""``risk-mppi benchmark``: every planner on every course of a generated suite
(:func:`sim.experiments.suite.run_suite`)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from .evaluate import add_loop_arguments, check_out, checkpoints, loop_config
from .options import (
    MAX_LAPS,
    MAX_NOISE_SCALE,
    MAX_VEHICLE_RADIUS_M,
    family_list,
    float_in,
    laps,
    planner_list,
    planners,
    positive_int,
    seed,
)

__all__ = ["add_arguments", "run"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    from sim.courses.generate import SUITES

    p.add_argument("--suite", choices=tuple(SUITES), required=True, help="dev: for tuning; test: held out")
    p.add_argument("--courses-per-family", type=positive_int, default=1, help="the first K seeds of each family")
    p.add_argument("--families", type=family_list, default=None, help="comma-separated (default: all)")
    p.add_argument(
        "--difficulty",
        type=float,
        default=None,
        help="in [0, 1] (default: seed i of the split gets level i %% 3 of 0.25, 0.5, 0.75)",
    )
    p.add_argument(
        "--planners",
        type=planner_list,
        default=["risk", "no-risk"],
        help="comma-separated: " + ", ".join(planners()),
    )
    p.add_argument("--laps", type=laps, default=1, help=f"laps per planner and course (<= {MAX_LAPS})")
    p.add_argument("--seed", type=seed, default=0, help="noise seed, an integer >= 0")
    p.add_argument("--out", required=True, help="output folder (a restart with the same arguments resumes)")
    p.add_argument(
        "--vehicle-radius",
        type=float_in(0.0, MAX_VEHICLE_RADIUS_M, open_lo=True),
        default=None,
        help="collision radius [m] of the flown vehicle and the planner (default: the vehicle TOML's)",
    )
    p.add_argument(
        "--noise-scale",
        type=float_in(0.0, MAX_NOISE_SCALE),
        default=1.0,
        help="factor on the odometry noise's standard deviations (default 1; 0: no noise)",
    )
    add_loop_arguments(p)


def run(args) -> int:
    check_out(args)
    import torch

    from sim.experiments.outdir import lock_output_dir
    from sim.experiments.suite import run_suite
    from sim.loop.backends import open_ray
    from sim.loop.planners import planner_preset

    torch.set_num_threads(1)
    loop = loop_config(args)
    t0 = time.time()

    def on_course(family, seed, report, skipped):
        what = "already in --out, skipped" if skipped else f"{time.time() - t0:.0f} s"
        if not args.no_progress:
            print(f"  {family}-{seed}: {what}", file=sys.stderr)

    with lock_output_dir(args.out), open_ray(args.ray) as backend:
        doc = run_suite(
            args.suite,
            args.courses_per_family,
            args.out,
            planners=args.planners,
            laps=args.laps,
            seed=args.seed,
            workers=args.workers,
            families=args.families,
            difficulty=args.difficulty,
            vehicle_radius=args.vehicle_radius,
            noise_scale=args.noise_scale,
            replan_period=args.replan_period,
            loop=loop,
            config=planner_preset(args.planner_config),
            checkpoints=checkpoints(args),
            figures=not args.no_figures,
            on_course=on_course,
            backend=backend,
            lockstep=args.lockstep,
            batch=args.batch,
        )
    out = Path(args.out)
    if not doc["courses"] and doc.get("excluded"):  # nothing was flown: bad input, not an empty success
        e = doc["excluded"][0]
        raise ValueError(
            f"--vehicle-radius {doc['vehicle_radius_m']:g}: every course of the suite is excluded "
            f"({len(doc['excluded'])}, listed in {out / 'suite.json'}; {e['dir']}: {e['reason']}); try a smaller radius"
        )
    print((out / "suite.md").read_text())
    this_run = doc["this_run"]  # what this run did (suite.json's added_planners is the suite's history)
    if this_run["added"]:
        print(
            f"added planner(s) {', '.join(this_run['added'])} to courses already complete in {out} "
            f"(the planners they held were kept, not flown again; suite.json: added_planners)"
        )
    elif not this_run["flown"]:
        print(f"nothing to fly: all runs are in {out} (the report was rebuilt from its files)")
    print(
        f"wrote {out / 'suite.json'}, {out / 'suite.md'}"
        + ("" if args.no_figures else " and figures")
        + f" ({len(doc['courses'])} courses, {time.time() - t0:.0f} s wall)"
    )
    return 0
