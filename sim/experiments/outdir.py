"""Output folders of the experiments: the write check, the run key, the series files, resuming.

One resume scheme serves :func:`sim.experiments.evaluate.evaluate` and the suites: a folder's
JSON document records the key of the arguments that made it; a planner counts as finished when
the document holds its whole summary (:func:`finished_planners`: every lap it flew) and its
``series_<planner>.npz`` is complete (:func:`series_complete`; for evaluate also its
``replay_<planner>.npz``). The callers decide what a
document with another key means (evaluate: refused unless ``overwrite``; a suite: a finished
course is refused, an unfinished one is flown again). An unfinished planner of evaluate goes on
from its last finished lap: ``flight_<planner>.safetensors`` holds its whole flight state then
(:mod:`sim.loop.flight_state`), saved with the run key (:func:`flight_states`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import shlex
import tempfile
from pathlib import Path

import numpy as np

from risk_models import files  # atomic writes: one implementation (not re-exported here)
from torch_mppi import validate
from torch_mppi.config import Composed

from ..courses import Course
from ..loop import flight_state
from ..loop.closed_loop import ClosedLoopResult
from .replay import replay_complete, replay_path
from .spec import RunSpec

__all__ = [
    "check_output_dir",
    "lock_output_dir",
    "LOCK_NAME",
    "run_key",
    "canonical",
    "course_identity",
    "key_differences",
    "read_json_object",
    "series_arrays",
    "save_series",
    "series_complete",
    "finished_planners",
    "flight_state_path",
    "save_flight_state",
    "flight_states",
    "saved_laps",
    "remove_flight_state",
    "remove_flight_states",
    "rerun_command",
    "flown_course_sha256",
]

#: the arrays every ``series_<planner>.npz`` holds (what :func:`save_series` writes)
SERIES_KEYS = frozenset({"events", "pos", "vel", "lap", "progress", "clearance"})


def check_output_dir(path, name: str = "--out") -> Path:
    """Create the output folder ``path`` if needed and check that files can be written in it;
    ``ValueError`` naming ``name`` and the path otherwise (a file, a file where a parent folder
    must be, a read-only folder). Called before anything is flown."""
    try:
        path = Path(os.fspath(path))
    except TypeError:
        validate.fail(name, "a folder path", path)
    try:
        if path.exists() and not path.is_dir():
            raise ValueError(f"{name} {str(path)!r} is not a folder (a file of that name exists)")
        files.make_parents(path, folder=True)
        fd, probe = tempfile.mkstemp(prefix=".write-check.", dir=path)
        os.close(fd)
        os.unlink(probe)
    except NotADirectoryError as e:
        raise ValueError(f"{name} {str(path)!r}: {e.strerror}") from None
    except OSError as e:
        raise ValueError(f"{name} {str(path)!r} is not writable ({e.strerror or e})") from None
    return path


#: the lock file :func:`lock_output_dir` holds in an output folder (it holds the holder's PID)
LOCK_NAME = files.LOCK_NAME


@contextlib.contextmanager
def lock_output_dir(path, name: str = "--out"):
    """Hold the output folder ``path`` (:func:`check_output_dir` first) for this process while
    the ``with`` block runs: an exclusive ``fcntl.flock`` on ``path/.risk-mppi.lock``, which holds
    this process's PID; released (and the file removed) on exit, and by the system when the
    process dies. A second process is refused at once: ``ValueError`` naming ``name``, the path
    and the holder's PID. A stale lock -- a file left by a process that is gone, or a lock still
    held (by a stray child) for a recorded PID that is no longer alive -- is taken over.
    Yields the folder as a :class:`~pathlib.Path`. (The primitive, shared with the commands that
    write one file: :func:`risk_models.files.hold_lock`.)"""
    path = check_output_dir(path, name)
    with files.hold_lock(path / LOCK_NAME, name, path, "folder"):
        yield path


# ---------------------------------------------------------------------------- the run key
def canonical(x):
    """``x`` as plain JSON values, dataclasses as ``{"type": class name, field: value, ...}`` (a
    config composed of sections, :class:`~torch_mppi.config.Composed`, by its flat fields: the
    run keys of the flat configs it replaced)."""
    if isinstance(x, Composed):
        return {"type": type(x).__name__, **{k: canonical(v) for k, v in x.flat().items()}}
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {"type": type(x).__name__, **{f.name: canonical(getattr(x, f.name)) for f in dataclasses.fields(x)}}
    if isinstance(x, dict):
        return {str(k): canonical(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [canonical(v) for v in x]
    if isinstance(x, os.PathLike):
        return os.fspath(x)
    return files.to_json(x)


def _sha256_json(x) -> str:
    return hashlib.sha256(json.dumps(canonical(x), sort_keys=True, allow_nan=False).encode()).hexdigest()


def course_identity(course: Course) -> dict:
    """The course's name and a SHA-256 over everything its file defines (bounds, start, goals,
    goal radius, obstacles, regions, vehicle radius, generator provenance, the ``[world]``
    resolutions where set): a reformatted or commented file still matches, any changed
    number does not. (The derived ``world`` and the file's location are left out.)"""
    content = {f.name: getattr(course, f.name) for f in dataclasses.fields(course) if f.name not in ("path", "world")}
    for k in ("esdf_resolution", "geodesic_resolution"):  # [world] keys not set: the hash from before them
        if content.get(k) is None:
            content.pop(k, None)
    return {"name": course.name, "sha256": _sha256_json(content)}


def _file_sha256(path: Path) -> str | None:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def _checkpoint_identity(checkpoints: dict) -> dict:
    """Per checkpoint kind, the SHA-256 of its ``.json`` and ``.safetensors`` files (``None``
    where missing: building the planner then fails with the checkpoint's own message)."""
    from risk_models.checkpoint import checkpoint_paths

    out = {}
    for kind in sorted(checkpoints):
        try:
            st, js = checkpoint_paths(checkpoints[kind])
        except ValueError:
            out[kind] = None
            continue
        out[kind] = {"json_sha256": _file_sha256(js), "safetensors_sha256": _file_sha256(st)}
    return out


def run_key(spec: RunSpec) -> dict:
    """What makes the runs of ``spec`` (stored in ``results.json`` as ``"run_key"``; a restart
    into the same folder resumes only when it is equal): the course (name + content hash,
    :func:`course_identity`), the seed, the laps and the replan period, every
    :class:`ClosedLoopConfig` field (noise, disturbance, calibration, ...) and the flown
    vehicle's parameters, the planner preset (so a changed default is noticed) and the
    checkpoints' content hashes. The planner list is not part of it: each planner's run depends
    only on these."""
    key = {
        "course": course_identity(spec.course),
        "seed": int(spec.seed),
        "laps": int(spec.loop.laps),
        "replan_period": float(spec.loop.replan_period),
        "loop": canonical(spec.loop),
        "vehicle": canonical(spec.vehicle),
        "planner_config": canonical(spec.preset),
        "checkpoints": _checkpoint_identity(spec.checkpoints),
    }
    return json.loads(json.dumps(key, allow_nan=False))  # exactly as it reads back from results.json


def key_differences(mine: dict, theirs) -> list[str]:
    """The fields (``loop.lap_timeout``: one level down) in which two keys differ, in the order
    of ``mine`` (then the fields only ``theirs`` has); ``["run_key"]`` if ``theirs`` is no dict."""
    if not isinstance(theirs, dict):
        return ["run_key"]
    diff = []
    for k in list(mine) + [k for k in theirs if k not in mine]:
        a, b = mine.get(k), theirs.get(k)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            diff += [f"{k}.{j}" for j in list(a) + [j for j in b if j not in a] if a.get(j) != b.get(j)]
        else:
            diff.append(k)
    return diff


def read_json_object(path: Path) -> dict:
    """The JSON object in ``path``; ``ValueError`` naming the file if it cannot be read as JSON
    or holds something else."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: cannot be read as JSON ({e})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: must hold a JSON object, got {type(doc).__name__}")
    return doc


# ---------------------------------------------------------------------------- series files
def series_arrays(result: ClosedLoopResult) -> dict[str, np.ndarray]:
    """The run's time series and collision events (``events (E, 4)``: time, position): the
    arrays of ``series_<planner>.npz``."""
    ev = np.array([[e.time, *e.position] for e in result.events], dtype=float).reshape(-1, 4)
    return {"events": ev, **result.series}


def save_series(path: Path, result) -> None:
    """:func:`series_arrays` of ``result`` (or such a dict) as ``.npz`` (atomic,
    :func:`risk_models.files.save_npz_atomic`)."""
    files.save_npz_atomic(path, result if isinstance(result, dict) else series_arrays(result))


def series_complete(path: Path) -> bool:
    """``path`` is a complete, readable ``series_<planner>.npz`` (what :func:`save_series` wrote)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception:  # noqa: BLE001 - missing, truncated, not a zip, a bad member: not finished
        return False
    return SERIES_KEYS <= set(arrays)


# ---------------------------------------------------------------------------- resuming
def finished_planners(folder: Path, summaries, names, replay: bool = False) -> dict:
    """The summaries (of ``summaries``: planner -> summary, as in ``results.json``) of the
    planners in ``names`` that finished: the whole summary (a lap list of ``laps_flown``
    entries) and a complete ``folder/series_<planner>.npz`` (with ``replay``, as evaluate asks:
    also a complete ``folder/replay_<planner>.npz``, :mod:`sim.experiments.replay`; a folder
    written before replay files existed flies its planners again)."""
    summaries = summaries if isinstance(summaries, dict) else {}
    done = {}
    for n in names:
        s = summaries.get(n)
        if (
            isinstance(s, dict)
            and isinstance(s.get("laps"), list)
            and len(s["laps"]) == s.get("laps_flown")
            and series_complete(Path(folder) / f"series_{n}.npz")
            and (not replay or replay_complete(replay_path(folder, n)))
        ):
            done[n] = s
    return done


def flight_state_path(folder, name: str) -> Path:
    """Where planner ``name``'s flight state at its last finished lap is kept in ``folder``."""
    return Path(folder) / f"flight_{name}.safetensors"


def save_flight_state(folder, name: str, state: dict, key: dict) -> None:
    """Planner ``name``'s flight ``state`` (:func:`sim.loop.flight_state.capture`) into ``folder``,
    atomically, with the run ``key``."""
    done = flight_state.laps_done(state)
    flight_state.save(flight_state_path(folder, name), state, {"run_key": key, "planner": name, "laps_done": done})


def flight_states(folder, key: dict, names) -> dict:
    """The flight states in ``folder`` of the planners ``names`` (name -> state; a planner without
    a file is not in it). A file that cannot be read, is cut off or corrupt, or was saved by another
    run key or planner is refused: ``ValueError`` naming it and why (a run is never restarted
    silently over a saved flight; ``overwrite``/``--force`` starts afresh)."""
    out = {}
    for n in names:
        path = flight_state_path(folder, n)
        if not os.path.lexists(path):
            continue
        advice = "pass --force to start afresh, or use another output folder"
        if not path.is_file():  # a folder, a device, a dangling link: never read, never flown over
            raise ValueError(f"{path}: cannot be resumed (not a regular file); {advice}")
        try:
            meta, state = flight_state.load(path)
            if not isinstance(meta, dict):
                raise ValueError(f"its header holds a {type(meta).__name__}, not a run's description")
        except (OSError, ValueError) as e:
            reason = (e.strerror if isinstance(e, OSError) and e.strerror else str(e)).removeprefix(f"{path}: ")
            raise ValueError(f"{path}: cannot be resumed ({reason}); {advice}") from None
        if meta.get("planner") != n:
            raise ValueError(f"{path}: holds the flight of planner {meta.get('planner')!r}, not {n!r}; {advice}")
        saved_key, mine = meta.get("run_key"), files.to_json(key)  # the key as the file holds it
        if not isinstance(saved_key, dict) or saved_key != mine:
            diff = key_differences(mine, saved_key) if isinstance(saved_key, dict) else ["run_key"]
            raise ValueError(f"{path} was saved by other arguments (differs in: {', '.join(diff)}); {advice}")
        out[n] = state
    return out


def saved_laps(folder, names) -> dict:
    """Planner -> the laps its flight state in ``folder`` has finished, for the planners ``names``
    that have a readable one (header only: what a rerun resumes from)."""
    out = {}
    for n in names:
        path = flight_state_path(folder, n)
        with contextlib.suppress(OSError, ValueError, TypeError, KeyError):
            out[n] = int(flight_state.read_meta(path)["laps_done"])
    return out


def remove_flight_state(folder, name: str) -> None:
    """Remove planner ``name``'s flight state from ``folder`` (it finished: its series holds the run)."""
    flight_state_path(folder, name).unlink(missing_ok=True)


def remove_flight_states(folder) -> None:
    """Remove every planner's flight state from ``folder`` (a run started afresh there)."""
    for path in Path(folder).glob("flight_*.safetensors"):
        path.unlink(missing_ok=True)


def flown_course_sha256(report: dict) -> str | None:
    """The SHA-256 of the flown course (:func:`course_identity`) that ``results.json``'s
    ``report`` records in its run key (``None`` for a file of an older version without one)."""
    key = report.get("run_key") if isinstance(report, dict) else None
    course = key.get("course") if isinstance(key, dict) else None
    sha = course.get("sha256") if isinstance(course, dict) else None
    return sha if isinstance(sha, str) and len(sha) == 64 else None


def rerun_command(folder, report: dict, planners) -> str:
    """The ``risk-mppi evaluate`` command that writes the files of ``planners`` in the evaluation
    folder ``folder`` again, from its ``results.json`` ``report``: the same course (the folder's
    ``course.toml``), laps, seed, replan period and loop options, into the same folder -- a
    resume, which flies only the planners whose files are missing. (The planner preset and the
    checkpoints are recorded by content hash only: the caller says to add them.)"""
    folder = Path(folder)
    q = lambda v: shlex.quote(str(v))  # noqa: E731
    course = folder / "course.toml" if (folder / "course.toml").is_file() else report.get("course", "COURSE")
    cmd = ["risk-mppi evaluate --course", q(course), "--planners", q(",".join(planners))]
    for flag, field in (("--laps", "laps"), ("--seed", "seed"), ("--replan-period", "replan_period")):
        v = report.get(field)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            cmd += [flag, f"{v:g}"]
    shown = report.get("loop") if isinstance(report.get("loop"), dict) else {}
    key = report.get("run_key") if isinstance(report.get("run_key"), dict) else {}
    loop = key.get("loop") if isinstance(key.get("loop"), dict) else {}
    if loop.get("physical") is True:
        cmd.append("--physical")
    if isinstance(loop.get("lap_timeout"), (int, float)) and loop["lap_timeout"] != 60.0:
        cmd += ["--lap-timeout", f"{loop['lap_timeout']:g}"]
    if shown.get("realtime") is True:
        cmd.append("--realtime")
        if isinstance(shown.get("latency_s"), (int, float)):
            cmd += ["--latency-ms", f"{shown['latency_s'] * 1e3:g}"]
    if shown.get("replan_from") not in (None, "commanded"):
        cmd += ["--replan-from", q(shown["replan_from"])]
    if isinstance(shown.get("disturbance"), str):
        cmd += ["--disturbance", q(shown["disturbance"])]
    calibration = shown.get("calibration")
    if isinstance(calibration, dict) and isinstance(calibration.get("mode"), str):
        cmd += ["--calibration", q(calibration["mode"])]
    return " ".join(cmd + ["--out", q(folder)])
