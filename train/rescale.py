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

import math
import sys

import numpy as np
import torch

import risk_models
from risk_models import Calibrated, save
from risk_models.fit import dataset_hash, predict, split_by_group
from torch_mppi import validate
from torch_mppi.planner import PlannerConfig

__all__ = ["rescale", "pooled", "checked_alpha"]


def rescale(data_path, base, out, alpha: float = 0.05, seed: int = 0) -> dict:
    """Fit and write the rescaled checkpoint; returns its record (factor, coverage on the test
    flights, mean bounds). ``alpha``, ``seed`` and the base model are checked before any data is
    read; the files of ``data_path`` are put together as ``risk-mppi train`` puts them
    (:func:`pooled`)."""
    from train.risk import REQUIRED_CLOSED_LOOP

    alpha = checked_alpha(alpha, "alpha")
    seed = validate.integer(seed, "seed", min=0, max=2**32 - 1)
    model = risk_models.load(base)
    inner = model.estimator
    data, data_path = pooled(data_path)
    _, cal, te = split_by_group(data["group"], (0.6, 0.2, 0.2), seed)
    planner = data["source"] == 1
    cal, te = cal[planner[cal]], te[planner[te]]
    if len(cal) < 20 or len(te) < 1:
        n_seg, n_flights = int(planner.sum()), len(np.unique(data["group"][planner]))
        per_flight = max(n_seg / max(n_flights, 1), 1.0)
        need = math.ceil(20 / 0.2 / per_flight)  # 20 calibration segments in the 20 % of flights
        raise ValueError(
            f"{data_path}: too few planner segments to calibrate on: the split by flight (60/20/20, "
            f"--seed {seed}) puts {len(cal)} of the {n_seg} planner segments ({n_flights} planner flights) "
            f"in calibration and {len(te)} in test; rescale needs >= 20 and >= 1: collect more planner "
            f"flights (`risk-mppi collect --closed-loop --planner-flights N`, about {need} in all)"
        )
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


def checked_alpha(alpha, name: str = "alpha") -> float:
    """The miscoverage level: a number in (0, 1) (ValueError naming ``name``, as train's)."""
    if not 0 < validate.number(alpha, name) < 1:
        validate.fail(name, "in (0, 1)", alpha)
    return float(alpha)


def pooled(data_path) -> tuple[dict, str]:
    """The closed-loop collections of ``data_path`` (one path or several) as one training set,
    exactly as ``risk-mppi train`` pools them (:func:`train.risk.concatenate`: a file given twice,
    copies or files that share a flight are refused, :mod:`train.sources`), and the path(s) as one
    string. Each file must be a closed-loop collection (its name in the error otherwise); the size
    limit (:data:`train.limits.MIN_TRAJECTORIES` segments) is that of the files together."""
    from train.limits import MIN_TRAJECTORIES
    from train.risk import concatenate, load_dataset

    paths = list(data_path) if isinstance(data_path, (list, tuple)) else [data_path]
    datasets = [load_dataset(p, min_trajectories=1) for p in paths]  # the size: of the files together
    data = concatenate(datasets, paths)
    for d, p in zip(datasets, paths):
        source = d["metadata"].get("source")
        if source != "closed_loop":
            kind = f"a {source!r} dataset" if isinstance(source, str) and source else "a dataset"
            raise ValueError(
                f"{p}: {kind}, not a closed-loop collection: the rescaled baseline is calibrated on the planner's "
                f"flights of one (risk-mppi collect --closed-loop)"
            )
    name = ",".join(str(p) for p in paths)
    M = len(data["group"])
    if M < MIN_TRAJECTORIES:
        together = f" in the {len(paths)} files together" if len(paths) > 1 else ""
        raise ValueError(
            f"{name}: too small dataset (M = {M} < {MIN_TRAJECTORIES} segments{together}; collect more flights, "
            f"or add another collection: --data a.npz b.npz)"
        )
    return data, name


if __name__ == "__main__":  # the command line lives in risk_mppi_cli
    from risk_mppi_cli.rescale import main

    sys.exit(main())
