"""``risk-mppi plot``: redraw the figures of an evaluation folder from its saved series
(:func:`sim.experiments.plots.replot`)."""

from __future__ import annotations

from pathlib import Path

__all__ = ["add_arguments", "run"]


def add_arguments(p) -> None:
    p.add_argument("--results", required=True, help="output folder of `risk-mppi evaluate`")
    p.add_argument("--course", default=None, help="course name or path (default: the one in results.json)")


def run(args) -> int:
    from sim.experiments.plots import replot

    d = Path(args.results)
    if not (d / "results.json").is_file():
        raise ValueError(f"{d}: no results.json (an output folder of `risk-mppi evaluate`)")
    for p in replot(d, args.course):
        print(f"wrote {p}")
    return 0
