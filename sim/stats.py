"""Alias of the former ``sim.stats``: the public names of :mod:`sim.experiments.stats`."""

from .experiments.stats import (
    BASELINE,
    aggregate,
    bootstrap_rate,
    bootstrap_ratio,
    poisson_rate,
    proportion,
    rate_ratio,
    summary,
)

__all__ = [
    "poisson_rate",
    "proportion",
    "bootstrap_ratio",
    "bootstrap_rate",
    "rate_ratio",
    "summary",
    "aggregate",
    "BASELINE",
]
