"""The labels of a flight log's segments (:func:`train.logs.from_arrays`), fast for overlapping ones.

A segment ``[t0, t1]`` of the log is labelled on its own samples: the polylines through the
commanded (``y``) and the measured (``x``) positions of the samples strictly inside it, closed at
both ends by points interpolated at ``t0`` and ``t1``. Every label is made of the distances from
each vertex of one window polyline to the nearest point on the segments of the other
(:func:`risk_models.hausdorff.point_polyline_distances`, exact point-segment distances):
:func:`window_distances` gives them, :func:`window_labels` the dataset's label columns.

Two ways to the same numbers (the same float64 operations on the same pairs, so equal to the last
bit, which ``tests/test_logs.py`` checks):

* ``direct``: each segment's vertex-to-segment matrix on its own, ``L^2`` pairs for ``L`` samples.
  Right when segments do not overlap (the default ``--stride`` = ``--segment``).
* ``band``: when segments overlap (a short ``--stride``), neighbouring segments share almost all
  their pairs. The distance from each sample to each commanded segment within a segment's length
  of it is computed once (a band of ``2 L`` per sample), and each window takes the minimum over
  its own range of the band by a sparse table (two look-ups per vertex); only the two end pieces
  of a window (its interpolated end points, and the partial segments to them) are computed per
  window. ``--stride`` one sample period on a 60 s log at 50 Hz: ~2750 windows of 250 samples,
  about 1000x fewer point-segment distances than ``direct``.

``auto`` (the default) takes ``band`` where the segments cover each sample ``>= 3`` times on
average and a chunk of the band (``4 L`` rows of ``2 L``) fits :data:`BAND_ELEMENTS`; ``direct``
otherwise (e.g. 5 s segments at 500 Hz).
"""

from __future__ import annotations

import sys

import numpy as np
import torch

__all__ = ["METHODS", "BAND_ELEMENTS", "window_indices", "window_distances", "window_labels"]

METHODS = ("auto", "direct", "band")
BAND_ELEMENTS = 8_000_000  # float64 entries of one band chunk (64 MB)
_MIN_OVERLAP = 3.0  # samples covered this many times on average, or more: the band method


def window_indices(t: np.ndarray, t0: np.ndarray, t1: np.ndarray, period: float) -> tuple[np.ndarray, np.ndarray]:
    """``(i_in, i_out)``: the samples strictly inside each window ``[t0, t1]`` (a thousandth of
    a period of slack) are ``i_in[w] <= i < i_out[w]``."""
    i_in = np.searchsorted(t, t0 + 1e-3 * period, side="left")
    i_out = np.searchsorted(t, t1 - 1e-3 * period, side="right")
    return i_in, np.maximum(i_out, i_in)


def _window(x, t, idx, ends_t):
    """Samples ``x[idx] (m, L, 3)`` closed by ``x`` interpolated at ``ends_t (m, 2)``: ``(m, L + 2, 3)``."""
    e = _ends(x, t, ends_t)
    return np.concatenate([e[:, :1], x[idx], e[:, 1:]], 1)


def _ends(x, t, ends_t):
    """``x`` interpolated at ``ends_t (m, 2)``: ``(m, 2, 3)``."""
    return np.stack([np.interp(ends_t.ravel(), t, x[:, c]) for c in range(3)], -1).reshape(-1, 2, 3)


def _point_segment(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Distance from ``p`` to the segment ``[a, b]`` (broadcast, ``(..., 3)`` -> ``(...)``): the
    operations of :func:`risk_models.hausdorff.point_polyline_distances`, in the same order."""
    d = b - a
    dd = (d * d).sum(-1).clamp_min(1e-30)
    rel = p - a
    u = ((rel * d).sum(-1) / dd).clamp(0.0, 1.0)
    return (rel - u[..., None] * d).norm(dim=-1)


def _choose(method: str, n: int, i_in, i_out) -> str:
    if method != "auto":
        return method
    lengths = i_out - i_in
    if not len(lengths) or lengths.max() < 3:
        return "direct"
    cover = np.zeros(n + 1, np.int64)
    np.add.at(cover, i_in, 1)
    np.add.at(cover, i_out, -1)
    covered = int((np.cumsum(cover)[:-1] > 0).sum())
    overlap = lengths.sum() / max(covered, 1)
    fits = 4 * int(lengths.max()) * 2 * int(lengths.max()) <= BAND_ELEMENTS
    return "band" if overlap >= _MIN_OVERLAP and fits else "direct"


def window_distances(x, y, t, t0, t1, period: float, method: str = "auto", bar=None) -> np.ndarray:
    """Distance from each vertex of each window's ``x`` polyline to its ``y`` polyline (module
    doc): ``(M, L_max + 2)`` float64, row ``w`` holding ``L_w + 2`` values (the interpolated start,
    the ``L_w`` samples inside, the interpolated end) and NaN after them. ``x, y (n, 3)`` at the
    times ``t (n,)``; windows ``[t0, t1] (M,)``; ``period``: the median sample period.
    ``method``: :data:`METHODS`. ``bar``: a tqdm bar to advance by the windows done, or None."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    t0, t1 = np.asarray(t0, dtype=np.float64), np.asarray(t1, dtype=np.float64)
    i_in, i_out = window_indices(t, t0, t1, period)
    lengths = i_out - i_in
    out = np.full((len(t0), int(lengths.max(initial=0)) + 2), np.nan)
    if not len(t0):
        return out
    if _choose(method, len(t), i_in, i_out) == "direct":
        _direct(out, x, y, t, t0, t1, i_in, lengths, bar)
    else:
        _band(out, x, y, t, t0, t1, i_in, i_out, bar)
    return out


def _direct(out, x, y, t, t0, t1, i_in, lengths, bar) -> None:
    from risk_models.hausdorff import point_polyline_distances

    for L in np.unique(lengths):
        sel = np.flatnonzero(lengths == L)
        idx = i_in[sel, None] + np.arange(L)[None]
        ends_t = np.stack([t0[sel], t1[sel]], 1)
        chunk = max(1, int(4e6 // ((L + 2) ** 2)))
        for s in range(0, len(sel), chunk):
            part = slice(s, s + chunk)
            wx, wy = (_window(v, t, idx[part], ends_t[part]) for v in (x, y))
            out[sel[part], : L + 2] = point_polyline_distances(wx, wy, chunk=chunk)
            if bar is not None:
                bar.update(len(wx))


def _band(out, x, y, t, t0, t1, i_in, i_out, bar) -> None:
    """:func:`window_distances` by the band method (module doc), into ``out``."""
    from risk_models.hausdorff import point_polyline_distances

    lengths = i_out - i_in
    ends_t = np.stack([t0, t1], 1)
    ex, ey = _ends(x, t, ends_t), _ends(y, t, ends_t)
    # the window's ends: the interpolated vertices to the whole window polyline, and the samples
    # inside to the two partial segments (interpolated end to the first / last sample inside)
    for L in np.unique(lengths):
        sel = np.flatnonzero(lengths == L)
        idx = i_in[sel, None] + np.arange(L)[None]
        wy = _window(y, t, idx, ends_t[sel])
        ends = point_polyline_distances(ex[sel], wy)
        out[sel, 0], out[sel, L + 1] = ends[:, 0], ends[:, 1]
        if L:
            inner = x[idx]
            first = point_polyline_distances(inner, np.stack([ey[sel, 0], y[idx[:, 0]]], 1))
            last = point_polyline_distances(inner, np.stack([y[idx[:, -1]], ey[sel, 1]], 1))
            out[sel, 1 : L + 1] = np.minimum(first, last)
    # the samples inside to the segments between samples inside: the band and its sparse table
    H = int(lengths.max()) - 1  # offsets j - i of a sample i and a segment j of one window: [-H, H)
    if H < 1:
        if bar is not None:
            bar.update(len(t0))
        return
    width = 2 * H
    xt, yt = torch.from_numpy(np.ascontiguousarray(x)), torch.from_numpy(np.ascontiguousarray(y))
    order = np.argsort(i_in, kind="stable")  # chunks of windows by their first sample
    reach = np.maximum.accumulate(i_out[order])  # the rows the windows so far need end before this
    w0 = 0
    while w0 < len(order):
        r0 = int(i_in[order[w0]])
        w1 = max(w0 + 1, int(np.searchsorted(reach, r0 + BAND_ELEMENTS // width, side="right")))
        chunk = order[w0:w1]
        r1 = int(reach[w1 - 1])
        tables = _sparse_table(_band_rows(xt, yt, r0, r1, H), lengths[chunk] - 1)
        for L in np.unique(lengths[chunk]):
            if L < 2:
                continue
            sel = chunk[lengths[chunk] == L]
            k = int(np.log2(L - 1))
            q = np.arange(L)
            rows = i_in[sel, None] + q[None] - r0  # (m, L): the samples inside, as band rows
            lo = np.broadcast_to(H - q, rows.shape)  # the band offset of the window's first segment
            c = np.minimum(tables[k][rows, lo], tables[k][rows, lo + (L - 1) - (1 << k)])
            out[sel, 1 : L + 1] = np.minimum(out[sel, 1 : L + 1], c)
        if bar is not None:
            bar.update(len(chunk))
        w0 = w1


def _band_rows(xt: torch.Tensor, yt: torch.Tensor, r0: int, r1: int, H: int) -> np.ndarray:
    """``D[r, o]``: the distance from ``x[r0 + r]`` to the segment ``[y[j], y[j + 1]]`` with
    ``j = r0 + r - H + o`` (``o < 2 H``); ``inf`` where there is no such segment."""
    n, width = yt.shape[0], 2 * H
    D = np.empty((r1 - r0, width))
    block = max(1, BAND_ELEMENTS // (4 * 3 * width))  # rows per evaluation: bounds the (rows, width, 3) temporaries
    off = torch.arange(width) - H
    for a in range(r0, r1, block):
        b = min(r1, a + block)
        j = torch.arange(a, b)[:, None] + off[None]  # (rows, width)
        jc = j.clamp(0, max(n - 2, 0))
        d = _point_segment(xt[a:b, None], yt[jc], yt[jc + 1])
        D[a - r0 : b - r0] = d.masked_fill((j < 0) | (j > n - 2), float("inf")).numpy()
    return D


def _sparse_table(D: np.ndarray, spans: np.ndarray) -> dict[int, np.ndarray]:
    """For each level ``k`` that a range of ``spans`` (lengths >= 1) needs, ``T_k[r, o] =
    min(D[r, o : o + 2**k])`` (a range of length ``s`` is ``min(T_k[lo], T_k[lo + s - 2**k])``,
    ``k = floor(log2 s)``)."""
    need = {int(np.log2(s)) for s in np.unique(spans) if s >= 1}
    tables, T = {}, D
    for k in range(max(need, default=-1) + 1):
        if k:
            h = 1 << (k - 1)
            T = np.minimum(T[:, :-h], T[:, h:])
        if k in need:
            tables[k] = T
    return tables


def window_labels(
    t, t0, t1, period: float, pos, meas, vel, method: str = "auto", progress: bool = False
) -> tuple[np.ndarray, ...]:
    """``d_hausdorff (M,)``, ``d_window_directed (M,)``, ``v_max (M,)`` and the per-time label
    (``flown_t, d_window_t (M, L)`` f4, NaN-padded) of the segments ``[t0, t1]`` (module doc):
    ``d_window_directed`` the largest distance from a measured vertex to the commanded polyline
    (``d_window_t`` each one's), ``d_hausdorff`` the larger of it and the other way round.
    ``progress``: a tqdm bar on stderr when it takes more than 2 s."""
    from tqdm import tqdm

    M = len(t0)
    bar = tqdm(
        total=2 * M, unit="segment", unit_scale=0.5, desc="labels", delay=2.0, disable=not progress, file=sys.stderr
    )
    try:
        per_point = window_distances(meas, pos, t, t0, t1, period, method, bar)  # (M, L + 2)
        reverse = window_distances(pos, meas, t, t0, t1, period, method, bar)
    finally:
        bar.close()
    i_in, i_out = window_indices(t, t0, t1, period)
    lengths = i_out - i_in
    d_w = np.nanmax(per_point, -1) if M else np.empty(0)
    d_h = np.maximum(d_w, np.nanmax(reverse, -1)) if M else np.empty(0)
    v_max = np.empty(M)
    w_t = np.full(per_point.shape, np.nan, dtype=np.float32)
    for L in np.unique(lengths):
        sel = np.flatnonzero(lengths == L)
        idx = i_in[sel, None] + np.arange(L)[None]  # (m, L)
        v_max[sel] = np.linalg.norm(_window(vel, t, idx, np.stack([t0[sel], t1[sel]], 1)), axis=-1).max(-1)
        w_t[sel, : L + 2] = np.concatenate([t0[sel, None], t[idx], t1[sel, None]], 1) - t0[sel, None]
    return d_h, d_w, v_max, w_t, per_point.astype(np.float32)
