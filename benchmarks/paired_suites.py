"""Compare two runs of the same suite that differ in one setting (JSON output; never a timed test).

``A`` and ``B`` are ``risk-mppi benchmark`` output folders over the same courses and noise seeds
(e.g. ``--planner-config default`` vs ``fast``, or ``--calibration static`` vs ``adaptive``). Per
planner flown in both: collisions and laps in each, the rate ratio B / A with its exact
conditional interval (:func:`sim.loop.stats.rate_ratio`), the per-course differences in collisions,
and the median per-course ratio of mean completed-lap times B / A with a bootstrap interval over
courses (:func:`sim.loop.stats.bootstrap_ratio`); the in-flight coverage of each.

Usage::

    python benchmarks/paired_suites.py A_DIR B_DIR [--planners risk,no-risk] [--first-laps N] [--out compare.json]

``--first-laps N`` compares only the first ``N`` laps of each run (e.g. a 2-lap run against a
1-lap one on the same seeds); the stalls of each side are counted too.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from risk_models.files import write_json_atomic
from sim.loop import stats
from torch_mppi import tune_allocator

ROOT = Path(__file__).resolve().parents[1]


def _courses(d: Path) -> dict:
    doc = json.loads((d / "suite.json").read_text())
    return {c["dir"]: c["results"]["planners"] for c in doc["courses"]}


def compare(a: Path, b: Path, planners: list[str], first_laps: int | None = None) -> dict:
    """``first_laps``: compare only each run's first laps (runs with different lap counts)."""
    ca, cb = _courses(a), _courses(b)
    if set(ca) != set(cb):
        raise ValueError(f"{a} and {b} hold different courses: {sorted(set(ca) ^ set(cb))}")
    out = {"a": str(a), "b": str(b), "courses": len(ca), "planners": {}}
    for n in planners:
        if any(n not in ca[k] or n not in cb[k] for k in ca):
            raise ValueError(f"planner {n!r} was not flown on every course of both runs")
        diffs, ta, tb, cov = [], [], [], {"a": [], "b": []}
        ea = eb = la = lb = 0
        stalls = {"a": 0, "b": 0}
        for k in sorted(ca):
            pa, pb = ({**p, "laps": p["laps"][:first_laps]} for p in (ca[k][n], cb[k][n]))
            stalls["a"] += sum(int(l.get("stalls", 0)) for l in pa["laps"])
            stalls["b"] += sum(int(l.get("stalls", 0)) for l in pb["laps"])
            xa, xb = sum(l["collisions"] for l in pa["laps"]), sum(l["collisions"] for l in pb["laps"])
            ea, eb, la, lb = ea + xa, eb + xb, la + len(pa["laps"]), lb + len(pb["laps"])
            diffs.append(xb - xa)
            done = [[l["lap_time_s"] for l in p["laps"] if l["completed"]] for p in (pa, pb)]
            ta.append(statistics.mean(done[0]) if done[0] else None)
            tb.append(statistics.mean(done[1]) if done[1] else None)
            for side, p in (("a", pa), ("b", pb)):
                if p.get("coverage_in_flight") is not None:
                    cov[side].append(p["coverage_in_flight"])
        out["planners"][n] = {
            "collisions": {"a": ea, "b": eb},
            "laps": {"a": la, "b": lb},
            "stalls": stalls,
            "rate_ratio_b_over_a": stats.rate_ratio(eb, lb, ea, la),
            "per_course_collision_difference_b_minus_a": diffs,
            "lap_time_ratio_b_over_a": stats.bootstrap_ratio(tb, ta),
            "coverage_in_flight_mean": {s: (statistics.mean(v) if v else None) for s, v in cov.items()},
        }
    return out


def main(argv=None) -> int:
    tune_allocator()  # the CLI's process setting: time what its users get (TORCH_MPPI_KEEP_HEAP=0: off)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("--planners", default="risk,no-risk")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--first-laps", type=int, default=None, help="compare only each run's first N laps")
    args = ap.parse_args(argv)
    res = compare(args.a, args.b, args.planners.split(","), args.first_laps)
    if args.out is not None:
        write_json_atomic(args.out, res)
    for n, r in res["planners"].items():
        rr, lt = r["rate_ratio_b_over_a"], r["lap_time_ratio_b_over_a"]
        print(
            f"{n}: collisions A {r['collisions']['a']}/{r['laps']['a']} laps, "
            f"B {r['collisions']['b']}/{r['laps']['b']}; "
            f"rate ratio B/A {rr['estimate']} [{rr['low']:.3g}, {rr['high']:.3g}]; lap time B/A {lt['estimate']:.4f} "
            f"[{lt['low']:.4f}, {lt['high']:.4f}]; coverage {r['coverage_in_flight_mean']}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
