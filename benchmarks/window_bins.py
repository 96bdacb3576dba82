"""Why the calibration is per window length (issue 28): one offset vs one per bin, dev side.

    python benchmarks/window_bins.py --data /work/data/tube_round0.npz --checkpoint CKPT \
        [--seed 0] [--out docs/results/issue28/window_bins.json]

The checkpoint's raw model (its calibration dropped) is calibrated on one half of the calibration
flights (the planner's, of ``risk-mppi train``'s split; halved by flight) and measured on the
other, both ways: once with one offset for every window, once with one per window-length bin
(:data:`risk_models.conformal.WINDOW_EDGES`). Reported: the share of windows wholly inside the
tube, all and those longer than 0.7 s (what a 1 s loop flies). No test flight is read.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import risk_models  # noqa: E402
from risk_models.conformal import WINDOW_EDGES  # noqa: E402
from risk_models.files import write_json_atomic  # noqa: E402
from risk_models.fit import split_by_group  # noqa: E402
from risk_models.tube_fit import calibrate_window, calibrated_offsets, calibrated_scores, tube_on_grid, window_scores  # noqa: E402
from torch_mppi.planner import PlannerConfig  # noqa: E402
from train.risk import concatenate, load_dataset  # noqa: E402
from train.tube import trimmed_points  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/window_bins.json"))
    args = ap.parse_args(argv)
    data = concatenate([load_dataset(p) for p in args.data], args.data)
    cfg = PlannerConfig.paper()
    _, cal, _ = split_by_group(data["group"], (0.6, 0.2, 0.2), args.seed)
    cal = cal[data["source"][cal] == 1]
    g = data["group"][cal]
    u = np.unique(g)
    first = set(np.random.default_rng(args.seed + 1).permutation(u)[: len(u) // 2].tolist())
    A, B = cal[np.isin(g, list(first))], cal[~np.isin(g, list(first))]
    t, d = trimmed_points(data)
    w = np.asarray(data["plan_inputs"], dtype=np.float64)[:, 6]
    est = risk_models.load(args.checkpoint).estimator
    G = tube_on_grid(est, data["coefficients"], float(data["T"]), cfg.horizon, cfg.K, data["plan_inputs"])
    out = {"marginal": [], "per_window_bin": []}
    for P, Q in ((A, B), (B, A)):
        e, _ = window_scores(t[P], d[P], G[P], cfg.horizon)
        for name, c in (
            ("marginal", calibrate_window(est, e)),
            ("per_window_bin", calibrate_window(est, e, 0.05, w[P], WINDOW_EDGES)),
        ):
            eq, _ = calibrated_scores(G[Q], calibrated_offsets(c, w[Q]), t[Q], d[Q], cfg.horizon)
            long_ = w[Q] > 0.7
            out[name].append(
                {
                    "windows": int(len(Q)),
                    "inside": float((eq <= 0).mean()),
                    "long_windows": int(long_.sum()),
                    "long_inside": float((eq[long_] <= 0).mean()),
                }
            )
    doc = {
        "command": "python benchmarks/window_bins.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "window_edges_s": list(WINDOW_EDGES),
        "halves": out,
    }
    write_json_atomic(Path(args.out), doc)
    for name, rows in out.items():
        print(
            name,
            ", ".join(f"all {r['inside']:.3f}, > 0.7 s {r['long_inside']:.3f} ({r['long_windows']})" for r in rows),
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
