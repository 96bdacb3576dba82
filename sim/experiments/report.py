"""The experiments' reports as text: the evaluation table, the suite's Markdown, timing-free documents.

* :func:`format_table` -- the per-planner table ``risk-mppi evaluate`` prints;
* :func:`format_markdown` -- ``suite.md``: a suite's arguments and aggregate as Markdown tables;
* :func:`without_timing` -- a ``results.json`` document without its wall times and latencies,
  to compare two runs of the same seeded work.
"""

from __future__ import annotations

import math

from ..loop.stats import BASELINE

__all__ = ["format_table", "format_markdown", "without_timing"]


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


def _fmt(x, fmt=".3f") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def _ci(d, fmt=".3f") -> str:
    if d is None or d.get("estimate") is None:
        return "-"
    ci = "" if d.get("low") is None else f" [{_fmt(d['low'], fmt)}, {_fmt(d['high'], fmt)}]"
    return f"{_fmt(d['estimate'], fmt)}{ci}"


def _pct(d) -> str:
    """A proportion dict as a percentage with its interval."""
    if d is None or d.get("estimate") is None:
        return "-"
    return f"{100 * d['estimate']:.1f} [{100 * d['low']:.1f}, {100 * d['high']:.1f}]"


def _reasons(by) -> str:
    """``stalls_by_reason`` as ``reason n, ...`` (``-``: not recorded, ``0``: none)."""
    if by is None:
        return "-"
    return ", ".join(f"{k} {v}" for k, v in by.items()) or "0"


def _clean_ratio(d) -> str:
    if d is None:
        return "-"
    return f"{_ci(d, '.3f')} ({d.get('units', 0)} courses, {d.get('dropped', 0)} dropped)"


def _table(block: dict) -> list[str]:
    """The headline table (user outcomes first: lap time over all laps, collisions, stalls, the
    paired all-laps ratio against every other planner; the clean-lap ratio as a secondary
    column), then the details (refusals by reason, latencies, collision depth, clean laps)."""
    names = list(block["planners"])
    head = [
        "planner",
        "courses",
        "laps (done)",
        "mean lap s (all laps)",
        "median lap s (all laps)",
        "coll./lap [95 %]",
        "stalls/lap [95 %]",
        "laps w/ stall % [95 %]",
        *[f"ratio vs {o} (all laps) [95 %]" for o in names],
    ]
    if BASELINE in names:  # the secondary ratio
        head.append(f"clean-lap ratio vs {BASELINE} [95 %] (conditioned on clean laps)")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for n, a in block["planners"].items():
        if not a.get("laps_flown"):
            lines.append(f"| {n} | {a.get('courses', 0)} | 0 |" + " - |" * (len(head) - 3))
            continue
        lt = a.get("lap_time_all_laps_s") or a["lap_time_s"]["completed"]
        ratios = a.get("lap_time_ratio_all_laps") or {}
        cells = [
            n,
            str(a["courses"]),
            f"{a['laps_flown']} ({a['laps_completed']})",
            _fmt(lt["mean"], ".2f"),
            _fmt(lt["median"], ".2f"),
            _ci(a["collisions_per_lap"]),
            _ci(a["stalls_per_lap"], ".3f"),
            _pct(a.get("laps_with_stall")),
            *["-" if o == n else _ci(ratios.get(o), ".3f") for o in names],
        ]
        if BASELINE in names:
            cells.append("-" if n == BASELINE else _clean_ratio(a.get(f"lap_time_ratio_vs_{BASELINE}")))
        lines.append("| " + " | ".join(cells) + " |")
    head = [
        "planner",
        "collisions",
        "laps w/ coll. [95 %]",
        "max depth m",
        "stalls by reason",
        "latency ms median / p95 / max",
        "p95 / median",
        "clean laps",
        "median lap s (clean)",
    ]
    lines += ["", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for n, a in block["planners"].items():
        if not a.get("laps_flown"):
            continue
        depth, lat, clean = a["penetration_depth_m"], a.get("planner_latency_ms"), a["lap_time_s"]["clean"]
        cells = [
            n,
            str(a["collisions"]),
            _ci(a["laps_with_collision"], ".2f"),
            _fmt(depth["max"] if depth else None, ".4f"),
            _reasons(a.get("stalls_by_reason")),
            "-" if lat is None else " / ".join(_fmt(lat[k], ".0f") for k in ("median", "p95", "max")),
            "-" if lat is None else _fmt(lat["p95_over_median"], ".1f"),
            _fmt(a.get("clean_laps"), "d"),
            _fmt(clean["median"] if clean else None, ".2f"),
        ]
        lines.append("| " + " | ".join(cells) + " |")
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
        "Lap times over all completed laps (clean or not). Ratios: median over courses of the per-course "
        "ratio of mean lap times (row planner / column planner), paired (same course, same noise seed); the "
        f"clean-lap ratio vs {BASELINE} conditions on clean laps (no stall, no collision) and drops the courses "
        "without one. Intervals: exact Poisson (collisions, stalls per lap), Clopper-Pearson (laps with a "
        "stall, laps with a collision), percentile bootstrap over courses (ratios). Stalls by reason: the "
        "first exact check a stalled plan failed (collision, bound, progress, stop) or unplannable; `late` "
        "counts plans that arrived later than predicted (stalls only if also refused). Latencies pooled "
        "over every plan; `-`: not recorded (an older results.json).",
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
