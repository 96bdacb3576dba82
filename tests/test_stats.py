"""sim.loop.stats: interval estimates against closed forms and coverage by simulation."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.loop import stats


def test_poisson_zero_events_upper_bound_is_minus_log_half_alpha():
    r = stats.poisson_rate(0, 40)
    assert r["estimate"] == 0 and r["low"] == 0
    assert r["high"] == pytest.approx(-math.log(0.025) / 40, rel=1e-9)  # 3.689 / 40


def test_poisson_known_values():
    # Garwood interval for k = 5: [1.6235, 11.6683] (standard tables)
    r = stats.poisson_rate(5, 1.0)
    assert r["low"] == pytest.approx(1.6235, abs=1e-3) and r["high"] == pytest.approx(11.6683, abs=1e-3)


def test_poisson_interval_covers_at_least_nominal():
    rng = np.random.default_rng(0)
    lam, n = 0.3, 50  # collisions per lap, laps
    k = rng.poisson(lam * n, size=2000)
    cover = np.mean([stats.poisson_rate(int(x), n)["low"] <= lam <= stats.poisson_rate(int(x), n)["high"] for x in k])
    assert cover >= 0.94  # exact intervals are conservative: >= 95 % up to Monte-Carlo error


def test_clopper_pearson_edges_and_known_value():
    assert stats.proportion(0, 10)["low"] == 0.0 and stats.proportion(10, 10)["high"] == 1.0
    r = stats.proportion(3, 10)  # tables: [0.0667, 0.6525]
    assert r["low"] == pytest.approx(0.0667, abs=1e-3) and r["high"] == pytest.approx(0.6525, abs=1e-3)
    with pytest.raises(ValueError, match="successes"):
        stats.proportion(11, 10)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(0.5, 2.0), min_size=3, max_size=12), st.floats(0.8, 1.25))
def test_bootstrap_ratio_scales_and_brackets(den, factor):
    num = [d * factor for d in den]
    r = stats.bootstrap_ratio(num, den, n_boot=200, seed=1)
    assert r["estimate"] == pytest.approx(factor, rel=1e-9)
    assert r["low"] == pytest.approx(factor, rel=1e-9) and r["high"] == pytest.approx(factor, rel=1e-9)


def test_bootstrap_ratio_drops_missing_and_is_seeded():
    num, den = [1.0, 1.2, None, 0.9, 1.1], [1.0, 1.0, 1.0, float("nan"), 1.0]
    a = stats.bootstrap_ratio(num, den, n_boot=500, seed=3)
    b = stats.bootstrap_ratio(num, den, n_boot=500, seed=3)
    assert a == b and a["units"] == 3 and a["dropped"] == 2
    assert a["low"] <= a["estimate"] <= a["high"]
    assert stats.bootstrap_ratio([None], [1.0])["estimate"] is None


def test_bootstrap_rate_pools_and_brackets():
    r = stats.bootstrap_rate([0, 2, 1, 0], [5, 5, 5, 5], n_boot=1000, seed=0)
    assert r["estimate"] == pytest.approx(3 / 20)
    assert r["low"] <= r["estimate"] <= r["high"]
    with pytest.raises(ValueError, match="exposure"):
        stats.bootstrap_rate([1], [0])


def test_summary_ignores_missing():
    s = stats.summary([0.001, None, 0.004, float("nan"), 0.002])
    assert s["n"] == 3 and s["max"] == 0.004 and s["median"] == 0.002
    assert stats.summary([])["n"] == 0


def test_rate_ratio_exact_conditional_interval():
    from scipy.stats import beta

    r = stats.rate_ratio(3, 40, 2, 40)
    assert r["estimate"] == pytest.approx(1.5)
    lo, hi = beta.ppf(0.025, 3, 3), beta.ppf(0.975, 4, 2)
    assert r["low"] == pytest.approx(lo / (1 - lo)) and r["high"] == pytest.approx(hi / (1 - hi))
    # unequal exposure scales the interval: the same counts over twice the exposure halve the ratio
    r2 = stats.rate_ratio(3, 80, 2, 40)
    assert (r2["estimate"], r2["low"], r2["high"]) == pytest.approx((0.75, r["low"] / 2, r["high"] / 2))
    z = stats.rate_ratio(0, 10, 5, 10)
    assert z["estimate"] == 0 and z["low"] == 0 and 0 < z["high"] < 1.5
    assert stats.rate_ratio(4, 10, 0, 10)["estimate"] is None and stats.rate_ratio(4, 10, 0, 10)["high"] == math.inf
    # coverage of the exact interval on simulated counts (it is conservative: >= 95 %)
    rng = np.random.default_rng(0)
    hits = 0
    for _ in range(400):
        x, y = rng.poisson(2.0 * 30), rng.poisson(1.0 * 30)
        c = stats.rate_ratio(int(x), 30, int(y), 30)
        hits += c["low"] <= 2.0 <= c["high"]
    assert hits / 400 >= 0.93
    with pytest.raises(ValueError, match="exposure_a"):
        stats.rate_ratio(1, 0.0, 1, 1)
