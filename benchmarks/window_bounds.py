"""Every shipped bound on the same held-out closed-loop windows (issue 19 §5's offline table).

    python benchmarks/window_bounds.py --data data/cl_round0.npz data/cl_round1.npz \
        --out docs/results/issue19/window_bounds.json

The test part of ``risk-mppi train``'s split (by flight, seed 0, 60/20/20), the planner's
flights only: the windows the shipped models were neither trained nor calibrated on. For each
bound: the coverage of the window label (Clopper-Pearson) and the mean bound; the new MLP also
without its plan-time inputs (zero error, the default window) to show what they add; and the MLP
against the line at *equal* coverage (each one's offset moved so that it covers the same share of
these windows, 0.95): the ratio of their mean bounds. (That last step reads the test windows, so
it is a comparison of shapes, not a calibration.)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

import risk_models
from risk_models.files import write_json_atomic
from risk_models.fit import predict, split_by_group
from sim.loop.stats import proportion
from torch_mppi.planner import PlannerConfig
from train.risk import concatenate, load_dataset

ROOT = Path(__file__).resolve().parents[1]
# issue 19's models (the plain names hold issue 28's tubes since; see benchmarks/tube_ablation.py)
MODELS = ("crazyflie2_mlp_scalar_issue19", "crazyflie2_vmax_linear_issue19", "crazyflie2_mlp_rescaled_issue19",
          "crazyflie2_mlp_paper", "crazyflie2_vmax_linear_paper")  # fmt: skip


def _at_coverage(raw: np.ndarray, d: np.ndarray, level: float) -> float:
    """Mean of ``raw + c`` with ``c`` the smallest offset covering ``level`` of ``d``."""
    c = float(np.quantile(d - raw, level, method="higher"))
    return float(np.maximum(raw + c, 0).mean())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--out", default=str(ROOT / "docs/results/issue19/window_bounds.json"))
    args = ap.parse_args(argv)
    data = concatenate([load_dataset(p) for p in args.data], list(args.data))
    _, _, te = split_by_group(data["group"], (0.6, 0.2, 0.2), 0)
    te = te[data["source"][te] == 1]
    d = np.asarray(data["d_window_directed"], float)[te]
    cfg = PlannerConfig.paper()
    t = torch.linspace(0.0, cfg.horizon, cfg.K)
    C, T, X = data["coefficients"][te], float(data["T"]), data["plan_inputs"][te]
    sym = np.asarray(data["d_flown"], float)[te]
    # the tracking error at takeover: the true position minus the plan's start, and its part
    # along the commanded velocity (lag)
    e = data["true_pos"][te] - data["start"][te, 0]
    v0 = data["start"][te, 1]
    u = v0 / np.maximum(np.linalg.norm(v0, axis=1, keepdims=True), 1e-9)
    along = np.abs((e * u).sum(1))
    rows, raw = {}, {}
    for name in MODELS:
        est = risk_models.load(ROOT / "checkpoints" / name)
        b = predict(est, C, T, t, inputs=X)
        raw[name] = predict(est.estimator, C, T, t, inputs=X)
        rows[name] = {
            "coverage": proportion(int((d <= b).sum()), len(d)),
            "mean_bound_m": float(b.mean()),
            "coverage_window_symmetric": float(np.mean(sym <= b)),  # v0.3's in-flight metric
        }
    est = risk_models.load(ROOT / "checkpoints" / MODELS[0])
    b = predict(est, C, T, t)  # no plan inputs: zero error, the default window
    rows[f"{MODELS[0]} without plan inputs"] = {
        "coverage": proportion(int((d <= b).sum()), len(d)),
        "mean_bound_m": float(b.mean()),
    }
    mlp, line = (_at_coverage(raw[k], d, 0.95) for k in MODELS[:2])
    doc = {
        "command": "python benchmarks/window_bounds.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "windows": int(len(te)),
        "flights": int(len(np.unique(data["group"][te]))),
        "label_mean_m": float(d.mean()),
        "window_symmetric_mean_m": float(sym.mean()),
        "takeover_error_mean_m": float(np.linalg.norm(e, axis=1).mean()),
        "takeover_error_along_track_mean_m": float(along.mean()),
        "speed_at_takeover_mean_m_s": float(np.linalg.norm(v0, axis=1).mean()),
        "bounds": rows,
        "equal_coverage_0.95": {"mlp_mean_bound_m": mlp, "line_mean_bound_m": line, "mlp_over_line": mlp / line},
    }
    write_json_atomic(Path(args.out), doc)
    for k, r in rows.items():
        c = r["coverage"]
        cov = f"{c['estimate']:.3f} [{c['low']:.3f}, {c['high']:.3f}]"
        print(f"{k:40s} coverage {cov}  mean {r['mean_bound_m'] * 1e3:.2f} mm")
    print(f"equal coverage 0.95: MLP {mlp * 1e3:.2f} mm, line {line * 1e3:.2f} mm, ratio {mlp / line:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
