"""Deprecated alias of the former ``sim.suite`` (removed in 0.5): its public names, now in
:mod:`sim.experiments` (the same objects).

``run_suite`` and the suite helpers live in :mod:`sim.experiments.suite`, ``aggregate`` and
``BASELINE`` in :mod:`sim.loop.stats`, ``format_markdown`` in
:mod:`sim.experiments.report`, ``plot_suite`` in :mod:`sim.experiments.plots`. Patch those
modules, not this alias, to change what a suite calls. Importing it raises a
:class:`DeprecationWarning`.
"""

import warnings

from .experiments.plots import plot_suite
from .experiments.report import format_markdown
from .experiments.suite import (
    SUITE_SCHEMA,
    course_dir_name,
    course_noise_seed,
    run_suite,
    scaled_noise,
    unplannable_goal,
    write_vehicle_toml,
)
from .loop.stats import BASELINE, aggregate

warnings.warn(
    "sim.suite is deprecated and will be removed in 0.5; import from sim.experiments.suite (run_suite, "
    "SUITE_SCHEMA, course_dir_name, ...), sim.loop.stats (aggregate, BASELINE), "
    "sim.experiments.report (format_markdown) or sim.experiments.plots (plot_suite)",
    DeprecationWarning,
    stacklevel=2,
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
