"""Alias of the former ``sim.plots``: the public names of :mod:`sim.experiments.plots`."""

from .experiments.plots import (
    COLORS,
    SavedRun,
    load_runs,
    plot_all,
    plot_coverage,
    plot_suite,
    plot_suite_paths,
    plot_suite_rates,
    plot_trajectories,
    plot_vs_progress,
    replot,
)

__all__ = [
    "COLORS",
    "plot_all",
    "plot_trajectories",
    "plot_vs_progress",
    "plot_coverage",
    "SavedRun",
    "load_runs",
    "replot",
    "plot_suite",
    "plot_suite_paths",
    "plot_suite_rates",
]
