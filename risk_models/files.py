"""Atomic file writes: the one implementation every package uses.

A write goes to a temporary file in the destination's folder, is flushed and ``fsync``-ed,
gets the mode a plain ``open()`` would have given it (``mkstemp`` makes 0600), and is renamed
over the destination with ``os.replace`` (atomic on POSIX). On any failure -- an exception, a
``KeyboardInterrupt`` -- the temporary file is removed and the destination is untouched, so an
interrupted run never leaves a half-written file looking current.

``risk_models`` is the lowest layer that writes files (checkpoints), so the helper lives here;
``sim``, ``train`` and ``benchmarks`` import it from this module.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import signal
import tempfile
import threading
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "FILE_MODE",
    "atomic_write",
    "write_bytes_atomic",
    "write_text_atomic",
    "write_json_atomic",
    "save_npz_atomic",
    "to_json",
    "replace_together",
    "staged_files",
]


def _default_mode() -> int:
    """The mode a plain open() would give a new file (0666 minus the umask)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


FILE_MODE = _default_mode()


def atomic_write(path, write: Callable[[str], None]) -> Path:
    """Call ``write(tmp_path)`` to fill a temporary file, then rename it to ``path``.

    The parent folder is created if needed. Returns ``path`` as a :class:`~pathlib.Path`. An
    ``OSError`` of the file system (a folder at ``path``, a name too long, no space) names
    ``path``, never the temporary file.
    """
    path = Path(os.fspath(path))
    tmp = None
    try:
        if path.is_dir():
            raise IsADirectoryError(errno.EISDIR, "is a folder (a file path is expected)", str(path))
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix="." + path.name[:64] + ".", suffix=".tmp", dir=path.parent)
        os.close(fd)
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    except BaseException as e:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
        if isinstance(e, OSError) and e.errno is not None and e.filename != str(path):
            raise type(e)(e.errno, e.strerror, str(path)) from None
        raise
    return path


#: the signals held back while a set of files is moved into place (:func:`replace_together`)
_DEFERRED = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))


def replace_together(moves: Sequence[tuple]) -> None:
    """``os.replace(src, dst)`` for every ``(src, dst)`` of ``moves``, in order: files written
    under temporary names put in place as one set. In the main thread a Ctrl-C (or a SIGTERM,
    SIGHUP) that arrives meanwhile is held back and delivered when the last file is in place,
    so it cannot split the set (a ``kill -9`` still can: order ``moves`` so that the file
    saying the set is complete comes last)."""
    got: list[int] = []
    old = {}
    if threading.current_thread() is threading.main_thread():
        for s in _DEFERRED:
            with contextlib.suppress(ValueError, OSError):  # (an embedded interpreter's restrictions)
                old[s] = signal.signal(s, lambda sig, _frame: got.append(sig))
    try:
        for src, dst in moves:
            os.replace(src, dst)
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
        for s in dict.fromkeys(got):
            signal.raise_signal(s)  # the handler of before: KeyboardInterrupt, exit, ...


@contextlib.contextmanager
def staged_files(paths: Sequence) -> Iterator[list[Path]]:
    """Temporary files next to each of ``paths`` (created empty), for the ``with`` block to
    fill; when it ends normally they are flushed to disk, given a plain file's mode and moved
    over ``paths`` together, in order (:func:`replace_together`). On any failure (an
    exception, a ``KeyboardInterrupt``) they are removed and ``paths`` are untouched."""
    paths = [Path(os.fspath(p)) for p in paths]
    tmps: list[Path] = []
    try:
        for p in paths:
            if p.is_dir():
                raise IsADirectoryError(errno.EISDIR, "is a folder (a file path is expected)", str(p))
            p.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix="." + p.name[:64] + ".", suffix=".tmp", dir=p.parent)
            os.close(fd)
            tmps.append(Path(tmp))
        yield list(tmps)
        for tmp in tmps:
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
            os.chmod(tmp, FILE_MODE)
        replace_together(list(zip(tmps, paths)))
    except OSError as e:  # named by the destination, never the temporary file (as atomic_write)
        dest = dict(zip(map(str, tmps), map(str, paths))).get(str(e.filename))
        if dest is not None and e.errno is not None:
            raise type(e)(e.errno, e.strerror, dest) from None
        raise
    finally:
        for tmp in tmps:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)


def write_bytes_atomic(path, data: bytes) -> Path:
    def write(tmp):
        with open(tmp, "wb") as f:
            f.write(data)

    return atomic_write(path, write)


def write_text_atomic(path, text: str) -> Path:
    return write_bytes_atomic(path, text.encode("utf-8"))


def to_json(x: Any) -> Any:
    """Plain JSON values: numpy scalars and arrays become numbers and lists, tuples lists, keys
    strings, and non-finite floats ``None`` (strict JSON has no NaN or Infinity)."""
    if isinstance(x, dict):
        return {str(k): to_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_json(v) for v in x]
    if isinstance(x, np.ndarray):
        return to_json(x.tolist())
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        x = x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def write_json_atomic(path, data: Any, indent: int | None = 2) -> Path:
    """``data`` as strict JSON (see :func:`to_json`), written atomically, with a final newline."""
    return write_text_atomic(path, json.dumps(to_json(data), indent=indent, allow_nan=False) + "\n")


def save_npz_atomic(path, arrays: dict, compressed: bool = True) -> Path:
    """``arrays`` (name -> array) as an ``.npz`` file, written atomically (never pickled:
    object arrays are refused)."""
    for k, v in arrays.items():
        if np.asarray(v).dtype == object:
            raise ValueError(f"array {k!r} has dtype object; .npz files here never hold pickles")

    def write(tmp):
        with open(tmp, "wb") as f:
            (np.savez_compressed if compressed else np.savez)(f, **arrays)

    return atomic_write(path, write)
