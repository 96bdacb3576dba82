"""``risk-mppi demo``: the main job, ``evaluate`` on paper_sim with the shipped checkpoint
(results in results/demo; :mod:`risk_mppi_cli.evaluate` has the options)."""

from __future__ import annotations

from . import evaluate

__all__ = ["add_arguments", "run"]


def add_arguments(p) -> None:
    evaluate.add_arguments(p, demo=True)


def run(args) -> int:
    return evaluate.run(args, demo=True)
