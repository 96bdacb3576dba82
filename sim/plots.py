"""Paper-like figures of closed-loop runs (matplotlib, headless-safe: no pyplot state).

* ``trajectories.png`` -- top-down flown paths of all laps coloured by speed, collisions as red
  dots, one panel per planner (the paper's Fig. 5a/b);
* ``clearance.png`` -- distance from the vehicle's collision sphere to the nearest obstacle
  against lap progress, per planner (Fig. 5c);
* ``speed.png`` -- speed against lap progress, per planner;
* ``coverage.png`` -- in-flight coverage of the bound: per executed plan segment the flown
  Hausdorff distance against the bound ``d_hat`` the planner used, per planner with a risk
  estimator (only written when there is one).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from risk_models.files import atomic_write

from .courses import Course, load, plot_course

__all__ = ["plot_all", "plot_trajectories", "plot_vs_progress", "plot_coverage", "SavedRun", "load_runs", "replot"]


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
    report = json.loads((d / "results.json").read_text())
    runs = {}
    for name, summary in report["planners"].items():
        with np.load(d / f"series_{name}.npz", allow_pickle=False) as z:
            series = {k: z[k] for k in z.files if k != "events"}
            events = [_Event(tuple(row[1:])) for row in z["events"]]
        runs[name] = SavedRun(
            series, events, [_Lap(bool(l["completed"]), l.get("segments", [])) for l in summary["laps"]]
        )
    return report, runs


def replot(results_dir, course: Course | str | None = None) -> list[Path]:
    """Redraw the figures of an evaluation folder from its saved series, without flying again."""
    report, runs = load_runs(results_dir)
    course = load(course or report["course"]) if not isinstance(course, Course) else course
    return plot_all(course, runs, Path(results_dir))


COLORS = {"risk": "tab:blue", "no-risk": "tab:orange", "vmax-linear": "tab:green", "inflate": "tab:purple"}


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
    """Flown Hausdorff distance of every executed plan segment against its bound ``d_hat``
    (planners with a risk estimator); points below the diagonal are covered."""
    fig = _figure(5.2, 4.6)
    ax = fig.subplots()
    top = 0.0
    for name, r in results.items():
        segs = _bounded(r)
        if not segs:
            continue
        d_hat = np.array([s["d_hat"] for s in segs])
        d = np.array([s["d_flown"] for s in segs])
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
    ax.plot([0, top], [0, top], color="black", lw=0.8, ls="--", label="d_flown = d_hat")
    ax.set_xlim(0, top)
    ax.set_ylim(0, top)
    ax.set_xlabel("bound d_hat of the plan [m]")
    ax.set_ylabel("flown Hausdorff distance over the executed segment [m]")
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
