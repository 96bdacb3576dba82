"""Keep freed heap memory in the process (glibc only): the planner's hot path allocates and frees
the same few-hundred-kB..MB tensors every MPPI iteration.  With glibc's defaults such blocks are
mmapped or trimmed back to the OS when freed, so every iteration page-faults its tensors in again
(measured: about half the CPU time of one batch + cost evaluation at N = 1000, one thread).

:func:`keep_heap` raises the mmap threshold to 32 MiB and the trim threshold to 256 MiB with
``mallopt`` once per process (no numeric effect; the process keeps up to 256 MiB of freed heap).
It is a no-op off glibc and when the environment sets ``TORCH_MPPI_KEEP_HEAP=0``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

__all__ = ["keep_heap"]

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_done: bool | None = None  # the outcome, once applied


def keep_heap() -> bool:
    """Apply the setting once (module doc); returns whether it is in effect."""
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
