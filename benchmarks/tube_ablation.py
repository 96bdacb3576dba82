"""What makes a tube narrow: the inputs and the time resolution of the learned tube (issue 28 §5).

    python benchmarks/tube_ablation.py --data /work/data/tube_round0.npz [more.npz] \
        [--seed 0] [--max-epochs 300] [--out docs/results/issue28/tube_ablation.json]

Every variant is trained on the training flights of ``risk-mppi train``'s split (60/20/20 by flight,
``--seed``) and measured on the *calibration* flights only (the planner's), cross-fitted: the
calibration flights are halved by flight, each half calibrates (split conformal on the window
score, offset or ratio) and the other half measures, and the two are averaged. The test flights
are not read: this is a dev-side choice. Reported per variant: the share of windows wholly inside
the calibrated tube and the mean tube width over the flown points, and the same width at exactly
0.95 coverage of each half ("equal coverage").

Variants: the scalar MLP (one number per plan, the constant tube); the tube MLP with 2 knots
(0, 1.1 s: linear in time), the default 6 knots (``DEFAULT_KNOTS``) and 12 knots (every 0.1 s);
the 6-knot tube without the plan-time inputs (zero error, 1 s window); the speed tube
(``a + b |v| + c |a|``) and the ``v_max`` line.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from risk_models import FeatureSpec  # noqa: E402
from risk_models.files import write_json_atomic  # noqa: E402
from risk_models.fit import fit_mlp, fit_vmax_linear, split_by_group  # noqa: E402
from risk_models.hausdorff import LAG_S  # noqa: E402
from risk_models.tube import DEFAULT_KNOTS, interp_matrix  # noqa: E402
from risk_models.tube_fit import (  # noqa: E402
    calibrated_scores,
    fit_speed_tube,
    fit_tube_mlp,
    lagged_label,
    on_grid,
    window_scores,
)
from torch_mppi.planner import PlannerConfig  # noqa: E402
from train.risk import concatenate, load_dataset, planner_features  # noqa: E402
from train.tube import kinematics_grid, trimmed_points  # noqa: E402


def _halves(group, idx, seed):
    g = group[idx]
    u = np.unique(g)
    first = set(np.random.default_rng(seed + 1).permutation(u)[: len(u) // 2].tolist())
    a = np.isin(g, list(first))
    return idx[a], idx[~a]


def _calibrate(grid, t, d, horizon, idx, score, alpha=0.05):
    """The offset (or factor) from windows ``idx``."""
    e, _ = window_scores(t[idx], d[idx], grid[idx], horizon)
    if score == "offset":
        k = int(np.ceil((len(e) + 1) * (1 - alpha)))
        return float(np.partition(e, k - 1)[k - 1])
    lo, hi = 0.05, 50.0  # the smallest factor with the conformal share inside (bisection in log)
    need = np.ceil((len(e) + 1) * (1 - alpha)) / len(e)
    for _ in range(50):
        mid = float(np.sqrt(lo * hi))
        e, _ = window_scores(t[idx], d[idx], grid[idx] * mid, horizon)
        lo, hi = (lo, mid) if (e <= 0).mean() >= need else (mid, hi)
    return hi


def _measure(grid, t, d, horizon, A, B, score):
    out = []
    for P, Q in ((A, B), (B, A)):
        c = _calibrate(grid, t, d, horizon, P, score)
        if score == "offset":
            e, w = calibrated_scores(grid[Q], c, t[Q], d[Q], horizon)
        else:
            e, w = window_scores(t[Q], d[Q], grid[Q] * c, horizon)
        eq, _ = window_scores(t[Q], d[Q], grid[Q], horizon)
        q = float(np.quantile(eq, 0.95, method="higher"))
        e2, w2 = calibrated_scores(grid[Q], q, t[Q], d[Q], horizon)
        out.append(((e <= 0).mean(), w.mean(), w2.mean()))
    cov, width, eq_width = np.mean(out, 0)
    return {"coverage": float(cov), "mean_width_m": float(width), "mean_width_at_equal_coverage_m": float(eq_width)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-epochs", type=int, default=300)
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/tube_ablation.json"))
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    data = concatenate([load_dataset(p) for p in args.data], args.data)
    cfg = PlannerConfig.paper()
    tr, cal, _ = split_by_group(data["group"], (0.6, 0.2, 0.2), args.seed)
    cal = cal[data["source"][cal] == 1]
    A, B = _halves(data["group"], cal, args.seed)
    t_fl, d_fl = trimmed_points(data)
    lab = lagged_label(t_fl, d_fl, LAG_S)
    t_grid = torch.linspace(0.0, cfg.horizon, cfg.K)
    grids, notes = {}, {}
    spec = FeatureSpec(horizon=cfg.horizon, plan_inputs=True)
    X, v = planner_features(data, args.data[0], spec, cfg)
    spec0 = FeatureSpec(horizon=cfg.horizon, plan_inputs=False)
    X0, _ = planner_features(data, args.data[0], spec0, cfg)
    d_w = np.asarray(data["d_window_directed"], dtype=np.float64)
    common = dict(groups=data["group"][tr], seed=args.seed, max_epochs=args.max_epochs)
    print("scalar MLP ...", flush=True)
    mlp, _ = fit_mlp(X[tr], d_w[tr], spec=spec, **common)
    with torch.no_grad():
        grids["scalar_mlp"] = np.repeat(mlp.predict_features(X).double().numpy()[:, None], cfg.K, 1)
    lin = fit_vmax_linear(v[tr], d_w[tr])
    grids["vmax_linear"] = np.repeat(lin.bound_from_vmax(torch.as_tensor(v)).numpy()[:, None], cfg.K, 1)
    sp_g, ac_g = kinematics_grid(data, t_grid)
    h = cfg.horizon / (cfg.K - 1)
    st = fit_speed_tube(
        np.where(np.isnan(t_fl), np.nan, on_grid(sp_g, t_fl, h))[tr], on_grid(ac_g, t_fl, h)[tr], lab[tr]
    )
    grids["speed_tube"] = st.from_kinematics(torch.from_numpy(sp_g), torch.from_numpy(ac_g)).numpy()
    variants = {
        "tube_2_knots": (X, spec, (0.0, 1.1)),
        "tube_6_knots": (X, spec, DEFAULT_KNOTS),
        "tube_12_knots": (X, spec, tuple(round(0.1 * i, 1) for i in range(12))),
        "tube_6_knots_no_plan_inputs": (X0, spec0, DEFAULT_KNOTS),
    }
    for name, (XX, sp, knots) in variants.items():
        print(f"{name} ...", flush=True)
        m, hist = fit_tube_mlp(XX[tr], t_fl[tr], lab[tr], spec=sp, knots=knots, **common)
        with torch.no_grad():
            kv = m.predict_features(torch.as_tensor(XX, dtype=torch.float32)).double()
        grids[name] = (kv @ interp_matrix(knots, t_grid.double()).t()).numpy()
        notes[name] = {"knots_s": list(knots), "best_epoch": hist["best_epoch"]}
    results = {}
    for name, g in grids.items():
        results[name] = {score: _measure(g, t_fl, d_fl, cfg.horizon, A, B, score) for score in ("offset", "ratio")}
        results[name].update(notes.get(name, {}))
        r = results[name]
        print(
            f"{name:28s} offset: inside {r['offset']['coverage']:.3f}, "
            f"width {r['offset']['mean_width_m'] * 1e3:.2f} mm; "
            f"ratio: inside {r['ratio']['coverage']:.3f}, width {r['ratio']['mean_width_m'] * 1e3:.2f} mm; "
            f"equal coverage {r['offset']['mean_width_at_equal_coverage_m'] * 1e3:.2f} mm",
            flush=True,
        )
    # the time profile of the label: why resolution in time earns little
    s = data["source"] == 1
    bins = [0.0, 0.1, 0.2, 0.3, 0.5, 0.7, 0.9, 1.2]
    profile = []
    for lo, hi in zip(bins[:-1], bins[1:]):
        sel = (t_fl[s] >= lo) & (t_fl[s] < hi)
        profile.append(
            {
                "t_s": [lo, hi],
                "mean_label_m": float(np.nanmean(np.where(sel, d_fl[s], np.nan))),
                "points": int(sel.sum()),
            }
        )
    doc = {
        "command": f"python benchmarks/tube_ablation.py --data {' '.join(args.data)} --seed {args.seed} "
        f"--max-epochs {args.max_epochs}",
        "measured_on": "the calibration flights (planner) of the train split, cross-fitted halves; test flights unread",
        "n_calibration_windows": [int(len(A)), int(len(B))],
        "lag_s": LAG_S,
        "variants": results,
        "label_profile_planner_flights": profile,
        "wall_s": time.perf_counter() - t0,
        "platform": platform.platform(),
    }
    write_json_atomic(Path(args.out), doc)
    print(f"wrote {args.out} ({doc['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
