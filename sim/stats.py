"""Deprecated alias of the former ``sim.stats`` (removed in 0.5): the public names of
:mod:`sim.loop.stats`, the same objects. Importing it raises a :class:`DeprecationWarning`."""

import warnings

from .loop import stats as _stats
from .loop.stats import *  # noqa: F403 (the alias: every public name of sim.loop.stats)

__all__ = list(_stats.__all__)

warnings.warn(
    "sim.stats is deprecated and will be removed in 0.5; import from sim.loop.stats",
    DeprecationWarning,
    stacklevel=2,
)
