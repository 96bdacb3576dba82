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
* :func:`latency_stats` -- median, p95 (nearest rank), max and p95 / median of planner latencies.
* :func:`lap_outcomes` -- what a user meets over a set of laps: lap time over all completed laps,
  the share of laps with a stall, stalls by reason, pooled latency percentiles.
* :func:`paired_lap_time_ratios` -- per-course paired ratios of mean lap time over all completed
  laps against every other planner, bootstrapped over courses.
* :func:`aggregate` -- a suite's statistics from its courses' ``results.json`` (per planner and
  per family), built from the functions above.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence

import numpy as np
from scipy import stats as _st

from torch_mppi import validate

from . import reasons

__all__ = [
    "poisson_rate",
    "proportion",
    "bootstrap_ratio",
    "bootstrap_rate",
    "rate_ratio",
    "summary",
    "latency_stats",
    "lap_outcomes",
    "paired_lap_time_ratios",
    "with_paired_ratios",
    "refreshed_summary",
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
    boots = stat(values[idx], axis=1)  # one row per resample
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


def latency_stats(ms: Sequence[float]) -> dict:
    """Planner latencies [ms]: ``median``, ``p95`` (nearest rank: the smallest value with at
    least 95 % of the values at or below it), ``max`` and ``p95_over_median`` (the tail a
    refused plan's recovery adds; ``None`` for a zero median); all ``None`` for no values."""
    if not len(ms):
        return {"median": None, "p95": None, "max": None, "p95_over_median": None}
    s = sorted(float(x) for x in ms)
    med = statistics.median(s)
    p95 = s[min(len(s) - 1, int(math.ceil(0.95 * len(s))) - 1)]
    return {"median": med, "p95": p95, "max": s[-1], "p95_over_median": _tail(med, p95)}


def _tail(median, p95) -> float | None:
    """``p95 / median`` (``None`` without both or for a zero median)."""
    return p95 / median if median and p95 is not None else None


# ---------------------------------------------------------------------------- runs and suites
def _lap_field(laps: list, name: str):
    """Per-lap values of ``name``, or ``None`` if any lap lacks it (an older results.json)."""
    if any(name not in l for l in laps):
        return None
    return [l[name] for l in laps]


def lap_outcomes(laps: Sequence[dict]) -> dict:
    """What a user meets, from laps as ``results.json`` stores them (one run or a suite's pool):

    * ``lap_time_all_laps_s``: :func:`summary` (``n, min, ..., median, ..., mean``) of the lap
      times of **all completed laps**, clean or not (a failed lap has no lap time);
    * ``laps_with_stall``: the share of the laps flown with at least one stall, with its
      Clopper-Pearson interval (:func:`proportion`);
    * ``stalls_by_reason``: the laps' ``stalls_by_reason`` added up
      (:mod:`sim.loop.reasons`: only the reasons that occurred; ``"late"`` counts late
      plans, which are stalls only if also refused);
    * ``planner_latency_ms``: :func:`latency_stats` of every plan of every lap (their
      ``plan_latency_ms``), plus ``plans``, their number.

    A field the laps lack (an older ``results.json``: ``stalls``, ``stalls_by_reason``,
    ``plan_latency_ms``) gives ``None``; so do no laps."""
    laps = list(laps)
    stalls = _lap_field(laps, "stalls")
    by = _lap_field(laps, "stalls_by_reason")
    lat = _lap_field(laps, "plan_latency_ms")
    ms = None if lat is None else [x for l in lat for x in l]
    return {
        "lap_time_all_laps_s": summary([l["lap_time_s"] for l in laps if l["completed"]]),
        "laps_with_stall": None
        if stalls is None or not laps
        else proportion(sum(int(x) > 0 for x in stalls), len(laps)),
        "stalls_by_reason": None if by is None else reasons.add(by),
        "planner_latency_ms": None if ms is None else {**latency_stats(ms), "plans": len(ms)},
    }


def _mean_completed(laps: Sequence[dict]) -> float | None:
    t = [float(l["lap_time_s"]) for l in laps if l["completed"]]
    return float(np.mean(t)) if t else None


#: what :func:`paired_lap_time_ratios` compares, per course
ALL_LAPS_BASIS = (
    "median over courses of the per-course ratio of mean lap times over all completed laps "
    "(clean or not; paired: the same course and noise seed)"
)


def paired_lap_time_ratios(courses: Sequence[tuple], planners: Sequence[str], seed: int = 0) -> dict:
    """Per planner ``a`` and every other planner ``b``: the ratio ``a / b`` of mean lap times
    over all completed laps, per course, summarised by the median over courses with a
    percentile bootstrap interval over courses (:func:`bootstrap_ratio`).

    ``courses`` is a sequence of ``(course id, {planner: laps})`` (laps as in ``results.json``).
    Returns ``{a: {b: ratio}}`` with ``ratio`` as :func:`bootstrap_ratio` gives it
    (``estimate, low, high, units, dropped, statistic, level, method``) plus ``basis``,
    ``course_ids`` and ``per_course`` (the ratio per course flown by both, in that order;
    ``None`` where either planner completed no lap: dropped), ``courses_slower`` /
    ``courses_faster`` (per-course ratio above / below 1), and ``ratio_of_pooled_means`` (the
    mean of all completed laps of ``a`` over those of ``b``, on the courses both flew: a
    secondary figure, laps of long courses weigh more). One course gives the ratio without an
    interval."""
    out: dict = {}
    for a in planners:
        out[a] = {}
        for b in planners:
            if b == a:
                continue
            both = [(cid, p) for cid, p in courses if a in p and b in p]
            num = [_mean_completed(p[a]) for _, p in both]
            den = [_mean_completed(p[b]) for _, p in both]
            per = [None if x is None or not y else x / y for x, y in zip(num, den)]
            r = bootstrap_ratio(num, den, seed=seed)
            pooled = [_mean_completed([l for _, p in both for l in p[k]]) for k in (a, b)]
            out[a][b] = {
                **r,
                "basis": ALL_LAPS_BASIS,
                "ratio_of_pooled_means": None if None in pooled or not pooled[1] else pooled[0] / pooled[1],
                "course_ids": [cid for cid, _ in both],
                "per_course": per,
                "courses_slower": sum(x is not None and x > 1 for x in per),
                "courses_faster": sum(x is not None and x < 1 for x in per),
            }
    return out


def with_paired_ratios(planners: dict, course: str) -> dict:
    """``planners`` (one run's ``{name: summary}``, as in ``results.json``) with each summary's
    ``lap_time_ratio_all_laps`` set against every other planner of the run
    (:func:`paired_lap_time_ratios` over the one course ``course``: ratios without an
    interval). The summaries are copied, not modified."""
    ratios = paired_lap_time_ratios([(course, {n: s["laps"] for n, s in planners.items()})], list(planners))
    return {n: {**s, "lap_time_ratio_all_laps": ratios[n]} for n, s in planners.items()}


def refreshed_summary(s: dict) -> dict:
    """One planner's run summary (as in ``results.json``, possibly of an older version) with the
    user-outcome fields of :meth:`~sim.loop.closed_loop.ClosedLoopResult.summary`
    recomputed from its laps (``lap_time_all_laps_s``, ``laps_with_stall``,
    ``stalls_by_reason``: ``None`` where the laps lack what they need) and ``p95_over_median``
    added to its ``planner_latency_ms`` when missing; a copy, the input is not modified."""
    o = lap_outcomes(s.get("laps", []))
    lat = dict(s.get("planner_latency_ms") or {})
    if "p95_over_median" not in lat and lat:
        lat["p95_over_median"] = _tail(lat.get("median"), lat.get("p95"))
    keys = ("lap_time_all_laps_s", "laps_with_stall", "stalls_by_reason")
    return {**s, **{k: o[k] for k in keys}, **({"planner_latency_ms": lat} if lat else {})}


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
        **lap_outcomes(laps),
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
    """The secondary, clean-lap ratio ``name / no-risk`` (conditioned on clean laps)."""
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
    out["conditions_on"] = (
        f"clean laps only (completed, no stall, no collision) of both planners: every stalled or colliding "
        f"lap is left out, and {out['dropped']} of {len(rows)} courses without a clean lap of either are dropped; "
        f"see lap_time_ratio_all_laps for all laps"
        if clean
        else f"completed laps (an older results.json without clean laps); "
        f"{out['dropped']} of {len(rows)} courses dropped"
    )
    out["per_course"] = [None if a is None or b is None or not b else a / b for a, b in zip(num, den)]
    return out


def _course_id(c: dict) -> str:
    return str(c.get("dir") or f"{c.get('family')}-{c.get('seed')}")


def aggregate(courses: list[dict], planners: Sequence[str], seed: int = 0) -> dict:
    """The suite's aggregate from its courses (each ``{"family", "seed", "results"}``, results
    as in ``results.json``): per planner and per family, laps, the user outcomes of
    :func:`lap_outcomes` (lap time over all completed laps, laps with a stall, stalls by reason,
    pooled latency percentiles), collisions, collisions per lap (exact Poisson and bootstrap over
    courses), the fraction of laps with a collision, every collision's penetration depth, stalls
    per lap, lap times on completed and clean laps, the paired all-laps lap-time ratio against
    every other planner (``lap_time_ratio_all_laps``: :func:`paired_lap_time_ratios`), and the
    secondary clean-lap ratio ``planner / no-risk`` (``lap_time_ratio_vs_no-risk``, which says
    what it conditions on). Per-lap fields an older ``results.json`` lacks (``stalls``,
    ``clean``, ``stalls_by_reason``, ``plan_latency_ms``, event ``depth``) give ``None``."""

    def block(cs):
        per = {}
        ratios = paired_lap_time_ratios(
            [(_course_id(c), {n: p["laps"] for n, p in c["results"].get("planners", {}).items()}) for c in cs],
            planners,
            seed,
        )
        for n in planners:
            rows = [c["results"]["planners"][n] for c in cs if n in c["results"].get("planners", {})]
            per[n] = _planner_aggregate(rows, seed)
            per[n]["lap_time_ratio_all_laps"] = ratios[n]
            if n != BASELINE and BASELINE in planners:
                per[n][f"lap_time_ratio_vs_{BASELINE}"] = _ratio(cs, n, seed)
        return {"courses": len(cs), "planners": per}

    fams = list(dict.fromkeys(c["family"] for c in courses))
    return {**block(courses), "families": {f: block([c for c in courses if c["family"] == f]) for f in fams}}
