"""Evaluation suites: every planner on every course of a generated suite, with intervals.

:func:`run_suite` takes the courses of ``sim.courses.generate.suite_courses(split, K)`` (the
first K seeds of the ``dev`` or ``test`` split per family), flies every planner on every course
with the same noise seed (paired runs: :func:`sim.evaluate.evaluate`), and writes into ``out``:

* ``<family>-<seed>/`` per course: ``course.toml`` (the generated course), ``results.json``
  (``evaluate``'s schema, plus ``"suite_run"``: the arguments that made it) and
  ``series_<planner>.npz``, all written atomically; ``results.json`` is written (``"complete":
  true``) only when every planner of the course is in; until then ``partial.json`` holds the
  planners finished so far (their series are already written), so a restart flies only the
  missing (course, planner) pairs; it is removed when the course is complete;
* ``suite.json``: the arguments, every course's ``results.json`` content (without the per-lap
  plan ``segments``, which stay in the course's file), and the aggregate
  (:func:`aggregate`), rebuilt from the course files, so a restarted run with the same
  arguments skips the courses already complete in ``out`` (a course made with other
  arguments is an error, never mixed in; a ``partial.json`` of other arguments is ignored and
  its planners are flown again);
* ``suite.md``: the aggregate as Markdown tables;
* ``paths_<family>.png`` (flown paths per course, collisions as red dots) and ``rates.png``
  (collisions per lap and the lap-time ratio per family, with 95 % intervals).

The unit of work (a :mod:`sim.backends` task) is one (course, planner) run: every planner of a
course flies with the course's noise seed ``SeedSequence([seed, family index, course seed])``
(one 32-bit word): paired across planners, independent across courses; the driver assembles
each course's ``results.json`` from its planners' runs. Sensitivity points: ``vehicle_radius``
(written as ``out/vehicle.toml``, so the simulated collision sphere and the planner's radius
agree) and ``noise_scale`` (scales the odometry noise's standard deviations; delays and rates
unchanged). The courses themselves are generated at the generator's default radius, so every
sensitivity point flies the same courses.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, fields, replace
from pathlib import Path

import numpy as np

from risk_models import files
from torch_mppi import validate
from torch_mppi.planner import PlannerConfig

from . import stats
from .closed_loop import ClosedLoopConfig
from .evaluate import PLANNERS, check_output_dir, evaluate, fan_out
from .sensors import OdometryNoise
from .vehicle import load_vehicle

__all__ = [
    "SUITE_SCHEMA",
    "run_suite",
    "course_dir_name",
    "course_noise_seed",
    "aggregate",
    "format_markdown",
    "scaled_noise",
    "write_vehicle_toml",
    "plot_suite",
]

SUITE_SCHEMA = 1
BASELINE = "no-risk"  # the denominator of the paired lap-time ratio


def course_dir_name(family: str, seed: int) -> str:
    return f"{family}-{int(seed)}"


def course_noise_seed(seed: int, family: str, course_seed: int) -> int:
    """The noise seed every planner flies course ``(family, course_seed)`` with."""
    from .courses.generate import FAMILIES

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
    gains are still found)."""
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


def _plain(x):
    """``x`` as it reads back from JSON (for comparing run keys)."""
    return json.loads(json.dumps(files.to_json(x)))


def _fly_run(
    family: str,
    course_seed: int,
    difficulty: float,
    name: str,
    laps: int,
    seed: int,
    replan_period: float,
    loop: ClosedLoopConfig,
    config,
    checkpoints,
    meta: dict,
) -> tuple:
    """One (course, planner) run of a suite (a :mod:`sim.backends` task, via
    :func:`sim.evaluate.fan_out`): generate the course, fly planner ``name`` on it with the
    course's noise ``seed``. Writes nothing (a worker may be on another machine): returns
    ``(family, course seed, name, course TOML text, evaluate's one-planner report, series
    arrays)``."""
    from .courses import from_dict
    from .courses.generate import generate, to_toml
    from .evaluate import series_arrays
    from .tomlio import tomllib

    doc = generate(family, course_seed, difficulty)
    text = to_toml(doc)
    course = from_dict(tomllib.loads(text), path=f"{course_dir_name(family, course_seed)}/course.toml")
    runs = {}
    report = evaluate(
        course,
        laps,
        [name],
        seed=seed,
        replan_period=replan_period,
        config=config,
        loop=loop,
        checkpoints=checkpoints,
        figures=False,
        workers=1,
        meta=meta,
        on_run=lambda n, r: runs.__setitem__(n, series_arrays(r)),
    )
    return family, course_seed, name, text, report, runs[name]


def _course_report(base: dict, names: list, planners: dict) -> dict:
    """A course's complete ``results.json`` from one of its one-planner reports (``base``: the
    fields common to all planners of the course) and every planner's summary, in ``names`` order."""
    return {
        **{k: v for k, v in base.items() if k not in ("requested", "planners", "complete")},
        "complete": True,
        "requested": list(names),
        "planners": {n: planners[n] for n in names},
    }


def _read_partial(d: Path, key: dict, names: list) -> tuple[dict | None, dict]:
    """``(base report, {planner: summary})`` of the planners of ``d/partial.json`` finished with
    the same suite arguments whose series are readable; ``(None, {})`` if there is none, it is
    unreadable or of other arguments (those planners are flown again)."""
    from .evaluate import _series_readable

    path = d / "partial.json"
    if not path.is_file():
        return None, {}
    try:
        doc = _read_json(path)
    except ValueError:
        return None, {}
    base = doc.get("report")
    if doc.get("suite_run") != key or not isinstance(base, dict) or base.get("suite_run") != key:
        return None, {}
    got = doc.get("planners") or {}
    return base, {n: got[n] for n in names if isinstance(got.get(n), dict) and _series_readable(d / f"series_{n}.npz")}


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
    replan_period: float = 1.0,
    loop: ClosedLoopConfig | None = None,
    config: PlannerConfig | None = None,
    checkpoints: dict | None = None,
    figures: bool = True,
    on_course: Callable[[str, int, dict, bool], None] | None = None,
    backend=None,
) -> dict:
    """Fly ``planners`` on every course of suite ``split`` (see the module doc); returns the
    ``suite.json`` document. ``on_course(family, seed, report, skipped)`` is called per course
    (``skipped``: it was already complete in ``out``), when the course is complete. One
    (course, planner) run is the unit of work fanned out to ``workers`` processes or a
    :mod:`sim.backends` ``backend`` (:func:`sim.evaluate.fan_out`); the workers return their
    results and this process writes every file: each run's series and ``partial.json`` as it
    arrives, the course's ``results.json`` when its last planner is in."""
    from .courses.generate import FAMILIES, suite_courses

    names = list(dict.fromkeys(planners))
    if not names:
        raise ValueError("planners must name at least one planner")
    for n in names:
        validate.one_of(n, "planner", PLANNERS)
    families = tuple(FAMILIES if families is None else families)
    specs = suite_courses(split, courses_per_family, difficulty, families)
    laps = validate.integer(laps, "laps", min=1)
    seed = validate.integer(seed, "seed", min=0)
    workers = validate.integer(workers, "workers", min=1)
    noise_scale = validate.number(noise_scale, "noise_scale", positive=True, max=100.0)
    out = check_output_dir(out)
    loop = replace(loop or ClosedLoopConfig(), laps=laps, replan_period=replan_period)
    loop = replace(loop, noise=scaled_noise(loop.noise, noise_scale))
    if vehicle_radius is not None:
        loop = replace(loop, vehicle=write_vehicle_toml(loop.vehicle, out / "vehicle.toml", vehicle_radius))
    radius = load_vehicle(loop.vehicle).collision_radius
    args = {
        "schema": SUITE_SCHEMA,
        "suite": split,
        "courses_per_family": int(courses_per_family),
        "families": list(families),
        "difficulty": difficulty,
        "planners": names,
        "laps": laps,
        "seed": seed,
        "replan_period": loop.replan_period,
        "vehicle_radius_m": radius,
        "noise_scale": noise_scale,
        "loop": {**loop.describe(), "physical": loop.physical, "lap_timeout": loop.lap_timeout},
        "planner_config": None if config is None else asdict(config),
        "checkpoints": {k: str(v) for k, v in sorted((checkpoints or {}).items())},
    }
    key = _plain(args)

    # a vehicle radius other than the one the courses were generated for may put a goal inside
    # the planner's inflated obstacles: such courses are excluded for every planner (paired), by
    # geometry alone, before anything is flown, and listed in suite.json / suite.md
    excluded = []
    if vehicle_radius is not None:
        excluded = [
            {"family": f, "seed": c, "dir": course_dir_name(f, c), "reason": why}
            for f, c, d in specs
            if (why := unplannable_goal(f, c, d, config, loop.vehicle)) is not None
        ]
        gone = {(e["family"], e["seed"]) for e in excluded}
        specs = [sp for sp in specs if (sp[0], sp[1]) not in gone]

    jobs, reports, partial = [], {}, {}
    for family, cseed, diff in specs:
        d = out / course_dir_name(family, cseed)
        done = _finished(d / "results.json", key)
        if done is not None:
            reports[(family, cseed)] = done
            if on_course is not None:
                on_course(family, cseed, done, True)
            continue
        base, kept = _read_partial(d, key, names)
        if len(kept) == len(names):  # (cannot happen from run_suite itself) a run is needed to assemble it
            kept.pop(names[-1])
        partial[(family, cseed)] = {"base": base, "planners": kept}
        for n in names:
            if n not in kept:
                jobs.append(
                    (
                        family,
                        cseed,
                        diff,
                        n,
                        laps,
                        course_noise_seed(seed, family, cseed),
                        loop.replan_period,
                        loop,
                        config,
                        checkpoints,
                        {"suite_run": key},
                    )
                )

    def finished(res):
        from .evaluate import save_series

        family, cseed, name, text, report, series = res
        d = out / course_dir_name(family, cseed)
        d.mkdir(parents=True, exist_ok=True)
        part = partial[(family, cseed)]
        save_series(d / f"series_{name}.npz", series)
        part["planners"][name] = report["planners"][name]
        part["base"] = part["base"] or {k: v for k, v in report.items() if k != "planners"}
        if any(n not in part["planners"] for n in names):  # more to come: what is in so far
            files.write_json_atomic(
                d / "partial.json", {"suite_run": key, "report": part["base"], "planners": part["planners"]}
            )
            return
        course_report = _course_report(part["base"], names, part["planners"])
        files.write_text_atomic(d / "course.toml", text)
        files.write_json_atomic(d / "results.json", course_report)  # last: the course counts as finished
        (d / "partial.json").unlink(missing_ok=True)
        reports[(family, cseed)] = course_report
        if on_course is not None:
            on_course(family, cseed, course_report, False)

    try:
        fan_out(_fly_run, jobs, workers, finished, backend=backend)
    except KeyboardInterrupt as e:
        done = sum(1 for f, c, _ in specs if _finished(out / course_dir_name(f, c) / "results.json", key) is not None)
        runs = sum(len(p["planners"]) for k, p in partial.items() if k not in reports)
        raise KeyboardInterrupt(
            f"interrupted; {done} of {len(specs)} courses are complete in {out}"
            + (f", plus {runs} planner run(s) of unfinished courses" if runs else "")
            + " (a restart with the same arguments skips them; suite.json was not written)"
            + (f"; last course: {e}" if str(e) else "")
        ) from None

    courses = []
    for family, cseed, diff in specs:  # from the files: what is on disk is what is aggregated
        d = out / course_dir_name(family, cseed)
        courses.append(
            {
                "family": family,
                "seed": cseed,
                "difficulty": diff,
                "dir": d.name,
                "results": _without_segments(_read_json(d / "results.json")),
            }
        )
    doc = {
        **args,
        "complete": all(c["results"].get("complete") for c in courses),
        "courses": courses,
        "excluded": excluded,
        "aggregate": aggregate(courses, names, seed=seed),
    }
    files.write_json_atomic(out / "suite.json", doc)
    files.write_text_atomic(out / "suite.md", format_markdown(doc))
    if figures:
        doc["figures"] = [str(p) for p in plot_suite(doc, out)]
        files.write_json_atomic(out / "suite.json", doc)
    return doc


def unplannable_goal(family: str, seed: int, difficulty: float, config: PlannerConfig | None, vehicle) -> str | None:
    """Why the planner (``config``, default ``PlannerConfig()``, with ``vehicle``'s radius) cannot
    plan to some goal of the generated course, or ``None``: planners that need the geodesic
    cost-to-go (goal metric, warm-start candidates or recovery) refuse a goal inside the
    obstacles inflated by ``radius + geodesic_margin``."""
    from .courses import from_dict
    from .courses.generate import generate, to_toml
    from .evaluate import vehicle_planner_config
    from .tomlio import tomllib

    cfg = vehicle_planner_config(PlannerConfig() if config is None else config, vehicle)
    if not (cfg.goal_metric == "geodesic" or cfg.warm_start_candidates or cfg.recovery):
        return None
    doc = generate(family, seed, difficulty)
    course = from_dict(tomllib.loads(to_toml(doc)), path=f"{course_dir_name(family, seed)}/course.toml")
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


def _without_segments(report: dict) -> dict:
    """``report`` without the per-lap plan ``segments`` (bulky: start states and waypoints of
    every plan; they stay in the course's own ``results.json``)."""
    planners = {
        n: {**p, "laps": [{k: v for k, v in l.items() if k != "segments"} for l in p.get("laps", [])]}
        for n, p in report.get("planners", {}).items()
    }
    return {**report, "planners": planners}


def _read_json(path: Path) -> dict:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: cannot be read as JSON ({e})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: must hold a JSON object, got {type(doc).__name__}")
    return doc


def _finished(path: Path, key: dict) -> dict | None:
    """The course's results if ``path`` is a complete run of the same suite arguments; ``None``
    if it is missing or incomplete (the course is flown again); ValueError if it is complete but
    was made with other arguments."""
    if not path.is_file():
        return None
    doc = _read_json(path)
    if not doc.get("complete"):
        return None
    if doc.get("suite_run") != key:
        theirs = doc.get("suite_run") or {}
        diff = sorted(k for k in set(key) | set(theirs) if key.get(k) != theirs.get(k))
        raise ValueError(
            f"{path} was made with other arguments (differs in: {', '.join(diff) or 'suite_run'}); "
            f"use another --out folder or remove it"
        )
    return doc


# ---------------------------------------------------------------------------- aggregate
def _lap_field(laps: list, name: str):
    """Per-lap values of ``name``, or ``None`` if any lap lacks it (an older results.json)."""
    if any(name not in l for l in laps):
        return None
    return [l[name] for l in laps]


def _planner_aggregate(rows: list[dict], seed: int) -> dict:
    laps = [l for r in rows for l in r["laps"]]
    n = len(laps)
    if n == 0:
        return {"courses": len(rows), "laps_flown": 0}
    coll = [int(l["collisions"]) for l in laps]
    events = [e for l in laps for e in l.get("events", [])]
    depths = None if any("depth" not in e for e in events) else [float(e["depth"]) for e in events]
    stalls = _lap_field(laps, "stalls")
    clean = _lap_field(laps, "clean")
    done = [l for l in laps if l["completed"]]
    per_course_events = [sum(int(l["collisions"]) for l in r["laps"]) for r in rows]
    per_course_laps = [len(r["laps"]) for r in rows]
    coverage = [r["coverage_in_flight"] for r in rows if r.get("coverage_in_flight") is not None]
    return {
        "courses": len(rows),
        "laps_flown": n,
        "laps_completed": len(done),
        "collisions": sum(coll),
        "collisions_per_lap": stats.poisson_rate(sum(coll), n),
        "collisions_per_lap_bootstrap": stats.bootstrap_rate(per_course_events, per_course_laps, seed=seed),
        "laps_with_collision": stats.proportion(sum(c > 0 for c in coll), n),
        "penetration_depth_m": None
        if depths is None
        else {"max": max(depths, default=None), "summary": stats.summary(depths), "values": depths},
        "stalls": None if stalls is None else int(sum(stalls)),
        "stalls_per_lap": None if stalls is None else stats.poisson_rate(int(sum(stalls)), n),
        "clean_laps": None if clean is None else int(sum(bool(c) for c in clean)),
        "lap_time_s": {
            "completed": stats.summary([l["lap_time_s"] for l in done]),
            "clean": None if clean is None else stats.summary([l["lap_time_s"] for l in laps if l["clean"]]),
        },
        "coverage_in_flight_mean": float(np.mean(coverage)) if coverage else None,
    }


def _ratio(courses: list[dict], name: str, seed: int) -> dict | None:
    rows = [c["results"]["planners"] for c in courses]
    rows = [r for r in rows if name in r and BASELINE in r]
    if not rows:
        return None
    clean = all("clean_mean_lap_time_s" in r[name] and "clean_mean_lap_time_s" in r[BASELINE] for r in rows)
    field = "clean_mean_lap_time_s" if clean else "mean_lap_time_s"
    num = [r[name][field] for r in rows]
    den = [r[BASELINE][field] for r in rows]
    out = stats.bootstrap_ratio(num, den, seed=seed)
    out["basis"] = "mean lap time on clean laps, per course" if clean else "mean lap time on completed laps, per course"
    out["per_course"] = [None if a is None or b is None or not b else a / b for a, b in zip(num, den)]
    return out


def aggregate(courses: list[dict], planners: Sequence[str], seed: int = 0) -> dict:
    """The suite's aggregate from its courses (each ``{"family", "seed", "results"}``, results
    as in ``results.json``): per planner and per family, laps, collisions, collisions per lap
    (exact Poisson and bootstrap over courses), the fraction of laps with a collision, every
    collision's penetration depth, stalls per lap, lap times on completed and clean laps, and
    the paired lap-time ratio ``planner / no-risk`` per course with a bootstrap interval.
    Per-lap fields an older ``results.json`` lacks (``stalls``, ``clean``, event ``depth``)
    give ``None``."""

    def block(cs):
        per = {}
        for n in planners:
            rows = [c["results"]["planners"][n] for c in cs if n in c["results"].get("planners", {})]
            per[n] = _planner_aggregate(rows, seed)
            if n != BASELINE and BASELINE in planners:
                per[n][f"lap_time_ratio_vs_{BASELINE}"] = _ratio(cs, n, seed)
        return {"courses": len(cs), "planners": per}

    fams = list(dict.fromkeys(c["family"] for c in courses))
    return {**block(courses), "families": {f: block([c for c in courses if c["family"] == f]) for f in fams}}


def _fmt(x, fmt=".3f") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def _ci(d, fmt=".3f") -> str:
    if d is None or d.get("estimate") is None:
        return "-"
    ci = "" if d.get("low") is None else f" [{_fmt(d['low'], fmt)}, {_fmt(d['high'], fmt)}]"
    return f"{_fmt(d['estimate'], fmt)}{ci}"


def _table(block: dict) -> list[str]:
    head = [
        "planner",
        "courses",
        "laps (done)",
        "collisions",
        "coll./lap [95 %]",
        "laps w/ coll. [95 %]",
        "max depth m",
        "stalls/lap [95 %]",
        "lap time s (all)",
        "lap time s (clean)",
        "ratio vs no-risk [95 %]",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for n, a in block["planners"].items():
        if not a.get("laps_flown"):
            lines.append(f"| {n} | {a.get('courses', 0)} | 0 |" + " - |" * (len(head) - 3))
            continue
        depth = a["penetration_depth_m"]
        lt = a["lap_time_s"]
        lines.append(
            "| "
            + " | ".join(
                [
                    n,
                    str(a["courses"]),
                    f"{a['laps_flown']} ({a['laps_completed']})",
                    str(a["collisions"]),
                    _ci(a["collisions_per_lap"]),
                    _ci(a["laps_with_collision"], ".2f"),
                    _fmt(depth["max"] if depth else None, ".4f"),
                    _ci(a["stalls_per_lap"], ".2f"),
                    _fmt(lt["completed"]["median"], ".2f"),
                    _fmt(lt["clean"]["median"] if lt["clean"] else None, ".2f"),
                    _ci(a.get(f"lap_time_ratio_vs_{BASELINE}"), ".3f"),
                ]
            )
            + " |"
        )
    return lines


def format_markdown(doc: dict) -> str:
    """``suite.md``: the arguments, then the aggregate as tables (all courses, then per family)."""
    agg = doc["aggregate"]
    lines = [
        f"# Suite `{doc['suite']}`: {agg['courses']} courses, {doc['laps']} lap(s) per planner",
        "",
        f"Seed {doc['seed']}, replan period {doc['replan_period']:g} s, vehicle radius "
        f"{doc['vehicle_radius_m']:g} m, noise scale {doc['noise_scale']:g}, real time "
        f"{doc['loop'].get('realtime')}, replan from {doc['loop'].get('replan_from')}"
        + ("" if doc.get("complete") else " -- **incomplete**"),
        "",
        "Lap times are medians; intervals: exact Poisson (collisions, stalls per lap), Clopper-Pearson "
        "(laps with a collision), percentile bootstrap over courses (lap-time ratio).",
        "",
        "## All courses",
        "",
        *_table(agg),
        "",
    ]
    for f, block in agg["families"].items():
        lines += [f"## {f} ({block['courses']} courses)", "", *_table(block), ""]
    if doc.get("excluded"):
        lines += [
            f"## Excluded ({len(doc['excluded'])} courses, for every planner, before flying)",
            "",
            *[f"- `{e['dir']}`: {e['reason']}" for e in doc["excluded"]],
            "",
        ]
    return "\n".join(lines)


# ---------------------------------------------------------------------------- figures
def plot_suite(doc: dict, out) -> list[Path]:
    """``paths_<family>.png`` per family (each course's flown paths, one colour per planner,
    collisions as red dots) and ``rates.png`` (per family: collisions per lap and the lap-time
    ratio, with 95 % intervals). Read from the course folders in ``out``."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    from .courses import load, plot_course
    from .plots import COLORS

    out = Path(out)
    written = []
    planners = doc["planners"]
    for family in dict.fromkeys(c["family"] for c in doc["courses"]):
        cs = [c for c in doc["courses"] if c["family"] == family]
        cols = min(4, len(cs))
        rows = math.ceil(len(cs) / cols)
        fig = Figure(figsize=(4.2 * cols, 3.4 * rows), dpi=100, layout="constrained")
        axes = fig.subplots(rows, cols, squeeze=False).ravel()
        for ax, c in zip(axes, cs):
            d = out / c["dir"]
            plot_course(load(d / "course.toml"), ax=ax, show_regions=False, show_route=False, annotate=False)
            for n in planners:
                p = d / f"series_{n}.npz"
                if not p.is_file():
                    continue
                with np.load(p, allow_pickle=False) as z:
                    pos, ev = z["pos"], z["events"]
                ax.plot(pos[:, 0], pos[:, 1], lw=0.9, color=COLORS.get(n, "k"), alpha=0.85)
                if len(ev):
                    ax.plot(ev[:, 1], ev[:, 2], "o", color="red", ms=4, zorder=5)
            ax.set_title(f"{c['dir']} (d = {c['difficulty']:g})", fontsize=9)
        for ax in axes[len(cs) :]:
            ax.set_visible(False)
        handles = [Line2D([], [], color=COLORS.get(n, "k"), label=n) for n in planners]
        handles.append(Line2D([], [], marker="o", ls="", color="red", label="collision"))
        fig.legend(handles=handles, loc="outside lower center", ncols=len(handles))
        fig.suptitle(f"{family}: flown paths ({doc['laps']} lap(s) per planner)")
        written.append(
            files.atomic_write(out / f"paths_{family}.png", lambda tmp, fig=fig: fig.savefig(tmp, format="png"))
        )

    fams = list(doc["aggregate"]["families"])
    fig = Figure(figsize=(10, 3.8), dpi=100, layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    x = np.arange(len(fams))
    width = 0.8 / max(1, len(planners))
    for i, n in enumerate(planners):
        est, lo, hi = [], [], []
        for f in fams:
            r = doc["aggregate"]["families"][f]["planners"][n].get("collisions_per_lap") or {}
            est.append(r.get("estimate", np.nan))
            lo.append(r.get("low", np.nan))
            hi.append(r.get("high", np.nan))
        est, lo, hi = (np.array(v, dtype=float) for v in (est, lo, hi))
        ax1.errorbar(
            x + (i - (len(planners) - 1) / 2) * width,
            est,
            yerr=[est - lo, hi - est],
            fmt="o",
            capsize=3,
            color=COLORS.get(n, "k"),
            label=n,
        )
    ax1.set_xticks(x, fams)
    ax1.set_ylabel("collisions per lap (95 % CI)")
    ax1.legend(fontsize=8)
    others = [n for n in planners if n != BASELINE and BASELINE in planners]
    for i, n in enumerate(others):
        est, lo, hi = [], [], []
        for f in fams:
            r = doc["aggregate"]["families"][f]["planners"][n].get(f"lap_time_ratio_vs_{BASELINE}") or {}
            est.append(np.nan if r.get("estimate") is None else r["estimate"])
            lo.append(np.nan if r.get("low") is None else r["low"])
            hi.append(np.nan if r.get("high") is None else r["high"])
        est, lo, hi = (np.array(v, dtype=float) for v in (est, lo, hi))
        err = np.nan_to_num(np.stack([est - lo, hi - est]), nan=0.0)
        ax2.errorbar(
            x + (i - (len(others) - 1) / 2) * width,
            est,
            yerr=err,
            fmt="s",
            capsize=3,
            color=COLORS.get(n, "k"),
            label=f"{n} / {BASELINE}",
        )
    ax2.axhline(1.0, color="0.5", lw=0.8, ls="--")
    ax2.set_xticks(x, fams)
    ax2.set_ylabel(f"lap time / {BASELINE} (median, 95 % CI)")
    for ax in (ax1, ax2):
        ax.set_xlim(-0.5, len(fams) - 0.5)
    if others:
        ax2.legend(fontsize=8)
    written.append(files.atomic_write(out / "rates.png", lambda tmp: fig.savefig(tmp, format="png")))
    return written
