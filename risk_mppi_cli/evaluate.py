"""``risk-mppi evaluate`` (and what ``demo`` and ``benchmark`` share with it): closed-loop laps of
a course, several planners (:func:`sim.experiments.evaluate.evaluate`)."""

from __future__ import annotations

import argparse
import contextlib
import time
from pathlib import Path

from .options import (
    MAX_LAP_TIMEOUT_S,
    MAX_LAPS,
    MAX_LATENCY_MS,
    MAX_WORKERS,
    add_lockstep_arguments,
    add_ray_argument,
    float_in,
    laps,
    planner_list,
    planners,
    positive_float,
    seed,
    workers,
)

__all__ = [
    "add_arguments",
    "add_loop_arguments",
    "run",
    "loop_config",
    "checkpoints",
    "check_out",
    "DEMO_UPGRADE_FIELDS",
]

#: run-key fields (sim.experiments.outdir.run_key) that only a new version of the code changes: a
#: results/demo that differs in nothing else is replaced (other arguments are refused without --force)
DEMO_UPGRADE_FIELDS = ("planner_config", "vehicle", "course.sha256")


def add_loop_arguments(p: argparse.ArgumentParser) -> None:
    """Closed-loop options shared by evaluate, demo and benchmark (-> ClosedLoopConfig)."""
    from sim.loop.closed_loop import CALIBRATIONS, REPLAN_FROM
    from sim.loop.planners import DEFAULT_PRESET, PLANNER_PRESETS

    p.add_argument(
        "--planner-config",
        choices=tuple(PLANNER_PRESETS),
        default=DEFAULT_PRESET,
        help="planner preset: fast (the default: geodesic goal, route warm starts, recovery; 250 x 16 "
        "samples, lambda 0.01), default (PlannerConfig(): the same at the paper's 50 x 200 samples), "
        "paper (the paper's exact setting), fast-anytime (fast() through the anytime loop: 150 x 12 samples, "
        "adaptive spread; issue 22's candidate)",
    )
    p.add_argument(
        "--replan-period", type=positive_float, default=1.0, help="seconds of simulated time (<= the planner horizon)"
    )
    p.add_argument(
        "--lap-timeout",
        type=float_in(0.0, MAX_LAP_TIMEOUT_S, open_lo=True),
        default=60.0,
        help="a lap taking longer [s] of simulated time (whatever the latency) is not completed",
    )
    p.add_argument("--physical", action="store_true", help="real contacts instead of ghost obstacles")
    p.add_argument("--realtime", action="store_true", help="time does not pause while planning")
    p.add_argument(
        "--latency-ms",
        type=float_in(0.0, MAX_LATENCY_MS),
        default=None,
        help="(with --realtime) simulated planner latency, <= the planner horizon; default: each plan's measured "
        "wall time",
    )
    p.add_argument(
        "--replan-from",
        choices=REPLAN_FROM,
        default=REPLAN_FROM[0],
        help="replan from the commanded reference state (default) or the measured odometry",
    )
    p.add_argument(
        "--disturbance",
        default=None,
        metavar="NAME",
        help="disturb the simulated vehicle: a table of sim/params/disturbances.toml (wind-light, "
        "wind-moderate, payload, weak-motor, noisy-odometry); default: none",
    )
    p.add_argument(
        "--calibration",
        choices=CALIBRATIONS,
        default=CALIBRATIONS[0],
        help="the risk bound as shipped (default) or recalibrated online in flight (AdaptiveConformal)",
    )
    p.add_argument("--workers", type=workers, default=1, help=f"fly in parallel processes (<= {MAX_WORKERS})")
    add_ray_argument(p)
    add_lockstep_arguments(p)
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--checkpoint-mlp", default=None, help="risk checkpoint for 'risk' (default: shipped)")
    p.add_argument("--checkpoint-linear", default=None, help="checkpoint for 'vmax-linear'/'inflate'")
    p.add_argument("--checkpoint-rescaled", default=None, help="checkpoint for 'risk-rescaled' (default: shipped)")
    p.add_argument("--checkpoint-speed-tube", default=None, help="checkpoint for 'speed-tube' (default: shipped)")


def add_arguments(p: argparse.ArgumentParser, demo: bool = False) -> None:
    """The ``evaluate`` options (``demo``: those of ``risk-mppi demo``)."""
    p.add_argument("--course", default="paper_sim", help="a name from sim/courses/ or a path to a course TOML")
    p.add_argument("--laps", type=laps, default=5, help=f"laps per planner (<= {MAX_LAPS})")
    p.add_argument(
        "--planners",
        type=planner_list,
        default=["risk", "no-risk"],
        help="comma-separated: " + ", ".join(planners()),
    )
    p.add_argument("--seed", type=seed, default=0, help="noise seed, an integer >= 0")
    p.add_argument(
        "--out",
        default=None,
        help="output folder (default results/<course>, results/demo for demo); "
        "a restart with the same arguments resumes: finished planners are not flown again (and are kept when "
        "--planners lists others), an unfinished one goes on from its last finished lap",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="start afresh in --out even if its results.json was made with other arguments"
        + (" (a demo made by an older version of the code is replaced without it)" if demo else ""),
    )
    add_loop_arguments(p)
    if demo:
        p.set_defaults(workers=2)


def loop_config(args):
    """The :class:`ClosedLoopConfig` of the parsed loop options (evaluate, demo, benchmark)."""
    from sim.loop.closed_loop import ClosedLoopConfig

    if args.latency_ms is not None and not args.realtime:
        raise ValueError(f"--latency-ms needs --realtime, got --latency-ms {args.latency_ms:g} without it")
    return ClosedLoopConfig(
        physical=args.physical,
        lap_timeout=args.lap_timeout,
        realtime=args.realtime,
        latency_s=None if args.latency_ms is None else args.latency_ms / 1e3,
        replan_from=args.replan_from,
        disturbance=args.disturbance,
        calibration=args.calibration,
    )


def checkpoints(args) -> dict:
    """The ``checkpoints`` argument of the library (planner key -> path) from the ``--checkpoint-*`` flags."""
    given = (
        ("mlp", args.checkpoint_mlp),
        ("vmax_linear", args.checkpoint_linear),
        ("mlp_rescaled", getattr(args, "checkpoint_rescaled", None)),
        ("speed_tube", getattr(args, "checkpoint_speed_tube", None)),
    )
    return {k: v for k, v in given if v}


def check_out(args) -> None:
    """The one check of ``--out`` (a folder that can be written), before any course is loaded or
    planner built (:func:`sim.experiments.outdir.check_output_dir`)."""
    if getattr(args, "out", None):
        from sim.experiments.outdir import check_output_dir

        check_output_dir(args.out)


def run(args, demo: bool = False) -> int:
    """Run a parsed ``evaluate`` (``demo``: ``demo``) command: a table on stdout, results in ``--out``."""
    check_out(args)
    import torch
    from tqdm import tqdm

    from risk_models.files import new_folders_removed_on_failure
    from sim.courses import load
    from sim.experiments.evaluate import evaluate
    from sim.experiments.outdir import lock_output_dir
    from sim.experiments.report import format_table
    from sim.loop.backends import open_ray
    from sim.loop.closed_loop import check_timing
    from sim.loop.planners import planner_preset
    from sim.vehicle import load_vehicle

    torch.set_num_threads(1)  # small tensors: threads only add overhead
    loop = loop_config(args)
    config = planner_preset(args.planner_config)
    check_timing(  # before a folder is made or a bar drawn (the library checks it again)
        args.replan_period,
        loop.latency_s,
        1.0 / load_vehicle(loop.vehicle).control_rate,
        config.horizon,
        names={"replan_period": "--replan-period"},
    )
    course = load(args.course)
    out = Path(args.out) if args.out else Path("results") / ("demo" if demo else course.name)
    total = args.laps * len(args.planners)

    def on_lap(name, lap):
        bar.set_postfix_str(f"{name} lap {lap.lap + 1}: {lap.lap_time_s:.1f} s, {lap.collisions} coll.")
        bar.update(1)

    t0 = time.time()
    with contextlib.ExitStack() as held:
        held.enter_context(new_folders_removed_on_failure(out))  # the default folder too (main: an --out)
        held.enter_context(lock_output_dir(out))  # a second process on --out is refused at once
        backend = held.enter_context(open_ray(args.ray))  # a bad --ray fails here, before the bar is drawn
        bar = tqdm(total=total, desc=f"{course.name}", unit="lap", disable=args.no_progress)
        try:
            remote = args.workers > 1 or backend is not None  # on_lap is not called there
            report = evaluate(
                course,
                args.laps,
                args.planners,
                seed=args.seed,
                replan_period=args.replan_period,
                out=out,
                loop=loop,
                config=config,
                checkpoints=checkpoints(args),
                figures=not args.no_figures,
                workers=args.workers,
                on_lap=on_lap,
                backend=backend,
                overwrite=args.force,
                # the demo after an upgrade: what the code sets (not the user) may differ, it flies afresh
                afresh_if_only=DEMO_UPGRADE_FIELDS if demo else (),
                on_run=(lambda name, r: bar.update(len(r.laps))) if remote else None,
                lockstep=args.lockstep,
                batch=args.batch,
            )
        finally:
            bar.close()
    print(
        f"\n{course.name}: {args.laps} laps per planner, seed {args.seed}, replan every {args.replan_period:g} s "
        f"({time.time() - t0:.0f} s wall)\n"
    )
    print(format_table(report))
    print(f"\nwrote {out / 'results.json'}" + ("" if args.no_figures else f" and figures in {out}/"))
    return 0
