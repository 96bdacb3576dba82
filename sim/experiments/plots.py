"""Paper-like figures of closed-loop runs (matplotlib, headless-safe: no pyplot state).

* ``trajectories.png`` -- top-down flown paths of all laps coloured by speed, collisions as red
  dots, one panel per planner (the paper's Fig. 5a/b);
* ``clearance.png`` -- distance from the vehicle's collision sphere to the nearest obstacle
  against lap progress, per planner (Fig. 5c);
* ``speed.png`` -- speed against lap progress, per planner;
* ``coverage.png`` -- in-flight coverage of the bound: per executed plan segment the flown
  Hausdorff distance against the bound ``d_hat`` the planner used, per planner with a risk
  estimator (only written when there is one);

and of a suite (:func:`plot_suite`, read from its output folder):

* ``paths_<family>.png`` -- each course's flown paths, one colour per planner, collisions as red dots;
* ``rates.png`` -- per family, collisions per lap and the lap-time ratio to ``no-risk``, with 95 % intervals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from risk_models.files import atomic_write

from ..courses import Course, load, plot_course
from ..loop.stats import BASELINE

__all__ = [
    "COLORS",
    "plot_all",
    "plot_trajectories",
    "plot_vs_progress",
    "plot_coverage",
    "SavedRun",
    "load_runs",
    "replot",
    "saved_course",
    "check_flown_course",
    "plot_suite",
    "plot_suite_paths",
    "plot_suite_rates",
]


@dataclass
class _Event:
    position: tuple


@dataclass
class _Lap:
    completed: bool
    segments: list


@dataclass
class SavedRun:
    """A closed-loop run read back from disk (what the plots need of a ``ClosedLoopResult``)."""

    series: dict
    events: list
    laps: list

    @property
    def segments(self) -> list[dict]:
        return [s for l in self.laps for s in l.segments]


def load_runs(results_dir) -> tuple[dict, dict[str, SavedRun]]:
    """``results.json`` and every ``series_<planner>.npz`` of an evaluation folder."""
    d = Path(results_dir)
    path = d / "results.json"
    if not path.is_file():
        raise ValueError(f"{d}: no results.json (an output folder of `risk-mppi evaluate`)")
    from .outdir import read_json_object, rerun_command, series_complete

    report = read_json_object(path)
    planners = report.get("planners")
    if not isinstance(planners, dict) or not planners:
        raise ValueError(f"{path}: 'planners' must be an object of planner results, got {planners!r:.60}")
    runs = {}
    for name, summary in planners.items():
        series_path = d / f"series_{name}.npz"
        laps = summary.get("laps") if isinstance(summary, dict) else None
        if not isinstance(laps, list) or not all(isinstance(l, dict) and "completed" in l for l in laps):
            raise ValueError(f"{path}: 'planners.{name}.laps' must be a list of laps (as evaluate writes it)")
        if not series_complete(series_path):
            raise ValueError(
                f"{series_path}: missing or not a complete series file (of planner {name!r}); write it again "
                f"with `{rerun_command(d, report, [name])}` (with the run's --planner-config and --checkpoint-* "
                f"options, if not the defaults: it flies {name!r} again and keeps the rest)"
            )
        with np.load(series_path, allow_pickle=False) as z:
            series = {k: z[k] for k in z.files if k != "events"}
            events = [_Event(tuple(row[1:])) for row in z["events"]]
        runs[name] = SavedRun(series, events, [_Lap(bool(l["completed"]), l.get("segments", [])) for l in laps])
    return report, runs


def replot(results_dir, course: Course | str | None = None, force: bool = False) -> list[Path]:
    """Redraw the figures of an evaluation folder from its saved series, without flying again.
    ``course`` (default: the folder's, :func:`saved_course`) must be the course the run was
    flown on -- its content hash is the one in ``results.json``'s run key -- else ``ValueError``
    naming both, unless ``force`` (drawing the run over another course's obstacles)."""
    report, runs = load_runs(results_dir)
    if course is None:
        course = saved_course(results_dir, report, force=force)
    else:
        given = course.path or course.name if isinstance(course, Course) else course
        course = course if isinstance(course, Course) else load(course)
        check_flown_course(
            course,
            report,
            results_dir,
            f"--course {given}",
            "omit --course to draw the folder's own course, or pass --force to draw over this one anyway",
            force,
        )
    return plot_all(course, runs, Path(results_dir))


#: the copy of the flown course file that :func:`sim.experiments.evaluate.evaluate` keeps in its
#: output folder, so that the figures can be redrawn wherever the course came from
COURSE_FILE = "course.toml"


def check_flown_course(course: Course, report: dict, results_dir, what: str, hint: str, force: bool = False) -> Course:
    """``course`` if it is the course the run of ``results.json``'s ``report`` was flown on
    (the same content hash, :func:`sim.experiments.outdir.course_identity`; a file of an older
    version records none and is not checked) or ``force``; otherwise ``ValueError``: one line
    naming ``what`` (where the course came from), both courses and their hashes, and ``hint``."""
    from .outdir import course_identity, flown_course_sha256

    flown = flown_course_sha256(report)
    mine = course_identity(course)["sha256"]
    if force or flown is None or flown == mine:
        return course
    name = report.get("course") if isinstance(report.get("course"), str) else "?"
    raise ValueError(
        f"{what}: course {course.name!r} (sha256 {mine[:12]}) is not the course {name!r} (sha256 "
        f"{flown[:12]}) that {Path(results_dir) / 'results.json'} was flown on; {hint}"
    )


def saved_course(results_dir, report: dict, force: bool = False, course_flag: bool = True) -> Course:
    """The course of an evaluation folder: its ``course.toml`` (:data:`COURSE_FILE`), else the
    shipped course named in ``results.json``; ``ValueError`` saying how to give it otherwise,
    or when it is not the course flown (:func:`check_flown_course`: the copy was edited, the
    shipped course has changed since) unless ``force``. ``course_flag``: the command has a
    ``--course`` option (``plot``) to name in that advice."""
    copy = Path(results_dir) / COURSE_FILE
    other = "pass --course PATH (the flown course file)" if course_flag else ""
    if copy.is_file():
        hint = "restore the copy of the flown course file" + (f", {other}" if other else "")
        return check_flown_course(load(copy), report, results_dir, str(copy), hint + ", or pass --force", force)
    name = report.get("course")
    try:
        course = load(str(name))
    except ValueError as e:
        raise ValueError(
            f"{Path(results_dir) / 'results.json'}: its course {name!r} cannot be loaded ({e}) and the folder has "
            f"no {COURSE_FILE}; " + (other or f"copy the flown course file to {copy}")
        ) from None
    where = f"the shipped course {name!r} (the folder has no {COURSE_FILE})"
    hint = "it has changed since the run: " + (other or f"copy the flown course file to {copy}") + ", or pass --force"
    return check_flown_course(course, report, results_dir, where, hint, force)


COLORS = {
    "risk": "tab:blue",
    "no-risk": "tab:orange",
    "vmax-linear": "tab:green",
    "inflate": "tab:purple",
    "risk-rescaled": "tab:brown",
    "speed-tube": "tab:red",
}


def _figure(w: float, h: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), dpi=110, layout="constrained")


def _save(fig, path: Path) -> Path:
    """``fig`` as PNG, written atomically (:func:`risk_models.files.atomic_write`)."""
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))


def plot_trajectories(course: Course, results: dict, path: Path, v_max: float | None = None) -> Path:
    from matplotlib.collections import LineCollection

    n = len(results)
    cols = 2 if n == 4 else n
    rows = -(-n // cols)
    fig = _figure(4.6 * cols + 0.8, 4.0 * rows + 0.2)
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax in axes[n:]:
        ax.set_visible(False)
    speeds = [np.linalg.norm(r.series["vel"], axis=1) for r in results.values()]
    vmax = v_max or max([float(s.max()) for s in speeds if len(s)] + [1.0])
    lc = None
    for ax, (name, r), speed in zip(axes, results.items(), speeds):
        plot_course(course, ax=ax, show_route=False, annotate=False)
        pos, lap = r.series["pos"], r.series["lap"]
        for k in np.unique(lap):
            sel = lap == k
            p = pos[sel, :2]
            segs = np.stack([p[:-1], p[1:]], axis=1)
            lc = LineCollection(segs, cmap="viridis", linewidths=1.0, alpha=0.85)
            lc.set_array(speed[sel][:-1])
            lc.set_clim(0.0, vmax)
            ax.add_collection(lc)
        if r.events:
            ev = np.array([e.position for e in r.events])
            ax.scatter(
                ev[:, 0],
                ev[:, 1],
                s=28,
                c="red",
                edgecolors="black",
                linewidths=0.5,
                zorder=5,
                label=f"{len(r.events)} collisions",
            )
            ax.legend(loc="upper right", fontsize=8)
        done = sum(l.completed for l in r.laps)
        ax.set_title(f"{name}: {done}/{len(r.laps)} laps, {len(r.events)} collisions", fontsize=10)
    if lc is not None:
        fig.colorbar(lc, ax=list(axes[:n]), label="speed [m/s]", shrink=0.85)
    return _save(fig, path)


def plot_vs_progress(results: dict, key: str, ylabel: str, path: Path, title: str) -> Path:
    fig = _figure(7.5, 3.6)
    ax = fig.subplots()
    for name, r in results.items():
        s = r.series
        y = np.linalg.norm(s["vel"], axis=1) if key == "speed" else s[key]
        color = COLORS.get(name)
        for i, k in enumerate(np.unique(s["lap"])):
            sel = s["lap"] == k
            ax.plot(s["progress"][sel], y[sel], color=color, lw=0.7, alpha=0.6, label=name if i == 0 else None)
    if key == "clearance":
        ax.axhline(0.0, color="red", lw=0.8, ls="--", label="contact")
        ax.set_ylim(bottom=min(-0.01, ax.get_ylim()[0]), top=min(ax.get_ylim()[1], 0.6))
    ax.set_xlabel("lap progress")
    ax.set_ylabel(ylabel)
    ax.set_xlim(0, 1)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
    return _save(fig, path)


def _bounded(r) -> list[dict]:
    return [s for s in getattr(r, "segments", []) if s.get("d_hat") is not None]


def plot_coverage(results: dict, path: Path) -> Path:
    """The window label of every executed plan segment (the directed distance from the flown
    window to the commanded path, ``d_window_directed``; v0.3's results: the symmetric ``d_flown``)
    against its bound ``d_hat`` (planners with a risk estimator); points below the diagonal are
    covered."""
    fig = _figure(5.2, 4.6)
    ax = fig.subplots()
    top = 0.0
    for name, r in results.items():
        segs = _bounded(r)
        if not segs:
            continue
        d_hat = np.array([s["d_hat"] for s in segs])
        key = "d_window_directed" if all(s.get("d_window_directed") is not None for s in segs) else "d_flown"
        d = np.array([s[key] for s in segs])
        top = max(top, float(d_hat.max()), float(d.max()))
        ax.scatter(
            d_hat,
            d,
            s=10,
            alpha=0.6,
            color=COLORS.get(name),
            label=f"{name}: {np.mean(d <= d_hat):.0%} covered ({len(segs)} segments)",
        )
    top = 1.05 * max(top, 1e-3)
    ax.plot([0, top], [0, top], color="black", lw=0.8, ls="--", label="distance = d_hat")
    ax.set_xlim(0, top)
    ax.set_ylim(0, top)
    ax.set_xlabel("bound d_hat of the plan [m]")
    ax.set_ylabel("flown window to commanded path, directed [m]")
    ax.set_title("in-flight coverage of the bound", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    return _save(fig, path)


def plot_all(course: Course, results: dict, out: Path) -> list[Path]:
    """Write the figures into ``out`` (``coverage.png`` only when a planner has a risk
    estimator); returns their paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    figures = [
        plot_trajectories(course, results, out / "trajectories.png"),
        plot_vs_progress(
            results,
            "clearance",
            "clearance to nearest obstacle [m]",
            out / "clearance.png",
            f"{course.name}: clearance of the collision sphere vs progress",
        ),
        plot_vs_progress(results, "speed", "speed [m/s]", out / "speed.png", f"{course.name}: speed vs progress"),
    ]
    if any(_bounded(r) for r in results.values()):
        figures.append(plot_coverage(results, out / "coverage.png"))
    return figures


# ---------------------------------------------------------------------------- suites
def plot_suite(doc: dict, out) -> list[Path]:
    """``paths_<family>.png`` per family (:func:`plot_suite_paths`) and ``rates.png``
    (:func:`plot_suite_rates`) of the suite document ``doc`` (``suite.json``), read from the
    course folders in ``out``; returns their paths."""
    out = Path(out)
    families = dict.fromkeys(c["family"] for c in doc["courses"])
    return [plot_suite_paths(doc, out, family) for family in families] + [plot_suite_rates(doc, out)]


def plot_suite_paths(doc: dict, out: Path, family: str) -> Path:
    """``out/paths_<family>.png``: each course of ``family`` with every planner's flown paths
    (from ``series_<planner>.npz``) and the collisions as red dots."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    planners = doc["planners"]
    cs = [c for c in doc["courses"] if c["family"] == family]
    cols = min(4, len(cs))
    rows = math.ceil(len(cs) / cols)
    fig = Figure(figsize=(4.2 * cols, 3.4 * rows), dpi=100, layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, c in zip(axes, cs):
        d = Path(out) / c["dir"]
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
    return atomic_write(Path(out) / f"paths_{family}.png", lambda tmp: fig.savefig(tmp, format="png"))


def _family_intervals(doc: dict, planner: str, field: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per family of the aggregate: estimate, low and high of ``planner``'s ``field`` (NaN where missing)."""
    rows = []
    for block in doc["aggregate"]["families"].values():
        r = block["planners"][planner].get(field) or {}
        rows.append([np.nan if r.get(k) is None else r[k] for k in ("estimate", "low", "high")])
    est, lo, hi = np.array(rows, dtype=float).reshape(-1, 3).T
    return est, lo, hi


def plot_suite_rates(doc: dict, out: Path) -> Path:
    """``out/rates.png``: per family, collisions per lap (every planner) and the lap-time ratio
    to :data:`~sim.loop.stats.BASELINE` (the others), with their 95 % intervals."""
    from matplotlib.figure import Figure

    planners = doc["planners"]
    fams = list(doc["aggregate"]["families"])
    fig = Figure(figsize=(10, 3.8), dpi=100, layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    x = np.arange(len(fams))
    width = 0.8 / max(1, len(planners))
    for i, n in enumerate(planners):
        est, lo, hi = _family_intervals(doc, n, "collisions_per_lap")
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
        est, lo, hi = _family_intervals(doc, n, f"lap_time_ratio_vs_{BASELINE}")
        ax2.errorbar(
            x + (i - (len(others) - 1) / 2) * width,
            est,
            yerr=np.nan_to_num(np.stack([est - lo, hi - est]), nan=0.0),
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
    return atomic_write(Path(out) / "rates.png", lambda tmp: fig.savefig(tmp, format="png"))
