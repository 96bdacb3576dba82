"""Alias of the former ``sim.stats``: the public names of :mod:`sim.experiments.stats`."""

from .experiments import stats as _stats
from .experiments.stats import *  # noqa: F403 (the alias: every public name of sim.experiments.stats)

__all__ = list(_stats.__all__)
