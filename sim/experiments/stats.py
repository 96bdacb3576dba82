"""Statistics for evaluation campaigns: rates, proportions and ratios with 95 % intervals.

Every function returns a plain dict ``{"estimate", "low", "high", "method", ...}`` so results
serialise straight into ``suite.json``. Intervals are two-sided at level ``1 - alpha``
(default 95 %). All randomness (the bootstrap) takes a seed.

* :func:`poisson_rate` -- events per unit exposure (collisions per lap) with the **exact**
  (Garwood) interval from the chi-square quantiles: ``[chi2(a/2, 2k)/2, chi2(1-a/2, 2k+2)/2] / n``.
  For 0 events the upper end is ``-ln(a/2) / n`` (3.69/n at 95 %), the "rule of three" cousin.
* :func:`proportion` -- a fraction of trials (laps with at least one collision, covered plan
  segments) with the exact Clopper-Pearson interval.
* :func:`bootstrap_ratio` -- the median (or mean) of per-course paired ratios (lap time risk /
  no-risk), with a percentile bootstrap interval over **courses** (the unit that was sampled;
  laps within a course are not independent draws of the course family).
* :func:`bootstrap_rate` -- collisions per lap with a bootstrap over courses, the alternative to
  the Poisson interval when the rate varies between courses (over-dispersion).
* :func:`summary` -- min / quantiles / max of a sample (penetration depths, lap times).
* :func:`aggregate` -- a suite's statistics from its courses' ``results.json`` (per planner and
  per family), built from the functions above.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy import stats as _st

from torch_mppi import validate

__all__ = [
    "poisson_rate",
    "proportion",
    "bootstrap_ratio",
    "bootstrap_rate",
    "rate_ratio",
    "summary",
    "aggregate",
    "BASELINE",
]

#: the planner in the denominator of a suite's paired lap-time ratio
BASELINE = "no-risk"


def _alpha(alpha: float) -> float:
    return validate.number(alpha, "alpha", min=1e-9, max=0.5)


def poisson_rate(events: int, exposure: float, alpha: float = 0.05) -> dict:
    """Rate ``events / exposure`` with the exact Poisson (Garwood) interval."""
    k = validate.integer(events, "events", min=0)
    n = validate.number(exposure, "exposure", positive=True)
    a = _alpha(alpha)
    low = 0.0 if k == 0 else float(_st.chi2.ppf(a / 2, 2 * k)) / 2
    high = float(_st.chi2.ppf(1 - a / 2, 2 * k + 2)) / 2
    return {
        "estimate": k / n,
        "low": low / n,
        "high": high / n,
        "events": k,
        "exposure": n,
        "level": 1 - a,
        "method": "exact Poisson (Garwood)",
    }


def proportion(successes: int, trials: int, alpha: float = 0.05) -> dict:
    """Fraction ``successes / trials`` with the exact Clopper-Pearson interval."""
    n = validate.integer(trials, "trials", min=1)
    k = validate.integer(successes, "successes", min=0, max=n)
    a = _alpha(alpha)
    low = 0.0 if k == 0 else float(_st.beta.ppf(a / 2, k, n - k + 1))
    high = 1.0 if k == n else float(_st.beta.ppf(1 - a / 2, k + 1, n - k))
    return {
        "estimate": k / n,
        "low": low,
        "high": high,
        "successes": k,
        "trials": n,
        "level": 1 - a,
        "method": "exact binomial (Clopper-Pearson)",
    }


def _bootstrap(values: np.ndarray, stat, n_boot: int, seed: int, alpha: float) -> tuple[float, float]:
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(values), size=(n_boot, len(values)))
    boots = np.array([stat(values[i]) for i in idx])
    return float(np.quantile(boots, alpha / 2)), float(np.quantile(boots, 1 - alpha / 2))


def bootstrap_ratio(
    numerator: Sequence[float],
    denominator: Sequence[float],
    statistic: str = "median",
    n_boot: int = 10000,
    seed: int = 0,
    alpha: float = 0.05,
) -> dict:
    """Per-unit paired ratios ``numerator[i] / denominator[i]`` (one per course) summarised by
    their ``median`` or ``mean``, with a percentile bootstrap interval over the units.

    Units where either value is missing (``None``/NaN: no clean lap to compare) are dropped and
    counted in ``"dropped"``. With fewer than 2 units the interval is ``None``.
    """
    validate.one_of(statistic, "statistic", ("median", "mean"))
    validate.integer(n_boot, "n_boot", min=100)
    a = _alpha(alpha)
    num = np.array([np.nan if x is None else float(x) for x in numerator])
    den = np.array([np.nan if x is None else float(x) for x in denominator])
    if num.shape != den.shape:
        raise ValueError(f"numerator and denominator must have the same length, got {len(num)} and {len(den)}")
    ok = np.isfinite(num) & np.isfinite(den) & (den > 0)
    r = num[ok] / den[ok]
    stat = np.median if statistic == "median" else np.mean
    out = {
        "statistic": statistic,
        "units": int(ok.sum()),
        "dropped": int((~ok).sum()),
        "level": 1 - a,
        "method": f"percentile bootstrap over units ({n_boot} resamples, seed {seed})",
    }
    if len(r) == 0:
        return {**out, "estimate": None, "low": None, "high": None}
    est = float(stat(r))
    if len(r) < 2:
        return {**out, "estimate": est, "low": None, "high": None}
    low, high = _bootstrap(r, stat, n_boot, seed, a)
    return {**out, "estimate": est, "low": low, "high": high}


def bootstrap_rate(
    events: Sequence[int], exposure: Sequence[float], n_boot: int = 10000, seed: int = 0, alpha: float = 0.05
) -> dict:
    """Pooled rate ``sum(events) / sum(exposure)`` with a bootstrap over units (courses)."""
    e = np.asarray(events, dtype=float)
    x = np.asarray(exposure, dtype=float)
    if e.shape != x.shape or e.ndim != 1 or len(e) == 0:
        raise ValueError(f"events and exposure must be equal-length, non-empty sequences, got {e.shape} and {x.shape}")
    if (x <= 0).any() or (e < 0).any():
        raise ValueError("exposure must be > 0 and events >= 0 for every unit")
    a = _alpha(alpha)
    est = float(e.sum() / x.sum())
    out = {
        "estimate": est,
        "units": len(e),
        "level": 1 - a,
        "method": f"percentile bootstrap over units ({n_boot} resamples, seed {seed})",
    }
    if len(e) < 2:
        return {**out, "low": None, "high": None}
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(e), size=(validate.integer(n_boot, "n_boot", min=100), len(e)))
    boots = e[idx].sum(1) / x[idx].sum(1)
    return {**out, "low": float(np.quantile(boots, a / 2)), "high": float(np.quantile(boots, 1 - a / 2))}


def rate_ratio(events_a: int, exposure_a: float, events_b: int, exposure_b: float, alpha: float = 0.05) -> dict:
    """The ratio of two Poisson rates ``(events_a / exposure_a) / (events_b / exposure_b)`` with
    the exact conditional interval: given the total ``n = events_a + events_b``, ``events_a`` is
    binomial with ``p = r t / (r t + 1)`` (``r`` the ratio, ``t = exposure_a / exposure_b``), so
    the Clopper-Pearson interval of ``p`` maps to one for ``r``. ``estimate`` is ``None`` when
    ``events_b`` is 0 (the upper end is then infinite); no events at all give ``[0, inf]``."""
    beta = _st.beta
    for name, v in (("events_a", events_a), ("events_b", events_b)):
        validate.integer(v, name, min=0)
    ta = validate.number(exposure_a, "exposure_a", positive=True)
    tb = validate.number(exposure_b, "exposure_b", positive=True)
    a = _alpha(alpha)
    x, n, t = int(events_a), int(events_a) + int(events_b), ta / tb
    lo_p = 0.0 if x == 0 else float(beta.ppf(a / 2, x, n - x + 1))
    hi_p = 1.0 if x == n else float(beta.ppf(1 - a / 2, x + 1, n - x))
    to_r = lambda p: p / (1 - p) / t if p < 1 else math.inf  # noqa: E731
    return {
        "estimate": None if events_b == 0 else (events_a / ta) / (events_b / tb),
        "low": to_r(lo_p) if n else 0.0,
        "high": to_r(hi_p) if n else math.inf,
        "events": [int(events_a), int(events_b)],
        "exposure": [ta, tb],
        "level": 1 - a,
        "method": "exact conditional (binomial, Clopper-Pearson)",
    }


def summary(values: Sequence[float]) -> dict:
    """``n, min, p05, p25, median, p75, p95, max, mean`` of the finite values (``None`` if empty)."""
    v = np.asarray([float(x) for x in values if x is not None and math.isfinite(float(x))], dtype=float)
    if len(v) == 0:
        return {
            "n": 0,
            "min": None,
            "p05": None,
            "p25": None,
            "median": None,
            "p75": None,
            "p95": None,
            "max": None,
            "mean": None,
        }
    q = np.quantile(v, [0.05, 0.25, 0.5, 0.75, 0.95])
    return {
        "n": int(len(v)),
        "min": float(v.min()),
        "p05": float(q[0]),
        "p25": float(q[1]),
        "median": float(q[2]),
        "p75": float(q[3]),
        "p95": float(q[4]),
        "max": float(v.max()),
        "mean": float(v.mean()),
    }


# ---------------------------------------------------------------------------- suites
def _lap_field(laps: list, name: str):
    """Per-lap values of ``name``, or ``None`` if any lap lacks it (an older results.json)."""
    if any(name not in l for l in laps):
        return None
    return [l[name] for l in laps]


def _planner_aggregate(rows: list[dict], seed: int) -> dict:
    laps = [l for r in rows for l in r["laps"]]
    n = len(laps)
    if n == 0:
        return {"courses": len(rows), "laps_flown": 0}
    coll = [int(l["collisions"]) for l in laps]
    events = [e for l in laps for e in l.get("events", [])]
    depths = None if any("depth" not in e for e in events) else [float(e["depth"]) for e in events]
    stalls = _lap_field(laps, "stalls")
    clean = _lap_field(laps, "clean")
    done = [l for l in laps if l["completed"]]
    per_course_events = [sum(int(l["collisions"]) for l in r["laps"]) for r in rows]
    per_course_laps = [len(r["laps"]) for r in rows]
    coverage = [r["coverage_in_flight"] for r in rows if r.get("coverage_in_flight") is not None]
    symmetric = [r["coverage_window_symmetric"] for r in rows if r.get("coverage_window_symmetric") is not None]
    return {
        "courses": len(rows),
        "laps_flown": n,
        "laps_completed": len(done),
        "collisions": sum(coll),
        "collisions_per_lap": poisson_rate(sum(coll), n),
        "collisions_per_lap_bootstrap": bootstrap_rate(per_course_events, per_course_laps, seed=seed),
        "laps_with_collision": proportion(sum(c > 0 for c in coll), n),
        "penetration_depth_m": None
        if depths is None
        else {"max": max(depths, default=None), "summary": summary(depths), "values": depths},
        "stalls": None if stalls is None else int(sum(stalls)),
        "stalls_per_lap": None if stalls is None else poisson_rate(int(sum(stalls)), n),
        "clean_laps": None if clean is None else int(sum(bool(c) for c in clean)),
        "lap_time_s": {
            "completed": summary([l["lap_time_s"] for l in done]),
            "clean": None if clean is None else summary([l["lap_time_s"] for l in laps if l["clean"]]),
        },
        "coverage_in_flight_mean": float(np.mean(coverage)) if coverage else None,
        "coverage_window_symmetric_mean": float(np.mean(symmetric)) if symmetric else None,
    }


def _ratio(courses: list[dict], name: str, seed: int) -> dict | None:
    rows = [c["results"]["planners"] for c in courses]
    rows = [r for r in rows if name in r and BASELINE in r]
    if not rows:
        return None
    clean = all("clean_mean_lap_time_s" in r[name] and "clean_mean_lap_time_s" in r[BASELINE] for r in rows)
    field = "clean_mean_lap_time_s" if clean else "mean_lap_time_s"
    num = [r[name][field] for r in rows]
    den = [r[BASELINE][field] for r in rows]
    out = bootstrap_ratio(num, den, seed=seed)
    out["basis"] = "mean lap time on clean laps, per course" if clean else "mean lap time on completed laps, per course"
    out["per_course"] = [None if a is None or b is None or not b else a / b for a, b in zip(num, den)]
    return out


def aggregate(courses: list[dict], planners: Sequence[str], seed: int = 0) -> dict:
    """The suite's aggregate from its courses (each ``{"family", "seed", "results"}``, results
    as in ``results.json``): per planner and per family, laps, collisions, collisions per lap
    (exact Poisson and bootstrap over courses), the fraction of laps with a collision, every
    collision's penetration depth, stalls per lap, lap times on completed and clean laps, and
    the paired lap-time ratio ``planner / no-risk`` per course with a bootstrap interval.
    Per-lap fields an older ``results.json`` lacks (``stalls``, ``clean``, event ``depth``)
    give ``None``."""

    def block(cs):
        per = {}
        for n in planners:
            rows = [c["results"]["planners"][n] for c in cs if n in c["results"].get("planners", {})]
            per[n] = _planner_aggregate(rows, seed)
            if n != BASELINE and BASELINE in planners:
                per[n][f"lap_time_ratio_vs_{BASELINE}"] = _ratio(cs, n, seed)
        return {"courses": len(cs), "planners": per}

    fams = list(dict.fromkeys(c["family"] for c in courses))
    return {**block(courses), "families": {f: block([c for c in courses if c["family"] == f]) for f in fams}}
