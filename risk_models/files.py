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
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "FILE_MODE",
    "make_parents",
    "new_folders_removed_on_failure",
    "atomic_write",
    "write_bytes_atomic",
    "write_text_atomic",
    "write_json_atomic",
    "save_npz_atomic",
    "to_json",
]


def _default_mode() -> int:
    """The mode a plain open() would give a new file (0666 minus the umask)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


FILE_MODE = _default_mode()


def _nearest_existing(path: Path) -> Path | None:
    """The first of ``path`` and its ancestors that exists (``None`` if none can be seen)."""
    for p in (path, *path.parents):
        if os.path.lexists(p):
            return p
    return None


def make_parents(path, folder: bool = False) -> Path:
    """Create the folders above ``path`` (with ``folder``, ``path`` itself too). A file where a
    folder must be is a :class:`NotADirectoryError` naming ``path`` and saying which ancestor is
    a file (``the parent good.mp4 is a file, not a folder``), not the system's bare ``File
    exists``. Returns ``path`` as a :class:`~pathlib.Path`."""
    path = Path(os.fspath(path))
    target = path if folder else path.parent
    found = _nearest_existing(target)
    if found is not None and not found.is_dir():
        what = "is a file, not a folder" if found == path else f"the parent {found} is a file, not a folder"
        raise NotADirectoryError(errno.ENOTDIR, what, str(path))
    target.mkdir(parents=True, exist_ok=True)
    return path


@contextlib.contextmanager
def new_folders_removed_on_failure(*paths) -> Iterator[Callable[[], None]]:
    """Remove again, when the ``with`` block fails (an exception, Ctrl-C) or calls the function
    it yields, the folders among ``paths`` and their ancestors that did not exist when it began
    and are still empty: a command refused after it made its output folder leaves nothing
    behind. A folder that existed before, or holds anything, is never touched (only
    ``os.rmdir``, which removes empty folders only). ``None`` entries are skipped."""
    new: list[Path] = []
    for p in paths:
        if p is None:
            continue
        p = Path(os.fspath(p)).absolute()
        for q in (p, *p.parents):
            if os.path.lexists(q):
                break
            if q not in new:
                new.append(q)

    def remove() -> None:
        for q in sorted(new, key=lambda q: len(q.parts), reverse=True):  # the deepest first
            with contextlib.suppress(OSError):
                q.rmdir()

    try:
        yield remove
    except BaseException:
        remove()
        raise


def atomic_write(path, write: Callable[[str], None]) -> Path:
    """Call ``write(tmp_path)`` to fill a temporary file, then rename it to ``path``.

    The parent folder is created if needed (:func:`make_parents`). Returns ``path`` as a
    :class:`~pathlib.Path`. An ``OSError`` of the file system (a folder at ``path``, a name too
    long, no space) names ``path``, never the temporary file.
    """
    path = Path(os.fspath(path))
    tmp = None
    try:
        if path.is_dir():
            raise IsADirectoryError(errno.EISDIR, "is a folder (a file path is expected)", str(path))
        make_parents(path)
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
