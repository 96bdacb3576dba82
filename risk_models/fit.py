"""Training utilities for the risk models (the ``train/risk.py`` script calls these).

* :func:`pinball_loss` -- the quantile (check) loss.
* :func:`split_by_group` -- seeded train / calibration / test split that keeps seed groups whole.
* :func:`fit_vmax_linear` -- exact linear quantile regression of ``d_H`` on ``v_max`` (an LP).
* :func:`fit_mlp` -- seeded, deterministic Adam training of a :class:`~risk_models.mlp.QuantileNet`
  with early stopping on a validation part of the training split.
* :func:`predict` -- any ``RiskEstimator`` over stored trajectories (through ``TrajectoryBatch``).
* :func:`evaluate_bound` -- coverage, tightness, pinball loss, false-safe rate.
* :func:`dataset_hash` -- SHA-256 over named arrays (for checkpoint metadata).
"""

from __future__ import annotations

import copy
import hashlib
import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

from torch_mppi import validate

from .features import FeatureSpec, over_stored
from .linear import VmaxLinear
from .mlp import MLPRisk, QuantileNet

__all__ = ["pinball_loss", "split_by_group", "fit_vmax_linear", "fit_mlp", "predict", "evaluate_bound", "dataset_hash"]


def _array(x, name: str) -> np.ndarray:
    return validate.array(x, name, (None,))


def _level(x, name: str) -> float:
    v = validate.number(x, name)
    if not 0.0 < v < 1.0:
        validate.fail(name, "in (0, 1)", x)
    return v


def pinball_loss(pred, target, tau) -> Tensor:
    """Mean pinball loss ``mean(max(tau r, (tau - 1) r))``, ``r = target - pred``.

    Args:
        pred: ``(M,)`` or ``(M, Q)``; target: ``(M,)``; tau: a level in (0, 1) or ``Q`` levels.
    Returns a 0-d tensor (differentiable in ``pred``); sums over quantiles, means over samples.
    """
    pred = torch.as_tensor(pred)
    target = torch.as_tensor(target, dtype=pred.dtype, device=pred.device)
    tau_t = torch.as_tensor(tau, dtype=pred.dtype, device=pred.device)
    if bool(((tau_t <= 0) | (tau_t >= 1)).any()):
        raise ValueError(f"tau must lie in (0, 1), got {tau!r}")
    if pred.ndim == 2:
        if tau_t.ndim != 1 or tau_t.shape[0] != pred.shape[1]:
            raise ValueError(f"tau must hold one level per column of pred ({pred.shape[1]}), got {tau!r}")
        target = target.unsqueeze(-1)
    elif pred.ndim != 1 or tau_t.ndim != 0:
        raise ValueError(f"pred must be (M,) with a scalar tau or (M, Q) with Q levels, got {tuple(pred.shape)}")
    if target.shape[0] != pred.shape[0]:
        raise ValueError(f"target must have {pred.shape[0]} entries, got {target.shape[0]}")
    r = target - pred
    return (
        torch.maximum(tau_t * r, (tau_t - 1) * r).sum(-1).mean()
        if pred.ndim == 2
        else torch.maximum(tau_t * r, (tau_t - 1) * r).mean()
    )


def split_by_group(groups, fractions: Sequence[float] = (0.6, 0.2, 0.2), seed: int = 0) -> tuple[np.ndarray, ...]:
    """Seeded split of sample indices into parts of about ``fractions`` of the samples, each
    group (e.g. a collection seed) wholly in one part.

    Args:
        groups: ``(M,)`` group labels (any hashable numpy dtype).
        fractions: non-negative, summing to 1.
    Returns one sorted ``int64`` index array per fraction.
    Raises ValueError when a positive fraction would get no group.
    """
    g = np.asarray(groups)
    if g.ndim != 1 or g.shape[0] == 0:
        raise ValueError(f"groups must be a non-empty 1-D array, got shape {g.shape}")
    fr = np.asarray(fractions, dtype=np.float64)
    if fr.ndim != 1 or fr.shape[0] < 1 or np.any(fr < 0) or not math.isclose(fr.sum(), 1.0, abs_tol=1e-9):
        raise ValueError(f"fractions must be non-negative and sum to 1, got {fractions!r}")
    uniq, inv, counts = np.unique(g, return_inverse=True, return_counts=True)
    perm = np.random.default_rng(seed).permutation(uniq.shape[0])
    mid = np.cumsum(counts[perm]) - counts[perm] / 2.0  # cumulative sample count at each group's middle
    edges = np.cumsum(fr)[:-1] * g.shape[0]
    part_of_perm = np.searchsorted(edges, mid, side="right")
    part = np.empty(uniq.shape[0], dtype=np.int64)
    part[perm] = part_of_perm
    out = []
    for i, f in enumerate(fr):
        idx = np.flatnonzero(part[inv] == i).astype(np.int64)
        if f > 0 and idx.size == 0:
            raise ValueError(
                f"split_by_group: {uniq.shape[0]} groups are too few for fractions {tuple(fractions)} "
                f"(part {i} would be empty)"
            )
        out.append(idx)
    return tuple(out)


def fit_vmax_linear(v_max, d_h, tau: float = 0.95) -> VmaxLinear:
    """Exact ``tau``-quantile regression ``d_h ~ a + b v_max`` (min pinball loss, an LP solved by
    HiGHS).  ``v_max, d_h (M,)``."""
    from scipy import sparse
    from scipy.optimize import linprog

    v, d = _array(v_max, "v_max"), _array(d_h, "d_h")
    if v.shape != d.shape or v.shape[0] < 2:
        raise ValueError(f"v_max and d_h must have the same shape (M >= 2), got {v.shape} and {d.shape}")
    tau = _level(tau, "tau")
    M = v.shape[0]
    # variables [a, b, u+ (M), u- (M)]: a + b v_i + u+_i - u-_i = d_i, min sum tau u+ + (1 - tau) u-
    c = np.concatenate([[0.0, 0.0], np.full(M, tau), np.full(M, 1.0 - tau)])
    eye = sparse.identity(M, format="csr")
    A = sparse.hstack([sparse.csr_matrix(np.stack([np.ones(M), v], 1)), eye, -eye], format="csr")
    bounds = [(None, None), (None, None)] + [(0, None)] * (2 * M)
    res = linprog(c, A_eq=A, b_eq=d, bounds=bounds, method="highs")
    if not res.success:
        raise RuntimeError(f"quantile-regression LP failed: {res.message}")
    return VmaxLinear(float(res.x[0]), float(res.x[1]), tau)


def fit_mlp(
    features,
    d_h,
    *,
    spec: FeatureSpec = FeatureSpec(),
    quantiles: Sequence[float] = (0.95,),
    hidden: Sequence[int] = (64, 64),
    groups=None,
    val_fraction: float = 0.2,
    seed: int = 0,
    max_epochs: int = 300,
    patience: int = 30,
    batch_size: int = 256,
    lr: float = 2e-3,
    weight_decay: float = 1e-3,
) -> tuple[MLPRisk, dict]:
    """Train a :class:`QuantileNet` on ``features (M, F)`` -> ``d_h (M,)`` [m].

    Seeded and deterministic: initialisation and minibatch order come from a
    ``torch.Generator(seed)``, the validation split from ``seed`` (by ``groups (M,)`` when given,
    else by sample).  Early stopping: the weights of the epoch with the lowest validation
    pinball loss are kept; training stops after ``patience`` epochs without improvement.

    Returns ``(MLPRisk at the largest quantile, history)`` with ``history`` = dict of
    ``train_loss``, ``val_loss`` lists, ``best_epoch``, ``epochs``.
    """
    X, y = _training_data(features, d_h, spec)
    val_fraction = _level(val_fraction, "val_fraction")
    max_epochs = validate.integer(max_epochs, "max_epochs", min=1)
    patience = validate.integer(patience, "patience", min=1)
    batch_size = validate.integer(batch_size, "batch_size", min=1)
    tr, va = validation_split(X.shape[0], groups, val_fraction, seed)
    Xtr, ytr, Xva, yva = X[tr], y[tr], X[va], y[va]
    taus = tuple(float(q) for q in quantiles)
    scale = float(torch.quantile(ytr.double(), max(taus)).clamp_min(1e-6))
    gen = torch.Generator().manual_seed(int(seed))
    net = QuantileNet(spec.n_features, hidden, taus, *normalisation(Xtr), scale, generator=gen)
    loss = _ScaledPinball(torch.tensor(taus), scale)
    hist = early_stopping_fit(
        net, loss, (Xtr, ytr), (Xva, yva), gen, max_epochs, patience, batch_size, lr, weight_decay
    )
    return MLPRisk.from_net(net, spec), hist


def early_stopping_fit(
    net, loss, train, val, gen, max_epochs: int, patience: int, batch_size: int, lr: float, weight_decay: float
) -> dict:
    """Adam on ``loss(net(X), Y)`` over minibatches of ``train = (X, Y)`` in a ``gen``-drawn
    order; after every epoch the validation loss on ``val``; the weights of the best epoch are
    kept (loaded into ``net``), training stops ``patience`` epochs without improvement. Returns
    the history: ``train_loss``, ``val_loss`` lists, ``best_epoch``, ``epochs``, ``best_val_loss``."""
    opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=weight_decay)
    best, best_state, best_epoch, bad = math.inf, copy.deepcopy(net.state_dict()), -1, 0
    hist = {"train_loss": [], "val_loss": []}
    for epoch in range(max_epochs):
        hist["train_loss"].append(_train_epoch(net, opt, loss, *train, batch_size, gen))
        vl = _validation_loss(net, loss, *val)
        hist["val_loss"].append(vl)
        if vl < best - 1e-7:
            best, best_state, best_epoch, bad = vl, copy.deepcopy(net.state_dict()), epoch, 0
        else:
            bad += 1
            if bad >= patience:
                break
    net.load_state_dict(best_state)
    hist.update(best_epoch=best_epoch, epochs=len(hist["val_loss"]), best_val_loss=best)
    return hist


def _training_data(features, d_h, spec: FeatureSpec) -> tuple[Tensor, Tensor]:
    """Checked float32 ``features (M, F)`` and labels ``d_h (M,)`` of :func:`fit_mlp`."""
    X = torch.as_tensor(features).detach().to(torch.float32)
    y = torch.as_tensor(_array(d_h, "d_h"), dtype=torch.float32)
    if X.ndim != 2 or X.shape[1] != spec.n_features:
        raise ValueError(f"features must have shape (M, {spec.n_features}), got {tuple(X.shape)}")
    if X.shape[0] != y.shape[0]:
        raise ValueError(f"features and d_h must hold the same number of samples, got {X.shape[0]} and {y.shape[0]}")
    if not bool(torch.isfinite(X).all()):
        raise ValueError("features must be finite")
    return X, y


def validation_split(M: int, groups, val_fraction: float, seed: int) -> tuple[Tensor, Tensor]:
    """Sorted (train, validation) index tensors of ``M`` samples: whole ``groups (M,)`` by
    :func:`split_by_group` when given, else a seeded permutation of the samples."""
    if groups is not None:
        g = np.asarray(groups)
        if g.shape != (M,):
            raise ValueError(f"groups must have shape ({M},), got {g.shape}")
        tr, va = split_by_group(g, (1.0 - val_fraction, val_fraction), seed)
    else:
        perm = np.random.default_rng(seed).permutation(M)
        n_val = max(1, int(round(val_fraction * M)))
        va, tr = np.sort(perm[:n_val]), np.sort(perm[n_val:])
    return torch.as_tensor(tr), torch.as_tensor(va)


def normalisation(X: Tensor) -> tuple[Tensor, Tensor]:
    """Feature ``mean, std (F,)`` of the training rows ``X (M, F)``; constant features get std 1."""
    mean = X.mean(0)
    std = X.std(0)
    std = torch.where(std > 1e-6 * (1.0 + mean.abs()), std, torch.ones_like(std))  # constant features
    return mean, std


class _ScaledPinball:
    """The training objective: :func:`pinball_loss` at ``taus (Q,)`` divided by the label ``scale``."""

    def __init__(self, taus: Tensor, scale: float):
        self.taus, self.scale = taus, scale

    def __call__(self, pred: Tensor, target: Tensor) -> Tensor:
        return pinball_loss(pred, target, self.taus) / self.scale


def _train_epoch(net, opt, loss: _ScaledPinball, X: Tensor, y: Tensor, batch_size: int, gen) -> float:
    """One epoch of Adam steps over minibatches in a ``gen``-drawn order; the mean training loss."""
    net.train()
    n = X.shape[0]
    order = torch.randperm(n, generator=gen)
    tot = 0.0
    for i in range(0, n, batch_size):
        idx = order[i : i + batch_size]
        value = loss(net(X[idx]), y[idx])
        opt.zero_grad(set_to_none=True)
        value.backward()
        opt.step()
        tot += float(value.detach()) * idx.numel()
    return tot / n


def _validation_loss(net, loss: _ScaledPinball, X: Tensor, y: Tensor) -> float:
    """The loss of ``net`` (in eval mode, no gradients) on the validation rows."""
    net.eval()
    with torch.no_grad():
        return float(loss(net(X), y))


def predict(estimator, coefficients, T, t, chunk: int = 4096, dtype=torch.float32, inputs=None) -> np.ndarray:
    """``estimator`` (any ``RiskEstimator``) on stored trajectories ``coefficients (M, P, 6, 3)``
    sampled at ``t (K,)`` (the planner's code path), in chunks, with their plan-time ``inputs``
    ``(M, 7)`` if given (e.g. a closed-loop collection's ``plan_inputs``).  Returns ``(M,)`` float64."""
    return over_stored(estimator, coefficients, T, t, chunk, dtype, inputs=inputs).double().numpy()


def evaluate_bound(bound, d_h, tau: float = 0.95) -> dict:
    """Quality of a bound ``(M,)`` against measured ``d_h (M,)`` [m].

    Returns ``n``, ``coverage`` (fraction with ``d_h <= bound``), ``false_safe_rate``
    (fraction with ``bound < d_h``), ``mean_bound`` [m], ``mean_d_h`` [m],
    ``tightness`` (mean bound / mean d_h), ``pinball`` (at ``tau``) [m].
    """
    b, d = _array(bound, "bound"), _array(d_h, "d_h")
    if b.shape != d.shape or b.shape[0] == 0:
        raise ValueError(f"bound and d_h must have the same non-empty shape, got {b.shape} and {d.shape}")
    cov = float(np.mean(d <= b))
    r = d - b
    return {
        "n": int(b.shape[0]),
        "coverage": cov,
        "false_safe_rate": float(np.mean(b < d)),
        "mean_bound": float(b.mean()),
        "mean_d_h": float(d.mean()),
        "tightness": float(b.mean() / d.mean()) if d.mean() > 0 else math.inf,
        "pinball": float(np.mean(np.maximum(tau * r, (tau - 1) * r))),
    }


def dataset_hash(arrays: Mapping[str, np.ndarray]) -> str:
    """``sha256:`` hex digest over names, dtypes, shapes and bytes of ``arrays`` (sorted by name)."""
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(np.asarray(arrays[k]))
        h.update(f"{k}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return "sha256:" + h.hexdigest()
