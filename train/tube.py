"""The tubes of ``risk-mppi train`` (issue 28): fitted on the per-time label of a closed-loop
collection (schema 4, ``d_window_t``), calibrated jointly over the window, compared with the
scalar models on the same windows.

:func:`train_tubes` is called by :func:`train.risk.train` with the split it made (60/20/20 by
flight; trained on every flight, calibrated and tested on the planner's flights):

1. the lagged label (:func:`risk_models.tube_fit.lagged_label`) at every flown point;
2. :class:`~risk_models.tube.SpeedTube` (``a + b |v| + c |a|``, exact pointwise LP at the same
   level) and :class:`~risk_models.tube.TubeMLP` (the MLP's features and plan-time inputs, one
   output per knot), both at ``tau = 0.95`` on the training flights;
3. all four models (the tubes and the scalar MLP and line) calibrated with split conformal on the
   window score ``max_t d(t) - d_hat(t)``, one offset per window-length bin
   (:data:`risk_models.conformal.WINDOW_EDGES`, Mondrian: the coverage holds for the long windows
   of a 1 s loop, not only on average over a collection of mostly short ones); the same score,
   level and windows for every model (for a constant bound the score is ``d_window - d_hat``);
4. metrics on the test windows for all four models: the share of windows wholly inside their
   tube (with its Clopper-Pearson interval), the mean tube width over the flown points, and the
   width when each model's offset is moved to cover exactly ``1 - alpha`` of the test windows
   (the "equal coverage" comparison; an explanation, not a result a user sees).
"""

from __future__ import annotations

import numpy as np
import torch

from risk_models.conformal import WINDOW_EDGES
from risk_models.features import over_stored
from risk_models.hausdorff import LAG_S
from risk_models.tube import DEFAULT_KNOTS, interp_matrix
from risk_models.tube_fit import (
    calibrate_window,
    calibrated_offsets,
    calibrated_scores,
    fit_speed_tube,
    fit_tube_mlp,
    lagged_label,
    on_grid,
    window_scores,
)

__all__ = ["train_tubes", "trimmed_points", "TUBE_MODELS"]

#: the tube checkpoints ``train`` writes next to the scalar ones (name -> file suffix)
TUBE_MODELS = {"mlp_tube": "mlp", "speed_tube": "speed_tube"}


def trimmed_points(data: dict) -> tuple[np.ndarray, np.ndarray]:
    """``flown_t, d_window_t`` as float64 ``(M, L)`` with the all-NaN trailing columns dropped."""
    t = np.asarray(data["flown_t"], dtype=np.float64)
    d = np.asarray(data["d_window_t"], dtype=np.float64)
    used = np.flatnonzero(~np.isnan(t).all(0))
    L = int(used[-1]) + 1 if len(used) else 1
    return t[:, :L], d[:, :L]


def kinematics_grid(data: dict, t_grid: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """``|v|, |a|`` ``(M, K)`` of the stored plans at the planner's sample times (float32 path)."""
    out = over_stored(
        lambda b: torch.stack([b.vel.norm(dim=-1), b.acc.norm(dim=-1)], -1),
        data["coefficients"],
        float(data["T"]),
        t_grid,
        empty=(len(t_grid), 2),
    )
    out = out.double().numpy()
    return out[..., 0], out[..., 1]


def _metrics(excess, width, alpha: float) -> dict:
    from sim.loop.stats import proportion

    inside = excess <= 0
    p = proportion(int(inside.sum()), int(len(inside)), alpha)
    return {
        "n": int(len(inside)),
        "coverage": float(inside.mean()),
        "coverage_ci": [p["low"], p["high"]],
        "mean_width": float(width.mean()),
    }


def _equal_coverage_width(grid_raw, t_fl, d_fl, horizon: float, level: float) -> dict:
    """The offset that puts exactly ``level`` of these windows inside the tube, and the mean
    width then (one bisection-free step: the ``level`` quantile of the raw scores)."""
    excess, _ = window_scores(t_fl, d_fl, grid_raw, horizon)
    q = float(np.quantile(excess, level, method="higher"))
    e, w = calibrated_scores(grid_raw, q, t_fl, d_fl, horizon)
    return {"offset_m": q, "coverage": float((e <= 0).mean()), "mean_width": float(w.mean())}


def _bound_grids(mlp, speed, scalars: dict, X, t_grid: torch.Tensor, speed_g, acc_g) -> tuple[dict, dict]:
    """``({name: estimator}, {name: raw bound (M, K)})`` of the tubes and the ``scalars``
    (:func:`train_tubes`) on the planner's sample times ``t_grid (K,)`` of every window (the
    speed tube from the kinematics ``speed_g``, ``acc_g`` there; a scalar bound is constant)."""
    with torch.no_grad():
        knot_vals = mlp.predict_features(torch.as_tensor(X, dtype=torch.float32)).double()
    grids = {
        "mlp_tube": (knot_vals @ interp_matrix(mlp.knots, t_grid.double()).t()).numpy(),
        "speed_tube": speed.from_kinematics(torch.from_numpy(speed_g), torch.from_numpy(acc_g)).numpy(),
    }
    models = {"mlp_tube": mlp, "speed_tube": speed}
    for name, (c, raw) in scalars.items():
        models[name] = c.estimator
        grids[name] = np.repeat(np.asarray(raw, dtype=np.float64)[:, None], len(t_grid), 1)
    return models, grids


def _test_metrics(c, grid_te, window_te, t_fl, d_fl, horizon: float, alpha: float) -> dict:
    """The test metrics of the calibrated model ``c`` (raw bound ``grid_te`` on the test
    windows, of lengths ``window_te`` [s]): overall, its offsets and per window-length bin."""
    bins = np.searchsorted(np.asarray(WINDOW_EDGES), window_te, side="right")
    e, w = calibrated_scores(grid_te, calibrated_offsets(c, window_te), t_fl, d_fl, horizon)
    return {
        **_metrics(e, w, alpha),
        "conformal_offset_m": c.offset,
        "conformal_by_window_m": list(c.window_offsets),
        "by_window": [
            {"window_s": [lo, hi], **_metrics(e[bins == i], w[bins == i], alpha)}
            for i, (lo, hi) in enumerate(zip((0.0,) + WINDOW_EDGES, WINDOW_EDGES + (None,)))
            if (bins == i).any()
        ],
    }


def _log_models(log, models: dict) -> None:
    """One line per model of :func:`train_tubes`' metrics ``models``."""
    for name, m in models.items():
        by = ", ".join(f"{b['window_s'][0]:g}-{b['window_s'][1] or ''} s {b['coverage']:.3f}" for b in m["by_window"])
        log(
            f"{name:12s} windows inside the tube {m['coverage']:.3f} [{m['coverage_ci'][0]:.3f}, "
            f"{m['coverage_ci'][1]:.3f}] ({by}), mean width {m['mean_width'] * 1000:.2f} mm "
            f"(at equal coverage {m['equal_coverage']['mean_width'] * 1000:.2f} mm)"
        )


def train_tubes(
    data: dict,
    X,
    spec,
    cfg,
    split: tuple,
    scalars: dict,
    *,
    seed: int,
    alpha: float,
    max_epochs: int,
    patience: int,
    knots=DEFAULT_KNOTS,
    log=print,
) -> tuple[dict, dict]:
    """Fit and calibrate the two tubes (module doc) and measure every model on the test windows.

    Args:
        data, X: the closed-loop dataset and its features at the planner's sample times.
        split: ``(tr, cal, te)`` index arrays (``cal, te``: the planner's flights).
        scalars: ``{name: (Calibrated scalar model, raw bounds (M,))}``, recalibrated and compared
            on the same windows.
    Returns ``({name: Calibrated model}, metrics)`` for the tubes and the scalars.
    """
    tr, cal, te = split
    t_fl, d_fl = trimmed_points(data)
    lab = lagged_label(t_fl, d_fl, LAG_S)
    t_grid = torch.linspace(0.0, cfg.horizon, cfg.K)
    speed_g, acc_g = kinematics_grid(data, t_grid)
    h = cfg.horizon / (cfg.K - 1)
    speed_pts, acc_pts = on_grid(speed_g, t_fl, h), on_grid(acc_g, t_fl, h)
    valid = ~np.isnan(t_fl)
    log(f"tubes: {int(valid[tr].sum())} labelled points in {len(tr)} training windows (lag {LAG_S:g} s)")
    speed = fit_speed_tube(np.where(valid, speed_pts, np.nan)[tr], acc_pts[tr], lab[tr], tau=0.95, seed=seed)
    log(
        f"SpeedTube: d_hat(t) = {speed.a * 1000:.2f} mm + {speed.b * 1000:.2f} mm/(m/s) |v| "
        f"+ {speed.c * 1000:.2f} mm/(m/s^2) |a|"
    )
    mlp, hist = fit_tube_mlp(
        X[tr],
        t_fl[tr],
        lab[tr],
        spec=spec,
        knots=knots,
        tau=0.95,
        groups=data["group"][tr],
        seed=seed,
        max_epochs=max_epochs,
        patience=patience,
    )
    log(f"TubeMLP: best epoch {hist['best_epoch']} of {hist['epochs']}, validation pinball {hist['best_val_loss']:.4f}")
    models, grids = _bound_grids(mlp, speed, scalars, X, t_grid, speed_g, acc_g)
    window = np.asarray(data["plan_inputs"], dtype=np.float64)[:, 6]
    calibrated, out = (
        {},
        {
            "knots_s": list(mlp.knots),
            "lag_s": LAG_S,
            "window_edges_s": list(WINDOW_EDGES),
            "calibration": "split conformal on the window score max_t d(t) - d_hat(t), "
            "one offset per window-length bin",
            "mlp_tube_training": {k: hist[k] for k in ("best_epoch", "epochs", "best_val_loss")},
            "speed_tube_coefficients": {"a_m": speed.a, "b_m_per_m_s": speed.b, "c_m_per_m_s2": speed.c},
            "models": {},
        },
    )
    for name, est in models.items():
        g = grids[name]
        raw_cal, _ = window_scores(t_fl[cal], d_fl[cal], g[cal], cfg.horizon)
        calibrated[name] = c = calibrate_window(est, raw_cal, alpha, window[cal], WINDOW_EDGES)
        out["models"][name] = _test_metrics(c, g[te], window[te], t_fl[te], d_fl[te], cfg.horizon, alpha)
    for name, g in grids.items():
        out["models"][name]["equal_coverage"] = _equal_coverage_width(g[te], t_fl[te], d_fl[te], cfg.horizon, 1 - alpha)
    base = out["models"]["mlp_tube"]["equal_coverage"]["mean_width"]
    out["width_at_equal_coverage_over_mlp_tube"] = {
        n: m["equal_coverage"]["mean_width"] / base for n, m in out["models"].items()
    }
    _log_models(log, out["models"])
    return calibrated, out
