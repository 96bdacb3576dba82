"""Deprecated path (removed in 0.5): the loop's modules moved to :mod:`sim.loop`, the layer that
``train`` may import. Importing this one warns and gives :mod:`sim.loop.collisions` itself, so that
patching either path patches the same object."""

import importlib
import sys
import warnings

warnings.warn(
    "sim.experiments.collisions is deprecated and will be removed in 0.5; import sim.loop.collisions",
    DeprecationWarning,
    stacklevel=2,
)
sys.modules[__name__] = importlib.import_module("sim.loop.collisions")
