"""``risk-mppi render`` (also ``python -m sim.experiments.render``): a flown lap of an evaluation
folder as a video (:func:`sim.experiments.render.load_flight`, :func:`~sim.experiments.render.render_video`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["add_arguments", "run", "main"]


def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The ``risk-mppi render`` arguments."""
    from sim.experiments.render import CAMERAS

    p.add_argument("--results", required=True, help="output folder of `risk-mppi evaluate` / `risk-mppi demo`")
    p.add_argument("--planner", default="risk", help="which planner's flight (default: risk)")
    p.add_argument("--lap", type=int, default=None, help="lap index as in results.json (default: the last lap)")
    p.add_argument("--out", default=None, help="video file, .mp4 or .gif (default: DIR/flight_<planner>.mp4)")
    p.add_argument("--camera", choices=CAMERAS, default="follow", help="follow (default), top or free")
    p.add_argument(
        "--fps", type=float, default=None, help="frames per second of run time (default 30 for .mp4, 25 for .gif)"
    )
    p.add_argument("--width", type=int, default=640, help="frame width [px] (default 640)")
    p.add_argument("--height", type=int, default=480, help="frame height [px] (default 480)")
    p.add_argument(
        "--force",
        action="store_true",
        help="draw the folder's course even if it is not the one flown (its hash differs from results.json's)",
    )
    return p


def run(args: argparse.Namespace) -> int:
    """``risk-mppi render``: one line on success; a missing OpenGL is one line on stderr, exit 1."""
    from sim.experiments.render import VIDEO_SUFFIXES, NoOpenGLError, load_flight, render_video

    out = Path(args.out) if args.out else Path(args.results) / f"flight_{args.planner}.mp4"
    if out.suffix.lower() not in VIDEO_SUFFIXES:  # the suffix picks the format: checked before anything is read
        raise ValueError(f"--out must end in {' or '.join(VIDEO_SUFFIXES)} (the format), got {str(out)!r}")
    flight = load_flight(args.results, args.planner, args.lap, force=args.force)
    try:
        info = render_video(flight, out, fps=args.fps, camera=args.camera, width=args.width, height=args.height)
    except NoOpenGLError as e:
        print(f"risk-mppi render: error: {e}", file=sys.stderr)
        return 1
    print(
        f"wrote {info['path']}: {args.planner}, lap {flight.lap}, {info['frames']} frames "
        f"({info['seconds']:.1f} s at {info['fps']:g} fps, {info['width']} x {info['height']}, "
        f"{len(flight.collision_t)} collision(s))"
    )
    return 0


def main(argv=None) -> int:  # pragma: no cover - python -m sim.experiments.render
    """``python -m sim.experiments.render`` entry point (the options of ``risk-mppi render``)."""
    return run(add_arguments(argparse.ArgumentParser(prog="risk-mppi render")).parse_args(argv))
