"""risk_models/adaptive.py: adaptive conformal recalibration (coverage under shift, API, errors)."""

import math

import numpy as np
import pytest
import torch

from risk_models.adaptive import GAMMA_FRACTION, AdaptiveConformal
from torch_mppi.costs import ConstantRisk
from torch_mppi.trajectory import TrajectoryBatch

ALPHA = 0.05
SHIFT, STEPS = 500, 3000
SIGMA0 = 0.02  # [m] error scale before the shift; 2x after


def stream(seed=0):
    """Synthetic segments: a speed-like feature x in [0.5, 1.5], flown error d = sigma_t x u with
    u ~ U(0, 1), sigma doubling at step SHIFT; the static bound 0.95 sigma0 x is the exact 95 %
    quantile before the shift (so static coverage falls to P(2u <= 0.95) = 0.475 after it)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.5, 1.5, STEPS)
    sigma = np.where(np.arange(STEPS) < SHIFT, SIGMA0, 2 * SIGMA0)
    d = sigma * x * rng.uniform(0, 1, STEPS)
    return x, d, (1 - ALPHA) * SIGMA0 * x


def run(model, raw, d):
    """One update per executed segment: the planner's bound, then the flown error."""
    covered = np.empty(len(d), dtype=bool)
    offsets = np.empty(len(d) + 1)
    offsets[0] = model.offset
    for i in range(len(d)):
        b = float(model.apply(torch.tensor(raw[i])))  # = model(batch) for that segment's plan
        covered[i] = d[i] <= b
        model.update(d[i], b)
        offsets[i + 1] = model.offset
    return covered, offsets


def test_recovers_coverage_after_a_shift_within_the_aci_bound():
    x, d, raw = stream()
    static = d <= raw
    assert abs(static[:SHIFT].mean() - 0.95) < 0.03  # calibrated before the shift
    assert static[SHIFT:].mean() < 0.55  # ... and collapses after it
    # gamma from the bound: scores s = d - raw lie in [s_min, s_max] (length B <= 0.06 m), so over
    # T = 2500 segments |coverage - (1 - alpha)| <= (B + gamma) / (gamma T); gamma = 1.5 mm makes
    # that <= 0.02 (the tolerance asked for), whatever the errors do
    gamma = 1.5e-3
    model = AdaptiveConformal(ConstantRisk(0.0), alpha=ALPHA, gamma=gamma)
    covered, offsets = run(model, raw, d)
    T = STEPS - SHIFT
    s = d - raw
    B = s.max() - s.min()
    tol = (B + gamma) / (gamma * T)
    assert tol <= 0.02
    cov = covered[SHIFT:].mean()
    assert abs(cov - (1 - ALPHA)) <= tol, (cov, tol)
    # the identity behind the bound: the offset moved by gamma * sum(err - alpha)
    assert math.isclose(offsets[-1] - offsets[SHIFT], gamma * ((~covered[SHIFT:]).sum() - ALPHA * T), abs_tol=1e-9)
    assert s.min() - gamma <= offsets.min() and offsets.max() <= s.max() + gamma
    # it adapts: the offset ends near what the new regime needs (P(2 sigma0 x u - raw <= q) = 0.95)
    assert offsets[-200:].mean() > 0.01
    assert model.n_updates == STEPS and math.isclose(model.coverage_so_far, covered.mean())


def test_default_gamma_rule_and_pid_variant_recover_too():
    x, d, raw = stream(seed=1)
    for variant in ("aci", "pid"):
        model = AdaptiveConformal(ConstantRisk(0.0), alpha=ALPHA, variant=variant)
        assert model.gamma is None
        covered, _ = run(model, raw, d)
        assert math.isclose(model.gamma, GAMMA_FRACTION * (1 - ALPHA) * SIGMA0 * x[0])  # first d_hat
        # default gamma ~ 1 mm: the bound gives (0.06 + g) / (g T) ~ 0.03 for T = 2500
        assert abs(covered[SHIFT:].mean() - (1 - ALPHA)) < 0.03, (variant, covered[SHIFT:].mean())
        assert covered[SHIFT + 200 :].mean() > 0.9  # recovered well within 200 segments


def test_is_a_risk_estimator_using_the_updated_offset_from_the_next_call():
    K = 11
    z = torch.zeros(4, K, 3)
    vel = torch.zeros(4, K, 3)
    vel[:, :, 0] = torch.arange(4.0)[:, None]
    batch = TrajectoryBatch(pos=z, vel=vel, acc=z, jerk=z, t=torch.linspace(0, 5, K))
    base = lambda b: 0.01 * b.vel.norm(dim=-1).amax(-1)  # 1 cm per m/s
    m = AdaptiveConformal(base, alpha=0.1, gamma=0.002)
    assert torch.allclose(m(batch), base(batch))
    d_hat = float(m(batch)[1])
    m.update(0.05, d_hat)  # a miss: offset += gamma (1 - alpha)
    assert math.isclose(m.offset, 0.002 * 0.9) and m.n_updates == 1 and m.coverage_so_far == 0.0
    assert torch.allclose(m(batch), base(batch) + 0.0018)
    m.observe(True)  # a hit: offset -= gamma alpha
    assert math.isclose(m.offset, 0.0018 - 0.0002) and m.coverage_so_far == 0.5
    m.update(np.array([0.0, 0.0]), np.array([0.01, 0.01]))  # several segments, in order
    assert m.n_updates == 4 and math.isclose(m.offset, 0.0016 - 2 * 0.0002)
    # the bound never goes negative
    m.offset = -1.0
    assert torch.all(m(batch) == 0) and m(batch).dtype == batch.pos.dtype
    m.reset()
    assert m.offset == 0.0 and m.n_updates == 0 and math.isnan(m.coverage_so_far) and m.gamma == 0.002
    assert m.state()["n_updates"] == 0


def test_bad_input():
    est = ConstantRisk(0.01)
    for kw, msg in [
        ({"alpha": 1.0}, "alpha must be in"),
        ({"gamma": 0.0}, "gamma must be > 0"),
        ({"variant": "p"}, "variant must be one of"),
        ({"scale": -1.0}, "scale must be > 0"),
    ]:
        with pytest.raises(ValueError, match=msg):
            AdaptiveConformal(est, **kw)
    with pytest.raises(TypeError, match="estimator must be a torch_mppi.RiskEstimator"):
        AdaptiveConformal("mlp")
    m = AdaptiveConformal(est)
    with pytest.raises(ValueError, match="gamma is unknown"):
        m.observe(True)
    with pytest.raises(ValueError, match="d_flown must be finite and >= 0"):
        m.update(float("nan"), 0.01)
    with pytest.raises(ValueError, match="same shape"):
        m.update([0.01, 0.02], 0.01)
    with pytest.raises(ValueError, match="covered must be a bool"):
        AdaptiveConformal(est, scale=0.01).observe(1)
    assert m.n_updates == 0
