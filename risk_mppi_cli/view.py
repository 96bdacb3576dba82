"""``risk-mppi view``: the closed loop live in a browser (:func:`sim.experiments.view.run`, the
``view`` extra)."""

from __future__ import annotations

import argparse

from .options import arg_type

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``risk-mppi view``'s options."""
    from sim.experiments.view import LIGHTING, MAX_SAMPLES_SHOWN
    from sim.loop.planners import DEFAULT_PRESET, PLANNER_PRESETS, PLANNERS

    _port = arg_type(int, lambda v: 0 <= v <= 65535, "a port in [0, 65535]")
    _speed = arg_type(float, lambda v: 0.05 <= v <= 20.0, "a number in [0.05, 20]")
    _seed = arg_type(int, lambda v: 0 <= v <= 2**32 - 1, "an integer in [0, 2^32 - 1]")
    _shown = arg_type(int, lambda v: 1 <= v <= MAX_SAMPLES_SHOWN, f"an integer in [1, {MAX_SAMPLES_SHOWN}]")

    parser.add_argument("--course", required=True, help="a name from sim/courses/ or a path to a course TOML")
    parser.add_argument("--planner", choices=PLANNERS, default="risk", help="the first lap's planner (default risk)")
    parser.add_argument("--port", type=_port, default=8080, help="TCP port (default 8080; 0: any free port)")
    parser.add_argument(
        "--host", default="127.0.0.1", help="address to bind (default 127.0.0.1; anything else is reachable by others)"
    )
    parser.add_argument("--speed", type=_speed, default=1.0, help="playback speed, simulated s per wall s (0.05..20)")
    parser.add_argument("--seed", type=_seed, default=0, help="noise seed of the first lap (lap k: seed + k)")
    parser.add_argument(
        "--planner-config",
        choices=tuple(PLANNER_PRESETS),
        default=DEFAULT_PRESET,
        help=f"planner preset (default {DEFAULT_PRESET})",
    )
    parser.add_argument(
        "--replan-period", type=_speed, default=1.0, help="seconds of simulated time between plans (default 1)"
    )
    parser.add_argument(
        "--samples", type=_shown, default=96, help=f"sampled trajectories drawn per plan (1..{MAX_SAMPLES_SHOWN})"
    )
    parser.add_argument("--laps", type=_shown, default=None, help="stop after this many laps (default: until Ctrl-C)")
    parser.add_argument(
        "--lighting",
        choices=LIGHTING,
        default="full",
        help="full: an environment map and shadows (default); simple: much cheaper in a software-rendered browser",
    )
    return parser


def run(args) -> int:
    """Run a parsed ``view`` command (exit 0 on Ctrl-C; bad input raises ValueError)."""
    from sim.experiments.view import run as view

    return view(
        args.course,
        args.planner,
        host=args.host,
        port=args.port,
        speed=args.speed,
        seed=args.seed,
        planner_config=args.planner_config,
        replan_period=args.replan_period,
        samples=args.samples,
        laps=args.laps,
        lighting=args.lighting,
    )
