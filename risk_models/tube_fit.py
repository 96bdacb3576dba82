"""Fitting and scoring time-varying bounds (:mod:`risk_models.tube`) on the per-time label.

A closed-loop dataset (schema 4, :mod:`train.closed_loop`) holds, for every executed window, the
times after takeover ``flown_t (M, L)`` of its flown points and each point's distance to the
commanded path ``d_window_t (M, L)`` (NaN-padded). From these:

* :func:`lagged_label` -- the label a tube value at time ``s`` must cover: the largest ``d(t)``
  over ``t in [s, s + lag]`` (a flown point is compared with the smallest bound over the lag
  before it, :func:`~risk_models.hausdorff.window_excess`);
* :func:`window_scores` -- the window score ``max_j d_j - low(t_j)`` of every window against a
  tube given on the planner's uniform sample grid (vectorised
  :func:`~risk_models.hausdorff.window_excess`), and the tube's mean width over the window;
* :func:`tube_on_grid` -- any estimator (scalar or tube) on stored plans at the planner's
  sample times, ``(M, K)``;
* :func:`fit_speed_tube` -- ``a + b |v| + c |a|`` by exact pointwise quantile regression on the
  lagged label (an LP on a seeded subsample of the points);
* :func:`fit_tube_mlp` -- the tube network, pinball loss at every labelled point with the tube
  interpolated to its time, early stopping on a validation part (as :func:`~risk_models.fit.fit_mlp`);
* :func:`calibrate_window` -- split conformal on the window score: the offset that puts the
  whole window inside the tube with probability ``>= 1 - alpha``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from torch_mppi import validate

from .conformal import Calibrated, conformal_rank
from .features import FeatureSpec, over_stored
from .hausdorff import LAG_S
from .tube import DEFAULT_KNOTS, SpeedTube, TubeMLP, TubeNet, interp_matrix, tube_values

__all__ = [
    "lagged_label",
    "window_scores",
    "tube_on_grid",
    "fit_speed_tube",
    "fit_tube_mlp",
    "calibrate_window",
    "calibrated_scores",
    "calibrated_offsets",
]


def _points(t_flown, d_flown) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t_flown, dtype=np.float64)
    d = np.asarray(d_flown, dtype=np.float64)
    if t.ndim != 2 or t.shape != d.shape:
        raise ValueError(f"flown_t and d_window_t must be equal (M, L) arrays, got {t.shape} and {d.shape}")
    if (np.isnan(t) != np.isnan(d)).any():
        raise ValueError("flown_t and d_window_t must be NaN at the same entries (after each window's end)")
    if (np.isnan(t[:, 0])).any():
        raise ValueError("every window needs at least one flown point (flown_t[:, 0] is NaN)")
    return t, d


def lagged_label(t_flown, d_flown, lag: float = LAG_S) -> np.ndarray:
    """``(M, L)``: at each flown point, the largest ``d`` of the window's points within ``lag``
    [s] after it (itself included); NaN where the window has no point."""
    t, d = _points(t_flown, d_flown)
    out = d.copy()
    L = t.shape[1]
    for j in range(1, L):
        later_t, later_d = t[:, j:], d[:, j:]
        within = (later_t - t[:, :-j]) <= lag + 1e-9
        if not within.any():
            break
        out[:, :-j] = np.where(within, np.fmax(out[:, :-j], later_d), out[:, :-j])
    return out


def on_grid(grid: np.ndarray, x: np.ndarray, h: float) -> np.ndarray:
    """Linear interpolation of ``grid (M, K)`` (times ``k h``) at ``x (M, L)``, held at the ends."""
    K = grid.shape[1]
    u = np.clip(np.nan_to_num(x) / h, 0.0, K - 1)
    i = np.minimum(np.floor(u).astype(np.int64), K - 2)
    w = u - i
    g0 = np.take_along_axis(grid, i, 1)
    g1 = np.take_along_axis(grid, i + 1, 1)
    return g0 * (1 - w) + g1 * w


def window_scores(t_flown, d_flown, grid, horizon: float, lag: float = LAG_S) -> tuple[np.ndarray, np.ndarray]:
    """Per window ``(excess (M,), mean width (M,))`` [m] of the tube ``grid (M, K)`` given at the
    uniform times ``linspace(0, horizon, K)``: ``excess = max_j d_j - low(t_j)`` (the window lies
    inside the tube when <= 0) and the mean of ``low(t_j)`` over the window's points, with
    ``low(t)`` the tube's smallest value over ``[t - lag, t]`` (exactly
    :func:`~risk_models.hausdorff.window_excess` for each window)."""
    t, d = _points(t_flown, d_flown)
    g = np.asarray(grid, dtype=np.float64)
    if g.ndim != 2 or g.shape[0] != t.shape[0] or g.shape[1] < 2:
        raise ValueError(f"grid must have shape ({t.shape[0]}, K >= 2), got {g.shape}")
    h = float(horizon) / (g.shape[1] - 1)
    low = np.minimum(on_grid(g, t, h), on_grid(g, t - lag, h))
    # grid points strictly inside (t - lag, t) can be lower than both ends
    first = np.floor(np.nan_to_num(t - lag) / h).astype(np.int64) + 1
    for m in range(int(math.ceil(lag / h)) + 1):
        k = first + m
        inside = (k >= 0) & (k < g.shape[1]) & (k * h < np.nan_to_num(t) - 1e-12) & (k * h > np.nan_to_num(t) - lag)
        if inside.any():
            vals = np.take_along_axis(g, np.clip(k, 0, g.shape[1] - 1), 1)
            low = np.where(inside, np.minimum(low, vals), low)
    valid = ~np.isnan(t)
    excess = np.where(valid, d - low, -np.inf).max(1)
    width = np.where(valid, low, 0.0).sum(1) / valid.sum(1)
    return excess, width


class _AtEveryTime:
    """``estimator`` as a function of a batch (and its plan-time inputs) that returns ``(..., K)``."""

    takes_plan_inputs = True  # handed on by call_estimator to estimators that read them

    def __init__(self, estimator):
        self.estimator = estimator

    def __call__(self, batch, inputs=None):
        return tube_values(self.estimator, batch, inputs)


def tube_on_grid(
    estimator, coefficients, T: float, horizon: float, K: int, inputs=None, chunk: int = 4096
) -> np.ndarray:
    """``estimator`` on stored plans ``coefficients (M, P, 6, 3)`` with their plan-time ``inputs``
    ``(M, 7)`` at the planner's sample times ``linspace(0, horizon, K)`` (float32, the planner's
    code path), ``(M, K)`` float64; a scalar estimator's bound repeated along time."""
    t = torch.linspace(0.0, float(horizon), int(K))
    out = over_stored(_AtEveryTime(estimator), coefficients, T, t, chunk, inputs=inputs, empty=(int(K),))
    return out.double().numpy()


def calibrate_window(estimator, excess_raw, alpha: float = 0.05, window=None, edges=None) -> Calibrated:
    """``Calibrated(estimator, q)`` with ``q`` the conformal quantile (rank ``ceil((n+1)(1-alpha))``)
    of the raw window scores ``excess_raw (n,)`` of the calibration windows: ``P(window inside the
    calibrated tube) >= 1 - alpha`` for an exchangeable new window. (The calibrated tube is
    ``max(0, tube + q)``; the clamp can only widen it.) With ``window (n,)`` (the windows'
    lengths [s], plan input 6) and bin ``edges`` [s], one offset per bin from the bin's own scores
    (Mondrian split conformal: coverage per bin, :mod:`risk_models.conformal`); ``q`` stays the
    marginal one, for the record. A bin with too few windows for its own quantile gets the largest
    offset of the others (and of the marginal one): never a narrower bound for want of data."""
    e = validate.array(excess_raw, "excess_raw", (None,))
    q = _quantile(e, alpha)
    if window is None:
        return Calibrated(estimator, q, alpha, int(e.shape[0]))
    w = validate.array(window, "window", (e.shape[0],))
    b = np.searchsorted(np.asarray(edges, dtype=np.float64), w, side="right")
    own = []
    for i in range(len(edges) + 1):
        sel = e[b == i]
        own.append(_quantile(sel, alpha) if len(sel) >= conformal_rank_need(alpha) else None)
    fallback = max([q] + [o for o in own if o is not None])
    offsets = tuple(fallback if o is None else o for o in own)
    return Calibrated(estimator, q, alpha, int(e.shape[0]), window_edges=tuple(edges), window_offsets=offsets)


def conformal_rank_need(alpha: float) -> int:
    """The fewest scores a split-conformal quantile at ``alpha`` needs."""
    return math.ceil((1.0 - alpha) / alpha - 1e-9)


def _quantile(e: np.ndarray, alpha: float) -> float:
    k = conformal_rank(e.shape[0], alpha)
    return float(np.partition(e, k - 1)[k - 1])


def calibrated_offsets(model: Calibrated, window) -> np.ndarray:
    """Each window's offset under ``model`` (per window-length bin or the one offset), ``(n,)``."""
    w = np.asarray(window, dtype=np.float64)
    return (
        np.array([model.offset_for(x) for x in w])
        if model.window_offsets is not None
        else np.full(len(w), model.offset)
    )


def calibrated_scores(grid_raw, offset, t_flown, d_flown, horizon: float, lag: float = LAG_S):
    """:func:`window_scores` of the calibrated tube ``max(0, grid_raw + offset)`` (``offset``: a
    float or one per window)."""
    off = np.asarray(offset, dtype=np.float64)
    off = off[:, None] if off.ndim == 1 else off
    return window_scores(t_flown, d_flown, np.maximum(np.asarray(grid_raw) + off, 0.0), horizon, lag)


# ---------------------------------------------------------------------------- speed tube
def fit_speed_tube(speed, acc, label, tau: float = 0.95, max_points: int = 40_000, seed: int = 0) -> SpeedTube:
    """Exact ``tau``-quantile regression ``label ~ a + b |v| + c |a|`` with ``b, c >= 0`` over
    labelled points (``speed, acc, label`` of any equal shape; NaN entries are dropped): an LP
    solved by HiGHS on a seeded subsample of at most ``max_points`` points."""
    from scipy import sparse
    from scipy.optimize import linprog

    v, a, y = (np.asarray(x, dtype=np.float64).ravel() for x in (speed, acc, label))
    if not v.shape == a.shape == y.shape:
        raise ValueError(f"speed, acc and label must have the same shape, got {v.shape}, {a.shape}, {y.shape}")
    keep = np.isfinite(v) & np.isfinite(a) & np.isfinite(y)
    v, a, y = v[keep], a[keep], y[keep]
    if len(y) < 3:
        raise ValueError(f"fit_speed_tube needs at least 3 labelled points, got {len(y)}")
    if len(y) > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(len(y), max_points, replace=False))
        v, a, y = v[idx], a[idx], y[idx]
    M = len(y)
    c = np.concatenate([[0.0, 0.0, 0.0], np.full(M, tau), np.full(M, 1.0 - tau)])
    eye = sparse.identity(M, format="csr")
    A = sparse.hstack([sparse.csr_matrix(np.stack([np.ones(M), v, a], 1)), eye, -eye], format="csr")
    bounds = [(None, None), (0, None), (0, None)] + [(0, None)] * (2 * M)
    res = linprog(c, A_eq=A, b_eq=y, bounds=bounds, method="highs")
    if not res.success:
        raise RuntimeError(f"speed-tube quantile-regression LP failed: {res.message}")
    return SpeedTube(float(res.x[0]), float(res.x[1]), float(res.x[2]), tau)


# ---------------------------------------------------------------------------- tube MLP
def fit_tube_mlp(
    features,
    t_flown,
    label,
    *,
    spec: FeatureSpec,
    knots: Sequence[float] = DEFAULT_KNOTS,
    tau: float = 0.95,
    hidden: Sequence[int] = (64, 64),
    groups=None,
    val_fraction: float = 0.2,
    seed: int = 0,
    max_epochs: int = 300,
    patience: int = 30,
    batch_size: int = 256,
    lr: float = 2e-3,
    weight_decay: float = 1e-3,
) -> tuple[TubeMLP, dict]:
    """Train a :class:`~risk_models.tube.TubeNet` on ``features (M, F)`` of whole windows and
    their labelled points (``t_flown, label (M, L)``, NaN-padded; the label is usually
    :func:`lagged_label`): mean pinball loss at ``tau`` over every point, the tube interpolated to
    the point's time. Seeded and deterministic, early stopping on a validation part (by
    ``groups`` when given) as :func:`risk_models.fit.fit_mlp`. Returns ``(TubeMLP, history)``."""
    from .fit import early_stopping_fit, normalisation, validation_split

    X = torch.as_tensor(features).detach().to(torch.float32)
    t = np.asarray(t_flown, dtype=np.float64)
    y = np.asarray(label, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != spec.n_features:
        raise ValueError(f"features must have shape (M, {spec.n_features}), got {tuple(X.shape)}")
    if t.shape != y.shape or t.ndim != 2 or t.shape[0] != X.shape[0]:
        raise ValueError(f"t_flown and label must be ({X.shape[0]}, L), got {t.shape} and {y.shape}")
    if not bool(torch.isfinite(X).all()):
        raise ValueError("features must be finite")
    knots = tuple(float(k) for k in knots)
    mask = np.isfinite(t) & np.isfinite(y)
    W = interp_matrix(knots, np.nan_to_num(t).ravel(), torch.float32).view(t.shape[0], t.shape[1], len(knots))
    W = W * torch.as_tensor(mask, dtype=torch.float32).unsqueeze(-1)  # no weight on padding
    target = torch.as_tensor(np.nan_to_num(y), dtype=torch.float32)
    pts = torch.as_tensor(mask, dtype=torch.float32)
    # the batch's "labels": interpolation weights, targets and the mask of each window, flattened
    Y = torch.cat([W.reshape(W.shape[0], -1), target, pts], 1)
    val_fraction = validate.number(val_fraction, "val_fraction", positive=True)
    tr, va = validation_split(X.shape[0], groups, val_fraction, seed)
    scale = float(np.quantile(y[tr.numpy()][mask[tr.numpy()]], tau)) if mask[tr.numpy()].any() else 1e-3
    scale = max(scale, 1e-6)
    gen = torch.Generator().manual_seed(int(seed))
    net = TubeNet(spec.n_features, knots, hidden, *normalisation(X[tr]), scale, generator=gen)
    loss = _PointPinball(tau, scale, len(knots), t.shape[1])
    epochs = validate.integer(max_epochs, "max_epochs", min=1)
    hist = early_stopping_fit(
        net, loss, (X[tr], Y[tr]), (X[va], Y[va]), gen, epochs, patience, batch_size, lr, weight_decay
    )
    return TubeMLP.from_net(net, spec, level=tau), hist


class _PointPinball:
    """Mean pinball loss over the labelled points of a minibatch of windows, divided by ``scale``;
    the "target" rows hold each window's interpolation weights, labels and point mask."""

    def __init__(self, tau: float, scale: float, n_knots: int, L: int):
        self.tau, self.scale, self.n, self.L = float(tau), float(scale), n_knots, L

    def __call__(self, pred: Tensor, rows: Tensor) -> Tensor:
        B, L, n = rows.shape[0], self.L, self.n
        W = rows[:, : L * n].view(B, L, n)
        y, m = rows[:, L * n : L * n + L], rows[:, L * n + L :]
        at_points = torch.bmm(W, pred.unsqueeze(-1)).squeeze(-1)  # (B, L)
        r = y - at_points
        pin = torch.maximum(self.tau * r, (self.tau - 1.0) * r) * m
        return pin.sum() / m.sum().clamp_min(1.0) / self.scale
