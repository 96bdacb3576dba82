"""Lap completion benchmark for issue #9, "A planner that gets there" (JSON output; never a timed test).

Flies ``risk``, ``no-risk`` and ``vmax-linear`` (:func:`sim.loop.planners.make_planner` with
``PlannerConfig()``, i.e. the geodesic goal distance, warm-start candidates, the graded obstacle
term, recovery and the stop-clearance rule) in the closed loop on

* ``--forests`` generated forests (``sim.courses.generate.generate_course("forest", seed,
  difficulty)``: 25-35 trees in an 8 x 5 m room, gaps >= 0.24 m at difficulty 0.5, goals at the
  room's corners), seeds from the ``--split`` suite (default ``dev``: courses for tuning), and
* the shipped courses (``--courses``, default ``paper_sim,rect_loop,city_block``),

and records per (course, planner): laps completed, infeasible plans (= stalls: every plan the
closed loop does not send) per lap, collisions, lap times, minimum clearance, which warm-start
candidate won how often, and how often each recovery stage was entered and rescued a plan.
Aggregates per planner and family, the issue's targets, and the committed campaign's collisions
per lap (``docs/results/campaign.json``) for comparison go into the same JSON.

Sweep mode: ``--sweep NAME=v1,v2,...`` flies ``--sweep-planners`` (default ``risk``) on the
forests only, once per value of the ``PlannerConfig`` field NAME (``--w-risk-sweep v1,v2,..`` is
``--sweep w_risk=v1,v2,..``), and reports the curve (collisions, completion and mean lap time
against the value). Sweeps are for tuning: run them on ``--split dev`` only.

Runs are sequential with one torch thread (CPU is scarce); everything is seeded.

Usage::

    nice python benchmarks/completion.py [--forests 3] [--forest-laps 1] [--shipped-laps 2]
        [--planners risk,no-risk,vmax-linear] [--courses paper_sim,rect_loop,city_block]
        [--w-risk-sweep 0,2,5,10,20] [--out benchmarks/results/completion.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from risk_models.files import write_json_atomic
from sim.courses import load
from sim.loop.closed_loop import ClosedLoopConfig, run_closed_loop
from sim.loop.planners import make_planner
from torch_mppi import tune_allocator
from torch_mppi.planner import PlannerConfig

ROOT = Path(__file__).resolve().parents[1]

TARGETS = {
    "laps_completed_fraction_min": 0.99,
    "infeasible_per_lap_max": 0.5,
    "risk_forest_collisions": 0,
    "city_block_risk_lap_time_vs_no_risk_clean_max": 0.10,
}


def forest_courses(n: int, split: str, difficulty: float, first: int = 0):
    """The first ``n`` forests of ``split`` (from seed index ``first``), as Course objects."""
    from sim.courses.generate import SUITES, generate_course

    seeds = list(SUITES[split])[first : first + n]
    return [(f"forest_{s}", generate_course("forest", s, difficulty)) for s in seeds]


def _summed(laps, attr: str) -> dict:
    """The per-lap counts ``attr`` of ``laps`` (:class:`sim.loop.closed_loop.LapMetrics`), added up."""
    total: Counter = Counter()
    for lap in laps:
        total.update(getattr(lap, attr))
    return dict(total)


def fly(
    course_name: str, course, planner_name: str, config: PlannerConfig, laps: int, seed: int, lap_timeout: float
) -> dict:
    """One closed-loop run of ``planner_name`` on ``course``: the row of the JSON.

    The plan counts come from the closed loop's lap records (:class:`sim.loop.closed_loop.LapMetrics`:
    ``warm_start_wins``, ``recovery_entered`` / ``recovery_rescued``, ``infeasible_plans``,
    ``plans``), collected as each lap ends, so a run that ends in an error (e.g. an unreachable
    goal) still reports the laps it finished. ``planner_infeasible`` counts the plans the planner
    flagged infeasible: the lap's infeasible plans less the unplannable ones (no PlanResult, so
    not in ``warm_start_wins``). A lap is clean as the closed loop defines it
    (:attr:`LapMetrics.clean <sim.loop.closed_loop.LapMetrics>`: completed, no stall, no collision).
    """
    planner = make_planner(planner_name, course, config, vehicle="crazyflie2")
    finished: list = []  # LapMetrics of every lap that ended
    t0 = time.perf_counter()
    err = None
    try:
        result = run_closed_loop(
            course,
            planner,
            ClosedLoopConfig(laps=laps, lap_timeout=lap_timeout),
            seed=seed,
            on_lap=finished.append,
        )
    except ValueError as e:  # e.g. an unreachable goal: reported, never hidden
        err, result = str(e), None
    wall = time.perf_counter() - t0
    wins = _summed(finished, "warm_start_wins")
    plans = sum(l.plans for l in finished)
    unplannable = plans - sum(wins.values())
    row = {
        "course": course_name,
        "planner": planner_name,
        "laps_flown": laps,
        "wall_time_s": wall,
        "error": err,
        "stop_bound_m": planner.stop_bound,
        "warm_start_wins": wins,
        "recovery_entered": _summed(finished, "recovery_entered"),
        "recovery_rescued": _summed(finished, "recovery_rescued"),
        "planner_infeasible": sum(l.infeasible_plans for l in finished) - unplannable,
    }
    if result is None:
        row.update(
            laps_completed=0,
            collisions=0,
            infeasible_plans=None,
            lap_times_s=[],
            clean_lap_times_s=[],
            min_clearance_m=None,
            plans=plans,
        )
        return row
    done = [l for l in result.laps if l.completed]
    row.update(
        laps_completed=result.laps_completed,
        collisions=result.collisions,
        infeasible_plans=result.infeasible_plans,
        infeasible_per_lap=result.infeasible_plans / laps,
        plans=len(result.latencies_ms),
        lap_times_s=[l.lap_time_s for l in done],
        clean_lap_times_s=[l.lap_time_s for l in result.laps if l.clean],
        mean_lap_time_s=float(np.mean([l.lap_time_s for l in done])) if done else None,
        min_clearance_m=min(l.min_clearance_m for l in result.laps),
        latency_median_ms=float(np.median(result.latencies_ms)) if result.latencies_ms else None,
        events=[{"t": e.time, "pos": list(e.position), "obstacle": e.obstacle} for e in result.events],
    )
    return row


def aggregate(rows: list[dict]) -> dict:
    """Per planner and family (``forest`` / ``shipped``): the target quantities."""
    out: dict = {}
    for r in rows:
        fam = "forest" if r["course"].startswith("forest_") else "shipped"
        a = out.setdefault(r["planner"], {}).setdefault(
            fam,
            {
                "laps_flown": 0,
                "laps_completed": 0,
                "collisions": 0,
                "infeasible_plans": 0,
                "errors": 0,
                "lap_times_s": [],
                "warm_start_wins": Counter(),
                "recovery_entered": Counter(),
                "recovery_rescued": Counter(),
            },
        )
        a["laps_flown"] += r["laps_flown"]
        a["laps_completed"] += r["laps_completed"]
        a["collisions"] += r["collisions"]
        a["infeasible_plans"] += r["infeasible_plans"] or 0
        a["errors"] += int(r["error"] is not None)
        a["lap_times_s"] += r["lap_times_s"]
        for k in ("warm_start_wins", "recovery_entered", "recovery_rescued"):
            a[k].update(r[k])
    for fams in out.values():
        for a in fams.values():
            a["completed_fraction"] = a["laps_completed"] / max(1, a["laps_flown"])
            a["infeasible_per_lap"] = a["infeasible_plans"] / max(1, a["laps_flown"])
            a["mean_lap_time_s"] = float(np.mean(a["lap_times_s"])) if a["lap_times_s"] else None
            for k in ("warm_start_wins", "recovery_entered", "recovery_rescued"):
                a[k] = dict(a[k])
    return out


def campaign_reference() -> dict:
    """Collisions per lap of the committed campaign, keyed ``course/planner``."""
    path = ROOT / "docs" / "results" / "campaign.json"
    if not path.exists():
        return {}
    rows = json.loads(path.read_text())["rows"]
    return {
        f"{r['course']}/{r['planner']}": {
            "collisions_per_lap": r["collisions_per_lap"],
            "mean_lap_time_s": r["mean_lap_time_s"],
            "infeasible_per_lap": r["infeasible_plans"] / max(1, r["laps_flown"]),
        }
        for r in rows
    }


def targets(rows: list[dict], agg: dict) -> dict:
    t: dict = {}
    for p, fams in agg.items():
        for fam, a in fams.items():
            t[f"{p}/{fam}/completed>=99%"] = a["completed_fraction"] >= TARGETS["laps_completed_fraction_min"]
            t[f"{p}/{fam}/infeasible_per_lap<=0.5"] = a["infeasible_per_lap"] <= TARGETS["infeasible_per_lap_max"]
    if "risk" in agg and "forest" in agg["risk"]:
        t["risk/forest/0 collisions"] = agg["risk"]["forest"]["collisions"] == 0
    by = {(r["course"], r["planner"]): r for r in rows}
    risk, base = by.get(("city_block", "risk")), by.get(("city_block", "no-risk"))
    if risk and base and risk["lap_times_s"] and base["clean_lap_times_s"]:
        ratio = float(np.mean(risk["lap_times_s"]) / np.mean(base["clean_lap_times_s"]) - 1)
        t["city_block risk lap time vs no-risk clean laps"] = ratio
        t["city_block risk within +10%"] = ratio <= TARGETS["city_block_risk_lap_time_vs_no_risk_clean_max"]
    ref = campaign_reference()
    new = {}
    for r in rows:
        k = f"{r['course']}/{r['planner']}"
        if k in ref:
            new[k] = {
                "collisions_per_lap": r["collisions"] / r["laps_flown"],
                "campaign_collisions_per_lap": ref[k]["collisions_per_lap"],
            }
    t["vs_campaign"] = new
    return t


def _value(s: str):
    for cast in (int, float):
        try:
            return cast(s)
        except ValueError:
            pass
    return {"true": True, "false": False, "none": None}.get(s.lower(), s)


def main(argv=None) -> int:
    tune_allocator()  # the CLI's process setting: time what its users get (TORCH_MPPI_KEEP_HEAP=0: off)
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--forests", type=int, default=3)
    ap.add_argument("--forest-first", type=int, default=0, help="index of the first seed of the split")
    ap.add_argument("--forest-laps", type=int, default=1)
    ap.add_argument("--shipped-laps", type=int, default=2)
    ap.add_argument("--split", default="dev", choices=("dev", "test"))
    ap.add_argument("--difficulty", type=float, default=0.5)
    ap.add_argument("--planners", default="risk,no-risk,vmax-linear")
    ap.add_argument("--courses", default="paper_sim,rect_loop,city_block", help="shipped courses ('' for none)")
    ap.add_argument("--seed", type=int, default=0, help="closed-loop noise seed")
    ap.add_argument("--lap-timeout", type=float, default=60.0)
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="PlannerConfig field override for every run (repeatable)",
    )
    ap.add_argument("--sweep", default=None, metavar="NAME=v1,v2,...")
    ap.add_argument("--w-risk-sweep", default=None, metavar="v1,v2,...")
    ap.add_argument("--sweep-planners", default="risk")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "completion.json"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    known = set(PlannerConfig().flat())
    overrides = {}
    for s in args.set:
        k, v = s.split("=", 1)
        if k not in known:
            ap.error(f"--set: unknown PlannerConfig field {k!r}")
        overrides[k] = _value(v)
    config = PlannerConfig(**overrides)
    if args.w_risk_sweep is not None:
        args.sweep = f"w_risk={args.w_risk_sweep}"
    t0 = time.perf_counter()
    forests = forest_courses(args.forests, args.split, args.difficulty, args.forest_first) if args.forests else []
    out = {
        "benchmark": "completion",
        "command": " ".join(["python", "benchmarks/completion.py", *sys.argv[1:]]),
        "split": args.split,
        "difficulty": args.difficulty,
        "seed": args.seed,
        "overrides": overrides,
        "forests": [name for name, _ in forests],
    }
    if args.sweep:
        name, values = args.sweep.split("=", 1)
        if name not in known:
            ap.error(f"--sweep: unknown PlannerConfig field {name!r}")
        curve = []
        for v in (_value(x) for x in values.split(",")):
            cfg = replace(config, **{name: v})
            for p in args.sweep_planners.split(","):
                rows = [fly(cn, c, p, cfg, args.forest_laps, args.seed, args.lap_timeout) for cn, c in forests]
                a = aggregate(rows)[p]["forest"]
                curve.append(
                    {
                        name: v,
                        "planner": p,
                        "collisions": a["collisions"],
                        "laps_flown": a["laps_flown"],
                        "laps_completed": a["laps_completed"],
                        "infeasible_per_lap": a["infeasible_per_lap"],
                        "mean_lap_time_s": a["mean_lap_time_s"],
                        "lap_times_s": a["lap_times_s"],
                        "rows": rows,
                    }
                )
                print(
                    f"{name}={v} {p}: collisions {a['collisions']}, completed {a['laps_completed']}/"
                    f"{a['laps_flown']}, infeasible/lap {a['infeasible_per_lap']:.2f}, mean lap "
                    f"{a['mean_lap_time_s']}",
                    flush=True,
                )
        out.update(mode="sweep", sweep=name, curve=curve)
    else:
        shipped = [(n, load(n)) for n in args.courses.split(",") if n]
        rows = []
        for cn, c in forests + shipped:
            laps = args.forest_laps if cn.startswith("forest_") else args.shipped_laps
            for p in args.planners.split(","):
                rows.append(fly(cn, c, p, config, laps, args.seed, args.lap_timeout))
                r = rows[-1]
                print(
                    f"{cn:>14} {p:>12}: {r['laps_completed']}/{laps} laps, collisions {r['collisions']}, "
                    f"infeasible {r['infeasible_plans']}, lap times {[round(x, 2) for x in r['lap_times_s']]}, "
                    f"wins {r['warm_start_wins']}, rescued {r['recovery_rescued']} of {r['recovery_entered']}"
                    + (f", ERROR {r['error']}" if r["error"] else ""),
                    flush=True,
                )
        agg = aggregate(rows)
        out.update(
            mode="completion", rows=rows, aggregate=agg, targets=targets(rows, agg), campaign=campaign_reference()
        )
    out["wall_time_s"] = time.perf_counter() - t0
    write_json_atomic(args.out, out)
    print(f"wrote {args.out} ({out['wall_time_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
