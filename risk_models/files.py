"""Atomic file writes: the one implementation every package uses.

A write goes to a temporary file in the destination's folder, is flushed and ``fsync``-ed,
gets the mode a plain ``open()`` would have given it (``mkstemp`` makes 0600), and is renamed
over the destination with ``os.replace`` (atomic on POSIX). On any failure -- an exception, a
``KeyboardInterrupt`` -- the temporary file is removed and the destination is untouched, so an
interrupted run never leaves a half-written file looking current.

``risk_models`` is the lowest layer that writes files (checkpoints), so the helper lives here;
``sim``, ``train`` and ``benchmarks`` import it from this module.

Outputs are also *held* while a command writes them (:func:`hold_lock`: an ``fcntl.flock`` on a
lock file that holds the PID), so that a second process on the same output is refused at once
instead of silently replacing the first one's work: a folder through
:func:`sim.experiments.outdir.lock_output_dir`, one file through :func:`lock_output_file`.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import signal
import tempfile
import threading
from collections.abc import Callable, Iterator, Sequence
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
    "LOCK_NAME",
    "pid_alive",
    "hold_lock",
    "lock_path",
    "lock_output_file",
    "replace_together",
    "staged_files",
    "errors_named",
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
        for tmp, p in zip(tmps, paths):
            with errors_named(p, tmp), open(tmp, "rb+") as f:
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


#: how a library written in Rust (safetensors) words an operating system's error
_OS_ERROR_WORDS = re.compile(r"\(os error (\d+)\)")


@contextlib.contextmanager
def errors_named(path, *aliases) -> Iterator[None]:
    """Errors of writing ``path`` name ``path``: an ``OSError`` of the block that names no file
    (a ``write`` or ``fsync`` that found no space left names none) or one of ``aliases`` (the
    temporary file that stands for ``path``) is raised again naming ``path``; so is an exception
    of another type whose message carries an operating system's error number as Rust words it
    (``... (os error 28)``: safetensors' ``SafetensorError``), as the ``OSError`` of that number."""
    names = {None, *map(os.fspath, aliases)}
    try:
        yield
    except OSError as e:
        if e.errno is None or e.filename not in names:
            raise
        raise type(e)(e.errno, e.strerror, os.fspath(path)) from None
    except Exception as e:  # noqa: BLE001 - only one worded as an OS error is translated
        found = _OS_ERROR_WORDS.search(str(e))
        if found is None:
            raise
        code = int(found.group(1))
        raise OSError(code, os.strerror(code), os.fspath(path)) from None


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


# ---------------------------------------------------------------------------- output locks
#: the lock file an output folder holds while a command writes it (the holder's PID in it)
LOCK_NAME = ".risk-mppi.lock"


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` runs (another user's counts as running)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return pid > 0  # another user's process (or a number no process can have)
    return True


def _read_pid(fd: int) -> int | None:
    try:
        text = os.pread(fd, 64, 0).decode("ascii", "replace").strip()
        return int(text) if text else None
    except (OSError, ValueError):
        return None


@contextlib.contextmanager
def hold_lock(lock, name: str, target, what: str = "folder"):
    """Hold the lock file ``lock`` (its folder must exist) for this process while the ``with``
    block runs: an exclusive ``fcntl.flock``, the file holding this process's PID; released (and
    the file removed) on exit, and by the system when the process dies. A second process is
    refused at once: ``ValueError`` naming ``name`` (the option), ``target`` (the output it
    guards, a ``what``: ``folder`` or ``file``) and the holder's PID. A stale lock -- a file left
    by a process that is gone, or a lock still held (by a stray child) for a recorded PID that is
    no longer alive -- is taken over."""
    import fcntl

    lock = Path(os.fspath(lock))
    fd = None
    for _ in range(5):
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise ValueError(f"{name} {str(target)!r}: cannot create its lock {lock} ({e.strerror or e})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # held by another open file: another process
            pid = _read_pid(fd)
            os.close(fd)
            fd = None
            if pid is not None and not pid_alive(pid):  # stale: its process is gone
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(lock)
                continue
            holder = f"PID {pid}" if pid is not None else "a process that is starting"
            raise ValueError(
                f"{name} {str(target)!r} is in use by another risk-mppi process ({holder}, lock {lock}); "
                f"wait for it to finish or use another {what}"
            ) from None
        try:  # the file may have been replaced while we waited: lock the one at the path
            same = os.path.samestat(os.fstat(fd), os.stat(lock))
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
        fd = None
    if fd is None:
        raise ValueError(f"{name} {str(target)!r}: cannot take its lock {lock} (it keeps changing)")
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield lock
    finally:
        with contextlib.suppress(OSError):
            if os.path.samestat(os.fstat(fd), os.stat(lock)):
                os.unlink(lock)  # still ours: removed while held (a waiting process retries on the new file)
        os.close(fd)


def lock_path(path) -> Path:
    """The lock file of the output file ``path``: ``.<name>.lock`` beside it."""
    path = Path(os.fspath(path))
    return path.parent / f".{path.name}.lock"


@contextlib.contextmanager
def lock_output_file(path, name: str = "--out"):
    """Hold the output file ``path`` for this process while the ``with`` block runs
    (:func:`hold_lock` on :func:`lock_path`, beside it), so that two commands writing the same
    file cannot both check that it is free and then replace each other's result: the second is
    refused at once. Folders missing above ``path`` are created for the lock and removed again
    when the block fails (a refused run leaves nothing behind). Yields ``path``."""
    path = Path(os.fspath(path))
    created = []
    for parent in reversed(path.parents):  # the first missing ancestor first
        if not parent.exists():
            created.append(parent)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"{name} {str(path)!r}: cannot create its folder ({e.strerror or e})") from None
    try:
        with hold_lock(lock_path(path), name, path, "file"):
            yield path
    except BaseException:
        for d in reversed(created):  # deepest first; only what this call made, and only if empty
            with contextlib.suppress(OSError):
                d.rmdir()
        raise
