"""Deprecated alias of the former ``sim.backends`` (removed in 0.5): the public names of
:mod:`sim.loop.backends`, the same objects. Importing it raises a
:class:`DeprecationWarning`.

``python -m sim.backends [ADDRESS]`` still prints a backend's resources (use
``python -m sim.loop.backends [ADDRESS]``).
"""

import warnings

from .loop import backends as _backends
from .loop.backends import *  # noqa: F403 (the alias: every public name of sim.loop.backends)

__all__ = list(_backends.__all__)

warnings.warn(
    "sim.backends is deprecated and will be removed in 0.5; import from sim.loop.backends "
    "(python -m sim.loop.backends [ADDRESS] prints a backend's resources)",
    DeprecationWarning,
    # run as a script (`python -m sim.backends`), the warning is the script's own, so it shows
    stacklevel=1 if __name__ == "__main__" else 2,
)

if __name__ == "__main__":  # pragma: no cover - `python -m sim.backends [ADDRESS]`: print the resources
    import runpy

    runpy.run_module("sim.loop.backends", run_name="__main__")
