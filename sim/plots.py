"""Alias of the former ``sim.plots``: the public names of :mod:`sim.experiments.plots`."""

from .experiments import plots as _plots
from .experiments.plots import *  # noqa: F403 (the alias: every public name of sim.experiments.plots)

__all__ = list(_plots.__all__)
