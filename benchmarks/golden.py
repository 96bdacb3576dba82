"""Golden record of same-seed plans and closed-loop laps: a refactor must leave it bit-identical.

``python benchmarks/golden.py --out golden.json`` writes, for every shipped planner and three
presets, the SHA-256 of the plan's waypoints and coefficients from a fixed start and seed, and
for two planners one short closed-loop lap (its lap record and the SHA-256 of the flown series).
``python benchmarks/golden.py --compare golden.json`` recomputes and lists every difference (exit
1 if any). ``--course PATH`` records on another course (default ``tests/data/small_loop.toml``),
e.g. a generated gates course, whose ESDF has a 3-D layer and whose cost-to-go is 3-D. Not a
test: it takes about a minute and reads the shipped checkpoints.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from sim.courses import load
from sim.loop.closed_loop import ClosedLoopConfig, run_closed_loop
from sim.loop.planners import PLANNERS, make_planner
from torch_mppi.planner import PlannerConfig

ROOT = Path(__file__).resolve().parent.parent
COURSE = ROOT / "tests" / "data" / "small_loop.toml"
PRESETS = {"fast": PlannerConfig.fast, "default": PlannerConfig, "paper": PlannerConfig.paper}


def _sha(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = a.detach().cpu().numpy() if torch.is_tensor(a) else np.asarray(a)
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def _num(x):
    return None if x is None else float(x)


def plans(course) -> dict:
    start, goal = np.asarray(course.start.position), np.asarray(course.goals[0])
    out = {}
    for preset, make in PRESETS.items():
        for name in PLANNERS:
            planner = make_planner(name, course, replace(make(), n_iter=8), vehicle="crazyflie2")
            first = planner.plan(start, np.zeros(3), np.zeros(3), goal, seed=7)
            again = planner.plan(start + 0.05, np.array([0.4, 0.0, 0.0]), np.zeros(3), goal, warm_start=first, seed=8)
            out[f"{preset}/{name}"] = {
                "first": _sha(first.waypoints, first.coefficients),
                "warm": _sha(again.waypoints, again.coefficients),
                "feasible": [bool(first.feasible), bool(again.feasible)],
                "bound": [_num(planner.bound(first)), _num(planner.bound(again))],
            }
    return out


def laps(course) -> dict:
    out = {}
    for name in ("risk", "vmax-linear"):
        planner = make_planner(name, course, replace(PlannerConfig.fast(), n_iter=20), vehicle="crazyflie2")
        r = run_closed_loop(course, planner, ClosedLoopConfig(laps=1, lap_timeout=30.0), seed=3)
        lap = r.laps[0]
        s = r.series
        out[name] = {
            "completed": bool(lap.completed),
            "lap_time_s": float(lap.lap_time_s),
            "collisions": int(lap.collisions),
            "plans": int(lap.plans),
            "infeasible_plans": int(lap.infeasible_plans),
            "min_clearance_m": float(lap.min_clearance_m),
            "series": _sha(s["t"], s["pos"], s["vel"], s["cmd_pos"]),
        }
    return out


def record(path=COURSE) -> dict:
    torch.set_num_threads(1)
    course = load(path)
    return {"plans": plans(course), "laps": laps(course)}


def _diff(a, b, path=""):
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                yield f"{path}/{k}: only in {'golden' if k in a else 'now'}"
            else:
                yield from _diff(a[k], b[k], f"{path}/{k}")
    elif a != b:
        yield f"{path}: golden {a!r}, now {b!r}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--out", type=Path, help="write the golden record here")
    g.add_argument("--compare", type=Path, help="compare against this golden record")
    ap.add_argument("--course", type=Path, default=COURSE, help="the course (default: %(default)s)")
    args = ap.parse_args(argv)
    now = record(args.course)
    if args.out:
        tmp = args.out.with_suffix(args.out.suffix + ".tmp")
        tmp.write_text(json.dumps(now, indent=1) + "\n")
        tmp.replace(args.out)
        print(f"wrote {args.out}")
        return 0
    diffs = list(_diff(json.loads(args.compare.read_text()), now))
    for d in diffs:
        print(d)
    print(f"{len(diffs)} difference(s) from {args.compare}")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
