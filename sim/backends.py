"""Alias of the former ``sim.backends``: the public names of :mod:`sim.experiments.backends`.

``python -m sim.backends [ADDRESS]`` still prints a backend's resources.
"""

from .experiments import backends as _backends
from .experiments.backends import *  # noqa: F403 (the alias: every public name of sim.experiments.backends)

__all__ = list(_backends.__all__)

if __name__ == "__main__":  # pragma: no cover - `python -m sim.backends [ADDRESS]`: print the resources
    import runpy

    runpy.run_module("sim.experiments.backends", run_name="__main__")
