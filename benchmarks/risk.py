"""Risk-model inference speed: MLP (+ features) and VmaxLinear on min-jerk TrajectoryBatches.

    python benchmarks/risk.py [--out benchmarks/results/risk.json] [--checkpoint PATH] [--repeats R] [--threads T]

Reports, per N in {50, 1000, 10000}: median microseconds per call and per trajectory (K = 51
samples over the 5 s horizon, float32, under torch.inference_mode as in the planner), and the
feature-extraction share (a ``FeatureExtractor``, as inside ``MLPRisk``).  Without
``--checkpoint`` a seeded, untrained 2 x 64 MLPRisk is timed (speed does not depend on the
weights).  Writes JSON atomically.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import torch

from risk_models import Calibrated, FeatureSpec, MLPRisk, QuantileNet, VmaxLinear, load
from risk_models.features import FeatureExtractor
from risk_models.files import write_json_atomic
from torch_mppi import tune_allocator
from torch_mppi.trajectory import TrajectoryBatch, min_jerk_coefficients


def make_batch(N: int, K: int, seed: int) -> TrajectoryBatch:
    g = torch.Generator().manual_seed(seed)
    p0 = torch.randn(N, 3, generator=g)
    v0 = torch.randn(N, 3, generator=g)
    a0 = torch.randn(N, 3, generator=g)
    wp = p0[:, None] + torch.randn(N, 2, 3, generator=g) * 2
    C = min_jerk_coefficients(p0, v0, a0, wp, 2.5)
    return TrajectoryBatch.from_coefficients(C, 2.5, torch.linspace(0.0, 5.0, K))


def median_us(fn, repeats: int, inner: int) -> float:
    for _ in range(max(3, inner)):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        ts.append((time.perf_counter() - t0) / inner)
    ts.sort()
    return ts[len(ts) // 2] * 1e6


def main(argv=None) -> int:
    tune_allocator()  # the CLI's process setting: time what its users get (TORCH_MPPI_KEEP_HEAP=0: off)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/results/risk.json")
    ap.add_argument("--checkpoint", default=None, help="a risk-model checkpoint to time instead of a random MLP")
    ap.add_argument("--repeats", type=int, default=31)
    ap.add_argument("--K", type=int, default=51)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's default)")
    args = ap.parse_args(argv)
    if args.threads is not None:
        if args.threads < 1:
            ap.error("--threads must be >= 1")
        torch.set_num_threads(args.threads)
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")
    spec = FeatureSpec()
    if args.checkpoint:
        mlp = load(args.checkpoint)
    else:
        net = QuantileNet(spec.n_features, (64, 64), (0.95,), generator=torch.Generator().manual_seed(args.seed))
        mlp = Calibrated(MLPRisk.from_net(net, spec), 0.01)
    lin = Calibrated(VmaxLinear(0.01, 0.03), 0.005)
    features = FeatureExtractor(spec)  # what MLPRisk holds: t constants kept across calls
    results = []
    batches = {N: make_batch(N, args.K, args.seed) for N in (50, 1000, 10000)}  # t: a plain tensor, as the planner's
    with torch.inference_mode():
        for N, b in batches.items():
            inner = max(1, 2000 // N)
            row = {"N": N, "K": args.K}
            for name, fn in (
                ("mlp", lambda b=b: mlp(b)),
                ("features", lambda b=b: features(b)),
                ("vmax_linear", lambda b=b: lin(b)),
            ):
                us = median_us(fn, args.repeats, inner)
                row[f"{name}_us_per_call"] = us
                row[f"{name}_us_per_trajectory"] = us / N
            results.append(row)
            print(
                f"N={N:6d}: mlp {row['mlp_us_per_call']:9.1f} us/call {row['mlp_us_per_trajectory']:7.3f} us/traj"
                f" (features {row['features_us_per_call']:9.1f} us)"
                f"  vmax_linear {row['vmax_linear_us_per_call']:8.1f} us"
            )
    doc = {
        "benchmark": "risk_models inference",
        "model": repr(mlp),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "machine": platform.processor() or platform.machine(),
        "repeats": args.repeats,
        "statistic": "median",
        "results": results,
        "load_average_1min": os.getloadavg()[0],
        "targets": {"mlp_us_per_call_N50": 150.0, "mlp_us_per_trajectory_N1000": 5.0},
    }
    out = write_json_atomic(args.out, doc, indent=1)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
