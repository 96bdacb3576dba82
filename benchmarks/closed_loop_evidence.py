"""Summarise suite runs for issue 19's evidence: collisions, clean laps, matched in-flight coverage.

    python benchmarks/closed_loop_evidence.py DIR [DIR ...] --out docs/results/issue19/evidence.json

For every suite folder (``risk-mppi benchmark --out DIR``) and planner: laps, collisions with the
exact Poisson interval, the paired clean-lap time ratio against ``no-risk`` (when flown), and the
matched in-flight coverage pooled over every executed plan of every course
(the window inside its bound: ``tube_excess <= 0``, for a constant bound ``d_window_directed <=
d_hat``; a plan cut by a lap boundary counted once) with its Clopper-Pearson interval, per family
too, plus the mean bound (a tube's largest value), the mean tube width over the flown points and
the mean window label over the same plans. Reads each course's ``results.json`` (which keeps the per-plan segments).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from risk_models.files import write_json_atomic
from sim.loop.laps import covered_windows
from sim.loop.stats import proportion


def _plans(segments: list[dict]) -> list[dict]:
    """One record per plan: the pieces of a plan cut by a lap boundary merged (max label)."""
    out: dict = {}
    for s in segments:
        if s.get("d_hat") is None:
            continue
        key = s["plan"]
        if key in out:
            out[key]["d_window_directed"] = max(out[key]["d_window_directed"], s["d_window_directed"])
            if "tube_excess" in s:
                out[key]["tube_excess"] = max(out[key].get("tube_excess", -np.inf), s["tube_excess"])
        else:
            out[key] = dict(s)
    return list(out.values())


def summarise(folder: Path) -> dict:
    suite = json.loads((folder / "suite.json").read_text())
    agg = suite["aggregate"]["planners"]
    out = {"suite": suite["suite"], "loop": suite["loop"], "planners": {}}
    for name in suite["planners"]:
        segs_by_family: dict = {}
        for c in suite["courses"]:
            res = json.loads((folder / c["dir"] / "results.json").read_text())
            p = res["planners"][name]
            segs = [s for lap in p["laps"] for s in lap["segments"]]
            segs_by_family.setdefault(c["family"], []).extend(_plans(segs))
        a = agg[name]
        row = {
            "laps": a["laps_flown"],
            "collisions": a["collisions"],
            "collisions_per_lap": a["collisions_per_lap"],
            "laps_with_collision": a["laps_with_collision"],
            "clean_laps": a.get("clean_laps"),
            "clean_lap_time_median_s": (a["lap_time_s"]["clean"] or {}).get("median"),
            "ratio_vs_no_risk": a.get("lap_time_ratio_vs_no-risk"),
        }
        plans = [s for v in segs_by_family.values() for s in v]
        if plans:
            cov = covered_windows(plans, "d_window_directed", False)  # plans already merged per course
            row["coverage_in_flight"] = proportion(sum(cov), len(cov))
            by = {f: covered_windows(v, "d_window_directed", False) for f, v in segs_by_family.items() if v}
            row["coverage_by_family"] = {f: proportion(sum(c), len(c)) for f, c in by.items()}
            row["mean_bound_m"] = float(np.mean([s["d_hat"] for s in plans]))
            widths = [s["tube_mean"] for s in plans if "tube_mean" in s]
            row["mean_tube_width_m"] = float(np.mean(widths)) if widths else None
            row["mean_window_label_m"] = float(np.mean([s["d_window_directed"] for s in plans]))
        out["planners"][name] = row
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folders", nargs="+")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    doc = {str(f): summarise(Path(f)) for f in args.folders}
    write_json_atomic(Path(args.out), doc)
    for f, s in doc.items():
        print(f)
        for name, r in s["planners"].items():
            c = r.get("coverage_in_flight") or {}
            print(
                f"  {name:14s} laps {r['laps']:4d} collisions {r['collisions']:3d} "
                f"[{r['collisions_per_lap']['low']:.3f}, {r['collisions_per_lap']['high']:.3f}]/lap  "
                f"clean t {r['clean_lap_time_median_s']}  coverage {c.get('estimate', float('nan')):.3f} "
                f"[{c.get('low', float('nan')):.3f}, {c.get('high', float('nan')):.3f}]  "
                f"bound {r.get('mean_bound_m', float('nan')) * 1e3:.2f} mm"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
