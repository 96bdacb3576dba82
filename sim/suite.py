"""Alias of the former ``sim.suite``: its public names, now in :mod:`sim.experiments`.

``run_suite`` and the suite helpers live in :mod:`sim.experiments.suite`, ``aggregate`` in
:mod:`sim.experiments.stats`, ``format_markdown`` in :mod:`sim.experiments.report`,
``plot_suite`` in :mod:`sim.experiments.plots`. Patch those modules, not this alias, to change
what a suite calls.
"""

from .experiments.plots import plot_suite
from .experiments.report import format_markdown
from .experiments.stats import BASELINE, aggregate
from .experiments.suite import (
    SUITE_SCHEMA,
    course_dir_name,
    course_noise_seed,
    run_suite,
    scaled_noise,
    unplannable_goal,
    write_vehicle_toml,
)

__all__ = [
    "SUITE_SCHEMA",
    "BASELINE",
    "run_suite",
    "course_dir_name",
    "course_noise_seed",
    "aggregate",
    "format_markdown",
    "scaled_noise",
    "write_vehicle_toml",
    "unplannable_goal",
    "plot_suite",
]
