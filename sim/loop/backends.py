"""Execution backends: where independent, seeded tasks run -- local processes or a Ray cluster.

Collection (:mod:`train.collect`, one task per shard) and the experiments
(:mod:`sim.experiments.evaluate`, one task per lockstep group of planners, as many as the
backend's :meth:`~Backend.slots`; :mod:`sim.experiments.suite`, one task per course's planners,
both through :func:`fan_out`) fan their work out through this
one small interface and never touch a process pool or Ray themselves::

    with make_backend(workers=2, ray=None) as backend:   # or ray="auto" / "host:6379" / "ray://host:10001"
        print(backend.describe())                        # the resources, one line
        for i, result in backend.imap_unordered(fn, [(a, b), (c, d)], max_retries=2):
            ...                                          # result == fn(*tasks[i]), as tasks finish

Contract (every backend):

* a task is a tuple of positional arguments: ``fn(*task)``; ``fn`` and the tasks must pickle
  (except in-process); a task must carry everything that makes its result (its seeds), so a
  retried task gives the same result;
* results come back to the caller (the driver), which alone writes files: workers never write
  results, so a cluster needs no shared file system;
* one BLAS/OpenMP/torch thread per task, so floating-point results do not depend on the
  machine or the caller's thread settings;
* a task whose *worker dies* (killed, out of memory, ``os._exit``) is run again, at most
  ``max_retries`` times; an exception raised by ``fn`` is not retried: it propagates (the
  original exception type, e.g. ``ValueError``), and the tasks still pending are cancelled --
  also on Ctrl-C or when the caller stops iterating.

Backends: :class:`LocalBackend` (``workers == 1``: in this process, in order; otherwise a pool of
spawned worker processes that exit when the parent dies) and :class:`RayBackend` (the optional
``ray`` extra: ``pip install 'risk-mppi[ray]'``). :func:`make_backend` picks one. Code on a Ray
cluster: every node needs ``risk-mppi`` installed (same version) -- tasks refer to its functions
by module path.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Protocol, runtime_checkable

from torch_mppi import validate

__all__ = [
    "Backend",
    "LocalBackend",
    "RayBackend",
    "make_backend",
    "INSTALL_RAY",
    "CONNECT_TIMEOUT_S",
    "single_threaded_env",
    "exit_with_parent",
    "open_ray",
    "fan_out",
    "task_slots",
]

#: how to get the optional dependency (the one line ``--ray`` prints without it)
INSTALL_RAY = "pip install 'risk-mppi[ray]'"
#: the longest a Ray connection attempt may take before it fails with one line
CONNECT_TIMEOUT_S = 30.0
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@runtime_checkable
class Backend(Protocol):
    """Runs ``fn(*task)`` for each task; see the module doc for the contract."""

    def imap_unordered(self, fn: Callable, tasks: Sequence, *, max_retries: int = 2) -> Iterator[tuple[int, Any]]:
        """Yield ``(task index, fn(*tasks[index]))`` as the tasks finish."""
        ...

    def describe(self) -> str:
        """The resources this backend runs on, one line."""
        ...

    def slots(self) -> int:
        """How many tasks it runs at once (>= 1): what a caller sizes its tasks by, e.g.
        :func:`sim.experiments.evaluate.evaluate` cuts a course's planners into this many
        lockstep groups."""
        ...

    def close(self) -> None:
        """Release the workers (idempotent)."""
        ...

    def __enter__(self) -> Backend: ...

    def __exit__(self, *exc) -> None: ...


# ---------------------------------------------------------------------------- worker side
def _one_thread() -> None:
    """One torch thread in this process, if torch is loaded (a torch imported later reads the
    ``OMP_NUM_THREADS=1`` that workers are started with)."""
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != 1:
        torch.set_num_threads(1)


def _parent_tuned() -> bool:
    """The calling process opted in to :func:`torch_mppi.tune_allocator` (then its workers do
    too; read without importing torch)."""
    allocator = sys.modules.get("torch_mppi.allocator")
    return bool(allocator is not None and allocator.tuned())


def _tune_if(tuned: bool) -> None:
    """A worker takes the allocator setting of the process that started it."""
    if tuned:
        from torch_mppi.allocator import tune_allocator

        tune_allocator()


def _call(fn: Callable, task: tuple, tuned: bool = False):
    """The task wrapper every worker runs: ``fn(*task)`` on one thread (with the parent's
    allocator setting, ``tuned``)."""
    _one_thread()
    _tune_if(tuned)
    try:
        return fn(*task)
    finally:
        _one_thread()


def exit_with_parent(parent_pid: int, poll_s: float = 0.25) -> None:
    """Make this (worker) process exit when ``parent_pid`` dies: ``PR_SET_PDEATHSIG`` on Linux
    (SIGKILL when the parent goes), and on every platform a daemon thread that polls
    ``os.getppid()`` (re-parenting means the parent is gone) and calls ``os._exit``."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    if os.getppid() != parent_pid:  # died before the line above
        os._exit(1)

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watchdog", daemon=True).start()


def _pool_worker_init(parent_pid: int, tuned: bool = False) -> None:
    """Initializer of a :class:`LocalBackend` pool process: exit when the parent dies
    (:func:`exit_with_parent`), leave Ctrl-C to the parent (it cancels and terminates us), one
    torch thread, the parent's allocator setting."""
    exit_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _one_thread()
    _tune_if(tuned)


@contextlib.contextmanager
def single_threaded_env():
    """Processes started inside inherit one BLAS/OpenMP thread (set before they import numpy)."""
    old = {k: os.environ.get(k) for k in _THREAD_VARS}
    os.environ.update({k: "1" for k in _THREAD_VARS})
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _check_tasks(tasks, max_retries) -> tuple[list[tuple], int]:
    tasks = [tuple(t) for t in tasks]
    return tasks, validate.integer(max_retries, "max_retries", min=0)


# ---------------------------------------------------------------------------- local
class LocalBackend:
    """Tasks on this machine: ``workers == 1`` in this process, in order (``fn`` may be a
    closure; unless ``in_process=False``), otherwise a pool of ``workers`` spawned processes
    (started on demand, at most one per task), one thread each, that exit when this process
    dies. A dead worker breaks the whole pool: the unfinished tasks then go to a fresh pool,
    at most ``max_retries`` times per :meth:`imap_unordered` call."""

    def __init__(self, workers: int = 1, *, in_process: bool | None = None):
        self.workers = validate.integer(workers, "workers", min=1)
        self.in_process = self.workers == 1 if in_process is None else validate.boolean(in_process, "in_process")
        if self.in_process and self.workers != 1:
            raise ValueError(f"in_process needs workers == 1, got workers {self.workers}")
        self._pool = None

    def describe(self) -> str:
        cpus = os.cpu_count() or 1
        if self.in_process:
            return f"local: in this process ({cpus} CPUs on this machine)"
        return f"local: {self.workers} worker process(es), one thread each ({cpus} CPUs on this machine)"

    def slots(self) -> int:
        return self.workers

    def _new_pool(self):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with single_threaded_env():  # the workers are spawned lazily, by submit: keep it set there too
            self._pool = ProcessPoolExecutor(
                self.workers,
                mp_context=mp.get_context("spawn"),
                initializer=_pool_worker_init,
                initargs=(os.getpid(), _parent_tuned()),
            )
        return self._pool

    def _kill_pool(self) -> None:
        pool, self._pool = self._pool, None
        if pool is None:
            return
        procs = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:  # running tasks would otherwise run on to their end
            with contextlib.suppress(Exception):
                p.terminate()
        for p in procs:
            with contextlib.suppress(Exception):
                p.join(5)

    def imap_unordered(self, fn: Callable, tasks: Sequence, *, max_retries: int = 2) -> Iterator[tuple[int, Any]]:
        tasks, max_retries = _check_tasks(tasks, max_retries)
        return self._iter_here(fn, tasks) if self.in_process else self._iter_pool(fn, tasks, max_retries)

    @staticmethod
    def _iter_here(fn, tasks):
        for i, task in enumerate(tasks):  # the caller's own thread settings: nothing is changed here
            yield i, fn(*task)

    def _iter_pool(self, fn, tasks, max_retries):
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        todo = set(range(len(tasks)))
        restarts = 0
        ok = False
        try:
            while todo:
                pool = self._pool or self._new_pool()
                with single_threaded_env():
                    pending = {pool.submit(_call, fn, tasks[i]): i for i in sorted(todo)}
                broken = False
                while pending:
                    done, _ = wait(pending, return_when=FIRST_COMPLETED)
                    for f in done:
                        i = pending.pop(f)
                        try:
                            result = f.result()
                        except BrokenProcessPool:
                            broken = True
                            continue
                        todo.discard(i)
                        yield i, result
                if broken:
                    self._kill_pool()
                    restarts += 1
                    if restarts > max_retries:
                        raise RuntimeError(
                            f"a worker process died {restarts} times (max_retries {max_retries}); "
                            f"{len(todo)} task(s) not finished"
                        )
            ok = True
        finally:
            if not ok:  # an error, Ctrl-C, or the caller stopped early: nothing keeps running
                self._kill_pool()

    def close(self) -> None:
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> LocalBackend:
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is None:
            self.close()
        else:
            self._kill_pool()


# ---------------------------------------------------------------------------- ray
def _import_ray():
    try:
        import ray
    except ImportError:
        raise ValueError(f"--ray needs the optional Ray dependency: {INSTALL_RAY}") from None
    return ray


class _Captured:
    text = ""


@contextlib.contextmanager
def _stderr_captured():
    """Everything written to file descriptor 2 (C++ logs included) while the block runs goes to
    a temporary file instead; its text is in the yielded object's ``text`` afterwards."""
    import tempfile

    out = _Captured()
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no fd 2 (a daemon): nothing to capture
        yield out
        return
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield out
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            out.text = tmp.read().decode("utf-8", "replace")


def _probe(address: str, timeout: float) -> None:
    """Fail fast (ValueError, one line) if nothing listens at ``host:port`` (``ray://`` allowed)."""
    hostport = address.split("://", 1)[-1].rstrip("/")
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"--ray must be 'auto', HOST:PORT or ray://HOST:PORT, got {address!r}")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
            pass
    except OSError as e:
        raise ValueError(f"--ray {address}: cannot reach the Ray cluster ({e.strerror or e})") from None


class RayBackend:
    """Tasks on a Ray cluster: ``address`` ``"auto"`` (the cluster in ``RAY_ADDRESS``, else the
    one started last on this machine, else a new local one), ``"HOST:PORT"`` (a cluster's GCS,
    usually port 6379) or ``"ray://HOST:PORT"`` (Ray client, usually port 10001). One CPU per
    task; ``max_retries`` is Ray's task retry on worker death. Connecting takes at most
    :data:`CONNECT_TIMEOUT_S` (else ValueError). If Ray is already initialised in this process
    (a test fixture, a notebook), that instance is used and left running by :meth:`close`."""

    def __init__(
        self, address: str = "auto", *, runtime_env: dict | None = None, connect_timeout: float = CONNECT_TIMEOUT_S
    ):
        if not isinstance(address, str) or not address.strip():
            validate.fail("ray", "'auto', HOST:PORT or ray://HOST:PORT", address)
        timeout = validate.number(connect_timeout, "connect_timeout", positive=True, max=CONNECT_TIMEOUT_S)
        ray = _import_ray()
        self.address = address = address.strip()
        self._ray = ray
        self._owner = not ray.is_initialized()
        if self._owner:
            target = (os.environ.get("RAY_ADDRESS") or None) if address == "auto" else address
            if target not in (None, "auto", "local"):
                _probe(target, timeout / 2)
            self._init(target, runtime_env)
        self._remote = ray.remote(num_cpus=1)(_call)
        self._fn_refs: dict = {}

    def _init(self, target, runtime_env) -> None:
        ray = self._ray
        env = {"env_vars": {k: "1" for k in _THREAD_VARS}}
        if runtime_env:
            env = {**runtime_env, "env_vars": {**env["env_vars"], **runtime_env.get("env_vars", {})}}
        kwargs = dict(
            address=target,
            ignore_reinit_error=True,
            log_to_driver=False,
            runtime_env=env,
            logging_level=logging.WARNING,
        )
        if target in (None, "local"):
            kwargs["include_dashboard"] = False  # only for starting an instance
        where = "a local Ray instance" if target in (None, "local") else target
        try:  # in this thread (Ray installs signal handlers); an address was probed above, so this is bounded
            with _stderr_captured() as captured:  # Ray's core logs its retries to fd 2 itself
                ray.init(**kwargs)
        except Exception as e:  # noqa: BLE001 - ConnectionError, RuntimeError, ... become one line
            msg = " ".join(str(e).split()) or type(e).__name__
            raise ValueError(f"--ray {self.address}: cannot connect to {where} ({msg[:300]})") from None
        if captured.text.strip() and os.environ.get("RISK_MPPI_DEBUG"):
            sys.stderr.write(captured.text)

    def describe(self) -> str:
        ray = self._ray
        res = ray.cluster_resources()
        try:
            nodes = sum(1 for n in ray.nodes() if n.get("Alive"))
        except Exception:  # Ray client may not list nodes
            nodes = None
        gib = res.get("memory", 0.0) / 2**30
        where = "local instance" if self.address == "auto" and self._owner else self.address
        return (
            f"ray ({where}): {'?' if nodes is None else nodes} node(s), {res.get('CPU', 0):g} CPUs, "
            f"{res.get('GPU', 0):g} GPUs, {gib:.1f} GiB memory"
        )

    def slots(self) -> int:
        """The cluster's CPUs now (one per task), at least 1."""
        return max(1, int(self._ray.cluster_resources().get("CPU", 1)))

    def imap_unordered(self, fn: Callable, tasks: Sequence, *, max_retries: int = 2) -> Iterator[tuple[int, Any]]:
        tasks, max_retries = _check_tasks(tasks, max_retries)
        return self._iter(fn, tasks, max_retries)

    def _iter(self, fn, tasks, max_retries):
        ray = self._ray
        remote = self._remote.options(max_retries=max_retries, retry_exceptions=False)
        fn_ref = ray.put(fn)
        tuned = _parent_tuned()
        refs = {remote.remote(fn_ref, task, tuned): i for i, task in enumerate(tasks)}
        try:
            while refs:
                done, _ = ray.wait(list(refs), num_returns=1)
                for ref in done:
                    i = refs.pop(ref)
                    yield i, self._get(ref)
        finally:
            for ref in refs:  # an error, Ctrl-C, or the caller stopped early
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)

    def _get(self, ref):
        ray = self._ray
        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as e:  # fn raised: the original exception
            cause = getattr(e, "cause", None)
            raise (cause if isinstance(cause, BaseException) else e.as_instanceof_cause()) from None
        except ray.exceptions.RayError as e:  # worker died more than max_retries times, node lost, ...
            last = [ln.strip() for ln in str(e).splitlines() if ln.strip()][-1:] or [""]
            hint = " (is risk-mppi installed on every node?)" if "ModuleNotFoundError" in str(e) else ""
            raise RuntimeError(f"a Ray task failed: {type(e).__name__}: {last[0][:300]}{hint}") from None

    def close(self) -> None:
        if self._owner and self._ray.is_initialized():
            self._ray.shutdown()
        self._owner = False

    def __enter__(self) -> RayBackend:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@contextlib.contextmanager
def open_ray(address: str | None, file=None):
    """For a command line: ``None`` if ``address`` is None, else a :class:`RayBackend` for it,
    with its resources printed (one line, to ``file``, default stderr) and closed at the end."""
    if address is None:
        yield None
        return
    with RayBackend(address) as backend:
        print(backend.describe(), file=sys.stderr if file is None else file, flush=True)
        yield backend


def make_backend(workers: int = 1, ray: str | None = None, *, in_process: bool | None = None) -> Backend:
    """:class:`RayBackend` ``(ray)`` if ``ray`` is given (``workers`` then does not apply),
    else :class:`LocalBackend` ``(workers, in_process=in_process)``."""
    if ray is None:
        return LocalBackend(workers, in_process=in_process)
    return RayBackend(ray)


def task_slots(backend, workers: int) -> int:
    """How many tasks run at once, what a caller sizes its tasks by: ``workers`` without a
    backend, else the backend's :meth:`Backend.slots` (``ValueError`` naming it unless an integer
    >= 1); 1 for a backend written before ``slots()`` joined the contract."""
    if backend is None:
        return workers
    if not callable(getattr(backend, "slots", None)):
        return 1
    return validate.integer(backend.slots(), "backend.slots()", min=1)


def fan_out(
    fn: Callable, jobs: Sequence[tuple], workers: int, on_result: Callable[[object], None], backend=None
) -> None:
    """Call ``fn(*job)`` for every job and ``on_result(result)`` as each finishes.

    The one place where the experiments fan runs out (:func:`sim.experiments.evaluate.evaluate`:
    one job per lockstep group of planners; :func:`sim.experiments.suite.run_suite`: one per
    course's planners): ``backend`` if given (e.g. a :class:`RayBackend`; left open), else
    ``make_backend(workers)`` for ``workers > 1`` (spawned processes; ``fn`` and the jobs must
    pickle; results as they finish). Without a backend and with ``workers == 1``: in this
    process, in order (``fn`` may be a closure; torch's thread setting is left as the caller has
    it). On an error or Ctrl-C the pending jobs are cancelled and the error propagates. Jobs
    return their results; the caller writes the files.
    """
    jobs = [tuple(j) for j in jobs]
    if backend is None and workers == 1:  # here, and the caller's torch thread setting left alone
        for job in jobs:
            on_result(fn(*job))
        return
    if backend is not None:
        for _, result in backend.imap_unordered(fn, jobs):
            on_result(result)
        return
    with make_backend(workers) as b:
        for _, result in b.imap_unordered(fn, jobs):
            on_result(result)


if __name__ == "__main__":  # pragma: no cover - `python -m sim.loop.backends [ADDRESS]`: print the resources
    with make_backend(ray=sys.argv[1] if len(sys.argv) > 1 else "auto") as _b:
        print(_b.describe())
