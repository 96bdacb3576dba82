"""``risk-mppi plot``: redraw the figures of an evaluation folder from its saved series
(:func:`sim.experiments.plots.replot`)."""

from __future__ import annotations

from pathlib import Path

__all__ = ["add_arguments", "run"]


def add_arguments(p) -> None:
    p.add_argument("--results", required=True, help="output folder of `risk-mppi evaluate`")
    p.add_argument(
        "--course",
        default=None,
        help="course name or path (default: the folder's course.toml); it must be the course flown "
        "(its content hash is in results.json)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="draw over --course (or the folder's course) even if it is not the one flown",
    )


def run(args) -> int:
    from sim.experiments.plots import replot

    d = Path(args.results)
    if not (d / "results.json").is_file():
        raise ValueError(f"{d}: no results.json (an output folder of `risk-mppi evaluate`)")
    for p in replot(d, args.course, force=args.force):
        print(f"wrote {p}")
    return 0
