"""An explicit, process-wide allocator setting for planning-heavy programs (glibc only).

The planner's hot path allocates and frees the same few-hundred-kB..MB tensors every MPPI
iteration. With glibc's defaults such blocks are mmapped, or trimmed back to the OS when freed,
so every iteration may page-fault its tensors in again. :func:`tune_allocator` raises the mmap
threshold to 32 MiB and the trim threshold to 256 MiB with ``mallopt`` (no numeric effect; the
process then keeps up to 256 MiB of freed heap).

It changes the whole host process, so the library never calls it on its own: a program opts in.
The ``risk-mppi`` CLI and the benchmarks do (``TORCH_MPPI_KEEP_HEAP=0`` in the environment
turns it off there); an application that embeds the planner decides for itself.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

__all__ = ["tune_allocator"]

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
