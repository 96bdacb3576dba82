"""Deprecated alias of the former ``sim.plots`` (removed in 0.5): the public names of
:mod:`sim.experiments.plots`, the same objects. Importing it raises a :class:`DeprecationWarning`."""

import warnings

from .experiments import plots as _plots
from .experiments.plots import *  # noqa: F403 (the alias: every public name of sim.experiments.plots)

__all__ = list(_plots.__all__)

warnings.warn(
    "sim.plots is deprecated and will be removed in 0.5; import from sim.experiments.plots",
    DeprecationWarning,
    stacklevel=2,
)
