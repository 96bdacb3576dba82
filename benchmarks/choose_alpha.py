"""Choose the risk level alpha for a per-lap collision target, on ``dev`` courses only (issue 19 §4).

    python benchmarks/choose_alpha.py --data data/cl_round0.npz [data/cl_round1.npz] \
        --checkpoint checkpoints/crazyflie2_mlp --alphas 0.05,0.02,0.01 \
        --courses-per-family 4 --laps 2 --target 0.01 --out docs/results/issue19/alpha

The shipped MLP's network is kept; only its conformal offset changes with alpha: for each alpha
the offset is the conformal quantile of ``d_window_directed - d_hat_raw`` on the calibration
flights of the closed-loop data (split by flight as ``risk-mppi train`` splits it: seed 0,
60/20/20, the planner's flights of the calibration part). Each calibrated model flies the ``dev``
suite (``risk`` planner, ``fast()``, 1 s replanning) and the collisions per lap (exact Poisson
interval), the laps with a collision, the clean-lap time and the in-flight coverage are
recorded. The chosen alpha is the largest one whose collisions per lap are at most ``--target``
(by the point estimate, with its interval reported); none qualifying: the smallest alpha.

How alpha relates to collisions per lap: alpha is the miss rate per executed window. A miss lets
the vehicle stray past the bound on one window, but it becomes a collision only where the plan
also runs with less than the bound's margin to an obstacle, so collisions per lap are far below
``alpha`` times the windows per lap; the table this writes measures the relation.

Writes ``OUT/alpha.json`` (the table and the choice) and ``OUT/mlp_a<alpha>.*`` checkpoints.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

import risk_models
from risk_models import Calibrated, save
from risk_models.conformal import conformal_offset
from risk_models.files import write_json_atomic
from risk_models.fit import predict, split_by_group
from sim.experiments.suite import run_suite
from torch_mppi.planner import PlannerConfig
from train.risk import concatenate, load_dataset


def calibration_scores(paths, checkpoint, seed: int = 0) -> tuple:
    """``(inner model, raw d_hat, d, calibration rows, test rows)`` on the planner's flights."""
    data = concatenate([load_dataset(p) for p in paths], list(paths))
    inner = risk_models.load(checkpoint).estimator
    _, cal, te = split_by_group(data["group"], (0.6, 0.2, 0.2), seed)
    planner = data["source"] == 1
    cal, te = cal[planner[cal]], te[planner[te]]
    cfg = PlannerConfig.paper()
    t = torch.linspace(0.0, cfg.horizon, cfg.K)
    inputs = data["plan_inputs"] if inner.spec.plan_inputs else None
    raw = predict(inner, data["coefficients"], float(data["T"]), t, inputs=inputs)
    return inner, raw, np.asarray(data["d_window_directed"], float), cal, te


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--checkpoint", default="checkpoints/crazyflie2_mlp")
    ap.add_argument("--alphas", default="0.05,0.02,0.01")
    ap.add_argument("--courses-per-family", type=int, default=4)
    ap.add_argument("--laps", type=int, default=2)
    ap.add_argument("--target", type=float, default=0.01, help="collisions per lap")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="docs/results/issue19/alpha")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    inner, raw, d, cal, te = calibration_scores(args.data, args.checkpoint)
    rows = []
    for alpha in [float(a) for a in args.alphas.split(",")]:
        offset = conformal_offset(d[cal], raw[cal], alpha)
        ck = out / f"mlp_a{alpha:g}"
        save(ck, Calibrated(inner, offset, alpha, len(cal)), {"label": "window_directed"})
        bound = np.maximum(raw[te] + offset, 0.0)
        suite = run_suite(
            "dev",
            args.courses_per_family,
            out / f"dev_a{alpha:g}",
            planners=["risk"],
            laps=args.laps,
            workers=args.workers,
            config=PlannerConfig.fast(),
            checkpoints={"mlp": str(ck)},
            figures=False,
        )
        agg = suite["aggregate"]["planners"]["risk"]
        rows.append(
            {
                "alpha": alpha,
                "offset_m": offset,
                "test_windows_coverage": float(np.mean(d[te] <= bound)),
                "test_windows_mean_bound_m": float(bound.mean()),
                "laps": agg["laps_flown"],
                "collisions": agg["collisions"],
                "collisions_per_lap": agg["collisions_per_lap"],
                "laps_with_collision": agg["laps_with_collision"],
                "clean_lap_time_s": (agg["lap_time_s"]["clean"] or {}).get("median"),
                "coverage_in_flight_mean": agg.get("coverage_in_flight_mean"),
            }
        )
        print(json.dumps(rows[-1]["collisions_per_lap"]), alpha, flush=True)
    ok = [r for r in rows if r["collisions_per_lap"]["estimate"] <= args.target]
    chosen = max(ok, key=lambda r: r["alpha"]) if ok else min(rows, key=lambda r: r["alpha"])
    doc = {
        "command": "python benchmarks/choose_alpha.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "target_collisions_per_lap": args.target,
        "suite": "dev",
        "rows": rows,
        "chosen_alpha": chosen["alpha"],
    }
    write_json_atomic(out / "alpha.json", doc)
    print(f"chosen alpha {chosen['alpha']:g} (target {args.target} collisions per lap); wrote {out / 'alpha.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
