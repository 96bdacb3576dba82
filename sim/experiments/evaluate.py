"""Closed-loop evaluation: the paper's experiments (Sec. V, VI) as one function.

:func:`evaluate` flies each planner (:mod:`sim.loop.planners`) on the same course with
the same noise seed (paired runs), N laps each, and returns / writes the per-planner metrics
(``results.json``), the time series (``series_<planner>.npz``), the replay files for
``risk-mppi render`` (``replay_<planner>.npz``, :mod:`sim.experiments.replay`) and the paper-like figures
(:mod:`sim.experiments.plots`). :func:`evaluate_spec` does the same for a
:class:`~sim.experiments.spec.RunSpec` built by the caller (the suites do).

Flights in lockstep (``lockstep=True``, the default): the planners flown are flown together, at
most ``batch`` at a time, in one simulator batch (:func:`sim.loop.lockstep.run_flights`: every
result, saved flight state and file bit for bit what one at a time gives, timing fields aside; a
planner resumed from a flight state flies alone). With ``workers > 1`` the planners are split into
one lockstep group per task (``ceil(planners / workers)`` each, at most ``batch``: :func:`groups`),
so every worker has work; with a backend (``--ray``) the same with its
:meth:`~sim.loop.backends.Backend.slots` (a cluster's CPUs) for the workers.
``lockstep=False``: one planner after the other (one per task).
"""

from __future__ import annotations

import copy
import json
import os
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from risk_models import files
from torch_mppi import validate
from torch_mppi.planner import PlannerConfig

from ..courses import Course
from ..loop.backends import fan_out, task_slots
from ..loop.closed_loop import ClosedLoopConfig, ClosedLoopResult, check_timing, run_closed_loop
from ..loop.lockstep import run_flights
from ..loop.planners import make_planner, planner_names
from ..loop.stats import with_paired_ratios
from . import plots
from .outdir import (
    check_output_dir,
    finished_planners,
    flight_state_path,
    flight_states,
    key_differences,
    remove_flight_state,
    remove_flight_states,
    run_key,
    save_flight_state,
    save_series,
    saved_laps,
)
from .replay import replay_path, save_replay
from .spec import RunSpec

__all__ = [
    "evaluate",
    "evaluate_spec",
    "EvaluationInterrupted",
    "region_speeds",
    "DEFAULT_BATCH",
    "MAX_BATCH",
    "groups",
]

#: flights per lockstep batch by default (``--batch``), and the most allowed
DEFAULT_BATCH, MAX_BATCH = 16, 1024


def groups(names: Sequence, batch: int, tasks: int = 1) -> list[list]:
    """``names`` cut into consecutive groups flown together: ``ceil(len / tasks)`` each (so
    ``tasks`` workers all get work), at most ``batch``."""
    names = list(names)
    size = max(1, min(batch, -(-len(names) // max(1, tasks))))
    return [names[k : k + size] for k in range(0, len(names), size)]


class EvaluationInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`evaluate`; its message says truthfully what was kept on disk."""


def evaluate(
    course: Course,
    laps: int,
    planners: Sequence[str] = ("risk", "no-risk"),
    seed: int = 0,
    replan_period: float | None = None,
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
    afresh_if_only: Sequence[str] = (),
    lockstep: bool = True,
    batch: int = DEFAULT_BATCH,
) -> dict:
    """Fly every planner ``laps`` laps on ``course`` with the same noise ``seed`` (paired runs):
    :func:`evaluate_spec` of ``RunSpec.build(course, laps, replan_period, loop=loop,
    config=config, checkpoints=checkpoints, seed=seed)``. ``laps`` and ``replan_period`` (when
    not ``None``) replace the fields of ``loop`` (default ``ClosedLoopConfig()``) of the same
    names; ``config`` (default ``PlannerConfig()``) is the planner preset, built for the flown
    vehicle (``loop.vehicle``)."""
    spec = RunSpec.build(course, laps, replan_period, loop=loop, config=config, checkpoints=checkpoints, seed=seed)
    return evaluate_spec(
        spec,
        planners,
        out=out,
        figures=figures,
        workers=workers,
        on_lap=on_lap,
        on_run=on_run,
        meta=meta,
        backend=backend,
        overwrite=overwrite,
        afresh_if_only=afresh_if_only,
        lockstep=lockstep,
        batch=batch,
    )


def evaluate_spec(
    spec: RunSpec,
    planners: Sequence[str] = ("risk", "no-risk"),
    out: str | os.PathLike | None = None,
    figures: bool = True,
    workers: int = 1,
    on_lap: Callable[[str, object], None] | None = None,
    on_run: Callable[[str, ClosedLoopResult], None] | None = None,
    meta: dict | None = None,
    backend=None,
    overwrite: bool = False,
    afresh_if_only: Sequence[str] = (),
    lockstep: bool = True,
    batch: int = DEFAULT_BATCH,
) -> dict:
    """Fly every planner of ``planners`` on the run ``spec`` (paired: the same course, loop and seed).

    Returns ``{"course", "seed", "laps", "replan_period", "loop", "run_key", "complete",
    "requested", "planners": {name: summary}}`` (the ``results.json`` schema; see
    :meth:`ClosedLoopResult.summary` and :func:`~sim.experiments.outdir.run_key`; each summary
    also holds ``lap_time_ratio_all_laps``, its mean lap time over all completed laps against
    every other planner of the report, :func:`sim.loop.stats.with_paired_ratios`), plus the
    entries of ``meta``. With ``out`` (checked writable before anything is built or flown:
    :func:`~sim.experiments.outdir.check_output_dir`) it also writes ``results.json``,
    ``series_<planner>.npz``, ``replay_<planner>.npz``, a copy of the course file (``course.toml``)
    and the figures there. ``results.json`` is replaced at once by one with ``"complete": false``
    and the ``requested`` planners (an older file never looks current), rewritten after every lap
    (``"in_progress"``: the laps so far of the planner being flown; in-process runs only) and every
    planner, and gets ``"complete": true`` at the end. On Ctrl-C it is rewritten with what finished
    and :class:`EvaluationInterrupted` says what was kept.

    Resuming: if ``out/results.json`` exists and was written with the same run key (course content,
    seed, laps, replan period, loop settings, planner preset, checkpoints), every requested planner
    it records as finished (:func:`~sim.experiments.outdir.finished_planners`) is kept and not flown
    again; only the others are flown, then the report is completed and the figures are drawn from
    all runs (the kept ones from their saved series, :func:`sim.experiments.plots.load_runs`).
    Finished planners that are not requested now are kept too (a rerun with another ``planners``
    list adds to the finished ones; ``requested`` says what this call asked for). An unfinished
    planner goes on from its last finished lap: flown in this process, its whole flight state is
    saved at every lap boundary (``flight_<planner>.safetensors``,
    :func:`~sim.experiments.outdir.save_flight_state`; before the lap enters ``in_progress``), and a
    rerun resumes it there, bit-identical to an uninterrupted run (timing aside) where the loop is
    reproducible; the file is removed when the planner finishes. Such a file that is cut off,
    corrupt, of another planner or saved with another run key is refused (``ValueError`` naming it),
    never flown over. A ``results.json`` written with another run key is refused (``ValueError``
    naming the file and the differing fields) unless ``overwrite=True`` (``--force``: start afresh,
    the saved flights removed); one without a ``run_key`` (an older version) is replaced, and so is
    one that differs only in fields of ``afresh_if_only`` (run-key fields such as
    ``"planner_config"`` or ``"course.sha256"``: the demo's, which a new version of the code
    changes, not its user).
    ``on_run`` / ``on_lap`` are called only for the planners flown.

    ``workers > 1`` (or a :mod:`sim.loop.backends` ``backend``) flies the planners in
    parallel processes (:func:`~sim.loop.backends.fan_out`; same results: every run is
    seeded); ``on_lap`` is then not called, ``on_run`` is called per finished planner in both cases;
    a task resumes from a saved flight state too, but saves none (it is resumed as a whole).

    ``lockstep``, ``batch``: flights in lockstep (module doc; ``False``: one after the other).
    """
    names = planner_names(planners)
    workers = validate.integer(workers, "workers", min=1)
    lockstep, batch = validate.boolean(lockstep, "lockstep"), validate.integer(batch, "batch", min=1, max=MAX_BATCH)
    overwrite = validate.boolean(overwrite, "overwrite")
    _check_backend(backend)  # before any folder or flight
    out = check_output_dir(out) if out is not None else None
    key = run_key(spec)
    afresh_if_only = tuple(afresh_if_only)
    kept = _resumable(out, key, names, overwrite, afresh_if_only) if out is not None else None
    todo = [n for n in names if n not in (kept or {})]
    states = flight_states(out, key, todo) if kept is not None else {}  # a bad file is refused here
    run = _Evaluation(spec, names, out, key, kept or {}, meta, on_lap, on_run, states)
    if out is not None and kept is None:
        remove_flight_states(out)  # started afresh: no older flight is resumed later
    run.write()  # the fresh, incomplete file (with the kept planners) replaces any older results.json at once
    if out is not None:
        _keep_course(out, spec.course)
    run.fly(workers, backend, batch if lockstep else 1)
    return run.finish(figures)


def _check_backend(backend) -> None:
    """TypeError unless ``backend`` is None or has the contract's ``imap_unordered`` and ``slots``
    (a backend written before ``slots()`` joined it)."""
    if backend is not None and not all(callable(getattr(backend, m, None)) for m in ("imap_unordered", "slots")):
        validate.fail("backend", "None or a Backend (imap_unordered and slots)", type(backend).__name__, TypeError)


def _keep_course(out: Path, course: Course) -> None:
    """A copy of the course file in ``out`` (:data:`sim.experiments.plots.COURSE_FILE`): ``risk-mppi
    plot`` redraws from it wherever the course came from (a path, a generated file)."""
    src = Path(course.path) if course.path is not None else None
    if src is not None and src.is_file():
        files.write_bytes_atomic(out / plots.COURSE_FILE, src.read_bytes())


def _resumable(out: Path, key: dict, names: list, overwrite: bool, afresh_if_only=()) -> dict:
    """The finished planners' summaries of ``out/results.json`` if it was written by the same
    run key (``None``: start afresh, if there is no such file, with ``overwrite``, or for a file
    of an older version without a ``run_key``, which is replaced as before); ``ValueError`` naming
    the file and the differing fields otherwise."""
    path = out / "results.json"
    if overwrite or not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(
            f"{path}: cannot be read as JSON ({e}); pass --force to start afresh, or use another output folder"
        ) from None
    if not isinstance(doc, dict) or "run_key" not in doc:
        return None  # an older results.json (no run_key): not resumable, replaced as before
    diff = key_differences(key, doc["run_key"])
    if diff and all(d in afresh_if_only or d.split(".")[0] in afresh_if_only for d in diff):
        return None  # e.g. the demo after an upgrade: started afresh
    if diff:
        raise ValueError(
            f"{path} was written by other arguments (differs in: {', '.join(diff)}); pass "
            f"--force to start afresh, or use another output folder"
        )
    before = doc.get("planners") if isinstance(doc.get("planners"), dict) else {}
    return finished_planners(out, before, list(before) + [n for n in names if n not in before], replay=True)


def _worker(spec: RunSpec, names: list, resume: list):
    """Worker-process entry point: build the planners ``names`` and fly them in lockstep
    (single-threaded torch; one planner: alone), each from its flight state in ``resume`` if
    given (no checkpoints are saved there: a task is resumed whole). Returns one
    ``(name, result, obstacle margin)`` per planner."""
    torch.set_num_threads(1)
    planners = [make_planner(n, spec.course, spec.planner_config, spec.checkpoints) for n in names]
    results = run_flights(spec.course, planners, spec.loop, spec.seed, resume=resume, closed_loop=run_closed_loop)
    return [(n, r, p.config.obstacle_margin) for n, r, p in zip(names, results, planners)]


class _Evaluation:
    """One call of :func:`evaluate_spec`: the report being written, the planners built here."""

    def __init__(self, spec: RunSpec, names, out, key, kept, meta, on_lap, on_run, states):
        self.spec, self.names, self.out, self.kept = spec, names, out, kept
        self.on_lap, self.on_run, self.key, self.states = on_lap, on_run, key, states
        self.todo = [n for n in names if n not in kept]
        self.order = list(kept) + self.todo  # every planner of the report: the kept ones first, in their order
        # built here first: a missing or broken checkpoint fails before any flight
        self.built = {n: make_planner(n, spec.course, spec.planner_config, spec.checkpoints) for n in self.todo}
        horizon = min((p.config.horizon for p in self.built.values()), default=float("inf"))
        check_timing(spec.loop.replan_period, spec.loop.latency_s, 1.0 / spec.vehicle.control_rate, horizon)
        self.report = {
            "course": spec.course.name,
            "seed": int(spec.seed),
            "laps": int(spec.loop.laps),
            "replan_period": float(spec.loop.replan_period),
            "loop": spec.loop.describe(),
            **(meta or {}),
            "run_key": key,
            "complete": False,
            "requested": names,
            "planners": dict(kept),
        }
        self.results: dict[str, ClosedLoopResult] = {}
        # the laps of the planners resumed from a flight state (results.json shows them at once)
        self.in_progress: dict[str, list] = {n: copy.deepcopy(s["laps"]) for n, s in states.items()}

    def write(self) -> None:
        if self.out is not None:
            doc = dict(self.report)
            if self.in_progress:
                doc["in_progress"] = {n: {"laps": laps} for n, laps in self.in_progress.items()}
            files.write_json_atomic(self.out / "results.json", doc)

    def done(self, res) -> None:
        """One planner's run is in: its summary into the report, its series on disk."""
        name, r, margin = res
        self.results[name] = r
        s = r.summary()
        if name == "inflate":
            s["obstacle_margin_m"] = margin
        s.update(region_speeds(self.spec.course, r))
        self.report["planners"][name] = s
        self.report["planners"] = with_paired_ratios(self.report["planners"], self.report["course"])
        self.in_progress.pop(name, None)
        if self.out is not None:
            save_series(self.out / f"series_{name}.npz", r)
            save_replay(replay_path(self.out, name), r)  # before the summary enters results.json
        self.write()
        if self.out is not None:  # finished: the series holds the run, the flight is not resumed
            remove_flight_state(self.out, name)
        if self.on_run is not None:
            self.on_run(name, r)

    def fly_here(self, names: list) -> None:
        """In this process, together (one planner: alone): the planners built above, each
        reported as it ends (:meth:`done`), laps written as they end (with an output folder, each
        lap boundary's flight state first: results.json never shows a lap that a rerun would not
        resume from)."""

        def lap_done(i, m):
            n = names[i]
            if self.out is None:
                self.in_progress.setdefault(n, []).append(asdict(m))
            self.write()
            if self.on_lap is not None:
                self.on_lap(n, m)

        def checkpoint(i, state):  # before lap_done, once for the laps that closed in one period
            save_flight_state(self.out, names[i], state, self.key)
            self.in_progress[names[i]] = copy.deepcopy(state["laps"])

        planners, spec = [self.built[n] for n in names], self.spec
        run_flights(
            spec.course,
            planners,
            spec.loop,
            spec.seed,
            on_lap=lap_done,
            on_checkpoint=checkpoint if self.out is not None else None,
            resume=[self.states.get(n) for n in names],
            on_result=lambda i, r: self.done((names[i], r, planners[i].config.obstacle_margin)),
            closed_loop=run_closed_loop,  # this module's name: what a caller (a test) may wrap
        )

    def fly(self, workers: int, backend, batch: int) -> None:
        try:
            if workers == 1 and backend is None:
                for group in groups(self.todo, batch):
                    self.fly_here(group)
            elif self.todo:  # each worker builds its own planners (cheaper than pickling the ESDF across)
                tasks = groups(self.todo, batch, task_slots(backend, workers))
                jobs = [(self.spec, g, [self.states.get(n) for n in g]) for g in tasks]
                fan_out(_worker, jobs, workers, lambda rs: [self.done(r) for r in rs], backend=backend)
        except KeyboardInterrupt:
            self.write()
            raise EvaluationInterrupted(self.kept_message()) from None

    def finish(self, figures: bool) -> dict:
        planners = {n: self.report["planners"][n] for n in self.order}
        self.report["planners"] = with_paired_ratios(planners, self.report["course"])  # kept ones included
        self.report["complete"] = True
        if self.out is not None and figures:
            if self.kept:  # the kept runs from their saved series (the file on disk lists every planner by now)
                saved = plots.load_runs(self.out)[1]
                self.results.update({n: saved[n] for n in self.kept})
            runs = {n: self.results[n] for n in self.order}
            self.report["figures"] = [str(p) for p in plots.plot_all(self.spec.course, runs, self.out)]
        self.write()
        return self.report

    def kept_message(self) -> str:
        """What an interrupt leaves on disk (read back from there) and what a rerun does with it."""
        if self.out is None:
            return "interrupted; nothing was written (no output folder)"
        finished = self.report["planners"]
        done = [n for n in self.names if n in finished]
        saved = {n: k for n, k in saved_laps(self.out, [n for n in self.todo if n not in finished]).items() if k}
        laps = self.spec.loop.laps
        part = [f"{k} of {laps} lap(s) of {n} ({flight_state_path(self.out, n).name})" for n, k in saved.items()]
        kept = ", ".join(([f"finished planner(s) {', '.join(done)}"] if done else []) + part) or "no finished lap"
        if done or saved:
            goes_on = "".join(
                f", {n} goes on from lap {k + 1}" if k < laps else f", {n} is only written" for n, k in saved.items()
            )
            rerun = f"rerun the same command to resume (finished planners are not flown again{goes_on})"
        else:
            rerun = "a rerun starts from the first lap"
        return (
            f'interrupted; kept {kept} in {self.out}/ (results.json marked "complete": false; '
            f"{len(done)} of {len(self.names)} planners finished); {rerun}"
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
