"""Fitting, scoring and calibrating tubes (issue 28): the window score, the lagged label, the
per-window-length calibration, the speed tube's LP and the ratio form of the online recalibration."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import risk_models
from risk_models import AdaptiveConformal, Calibrated
from risk_models.conformal import WINDOW_EDGES
from risk_models.hausdorff import window_excess
from risk_models.tube import SpeedTube
from risk_models.tube_fit import (
    calibrate_window,
    calibrated_offsets,
    calibrated_scores,
    fit_speed_tube,
    lagged_label,
    window_scores,
)
from torch_mppi.costs import ConstantRisk
from torch_mppi.trajectory import TrajectoryBatch


def _windows(rng, M=60, L=30):
    t = np.full((M, L), np.nan)
    d = np.full((M, L), np.nan)
    for i in range(M):
        n = rng.integers(1, L + 1)
        t[i, :n] = np.sort(rng.uniform(0, 1.2, n))
        t[i, 0] = 0.0
        t[i, :n] = np.maximum.accumulate(t[i, :n] + np.arange(n) * 1e-6)
        d[i, :n] = rng.uniform(0, 0.01, n)
    return t, d


def test_vectorised_window_scores_equal_the_per_window_definition():
    rng = np.random.default_rng(0)
    t, d = _windows(rng)
    K, H = 51, 5.0
    grid = rng.uniform(0.001, 0.012, (len(t), K))
    excess, width = window_scores(t, d, grid, H)
    tt = np.linspace(0, H, K)
    for i in range(len(t)):
        n = int((~np.isnan(t[i])).sum())
        e, w = window_excess(t[i, :n], d[i, :n], tt, grid[i])
        assert excess[i] == pytest.approx(e, abs=1e-12) and width[i] == pytest.approx(w, abs=1e-12)


def test_the_lagged_label_is_the_largest_label_within_the_lag_after_each_point():
    rng = np.random.default_rng(1)
    t, d = _windows(rng)
    lab = lagged_label(t, d, lag=0.1)
    for i in range(len(t)):
        for j in np.flatnonzero(~np.isnan(t[i])):
            later = (t[i] >= t[i, j]) & (t[i] <= t[i, j] + 0.1 + 1e-9)
            assert lab[i, j] == pytest.approx(np.nanmax(d[i][later]))
    assert np.isnan(lab[np.isnan(t)]).all()


def test_per_window_calibration_covers_the_long_windows_a_marginal_one_misses():
    """Long windows have larger scores and are rare among the calibration windows: one marginal
    offset leaves them under-covered; per-bin offsets cover every bin at about 1 - alpha."""
    rng = np.random.default_rng(2)

    def draw(n):
        w = np.where(rng.uniform(size=n) < 0.9, rng.uniform(0.05, 0.3, n), rng.uniform(0.8, 1.1, n))
        e = rng.exponential(1.0, n) * np.where(w > 0.7, 3.0, 1.0)
        return w, e

    w_cal, e_cal = draw(4000)
    w_te, e_te = draw(40000)
    est = ConstantRisk(0.0)
    marginal = calibrate_window(est, e_cal, 0.05)
    binned = calibrate_window(est, e_cal, 0.05, w_cal, WINDOW_EDGES)
    long_ = w_te > 0.7
    assert np.mean(e_te[long_] <= marginal.offset) < 0.85  # the marginal offset misses the long windows
    off = calibrated_offsets(binned, w_te)
    for sel in (long_, ~long_):
        assert np.mean(e_te[sel] <= off[sel]) >= 0.93
    # a bin without enough windows falls back to the largest offset, never a narrower one
    few = calibrate_window(est, e_cal[w_cal < 0.35], 0.05, w_cal[w_cal < 0.35], WINDOW_EDGES)
    assert few.window_offsets[1] == few.window_offsets[2] == max(few.window_offsets[0], few.offset)


def test_the_offset_of_a_plan_follows_its_window_in_every_path(tmp_path):
    base = SpeedTube(0.002, 0.003, 0.001)
    cal = Calibrated(base, 0.001, 0.05, 100, window_edges=WINDOW_EDGES, window_offsets=(0.001, 0.002, 0.004))
    assert cal.takes_plan_inputs and cal.offset_for(None) == 0.004 and cal.offset_for(0.2) == 0.001
    g = torch.Generator().manual_seed(0)
    K = 51
    b = TrajectoryBatch(
        pos=torch.randn(3, K, 3, generator=g),
        vel=torch.randn(3, K, 3, generator=g),
        acc=torch.randn(3, K, 3, generator=g),
        jerk=torch.randn(3, K, 3, generator=g),
        t=torch.linspace(0, 5, K),
        weights=torch.full((K,), 0.1),
    )
    raw = base(b)
    inputs = torch.zeros(3, 7)
    inputs[:, 6] = torch.tensor([0.2, 0.5, 1.0])
    out = cal(b, inputs=inputs)
    assert torch.allclose(out - raw, torch.tensor([0.001, 0.002, 0.004]).unsqueeze(-1).expand(3, K), atol=1e-7)
    risk_models.save(tmp_path / "w", cal, {"label": "window_directed"})
    back = risk_models.load(tmp_path / "w")
    assert back.window_offsets == cal.window_offsets and torch.allclose(back(b, inputs=inputs), out)


def test_the_speed_tube_lp_recovers_a_linear_quantile():
    rng = np.random.default_rng(3)
    v, a = rng.uniform(0, 3, 20000), rng.uniform(0, 5, 20000)
    y = 0.002 + 0.003 * v + 0.001 * a + rng.exponential(0.001, 20000)
    st = fit_speed_tube(v, a, y, tau=0.9, max_points=8000)
    q = 0.001 * np.log(10)  # the 0.9 quantile of the exponential noise
    assert st.a == pytest.approx(0.002 + q, abs=3e-4)
    assert st.b == pytest.approx(0.003, abs=3e-4) and st.c == pytest.approx(0.001, abs=2e-4)
    cover = np.mean(y <= st.from_kinematics(torch.from_numpy(v), torch.from_numpy(a)).numpy())
    assert 0.88 <= cover <= 0.92


def test_calibrated_scores_take_one_offset_per_window():
    rng = np.random.default_rng(4)
    t, d = _windows(rng, M=10)
    grid = np.full((10, 51), 0.004)
    offs = np.linspace(-0.002, 0.004, 10)
    e, _ = calibrated_scores(grid, offs, t, d, 5.0)
    e2, _ = window_scores(t, d, np.maximum(grid + offs[:, None], 0), 5.0)
    assert np.array_equal(e, e2)


def test_the_ratio_recalibration_follows_a_tenfold_shift_in_few_windows():
    """After the error grows tenfold, the ratio form is back at the target within ~10 windows
    (its step scales with the bound), the additive form with its default step needs far more."""
    est = ConstantRisk(0.001)
    ratio = AdaptiveConformal(est, alpha=0.05, variant="ratio")
    additive = AdaptiveConformal(est, alpha=0.05, scale=0.001)
    b = TrajectoryBatch(
        pos=torch.zeros(1, 5, 3),
        vel=torch.zeros(1, 5, 3),
        acc=torch.zeros(1, 5, 3),
        jerk=torch.zeros(1, 5, 3),
        t=torch.linspace(0, 1, 5),
        weights=torch.full((5,), 0.25),
    )
    caught = {}
    for name, a in (("ratio", ratio), ("additive", additive)):
        for k in range(60):
            d_hat = float(a(b)[0])
            a.update_window(0.008 - d_hat, d_hat)  # the window's error is 8 mm now
            if d_hat >= 0.008 and name not in caught:
                caught[name] = k
    assert caught["ratio"] <= 10 and caught.get("additive", 99) > 30
    assert ratio.state()["factor"] == pytest.approx(ratio.factor) and ratio.state_key == (ratio.offset, ratio.factor)
