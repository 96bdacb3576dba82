"""The ``risk-rescaled`` baseline: a v0.3 (paper-label) MLP times one constant factor.

    python -m train.rescale --data data/cl_round0.npz [data/cl_round1.npz] --base checkpoints/crazyflie2_mlp_paper \
        --out checkpoints/crazyflie2_mlp_rescaled [--alpha 0.05] [--seed 0]

The simplest fix of v0.3's bound (issue 19 §5): keep the network, scale it. The factor ``c`` is
the conformal ``1 - alpha`` quantile of ``d_window_directed / d_hat_v03`` over the calibration
flights of a closed-loop collection (``risk-mppi collect --closed-loop``), split by flight exactly
as ``risk-mppi train`` splits it (seed ``--seed``, 60/20/20, the planner's flights of the
calibration part), so the two models are calibrated on the same windows for the same coverage.
``d_hat_v03`` is the base model's raw output (its own conformal offset dropped).
"""

from __future__ import annotations

import sys

import numpy as np
import torch

import risk_models
from risk_models import Calibrated, save
from risk_models.fit import dataset_hash, predict, split_by_group
from torch_mppi import validate
from torch_mppi.planner import PlannerConfig

__all__ = ["rescale"]


def rescale(data_path, base, out, alpha: float = 0.05, seed: int = 0) -> dict:
    """Fit and write the rescaled checkpoint; returns its record (factor, coverage on the test
    flights, mean bounds)."""
    from train.risk import REQUIRED_CLOSED_LOOP, concatenate, load_dataset

    paths = list(data_path) if isinstance(data_path, (list, tuple)) else [data_path]
    data = concatenate([load_dataset(p) for p in paths], paths)
    data_path = ",".join(str(p) for p in paths)
    if data["metadata"].get("source") != "closed_loop":
        raise ValueError(f"{data_path}: not a closed-loop collection (risk-mppi collect --closed-loop)")
    alpha = validate.number(alpha, "alpha")
    model = risk_models.load(base)
    inner = model.estimator
    _, cal, te = split_by_group(data["group"], (0.6, 0.2, 0.2), seed)
    planner = data["source"] == 1
    cal, te = cal[planner[cal]], te[planner[te]]
    if len(cal) < 20 or len(te) < 1:
        raise ValueError(f"{data_path}: too few planner segments to calibrate on ({len(cal)} / {len(te)})")
    cfg = PlannerConfig.paper()
    t = torch.linspace(0.0, cfg.horizon, cfg.K)
    d = np.asarray(data["d_window_directed"], dtype=np.float64)
    raw = predict(inner, data["coefficients"], float(data["T"]), t)
    scaled = Calibrated.fit_scale(inner, raw[cal], d[cal], alpha)
    bound_te = raw[te] * scaled.scale
    record = {
        "base": str(base),
        "factor": scaled.scale,
        "alpha": alpha,
        "n_calibration": int(len(cal)),
        "n_test": int(len(te)),
        "test_coverage": float(np.mean(d[te] <= bound_te)),
        "test_mean_bound_m": float(bound_te.mean()),
        "dataset": str(data_path),
        "dataset_hash": dataset_hash({k: data[k] for k in REQUIRED_CLOSED_LOOP}),
    }
    save(out, scaled, {"label": "window_directed", "rescaled": record})
    return record


if __name__ == "__main__":  # the command line lives in risk_mppi_cli
    from risk_mppi_cli.rescale import main

    sys.exit(main())
