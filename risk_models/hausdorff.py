"""Distances between trajectories: the one home of the tracking-error label.

Two definitions of the symmetric Hausdorff distance ``max(h(a, b), h(b, a))`` between a
commanded and a flown path, both sampled as point sequences ``(B, K, 3)``:

* :func:`symmetric_hausdorff` -- the **point-set** distance of the samples (what scipy's
  ``directed_hausdorff`` gives taken both ways). It over-estimates the distance between the
  continuous curves by up to half the sample spacing: a vertex of one path is compared with
  the other path's vertices only.
* :func:`polyline_hausdorff` -- the distance between the **polylines** through the samples: a
  vertex of one path is compared with the nearest point on the other's *segments* (exact
  point-segment distances). It is <= the point-set distance and converges to the continuous
  definition of the paper (Eq. 7) as the sampling gets finer. This is the training label
  (``d_hausdorff`` in datasets) and the in-flight coverage metric.

Both are batched torch float64 code, chunked over the batch to bound memory.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = [
    "symmetric_hausdorff",
    "polyline_hausdorff",
    "directed_polyline_distance",
    "point_polyline_distances",
    "LAG_S",
    "window_excess",
    "LABELS",
    "LEGACY_LABEL",
    "checkpoint_label",
]

#: the labels a bound is trained on (``metadata["label"]`` of a checkpoint) -> the dataset column:
#: ``window_directed``, the directed distance from the flown window to the commanded path (what
#: keeps the vehicle out of obstacles), and ``paper_symmetric``, the paper's symmetric Hausdorff
#: distance of the whole plan
LABELS = {"window_directed": "d_window_directed", "paper_symmetric": "d_hausdorff"}
#: the label of a checkpoint whose metadata names none (v0.3 and earlier: the paper's)
LEGACY_LABEL = "paper_symmetric"


def checkpoint_label(metadata: dict) -> str:
    """The label a checkpoint's bound was trained on, from its metadata (:data:`LEGACY_LABEL` when
    it names none); ValueError for a name that is not one of :data:`LABELS`."""
    label = metadata.get("label", LEGACY_LABEL) if isinstance(metadata, dict) else LEGACY_LABEL
    if label not in LABELS:
        raise ValueError(f"metadata label must be one of {', '.join(LABELS)}, got {label!r}")
    return label


def symmetric_hausdorff(a, b, chunk: int = 64) -> np.ndarray:
    """Symmetric Hausdorff distance ``max(h(a, b), h(b, a))`` per batch element.

    Args:
        a: (B, K, 3) and b: (B, L, 3) point sequences (numpy or torch). chunk: batch rows per
            distance-matrix evaluation (bounds memory to chunk*K*L floats).

    Returns:
        (B,) float64 distances, equal to scipy's ``directed_hausdorff`` taken both ways.
    """
    a = a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a, dtype=np.float64)
    b = b.detach().cpu().numpy() if isinstance(b, torch.Tensor) else np.asarray(b, dtype=np.float64)
    if a.ndim != 3 or a.shape[-1] != 3 or a.shape[1] < 1:
        raise ValueError(f"a must have shape (B, K, 3), got {a.shape}")
    if b.ndim != 3 or b.shape[-1] != 3 or b.shape[0] != a.shape[0] or b.shape[1] < 1:
        raise ValueError(f"b must have shape (B={a.shape[0]}, L, 3), got {b.shape}")
    out = np.empty(a.shape[0])
    for s in range(0, a.shape[0], chunk):
        ta, tb = (
            torch.from_numpy(np.ascontiguousarray(a[s : s + chunk], dtype=np.float64)),
            torch.from_numpy(np.ascontiguousarray(b[s : s + chunk], dtype=np.float64)),
        )
        d = torch.cdist(ta, tb, compute_mode="donot_use_mm_for_euclid_dist")  # (c, K, L)
        out[s : s + chunk] = torch.maximum(d.amin(2).amax(1), d.amin(1).amax(1)).numpy()
    return out


def polyline_hausdorff(a, b, chunk: int = 16) -> np.ndarray:
    """Symmetric Hausdorff distance between the polylines through ``a (B, K, 3)`` and ``b (B, L, 3)``.

    Directed part: the largest distance from a vertex of one polyline to the nearest point on the
    *segments* of the other (exact point-segment distances). It is <= the point-set distance of
    the vertices and converges to the continuous curve distance as the sampling gets finer.
    Returns (B,) float64.
    """
    a = torch.as_tensor(np.asarray(a, dtype=np.float64))
    b = torch.as_tensor(np.asarray(b, dtype=np.float64))
    if a.ndim != 3 or a.shape[-1] != 3 or b.ndim != 3 or b.shape[-1] != 3 or a.shape[0] != b.shape[0]:
        raise ValueError(f"a, b must have shapes (B, K, 3), (B, L, 3); got {tuple(a.shape)}, {tuple(b.shape)}")

    out = np.empty(a.shape[0])
    for s in range(0, a.shape[0], chunk):
        x, y = a[s : s + chunk], b[s : s + chunk]
        out[s : s + chunk] = torch.maximum(_directed(x, y), _directed(y, x)).numpy()
    return out


def _directed(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Largest distance from a vertex of ``x (c, K, 3)`` to the polyline ``y (c, L, 3)``: ``(c,)``."""
    return _to_polyline(x, y).amax(-1)


def _to_polyline(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Distance from each vertex of ``x (c, K, 3)`` to the polyline ``y (c, L, 3)``: ``(c, K)``."""
    if y.shape[1] == 1:
        return (x - y).norm(dim=-1)
    y0, d = y[:, :-1], y[:, 1:] - y[:, :-1]  # (c, L-1, 3)
    dd = (d * d).sum(-1).clamp_min(1e-30)  # (c, L-1)
    rel = x[:, :, None] - y0[:, None]  # (c, K, L-1, 3)
    u = ((rel * d[:, None]).sum(-1) / dd[:, None]).clamp(0.0, 1.0)
    dist = (rel - u[..., None] * d[:, None]).norm(dim=-1)
    return dist.amin(-1)


def directed_polyline_distance(a, b, chunk: int = 16) -> np.ndarray:
    """Directed distance from the points ``a (B, K, 3)`` to the polylines ``b (B, L, 3)``: the
    largest distance from a point of ``a`` to the nearest point on ``b``'s segments (exact
    point-segment distances), ``(B,)`` float64.

    This is the quantity that keeps a vehicle out of obstacles: if every flown point lies within
    ``d`` of the commanded path (``directed_polyline_distance(flown, path) <= d``) and the path
    keeps a signed distance ``>= d + radius`` from every obstacle, no flown point's sphere of
    ``radius`` touches one (the signed distance is 1-Lipschitz). The symmetric distances above
    also count how far the *path* strays from the flown points, which a collision does not care
    about."""
    a = torch.as_tensor(np.asarray(a, dtype=np.float64))
    b = torch.as_tensor(np.asarray(b, dtype=np.float64))
    if a.ndim != 3 or a.shape[-1] != 3 or b.ndim != 3 or b.shape[-1] != 3 or a.shape[0] != b.shape[0]:
        raise ValueError(f"a, b must have shapes (B, K, 3), (B, L, 3); got {tuple(a.shape)}, {tuple(b.shape)}")
    if a.shape[1] < 1 or b.shape[1] < 1:
        raise ValueError(f"a and b need at least one point each, got {tuple(a.shape)}, {tuple(b.shape)}")
    out = np.empty(a.shape[0])
    for s in range(0, a.shape[0], chunk):
        out[s : s + chunk] = _directed(a[s : s + chunk], b[s : s + chunk]).numpy()
    return out


def point_polyline_distances(points, path, chunk: int = 256) -> np.ndarray:
    """Distance from each of ``points (K, 3)`` to the polyline ``path (L, 3)`` (exact
    point-segment distances), ``(K,)`` float64: the per-time label ``d(t)`` of a flown window
    (``d_window_t`` in datasets), whose maximum is :func:`directed_polyline_distance`. Batched:
    ``points (B, K, 3)`` and ``path (B, L, 3)`` give ``(B, K)`` (``chunk``: batch rows at a time)."""
    a = torch.as_tensor(np.asarray(points, dtype=np.float64))
    b = torch.as_tensor(np.asarray(path, dtype=np.float64))
    if a.ndim == 3 and b.ndim == 3 and a.shape[0] == b.shape[0] and a.shape[-1] == b.shape[-1] == 3 and b.shape[1]:
        out = np.empty(a.shape[:2])
        for s in range(0, a.shape[0], chunk):
            out[s : s + chunk] = _to_polyline(a[s : s + chunk], b[s : s + chunk]).numpy()
        return out
    if a.ndim != 2 or a.shape[-1] != 3 or b.ndim != 2 or b.shape[-1] != 3 or len(b) < 1:
        raise ValueError(f"points, path must have shapes (K, 3), (L >= 1, 3); got {tuple(a.shape)}, {tuple(b.shape)}")
    out = np.empty(a.shape[0])
    for s in range(0, a.shape[0], chunk):
        out[s : s + chunk] = _to_polyline(a[None, s : s + chunk], b[None])[0].numpy()
    return out


#: [s] the tracking lag a time-varying bound is measured over: a flown point at time ``t`` after
#: takeover is scored against the *smallest* bound over ``[t - LAG_S, t]``, because the nearest
#: point of the commanded path is the one the vehicle lags (at most ``LAG_S`` behind; measured in
#: the README, "A tube, not a number"), and the planner keeps the bound at that point's time. For
#: a constant bound this is the plain comparison ``d(t) <= d_hat``.
LAG_S = 0.1


def window_excess(t_flown, d_flown, tube_t, tube, lag: float = LAG_S) -> tuple[float, float]:
    """How far a flown window leaves its tube: ``(max_j d_j - low(t_j), mean_j low(t_j))`` [m],
    with ``low(t)`` the smallest value of the tube over ``[t - lag, t]``; the tube is
    ``tube (n,)`` at the increasing times ``tube_t (n,)`` [s after takeover], linear between them
    and held beyond its ends. The window lies inside the tube when the excess is <= 0."""
    t = np.asarray(t_flown, dtype=np.float64)
    d = np.asarray(d_flown, dtype=np.float64)
    tt, v = np.asarray(tube_t, dtype=np.float64), np.asarray(tube, dtype=np.float64)
    if t.shape != d.shape or t.ndim != 1 or not len(t):
        raise ValueError(f"t_flown and d_flown must be equal non-empty (K,) arrays, got {t.shape} and {d.shape}")
    low = np.minimum(np.interp(t, tt, v), np.interp(t - lag, tt, v))
    if len(tt) > 2:  # a knot inside [t - lag, t] can be lower than both ends
        inside = (tt[None, :] > (t - lag)[:, None]) & (tt[None, :] < t[:, None])
        if inside.any():
            low = np.minimum(low, np.where(inside, v[None, :], np.inf).min(1))
    return float((d - low).max()), float(low.mean())
