"""An explicit, process-wide allocator setting for planning-heavy programs (glibc only).

The planner's hot path reuses its own buffers across MPPI iterations (the samples, the grid
coordinates, the squared norms, the flatness inputs and excesses, the MLP's inputs:
:class:`torch_mppi.samples.Workspace`), so with glibc's defaults a plan's cost at N = 1000 takes
no page fault per evaluation. At larger batches the remaining per-iteration temporaries (grid
lookups, elementwise results, a few MB each at N = 10000) are still returned to the OS when freed
and faulted in again (``benchmarks/allocator.py``). :func:`tune_allocator` raises the mmap
threshold to 32 MiB and the trim threshold to 256 MiB with ``mallopt`` (no numeric effect; the
process then keeps up to 256 MiB of freed heap), which removes those too.

It changes the whole host process, so the library never calls it on its own: a program opts in.
The ``risk-mppi`` CLI and the benchmarks do (``TORCH_MPPI_KEEP_HEAP=0`` in the environment
turns it off there); an application that embeds the planner decides for itself.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

__all__ = ["tune_allocator", "tuned", "outcome", "forget_outcome"]

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_done: bool | None = None  # the outcome, once applied


def tune_allocator() -> bool:
    """Apply the setting (module doc) once per process; returns whether it is in effect (False
    off glibc, or when the environment sets ``TORCH_MPPI_KEEP_HEAP=0``)."""
    global _done
    if _done is not None:
        return _done
    ok = False
    if os.environ.get("TORCH_MPPI_KEEP_HEAP", "1") != "0":
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            mallopt = getattr(libc, "mallopt", None)
            gnu = getattr(libc, "gnu_get_libc_version", None)
            if mallopt is not None and gnu is not None:  # glibc
                ok = bool(mallopt(_M_MMAP_THRESHOLD, 32 << 20)) and bool(mallopt(_M_TRIM_THRESHOLD, 256 << 20))
        except OSError:
            ok = False
    _done = ok
    return ok


def outcome() -> bool | None:
    """What :func:`tune_allocator` decided in this process: True / False, or None before it ran."""
    return _done


def forget_outcome() -> None:
    """Forget the outcome, as in a new process (the next :func:`tune_allocator` decides again)."""
    global _done
    _done = None


def tuned() -> bool:
    """Whether :func:`tune_allocator` is in effect in this process (process pools and Ray
    workers started by ``sim.loop.backends`` take the same setting)."""
    return _done is True
