"""The shift between two rounds of closed-loop collection (issue 19 §2: collect, train, re-collect).

    python benchmarks/round_shift.py --rounds data/cl_round0.npz data/cl_round1.npz \
        --checkpoint ROUND1_COLLECTOR_MLP --out docs/results/issue19/round_shift.json

Round 0 is flown by the planner with v0.3's bound, round 1 by the planner with the bound trained
on round 0 (``--checkpoint``). On the planner's flights of each round: how many windows, the
window label (mean, 95th percentile), the commanded top speed, the tracking error at plan time,
and the round-0 model's coverage and mean bound -- on round 0's held-out flights (the test part of
``risk-mppi train``'s split) and on all of round 1 (flights it never saw, flown with it).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

import risk_models
from risk_models.files import write_json_atomic
from risk_models.fit import predict, split_by_group
from torch_mppi.planner import PlannerConfig
from train.risk import load_dataset


def _describe(data, rows, est) -> dict:
    cfg = PlannerConfig.paper()
    t = torch.linspace(0.0, cfg.horizon, cfg.K)
    d = np.asarray(data["d_window_directed"], float)[rows]
    b = predict(est, data["coefficients"][rows], float(data["T"]), t, inputs=data["plan_inputs"][rows])
    e = np.linalg.norm(data["plan_inputs"][rows, :3], axis=1)
    window = {}
    if "d_window_t" in data:  # schema 4: the window inside its tube (a constant bound: d <= b), the mean width
        from risk_models.tube_fit import tube_on_grid, window_scores
        from train.tube import trimmed_points

        tf, df = trimmed_points(data)
        grid = tube_on_grid(
            est, data["coefficients"][rows], float(data["T"]), cfg.horizon, cfg.K, data["plan_inputs"][rows]
        )
        excess, width = window_scores(tf[rows], df[rows], grid, cfg.horizon)
        window = {"coverage_window_inside": float(np.mean(excess <= 0)), "mean_tube_width_m": float(width.mean())}
        b = grid.max(1)  # a tube's largest value, for the scalar fields below
    return {
        "windows": int(len(rows)),
        "flights": int(len(np.unique(data["group"][rows]))),
        "label_mean_m": float(d.mean()),
        "label_p95_m": float(np.quantile(d, 0.95)),
        "v_max_mean_m_s": float(np.asarray(data["v_max"])[rows].mean()),
        "position_error_at_plan_mean_m": float(e.mean()),
        "coverage": float(np.mean(d <= b)),
        "mean_bound_m": float(b.mean()),
        **window,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", nargs=2, required=True)
    ap.add_argument("--checkpoint", required=True, help="the model trained on round 0 (round 1's collector)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    est = risk_models.load(args.checkpoint)
    r0, r1 = (load_dataset(p) for p in args.rounds)
    _, _, te = split_by_group(r0["group"], (0.6, 0.2, 0.2), 0)
    te0 = te[r0["source"][te] == 1]
    all1 = np.flatnonzero(r1["source"] == 1)
    doc = {
        "command": "python benchmarks/round_shift.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "round0_test_flights": _describe(r0, te0, est),
        "round1_all": _describe(r1, all1, est),
    }
    write_json_atomic(Path(args.out), doc)
    print(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
