"""Closed-loop evaluation: the paper's experiments (Sec. V, VI) as one function.

:func:`evaluate` flies each planner on the same course with the same noise seed (paired runs),
N laps each, and returns / writes the per-planner metrics (``results.json``), the time series
(``series_<planner>.npz``) and the paper-like figures (:mod:`sim.plots`).

Planners (``PLANNERS``):

* ``risk`` -- the shipped MLP risk checkpoint in the cost (the paper's full approach, with our
  learned, calibrated bound);
* ``no-risk`` -- the same planner with ``w_rho = 0`` (the paper's baseline);
* ``vmax-linear`` -- the paper's own risk model: a 95th-percentile line in ``v_max``;
* ``inflate`` -- risk-agnostic, obstacles inflated by a constant margin equal to the tracking
  error bound at top speed (the conservative baseline).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from risk_models import files  # atomic writes: one implementation (not re-exported here)
from torch_mppi import validate
from torch_mppi.planner import MPPIPlanner, PlannerConfig
from torch_mppi.trajectory import GRAVITY, TrajectoryBatch

from .closed_loop import ClosedLoopConfig, ClosedLoopResult, run_closed_loop
from .courses import Course
from .vehicle import load_vehicle

__all__ = [
    "PLANNERS",
    "DEFAULT_CHECKPOINTS",
    "THRUST_AUTHORITY",
    "make_planner",
    "vehicle_planner_config",
    "PLANNER_PRESETS",
    "DEFAULT_PRESET",
    "planner_preset",
    "top_speed_bound",
    "evaluate",
    "format_table",
    "save_series",
    "series_arrays",
    "region_speeds",
    "check_output_dir",
    "fan_out",
    "EvaluationInterrupted",
    "run_key",
    "without_timing",
]

PLANNERS = ("risk", "no-risk", "vmax-linear", "inflate")
_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CHECKPOINTS = {
    "mlp": _ROOT / "checkpoints" / "crazyflie2_mlp",
    "vmax_linear": _ROOT / "checkpoints" / "crazyflie2_vmax_linear",
}

#: share of the vehicle's full thrust the planner may use (``PlannerConfig.thrust_max``): leave
#: the controller 20 % authority to correct tracking errors.
THRUST_AUTHORITY = 0.8


#: the planner presets by name (``--planner-config``); the closed-loop tools default to ``fast``
#: (issue #11 §5: the time-to-quality preset of ``benchmarks/planner_quality.py``)
PLANNER_PRESETS = {"fast": PlannerConfig.fast, "default": PlannerConfig, "paper": PlannerConfig.paper}
DEFAULT_PRESET = "fast"


def planner_preset(name: str) -> PlannerConfig:
    """The :class:`PlannerConfig` of a preset name (:data:`PLANNER_PRESETS`)."""
    return PLANNER_PRESETS[validate.one_of(name, "planner config", tuple(PLANNER_PRESETS))]()


def vehicle_planner_config(config: PlannerConfig, vehicle="crazyflie2") -> PlannerConfig:
    """``config`` with the vehicle's facts from its TOML (:func:`sim.vehicle.load_vehicle`):
    ``vehicle_radius = collision_radius`` and ``thrust_max = THRUST_AUTHORITY *
    thrust_to_weight * GRAVITY`` (17.66 m/s^2 for the Crazyflie 2)."""
    params = load_vehicle(vehicle)
    full = getattr(params, "max_acceleration", None)
    full = params.thrust_to_weight * GRAVITY if full is None else full
    return replace(config, vehicle_radius=params.collision_radius, thrust_max=THRUST_AUTHORITY * full)


def top_speed_bound(estimator, config: PlannerConfig) -> float:
    """The estimator's bound [m] for a straight, level flight at the planner's speed limit
    ``config.v_max`` (constant velocity over the whole horizon): the margin of ``inflate``."""
    K = config.K
    t = torch.linspace(0.0, config.horizon, K)
    v = torch.tensor([config.v_max, 0.0, 0.0])
    pos = (t[:, None] * v)[None]
    vel = v.expand(1, K, 3).clone()
    zeros = torch.zeros(1, K, 3)
    with torch.inference_mode():
        return float(estimator(TrajectoryBatch(pos=pos, vel=vel, acc=zeros, jerk=zeros, t=t))[0])


def _load_checkpoint(kind: str, checkpoints: dict):
    import risk_models  # sim -> risk_models is an allowed dependency

    path = Path(checkpoints[kind])
    return risk_models.load(path)


def make_planner(
    name: str,
    course: Course,
    config: PlannerConfig | None = None,
    checkpoints: dict | None = None,
    vehicle="crazyflie2",
) -> MPPIPlanner:
    """Build one of :data:`PLANNERS` for ``course`` (weights from ``config``, default
    ``PlannerConfig()``: the geodesic goal distance, warm-start candidates, the graded obstacle
    term, recovery and the stop-clearance rule; pass :meth:`PlannerConfig.paper` to reproduce the
    paper's planner), for ``vehicle`` (a name or path for
    :func:`sim.vehicle.load_vehicle`): the vehicle's collision radius and thrust limit replace
    ``config.vehicle_radius`` and ``config.thrust_max`` (:func:`vehicle_planner_config`)."""
    validate.one_of(name, "planner", PLANNERS)
    if config is not None and not isinstance(config, PlannerConfig):
        validate.fail("config", "a PlannerConfig or None", type(config).__name__)
    config = vehicle_planner_config(PlannerConfig() if config is None else config, vehicle)
    checkpoints = {**DEFAULT_CHECKPOINTS, **(checkpoints or {})}
    if name == "no-risk":
        return MPPIPlanner(course.world, replace(config, w_risk=0.0))
    if name == "risk":
        return MPPIPlanner(course.world, config, risk=_load_checkpoint("mlp", checkpoints))
    linear = _load_checkpoint("vmax_linear", checkpoints)
    if name == "vmax-linear":
        return MPPIPlanner(course.world, config, risk=linear)
    margin = top_speed_bound(linear, config)
    return MPPIPlanner(course.world, replace(config, w_risk=0.0, obstacle_margin=margin))


def series_arrays(result: ClosedLoopResult) -> dict[str, np.ndarray]:
    """The run's time series and collision events (``events (E, 4)``: time, position): the
    arrays of ``series_<planner>.npz``."""
    ev = np.array([[e.time, *e.position] for e in result.events], dtype=float).reshape(-1, 4)
    return {"events": ev, **result.series}


def save_series(path: Path, result) -> None:
    """:func:`series_arrays` of ``result`` (or such a dict) as ``.npz`` (atomic,
    :func:`risk_models.files.save_npz_atomic`)."""
    files.save_npz_atomic(path, result if isinstance(result, dict) else series_arrays(result))


class EvaluationInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`evaluate`; its message says truthfully what was kept on disk."""


def check_output_dir(path, name: str = "--out") -> Path:
    """Create the output folder ``path`` if needed and check that files can be written in it;
    ``ValueError`` naming ``name`` and the path otherwise (a file, a read-only folder). Called
    before anything is flown."""
    try:
        path = Path(os.fspath(path))
    except TypeError:
        validate.fail(name, "a folder path", path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{name} {str(path)!r} is not a folder (a file of that name exists)")
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-check.", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise ValueError(f"{name} {str(path)!r} is not writable ({e.strerror or e})") from None
    return path


def fan_out(
    fn: Callable, jobs: Sequence[tuple], workers: int, on_result: Callable[[object], None], backend=None
) -> None:
    """Call ``fn(*job)`` for every job and ``on_result(result)`` as each finishes.

    The one place where evaluation fans runs out (:func:`evaluate`: one job per planner run;
    :func:`sim.suite.run_suite`: one per (course, planner) run), through :mod:`sim.backends`: ``backend`` if
    given (e.g. a ``RayBackend``; left open), else ``make_backend(workers)`` for ``workers > 1``
    (spawned processes; ``fn`` and the jobs must pickle; results as they finish). Without a
    backend and with ``workers == 1``: in this process, in order (``fn`` may be a closure;
    torch's thread setting is left as the caller has it). On an error or Ctrl-C the pending jobs are
    cancelled and the error propagates. Jobs return their results; the caller writes the files.
    """
    jobs = [tuple(j) for j in jobs]
    if backend is None and workers == 1:  # here, and the caller's torch thread setting left alone
        for job in jobs:
            on_result(fn(*job))
        return
    from .backends import make_backend

    if backend is not None:
        for _, result in backend.imap_unordered(fn, jobs):
            on_result(result)
        return
    with make_backend(workers) as b:
        for _, result in b.imap_unordered(fn, jobs):
            on_result(result)


def without_timing(report):
    """``report`` (a ``results.json`` document, or any part of it) without its timing fields, to
    compare two runs of the same seeded work: at every depth of nested dicts and lists, the dict
    keys that contain ``"latency_ms"`` (planner latencies such as ``planner_latency_ms``) or
    ``"wall"`` (wall-clock times such as ``wall_s``) are left out. Other values are returned as
    they are; the input is not modified."""
    if isinstance(report, dict):
        return {k: without_timing(v) for k, v in report.items() if "latency_ms" not in k and "wall" not in k}
    if isinstance(report, list):
        return [without_timing(v) for v in report]
    return report


def _canon(x):
    """``x`` as plain JSON values, dataclasses as ``{"type": class name, field: value, ...}``."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {"type": type(x).__name__, **{f.name: _canon(getattr(x, f.name)) for f in dataclasses.fields(x)}}
    if isinstance(x, dict):
        return {str(k): _canon(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_canon(v) for v in x]
    if isinstance(x, os.PathLike):
        return os.fspath(x)
    return files.to_json(x)


def _sha256_json(x) -> str:
    return hashlib.sha256(json.dumps(_canon(x), sort_keys=True, allow_nan=False).encode()).hexdigest()


def _course_identity(course: Course) -> dict:
    """The course's name and a SHA-256 over everything its file defines (bounds, start, goals,
    goal radius, obstacles, regions, vehicle radius, generator provenance): a reformatted or
    commented file still matches, any changed number does not. (The derived ``world`` and the
    file's location are left out.)"""
    content = {f.name: getattr(course, f.name) for f in dataclasses.fields(course) if f.name not in ("path", "world")}
    return {"name": course.name, "sha256": _sha256_json(content)}


def _file_sha256(path: Path) -> str | None:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def _checkpoint_identity(checkpoints: dict | None) -> dict:
    """Per checkpoint kind, the SHA-256 of its ``.json`` and ``.safetensors`` files (``None``
    where missing: building the planner then fails with the checkpoint's own message)."""
    from risk_models.checkpoint import checkpoint_paths

    merged = {**DEFAULT_CHECKPOINTS, **(checkpoints or {})}
    out = {}
    for kind in sorted(merged):
        try:
            st, js = checkpoint_paths(merged[kind])
        except ValueError:
            out[kind] = None
            continue
        out[kind] = {"json_sha256": _file_sha256(js), "safetensors_sha256": _file_sha256(st)}
    return out


def run_key(
    course: Course,
    seed: int,
    laps: int,
    replan_period: float,
    loop: ClosedLoopConfig | None = None,
    config: PlannerConfig | None = None,
    checkpoints: dict | None = None,
) -> dict:
    """What makes the runs of :func:`evaluate` (stored in ``results.json`` as ``"run_key"``; a
    restart into the same folder resumes only when it is equal): the course (name + content
    hash, :func:`_course_identity`), ``seed``, ``laps``, ``replan_period``, every
    :class:`ClosedLoopConfig` field (noise, disturbance, calibration, ...) and the flown
    vehicle's parameters, the planner config (``PlannerConfig()`` when ``None``, so a changed
    default is noticed) and the checkpoints' content hashes. The planner list is not part of it:
    each planner's run depends only on these."""
    loop = replace(loop or ClosedLoopConfig(), laps=laps, replan_period=replan_period)
    key = {
        "course": _course_identity(course),
        "seed": int(seed),
        "laps": int(laps),
        "replan_period": float(replan_period),
        "loop": _canon(loop),
        "vehicle": _canon(load_vehicle(loop.vehicle)),
        "planner_config": _canon(PlannerConfig() if config is None else config),
        "checkpoints": _checkpoint_identity(checkpoints),
    }
    return json.loads(json.dumps(key, allow_nan=False))  # exactly as it reads back from results.json


def _key_differences(mine: dict, theirs) -> list[str]:
    """The fields (``loop.lap_timeout``: one level down) in which two run keys differ."""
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


def _series_readable(path: Path) -> bool:
    """``path`` is a complete, readable ``series_<planner>.npz`` (what :func:`save_series` wrote)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception:  # noqa: BLE001 - missing, truncated, not a zip, a bad member: not finished
        return False
    return {"events", "pos", "vel", "lap", "progress", "clearance"} <= set(arrays)


def _resumable(out: Path, key: dict, names: list, overwrite: bool) -> dict:
    """The finished planners' summaries of ``out/results.json`` if it was written by the same
    :func:`run_key` (``{}`` if there is no such file, with ``overwrite``, or for a file of an
    older version without a ``run_key``, which is replaced as before); ``ValueError`` naming
    the file and the differing fields otherwise."""
    path = out / "results.json"
    if overwrite or not path.is_file():
        return {}
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(
            f"{path}: cannot be read as JSON ({e}); pass overwrite=True (--force) to start afresh, "
            f"or use another output folder"
        ) from None
    if not isinstance(doc, dict) or "run_key" not in doc:
        return {}  # an older results.json (no run_key): not resumable, replaced as before
    diff = _key_differences(key, doc["run_key"])
    if diff:
        raise ValueError(
            f"{path} was written by other arguments (differs in: {', '.join(diff)}); pass "
            f"overwrite=True (--force) to start afresh, or use another output folder"
        )
    done = {}
    for n in names:
        s = (doc.get("planners") or {}).get(n)
        if (
            isinstance(s, dict)
            and isinstance(s.get("laps"), list)
            and len(s["laps"]) == s.get("laps_flown")
            and _series_readable(out / f"series_{n}.npz")
        ):
            done[n] = s
    return done


def _worker(course: Course, name: str, config, checkpoints, loop: ClosedLoopConfig, seed: int):
    """Worker-process entry point: build one planner and fly it (single-threaded torch)."""
    torch.set_num_threads(1)
    planner = make_planner(name, course, config, checkpoints, vehicle=loop.vehicle)
    return name, run_closed_loop(course, planner, loop, seed=seed), planner.config.obstacle_margin


def evaluate(
    course: Course,
    laps: int,
    planners: Sequence[str] = ("risk", "no-risk"),
    seed: int = 0,
    replan_period: float = 1.0,
    out: str | os.PathLike | None = None,
    config: PlannerConfig | None = None,
    loop: ClosedLoopConfig | None = None,
    checkpoints: dict | None = None,
    figures: bool = True,
    workers: int = 1,
    on_lap: Callable[[str, object], None] | None = None,
    on_run: Callable[[str, ClosedLoopResult], None] | None = None,
    meta: dict | None = None,
    backend=None,
    overwrite: bool = False,
) -> dict:
    """Fly every planner ``laps`` laps on ``course`` with the same noise ``seed`` (paired runs).

    Returns ``{"course", "seed", "laps", "replan_period", "loop", "run_key", "complete",
    "requested", "planners": {name: summary}}`` (the ``results.json`` schema; see
    :meth:`ClosedLoopResult.summary` and :func:`run_key`), plus the entries of ``meta``. With
    ``out`` (checked writable before anything is built or flown: :func:`check_output_dir`) it
    also writes ``results.json``, ``series_<planner>.npz`` and the figures there.
    ``results.json`` is replaced at once by one with ``"complete": false`` and the
    ``requested`` planners (an older file never looks current), rewritten after every lap
    (``"in_progress"``: the laps so far of the planner being flown; in-process runs only) and
    every planner, and gets ``"complete": true`` at the end. On Ctrl-C it is rewritten with what
    finished and :class:`EvaluationInterrupted` says what was kept.

    Resuming: if ``out/results.json`` exists and was written with the same :func:`run_key`
    (course content, seed, laps, replan period, loop settings, planner config, checkpoints),
    every requested planner it records as finished (its whole summary, and its
    ``series_<planner>.npz`` readable) is kept and not flown again; only the others are flown,
    then the report is completed and the figures are drawn from all runs (the kept ones from
    their saved series, :func:`sim.plots.load_runs`). Finished planners that are not requested
    now are left out of the new report. The per-lap ``in_progress`` data of an unfinished
    planner is not resumed: that planner is flown again from its first lap. A ``results.json``
    written with another ``run_key`` is refused (``ValueError`` naming the file and the
    differing fields) unless ``overwrite=True`` (``--force``: start afresh); one without a
    ``run_key`` (an older version) is replaced. ``on_run`` / ``on_lap`` are called only for
    the planners flown.

    ``workers > 1`` (or a :mod:`sim.backends` ``backend``) flies the planners in parallel
    processes (:func:`fan_out`; same results: every run is seeded); ``on_lap`` is then not
    called, ``on_run`` is called per finished planner in both cases.
    """
    names = list(dict.fromkeys(planners))
    for n in names:
        if n not in PLANNERS:
            raise ValueError(f"unknown planner {n!r}; choose from {', '.join(PLANNERS)}")
    if not names:
        raise ValueError("planners must name at least one planner")
    workers = validate.integer(workers, "workers", min=1)
    overwrite = validate.boolean(overwrite, "overwrite")
    out = check_output_dir(out) if out is not None else None
    loop = replace(loop or ClosedLoopConfig(), laps=laps, replan_period=replan_period)
    key = run_key(course, seed, laps, replan_period, loop, config, checkpoints)
    kept = _resumable(out, key, names, overwrite) if out is not None else {}
    todo = [n for n in names if n not in kept]
    # built here first: a missing or broken checkpoint fails before any flight; the planners
    # are built for the vehicle that is flown
    built = {n: make_planner(n, course, config, checkpoints, vehicle=loop.vehicle) for n in todo}
    horizon = min((p.config.horizon for p in built.values()), default=float("inf"))
    if loop.replan_period > horizon:
        raise ValueError(
            f"replan_period must be <= the planner horizon {horizon:g} s (P * T: a plan must "
            f"cover the period it is flown), got {loop.replan_period:g}"
        )
    report = {
        "course": course.name,
        "seed": int(seed),
        "laps": int(laps),
        "replan_period": float(replan_period),
        "loop": loop.describe(),
        **(meta or {}),
        "run_key": key,
        "complete": False,
        "requested": names,
        "planners": dict(kept),
    }
    results: dict[str, ClosedLoopResult] = {}
    in_progress: dict[str, list] = {}

    def write():
        if out is not None:
            doc = dict(report)
            if in_progress:
                doc["in_progress"] = {n: {"laps": laps_} for n, laps_ in in_progress.items()}
            files.write_json_atomic(out / "results.json", doc)

    def finish(res):
        name, r, margin = res
        results[name] = r
        s = r.summary()
        if name == "inflate":
            s["obstacle_margin_m"] = margin
        s.update(region_speeds(course, r))
        report["planners"][name] = s
        in_progress.pop(name, None)
        if out is not None:
            save_series(out / f"series_{name}.npz", r)
        write()
        if on_run is not None:
            on_run(name, r)

    def fly_here(n):  # in this process: the planner built above, laps written as they end
        def lap_done(m):
            in_progress.setdefault(n, []).append(asdict(m))
            write()
            if on_lap is not None:
                on_lap(n, m)

        return n, run_closed_loop(course, built[n], loop, seed=seed, on_lap=lap_done), built[n].config.obstacle_margin

    write()  # the fresh, incomplete file (with the kept planners) replaces any older results.json at once
    try:
        if workers == 1 and backend is None:
            fan_out(fly_here, [(n,) for n in todo], 1, finish)
        elif todo:  # each worker builds its own planner (cheaper than pickling the ESDF across)
            fan_out(
                _worker, [(course, n, config, checkpoints, loop, seed) for n in todo], workers, finish, backend=backend
            )
    except KeyboardInterrupt:
        write()
        raise EvaluationInterrupted(_kept_message(out, names, report["planners"], in_progress)) from None
    report["planners"] = {n: report["planners"][n] for n in names}
    report["complete"] = True
    if out is not None and figures:
        from .plots import load_runs, plot_all

        if kept:  # the kept runs from their saved series (the file on disk lists every planner by now)
            saved = load_runs(out)[1]
            results.update({n: saved[n] for n in kept})
        report["figures"] = [str(p) for p in plot_all(course, {n: results[n] for n in names}, out)]
    write()
    return report


def _kept_message(out, names, finished: dict, in_progress: dict) -> str:
    if out is None:
        return "interrupted; nothing was written (no output folder)"
    done = [n for n in names if n in finished]
    part = [f"{len(v)} lap(s) of {n}" for n, v in in_progress.items() if v]
    kept = ", ".join(([f"finished planner(s) {', '.join(done)}"] if done else []) + part) or "no finished lap"
    return (
        f'interrupted; kept {kept} in {out / "results.json"} (marked "complete": false; '
        f"{len(done)} of {len(names)} planners finished)"
    )


def region_speeds(course: Course, r: ClosedLoopResult) -> dict:
    """Mean true speed inside each named region of the course (e.g. corridor C of paper_sim)."""
    out = {}
    for reg in getattr(course, "regions", ()):
        inside = reg.contains(r.series["pos"])
        if inside.any():
            speed = np.linalg.norm(r.series["vel"][inside], axis=1)
            out.setdefault("region_mean_speed", {})[reg.name] = float(speed.mean())
    return out


def format_table(report: dict) -> str:
    """The per-planner table printed by ``risk-mppi evaluate``."""
    head = (
        "planner",
        "laps",
        "coll.",
        "coll/lap",
        "lap time s",
        "mean v",
        "max v",
        "min clear. m",
        "lat. med ms",
        "lat. p95 ms",
        "infeas.",
    )
    rows = []
    for name, s in report["planners"].items():
        lat = s["planner_latency_ms"]
        f = lambda x, fmt: "-" if x is None else format(x, fmt)
        rows.append(
            (
                name,
                f"{s['laps_completed']}/{s['laps_flown']}",
                str(s["collisions"]),
                f(s["collisions_per_lap"], ".2f"),
                f(s["mean_lap_time_s"], ".2f"),
                f(s["mean_speed"], ".2f"),
                f(s["max_speed"], ".2f"),
                f(s["min_clearance_m"], ".3f"),
                f(lat["median"], ".0f"),
                f(lat["p95"], ".0f"),
                str(s["infeasible_plans"]),
            )
        )
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]
    line = lambda cells: "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths)))
    return "\n".join([line(head), line(["-" * w for w in widths])] + [line(r) for r in rows])
