"""Evaluation suites: every planner on every course of a generated suite, with intervals.

:func:`run_suite` takes the courses of ``sim.courses.generate.suite_courses(split, K)`` (the
first K seeds of the ``dev`` or ``test`` split per family), flies every planner on every course
with the same noise seed (paired runs: :func:`sim.experiments.evaluate.evaluate_spec`), and writes into ``out``:

* ``<family>-<seed>/`` per course: ``course.toml`` (the generated course), ``results.json``
  (``evaluate``'s schema, plus ``"suite_run"``: the arguments that made it) and
  ``series_<planner>.npz``, all written atomically; ``results.json`` is written (``"complete":
  true``) only when every planner of the course is in; until then ``partial.json`` holds the
  planners finished so far (their series are already written), so a restart flies only the
  missing (course, planner) pairs; it is removed when the course is complete;
* ``suite.json``: the arguments, every course's ``results.json`` content (without the per-lap
  plan ``segments``, which stay in the course's file), and the aggregate
  (:func:`sim.loop.stats.aggregate`), rebuilt from the course files, so a restarted run with the same
  arguments skips the courses already complete in ``out`` (a course made with other
  arguments is an error naming the differing fields, never mixed in; a ``partial.json`` of other
  arguments is ignored and its planners are flown again); :func:`reaggregate` recomputes it from
  the laps it holds (an older ``suite.json`` too: ``benchmarks/recompute_suite.py``);
* planners added: the planner list is no part of the arguments that must match (each (course,
  planner) run depends only on the others). A run with more or other ``planners`` into a suite
  flies, on every course, only the planners it lacks, keeps the runs it holds, and rebuilds every
  course file, the paired ratios, the aggregate and the report with all of them (the planners
  already there first, in their order): what one run with all of them gives for the same seeds
  (as ``evaluate`` adds planners to a finished run). What was added says so: a course file's
  ``added_planners`` lists the planners flown into it after it was complete, ``suite.json``'s
  those added to any course (``[]`` for a suite flown at once);
* ``suite.md``: the aggregate as Markdown tables (:func:`sim.experiments.report.format_markdown`:
  user outcomes first -- lap time over all laps, collisions, stalls, laps with a stall, the
  paired ratio against every other planner -- then stalls by reason and latency percentiles);
* ``paths_<family>.png`` (flown paths per course, collisions as red dots) and ``rates.png``
  (collisions per lap and the lap-time ratio per family, with 95 % intervals):
  :func:`sim.experiments.plots.plot_suite`.

The unit of work (a :mod:`sim.loop.backends` task) is a group of (course, planner) runs of one
course (all the planners it lacks, at most ``batch``, flown in lockstep, cut into several groups
when fewer courses are left to fly than the workers or the backend's ``slots()``; one run with
``lockstep=False``): every planner of a course flies with the course's noise seed
``SeedSequence([seed, family index, course seed])`` (one 32-bit word): paired across planners,
independent across courses; the driver assembles each course's ``results.json`` from its
planners' runs. Sensitivity points: ``vehicle_radius``
(the loop's :class:`~sim.vehicle.VehicleParams` with that collision radius, so the simulated
collision sphere and the planner's radius agree) and ``noise_scale`` (scales the odometry noise's
standard deviations; delays and rates unchanged). The courses themselves are generated at the
generator's default radius, so every sensitivity point flies the same courses.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import fields, replace
from pathlib import Path

import numpy as np

from risk_models import files
from torch_mppi import validate
from torch_mppi.planner import PlannerConfig

from ..courses.generate import FAMILIES, generate, generate_course, suite_courses, write_course
from ..loop.backends import fan_out, task_slots
from ..loop.closed_loop import ClosedLoopConfig
from ..loop.planners import planner_names
from ..loop.stats import aggregate, refreshed_summary, with_paired_ratios
from ..sensors import OdometryNoise
from ..vehicle import load_vehicle
from . import plots
from .evaluate import DEFAULT_BATCH, MAX_BATCH, evaluate_spec, groups
from .outdir import (
    check_output_dir,
    finished_planners,
    key_differences,
    read_json_object,
    save_series,
    series_arrays,
)
from .report import format_markdown
from .spec import RunSpec, loop_config

__all__ = [
    "SUITE_SCHEMA",
    "run_suite",
    "course_dir_name",
    "course_noise_seed",
    "scaled_noise",
    "write_vehicle_toml",
    "unplannable_goal",
    "reaggregate",
    "kept_on_disk",
]

SUITE_SCHEMA = 1


def course_dir_name(family: str, seed: int) -> str:
    return f"{family}-{int(seed)}"


def course_noise_seed(seed: int, family: str, course_seed: int) -> int:
    """The noise seed every planner flies course ``(family, course_seed)`` with."""
    ss = np.random.SeedSequence([int(seed), FAMILIES.index(family), int(course_seed)])
    return int(ss.generate_state(1)[0])


def scaled_noise(noise: OdometryNoise | None, scale: float) -> OdometryNoise | None:
    """``noise`` with its standard deviations (position, velocity, attitude, body rate) times
    ``scale``; delays and rates unchanged."""
    scale = validate.number(scale, "noise_scale", nonneg=True)
    if noise is None or scale == 1.0:
        return noise
    return replace(noise, **{k: getattr(noise, k) * scale for k in ("position", "velocity", "attitude", "body_rate")})


def write_vehicle_toml(vehicle, path, collision_radius: float) -> str:
    """Write the parameters of ``vehicle`` (name or path) with ``collision_radius`` replaced to
    ``path`` (atomically) and return the spec ``"PATH:table"`` for
    :func:`sim.vehicle.load_vehicle` (the table keeps the vehicle's name, so its controller
    gains are still found): a vehicle variant as a file, for tools that take a vehicle path.
    Suites pass the variant itself (a :class:`~sim.vehicle.VehicleParams`)."""
    params = load_vehicle(vehicle)
    r = validate.number(collision_radius, "vehicle_radius", positive=True, max=1.0)

    def value(v):
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (tuple, list)):
            return "[" + ", ".join(repr(float(x)) for x in v) + "]"
        return repr(float(v))

    lines = [f"# {params.name} with collision_radius = {r!r} m (written by sim.suite)", f"[{params.name}]"]
    for f in fields(params):
        if f.name != "name":
            lines.append(f"{f.name} = {value(r if f.name == 'collision_radius' else getattr(params, f.name))}")
    files.write_text_atomic(path, "\n".join(lines) + "\n")
    spec = f"{Path(path)}:{params.name}"
    got = load_vehicle(spec)
    if got != replace(params, collision_radius=r):  # pragma: no cover - a writer bug
        raise RuntimeError(f"{path}: the written vehicle does not read back as written")
    return spec


def unplannable_goal(family: str, seed: int, difficulty: float, config: PlannerConfig | None, vehicle) -> str | None:
    """Why the planner (``config``, default ``PlannerConfig()``, with ``vehicle``'s radius) cannot
    plan to some goal of the generated course, or ``None``: planners that need the geodesic
    cost-to-go (goal metric, warm-start candidates or recovery) refuse a goal inside the
    obstacles inflated by ``radius + geodesic_margin``."""
    cfg = (PlannerConfig() if config is None else config).for_vehicle(load_vehicle(vehicle))
    if not (cfg.goal_metric == "geodesic" or cfg.warm_start_candidates or cfg.recovery):
        return None
    course = generate_course(family, seed, difficulty)
    for g in course.goals:
        try:
            course.world.cost_to_go(
                tuple(float(v) for v in g),
                resolution=cfg.geodesic_resolution,
                margin=cfg.geodesic_margin,
                radius=cfg.vehicle_radius,
            )
        except ValueError as e:
            return f"radius {cfg.vehicle_radius:g} m: {e}"
    return None


def _plain(x):
    """``x`` as it reads back from JSON (for comparing suite keys)."""
    return json.loads(json.dumps(files.to_json(x)))


def _fly_run(
    family: str,
    course_seed: int,
    difficulty: float,
    names: list,
    loop: ClosedLoopConfig,
    config: PlannerConfig,
    checkpoints: dict,
    seed: int,
    meta: dict,
) -> tuple:
    """The (course, planner) runs of a group of planners of one course (a
    :mod:`sim.loop.backends` task, via :func:`~sim.loop.backends.fan_out`): generate the course,
    fly the planners ``names`` on it with the course's noise ``seed``, together in lockstep
    (:func:`sim.loop.lockstep.run_flights`; one planner: alone). Writes nothing (a worker may be
    on another machine): returns ``(family, course seed, names, evaluate's report of them,
    {name: series arrays})``."""
    spec = RunSpec(generate_course(family, course_seed, difficulty), loop, config, checkpoints, seed)
    runs = {}
    report = evaluate_spec(
        spec,
        names,
        figures=False,
        meta=meta,
        on_run=lambda n, r: runs.__setitem__(n, series_arrays(r)),
        batch=max(1, len(names)),
    )
    return family, course_seed, names, report, runs


def _course_report(base: dict, names: list, planners: dict, key: dict) -> dict:
    """A course's complete ``results.json`` from one of its one-planner reports (``base``: the
    fields common to all planners of the course; or the course's earlier ``results.json``, when
    planners are added to it) and every planner's summary, in ``names`` order, with the paired
    ratios between them (as :func:`~sim.experiments.evaluate.evaluate_spec`); ``suite_run``: the
    suite arguments ``key`` of this run (every planner)."""
    return {
        **{k: v for k, v in base.items() if k not in ("requested", "planners", "complete")},
        **({"suite_run": key} if "suite_run" in base else {}),
        "complete": True,
        "requested": list(names),
        "planners": with_paired_ratios({n: planners[n] for n in names}, base["course"]),
    }


def _added(done: dict, names: list) -> list[str]:
    """The planners added to the complete course ``done`` (its ``results.json``): those it
    records as added by earlier runs, then those of ``names`` it lacks (flown now)."""
    before = [n for n in done.get("added_planners") or () if isinstance(n, str)]
    held = done.get("planners") if isinstance(done.get("planners"), dict) else {}
    return before + [n for n in names if n not in held and n not in before]


def _same_suite(key: dict, other) -> bool:
    """``other`` (a stored ``suite_run``) holds the suite arguments ``key``, whatever its planners:
    the planner list is no part of a run's identity (each (course, planner) run depends only on
    the rest), so a suite's planners can be added to."""
    return isinstance(other, dict) and {k: v for k, v in other.items() if k != "planners"} == {
        k: v for k, v in key.items() if k != "planners"
    }


def _read_partial(d: Path, key: dict, names: list) -> tuple[dict | None, dict]:
    """``(base report, {planner: summary})`` of the planners of ``d/partial.json`` finished with
    the same suite arguments (:func:`~sim.experiments.outdir.finished_planners`); ``(None, {})``
    if there is none, it is unreadable or of other arguments (those planners are flown again)."""
    path = d / "partial.json"
    if not path.is_file():
        return None, {}
    try:
        doc = read_json_object(path)
    except ValueError:
        return None, {}
    base = doc.get("report")
    if not _same_suite(key, doc.get("suite_run")) or not isinstance(base, dict):
        return None, {}
    if not _same_suite(key, base.get("suite_run")):
        return None, {}
    return base, finished_planners(d, doc.get("planners"), names)


def _finished(path: Path, key: dict) -> dict | None:
    """The course's results if ``path`` is a complete run of the same suite arguments (its
    planners may be fewer or others: :func:`_same_suite`); ``None`` if it is missing or
    incomplete (the course is flown again); ValueError naming the differing fields if it is
    complete but was made with other arguments."""
    if not path.is_file():
        return None
    doc = read_json_object(path)
    if not doc.get("complete"):
        return None
    if not _same_suite(key, doc.get("suite_run")):
        diff = [f for f in key_differences(key, doc.get("suite_run") or {}) if f != "planners"]
        raise ValueError(
            f"{path} was made with other arguments (differs in: {', '.join(diff) or 'suite_run'}); "
            f"use another --out folder or remove it"
        )
    return doc


def _all_planners(out: Path, courses: list[tuple], key: dict, names: list) -> list[str]:
    """The planners of a run into ``out``: those of every course already complete there with the
    same suite arguments, in their order, then the requested ``names`` not among them (as
    evaluate adds planners to a finished run). ValueError (:func:`_finished`), before anything
    is flown, for a course made with other arguments."""
    union: list[str] = []
    for family, cseed, _ in courses:
        doc = _finished(out / course_dir_name(family, cseed) / "results.json", key)
        if doc is not None and isinstance(doc.get("planners"), dict):
            union += [n for n in doc["planners"] if n not in union]
    return planner_names(union + [n for n in names if n not in union])


def _without_segments(report: dict) -> dict:
    """``report`` without the per-lap plan ``segments`` (bulky: start states and waypoints of
    every plan; they stay in the course's own ``results.json``)."""
    planners = {
        n: {**p, "laps": [{k: v for k, v in l.items() if k != "segments"} for l in p.get("laps", [])]}
        for n, p in report.get("planners", {}).items()
    }
    return {**report, "planners": planners}


def run_suite(
    split: str,
    courses_per_family: int,
    out,
    planners: Sequence[str] = ("risk", "no-risk"),
    laps: int = 1,
    seed: int = 0,
    workers: int = 1,
    families: Sequence[str] | None = None,
    difficulty: float | None = None,
    vehicle_radius: float | None = None,
    noise_scale: float = 1.0,
    replan_period: float | None = None,
    loop: ClosedLoopConfig | None = None,
    config: PlannerConfig | None = None,
    checkpoints: dict | None = None,
    figures: bool = True,
    on_course: Callable[[str, int, dict, bool], None] | None = None,
    backend=None,
    lockstep: bool = True,
    batch: int = DEFAULT_BATCH,
) -> dict:
    """Fly ``planners`` on every course of suite ``split`` (see the module doc); returns the
    ``suite.json`` document plus ``"this_run"`` (not written): ``flown``, the (course, planner) runs
    this call flew, and ``added``, the planners it put into courses complete without them. ``laps`` and
    ``replan_period`` (when not ``None``) replace the fields of ``loop`` of the same names
    (:func:`sim.experiments.spec.loop_config`); ``config`` (default ``PlannerConfig()``) is the
    planner preset. ``on_course(family, seed, report, skipped)`` is called per course when it is
    complete (``skipped``: it was already complete in ``out``). Tasks are fanned out to ``workers``
    processes or a :mod:`sim.loop.backends` ``backend`` (:func:`~sim.loop.backends.fan_out`); the
    workers return their results and this process writes every file: each run's series and
    ``partial.json`` as it arrives, the course's ``results.json`` when its last planner is in.
    ``lockstep`` (default True): the planners a course lacks go to a task together (at most
    ``batch`` per task) and fly there in one simulator batch (:func:`sim.loop.lockstep.run_flights`;
    the same results and files as ``lockstep=False``, one task per (course, planner) run, timing
    fields aside)."""
    names = planner_names(planners)
    lockstep = validate.boolean(lockstep, "lockstep")
    batch = validate.integer(batch, "batch", min=1, max=MAX_BATCH)
    families = tuple(FAMILIES if families is None else families)
    courses = suite_courses(split, courses_per_family, difficulty, families)
    laps = validate.integer(laps, "laps", min=1)
    seed = validate.integer(seed, "seed", min=0)
    workers = validate.integer(workers, "workers", min=1)
    noise_scale = validate.number(noise_scale, "noise_scale", nonneg=True, max=100.0)
    out = check_output_dir(out)
    loop = loop_config(loop, laps, replan_period)
    loop = replace(loop, noise=scaled_noise(loop.noise, noise_scale))
    if vehicle_radius is not None:  # the simulated sphere and the planner's radius agree (RunSpec)
        r = validate.number(vehicle_radius, "vehicle_radius", positive=True, max=1.0)
        loop = replace(loop, vehicle=replace(load_vehicle(loop.vehicle), collision_radius=r))
    args = {
        "schema": SUITE_SCHEMA,
        "suite": split,
        "courses_per_family": int(courses_per_family),
        "families": list(families),
        "difficulty": difficulty,
        "planners": names,
        "laps": loop.laps,
        "seed": seed,
        "replan_period": loop.replan_period,
        "vehicle_radius_m": load_vehicle(loop.vehicle).collision_radius,
        "noise_scale": noise_scale,
        "loop": {**loop.describe(), "physical": loop.physical, "lap_timeout": loop.lap_timeout},
        "planner_config": None if config is None else config.flat(),
        "checkpoints": {k: str(v) for k, v in sorted((checkpoints or {}).items())},
    }
    # a vehicle radius other than the one the courses were generated for may put a goal inside
    # the planner's inflated obstacles: such courses are excluded for every planner (paired), by
    # geometry alone, before anything is flown, and listed in suite.json / suite.md
    excluded = [] if vehicle_radius is None else _unplannable(courses, config, loop.vehicle)
    gone = {(e["family"], e["seed"]) for e in excluded}
    courses = [c for c in courses if (c[0], c[1]) not in gone]
    preset = PlannerConfig() if config is None else config
    # planners added to a finished suite: only they are flown, the report covers them all
    names = args["planners"] = _all_planners(out, courses, _plain(args), names)
    run = _SuiteRun(out, _plain(args), names, on_course, batch if lockstep else 1)
    run.fly(courses, (loop, preset, checkpoints or {}, seed), workers, backend)
    doc = _write_suite(out, args, courses, excluded, figures)
    return {**doc, "this_run": {"flown": run.flown, "added": run.added}}


def _unplannable(courses: list[tuple], config: PlannerConfig | None, vehicle) -> list[dict]:
    """The courses of ``courses`` (``(family, seed, difficulty)``) with a goal the planner
    cannot plan to (:func:`unplannable_goal`), each ``{"family", "seed", "dir", "reason"}``."""
    return [
        {"family": f, "seed": c, "dir": course_dir_name(f, c), "reason": why}
        for f, c, d in courses
        if (why := unplannable_goal(f, c, d, config, vehicle)) is not None
    ]


class _SuiteRun:
    """The (course, planner) runs of one :func:`run_suite` call: which are flown, and the files
    written as they arrive (series and ``partial.json`` per run, ``results.json`` per course)."""

    def __init__(self, out: Path, key: dict, names: list, on_course, batch: int = 1):
        self.out, self.key, self.names, self.on_course = out, key, names, on_course
        self.batch = batch  # planners of a course per task (flown in lockstep)
        self.reports: dict[tuple, dict] = {}  # complete courses
        self.partial: dict[tuple, dict] = {}  # unfinished courses: {"base", "planners", "difficulty"}
        self.added: list[str] = []  # the planners this run puts into courses that were complete
        self.flown = 0  # the (course, planner) runs this run flew

    def jobs(self, courses: list[tuple], settings: tuple, slots: int = 1) -> list[tuple]:
        """The tasks for the runs not yet in ``out`` (``settings``: loop, preset, checkpoints,
        suite seed); complete courses are reported to ``on_course`` as skipped. A course's
        missing planners are cut into as many groups as it takes for ``slots`` workers to all
        get work (fewer courses to fly than workers: several tasks per course; :func:`groups`)."""
        loop, preset, checkpoints, seed = settings
        pending = []
        for family, cseed, diff in courses:
            d = self.out / course_dir_name(family, cseed)
            done = _finished(d / "results.json", self.key)
            base, kept = _read_partial(d, self.key, self.names)
            if done is not None:  # complete: skipped, or the planners it lacks are added
                have = finished_planners(d, done.get("planners"), self.names)
                if list(have) == self.names and list(done.get("planners") or ()) == self.names:
                    self.reports[(family, cseed)] = done
                    if self.on_course is not None:
                        self.on_course(family, cseed, done, True)
                    continue
                base, kept = {k: v for k, v in done.items() if k not in ("planners", "requested")}, {**kept, **have}
                base["added_planners"] = _added(done, self.names)
                self.added += [n for n in self.names if n not in have and n not in self.added]
            self.partial[(family, cseed)] = {"base": base, "planners": kept, "difficulty": diff}
            if all(n in kept for n in self.names):  # nothing to fly: only the course file to assemble
                self.complete(family, cseed)
                continue
            todo = [n for n in self.names if n not in kept]
            pending.append((family, cseed, diff, todo, course_noise_seed(seed, family, cseed)))
        per_course = -(-slots // max(1, len(pending)))
        meta = {"suite_run": self.key}
        return [
            (family, cseed, diff, g, loop, preset, checkpoints, noise_seed, meta)
            for family, cseed, diff, todo, noise_seed in pending
            for g in groups(todo, self.batch, per_course)
        ]

    def arrived(self, res: tuple) -> None:
        """One run is in: its series and ``partial.json``, or the course's ``results.json`` if it was the last."""
        family, cseed, names, report, series = res
        self.flown += len(names)
        d = self.out / course_dir_name(family, cseed)
        d.mkdir(parents=True, exist_ok=True)
        part = self.partial[(family, cseed)]
        for name in names:
            save_series(d / f"series_{name}.npz", series[name])
            part["planners"][name] = report["planners"][name]
        part["base"] = part["base"] or {k: v for k, v in report.items() if k != "planners"}
        if any(n not in part["planners"] for n in self.names):  # more to come: what is in so far
            files.write_json_atomic(
                d / "partial.json", {"suite_run": self.key, "report": part["base"], "planners": part["planners"]}
            )
            return
        self.complete(family, cseed)

    def complete(self, family: str, cseed: int) -> None:
        """Every planner of the course is in: its ``results.json`` (and ``course.toml``)."""
        d = self.out / course_dir_name(family, cseed)
        part = self.partial[(family, cseed)]
        course_report = _course_report(part["base"], self.names, part["planners"], self.key)
        write_course(generate(family, cseed, part["difficulty"]), d / "course.toml")
        files.write_json_atomic(d / "results.json", course_report)  # last: the course counts as finished
        (d / "partial.json").unlink(missing_ok=True)
        self.reports[(family, cseed)] = course_report
        if self.on_course is not None:
            self.on_course(family, cseed, course_report, False)

    def fly(self, courses: list[tuple], settings: tuple, workers: int, backend) -> None:
        """Fly the missing runs (:meth:`jobs`); on Ctrl-C a ``KeyboardInterrupt`` saying what is kept."""
        slots = task_slots(backend, workers)  # a backend without slots(): 1 (one task per course)
        try:
            fan_out(_fly_run, self.jobs(courses, settings, slots), workers, self.arrived, backend=backend)
        except KeyboardInterrupt:
            # what a restart finds, read back from ``out`` (not what this process meant to write; the
            # interrupted flight's own message is about a folder it never had)
            raise KeyboardInterrupt(f"interrupted; {kept_on_disk(self.out, self.key, self.names, courses)}") from None


def _runs_on_disk(d: Path, key: dict, names: list) -> tuple[bool, int]:
    """``(complete, runs)`` of course folder ``d`` as a restart of the suite arguments ``key``
    with planners ``names`` reads it: complete with every planner, and how many of its
    (course, planner) runs it keeps (``results.json`` and ``partial.json`` together)."""
    try:
        done = _finished(d / "results.json", key)
    except ValueError:  # unreadable, or of other arguments: nothing of it is kept
        done = None
    have = {} if done is None else finished_planners(d, done.get("planners"), names)
    kept = {**_read_partial(d, key, names)[1], **have}
    return (done is not None and len(have) == len(names)), len(kept)


def kept_on_disk(out, key: dict, names: Sequence[str], courses: Sequence[tuple]) -> str:
    """What a run into ``out`` of the suite arguments ``key`` (:func:`run_suite`'s ``suite_run``),
    planners ``names``, keeps of ``courses`` (``(family, seed, difficulty)``), in words, read from
    the files: the courses complete, then each course folder with only some of its runs
    (``gates-0, 1 of 3 planner runs kept in OUT/gates-0``; the first three, then how many more)."""
    out, names = Path(out), list(names)
    complete, unfinished = 0, []
    for family, cseed, _ in courses:
        d = out / course_dir_name(family, cseed)
        if not d.is_dir():
            continue
        whole, runs = _runs_on_disk(d, key, names)
        complete += whole
        if not whole:
            unfinished.append(f"{d.name}, {runs} of {len(names)} planner runs kept in {d}")
    more = f"; and {len(unfinished) - 3} more unfinished course(s)" if len(unfinished) > 3 else ""
    return (
        f"{complete} of {len(courses)} courses are complete in {out}"
        + ("; unfinished: " + "; ".join(unfinished[:3]) if unfinished else "")
        + more
        + " (a restart with the same arguments flies only the missing runs; suite.json was not written)"
    )


def reaggregate(doc: dict) -> dict:
    """A ``suite.json`` document (possibly written by an older version) with what this version
    derives from its laps recomputed: every course's per-planner summaries
    (:func:`~sim.loop.stats.refreshed_summary` and the paired ratios between the
    planners, :func:`~sim.loop.stats.with_paired_ratios`) and the ``aggregate``
    (:func:`~sim.loop.stats.aggregate`, with the suite's seed). What the laps do not
    record (an older file: per-plan stall reasons, per-plan latencies) comes out ``None``. The
    input is not modified; ``ValueError`` if ``doc`` is not a suite document."""
    if not (isinstance(doc, dict) and isinstance(doc.get("courses"), list) and isinstance(doc.get("planners"), list)):
        raise ValueError("doc must be a suite.json document (with 'courses' and 'planners' lists)")
    courses = []
    for c in doc["courses"]:
        res = c.get("results") if isinstance(c, dict) else None
        if not isinstance(res, dict) or not isinstance(res.get("planners"), dict):
            raise ValueError(f"course {c.get('dir') if isinstance(c, dict) else c!r}: no 'results' with 'planners'")
        planners = {n: refreshed_summary(p) for n, p in res["planners"].items()}
        course = res.get("course") or c.get("dir") or f"{c.get('family')}-{c.get('seed')}"
        courses.append({**c, "results": {**res, "planners": with_paired_ratios(planners, course)}})
    return {**doc, "courses": courses, "aggregate": aggregate(courses, doc["planners"], seed=int(doc.get("seed", 0)))}


def _write_suite(out: Path, args: dict, courses: list[tuple], excluded: list, figures: bool) -> dict:
    """``suite.json`` and ``suite.md`` (and the figures) from the course files in ``out``: what
    is on disk is what is aggregated."""
    rows = [
        {
            "family": family,
            "seed": cseed,
            "difficulty": diff,
            "dir": course_dir_name(family, cseed),
            "results": _without_segments(read_json_object(out / course_dir_name(family, cseed) / "results.json")),
        }
        for family, cseed, diff in courses
    ]
    doc = {
        **args,
        "complete": all(c["results"].get("complete") for c in rows),
        "courses": rows,
        "excluded": excluded,
        "aggregate": aggregate(rows, args["planners"], seed=args["seed"]),
        # the planners flown into courses that were already complete with others (not reflown)
        "added_planners": [
            n for n in args["planners"] if any(n in c["results"].get("added_planners", ()) for c in rows)
        ],
    }
    files.write_json_atomic(out / "suite.json", doc)
    files.write_text_atomic(out / "suite.md", format_markdown(doc))
    if figures and rows:  # no course flown (all excluded): nothing to draw
        doc["figures"] = [str(p) for p in plots.plot_suite(doc, out)]
        files.write_json_atomic(out / "suite.json", doc)
    return doc
