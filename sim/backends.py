"""Alias of the former ``sim.backends``: the public names of :mod:`sim.experiments.backends`.

``python -m sim.backends [ADDRESS]`` still prints a backend's resources.
"""

from .experiments.backends import (
    CONNECT_TIMEOUT_S,
    INSTALL_RAY,
    RAY_HELP,
    Backend,
    LocalBackend,
    RayBackend,
    add_ray_argument,
    exit_with_parent,
    fan_out,
    make_backend,
    open_ray,
    single_threaded_env,
)

__all__ = [
    "Backend",
    "LocalBackend",
    "RayBackend",
    "make_backend",
    "INSTALL_RAY",
    "CONNECT_TIMEOUT_S",
    "single_threaded_env",
    "exit_with_parent",
    "add_ray_argument",
    "open_ray",
    "RAY_HELP",
    "fan_out",
]

if __name__ == "__main__":  # pragma: no cover - `python -m sim.backends [ADDRESS]`: print the resources
    import runpy

    runpy.run_module("sim.experiments.backends", run_name="__main__")
