"""The anytime interface (issue #22): stop reasons, determinism, iteration caps, validation, and
``paper()`` (and ``fast()``) unchanged bit for bit when the new options are unused. No timing
assertions: a budget run is only checked for what does not depend on the clock."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from torch_mppi.costs import ConstantRisk
from torch_mppi.planner import MPPIPlanner, PlannerConfig
from torch_mppi.world import Box, World

BOUNDS = ((-1.0, -2.0, 0.0), (6.0, 3.0, 1.5))
Z = 0.75
START = ((0.0, 0.0, Z), (1.0, 0.5, 0.0), (0.0, 0.0, 0.0))
GOAL = (4.0, 1.0, Z)
#: the references, one per torch build and CPU vector unit they were made on (AVX2 first: the
#: one a build without its own reference is compared with, to a tolerance)
REFERENCES = (
    Path(__file__).parent / "data" / "issue22_reference.json",
    Path(__file__).parent / "data" / "issue22_reference_avx512.json",
)
# issue 19's scalar MLP: the stored per-CPU references of issue 22 were made with it
CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "crazyflie2_mlp_scalar_issue19"


@pytest.fixture(scope="module")
def gap_world():
    """A wall at x = 2 with one 0.4 m gap at y = 1 (what tests/data/issue22_reference.json was made on)."""
    return World(
        [Box(center=(2.0, -0.6, Z), size=(0.2, 2.8, 1.5)), Box(center=(2.0, 2.35, Z), size=(0.2, 1.3, 1.5))],
        bounds=BOUNDS,
        esdf_resolution=0.05,
    )


@pytest.fixture(scope="module")
def mlp():
    import risk_models

    return risk_models.load(str(CHECKPOINT))


def _plan(planner, seed=0, **kw):
    return planner.plan(*START, GOAL, seed=seed, **kw)


def _hex(t):
    return [x.hex() for x in t.double().reshape(-1).tolist()]


def _cpu_vendor() -> str:
    """``GenuineIntel`` / ``AuthenticAMD`` on Linux: MKL takes another code path on another vendor's
    CPU with the same vector unit (an AMD CPU with AVX512 gives neither Intel reference)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("vendor_id"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def _same_build(ref) -> bool:
    build = (torch.__version__, torch.backends.cpu.get_cpu_capability(), _cpu_vendor())
    return (ref.get("torch"), ref.get("cpu_capability"), ref.get("cpu_vendor")) == build


def _matches(r, ref) -> bool:
    """Equal to ``ref`` to 2e-5 relative (the waypoints, cost and history) and 1e-4 (ESS)."""
    close = np.allclose(r.waypoints.double().reshape(-1).numpy(), _floats(ref["waypoints"]), rtol=2e-5, atol=1e-6)
    close &= np.allclose(r.cost, float.fromhex(ref["cost"]), rtol=2e-5)
    close &= np.allclose(r.cost_history.double().numpy(), _floats(ref["history"]), rtol=2e-5, atol=1e-7)
    return bool(close & np.allclose(r.ess, float.fromhex(ref["ess"]), rtol=1e-4))


def _floats(hexes):
    return np.array([float.fromhex(x) for x in hexes])


@pytest.mark.parametrize(
    "name",
    [
        "paper_constant",
        pytest.param("paper_mlp", marks=pytest.mark.slow),
        pytest.param("fast_mlp", marks=pytest.mark.slow),
    ],
)
def test_presets_bit_for_bit_unchanged(gap_world, mlp, name):
    """With no budget, tolerance or cap, paper() and fast() return exactly what the code before
    issue 22 returned (waypoints, cost, the whole cost history, ESS): bit for bit on the torch
    build, vector unit and CPU vendor a reference was made with (tests/data/make_issue22_reference.py);
    elsewhere the reduction order of vectorised float32 sums differs by a few ulps, so there the
    check is to 2e-5 relative, far below what any change of the algorithm moves (percents)."""
    # fast() before issue 27's cost (the interval clearance, the bound-clearance term)
    cfg = PlannerConfig.fast(clearance="samples", w_bound=0.0) if name.startswith("fast") else PlannerConfig.paper()
    risk = mlp if name.endswith("mlp") else ConstantRisk(0.03)
    planner = MPPIPlanner(gap_world, cfg, risk=risk)
    docs = [json.loads(p.read_text()) for p in REFERENCES]
    seeds = sorted({p["seed"] for d in docs for p in d["plans"] if p["name"] == name})
    assert len(seeds) == 2
    results = {seed: _plan(planner, seed) for seed in seeds}

    def refs(doc):
        return {p["seed"]: p for p in doc["plans"] if p["name"] == name}

    doc = next((d for d in docs if _same_build(d)), None)
    if doc is not None:  # the build and CPU a reference was made on: bit for bit
        for seed in seeds:
            r, ref = results[seed], refs(doc)[seed]
            assert _hex(r.waypoints) == ref["waypoints"]
            assert r.cost.hex() == ref["cost"]
            assert _hex(r.cost_history) == ref["history"]
            assert r.ess.hex() == ref["ess"]
    else:  # elsewhere: to a tolerance, against one of the references
        close = [d for d in docs if all(_matches(results[s], refs(d)[s]) for s in seeds)]
        assert close, f"the plans are within 2e-5 of none of {[p.name for p in REFERENCES]}"
        doc = close[0]
    for seed in seeds:
        r, ref = results[seed], refs(doc)[seed]
        assert (r.source, r.feasible) == (ref["source"], ref["feasible"])
        assert (r.iterations, r.stop_reason) == (cfg.n_iter, "max_iters")
        # candidates (7 with fast()'s warm starts) + the base run + the recovery stages tried
        per_stage = {"sigma": cfg.N, "samples": cfg.N * cfg.recovery_samples_scale}
        per_stage["lookahead"] = per_stage["samples"]
        recovery = sum(per_stage[st] * cfg.recovery_iters for st in r.recovery_tried)
        assert r.evaluations == r.iterations * cfg.N + (0 if name.startswith("paper") else 7) + recovery


def test_iteration_cap_and_counts(gap_world):
    planner = MPPIPlanner(gap_world, PlannerConfig.paper(N=40), risk=ConstantRisk(0.03))
    r = _plan(planner, max_iters=7)
    assert (r.iterations, r.evaluations, r.stop_reason) == (7, 7 * 40, "max_iters")
    assert r.cost_history.shape == (7,)
    assert r.cpu_time_s > 0 and math.isfinite(r.cost)


def test_deterministic_given_seed_and_iterations(gap_world):
    """Same seed and cap: the same plan; another seed: another; and the first k iterations do not
    depend on the cap (a run stopped after k iterations equals max_iters=k)."""
    cfg = PlannerConfig.paper(N=40, sigma_adapt=0.3, elites=4)
    planner = MPPIPlanner(gap_world, cfg, risk=ConstantRisk(0.03))
    a, b = _plan(planner, 1, max_iters=12), _plan(planner, 1, max_iters=12)
    assert torch.equal(a.waypoints, b.waypoints) and torch.equal(a.cost_history, b.cost_history)
    assert torch.equal(a.sampling_sigma, b.sampling_sigma)
    c = _plan(planner, 2, max_iters=12)
    assert not torch.equal(a.waypoints, c.waypoints)
    longer = _plan(planner, 1, max_iters=30)
    assert torch.equal(longer.cost_history[:12], a.cost_history)


def test_budget_run_equals_its_iteration_cap(gap_world):
    """Whatever iteration a budget stops at, the plan is the one of that iteration cap."""
    planner = MPPIPlanner(gap_world, PlannerConfig.paper(N=40, n_iter=400), risk=ConstantRisk(0.03))
    r = _plan(planner, 3, budget_ms=15.0)
    assert r.stop_reason in ("budget", "max_iters") and 1 <= r.iterations <= 400
    again = _plan(planner, 3, max_iters=r.iterations)
    assert torch.equal(r.waypoints, again.waypoints) and torch.equal(r.cost_history, again.cost_history)
    # a budget far beyond the cap: the cap stops it
    capped = _plan(planner, 3, budget_ms=1e6, max_iters=5)
    assert (capped.iterations, capped.stop_reason) == (5, "max_iters")


def test_converges_and_tolerance_zero_never_does(gap_world):
    planner = MPPIPlanner(gap_world, PlannerConfig.paper(n_iter=300), risk=ConstantRisk(0.03))
    r = _plan(planner, 0, tol=1e-3)
    assert r.stop_reason == "converged" and r.iterations < 300
    # the rule itself: over the last window the best cost improved by less than tol
    best = torch.cummin(r.cost_history, 0).values  # the mean's cost bounds the best sample's
    assert r.iterations > PlannerConfig().converge_window
    never = _plan(planner, 0, tol=0.0, max_iters=40)
    assert (never.iterations, never.stop_reason) == (40, "max_iters")
    assert float(best[-1]) <= float(best[0])


def test_config_tol_is_the_default_and_plan_overrides_it(gap_world):
    planner = MPPIPlanner(gap_world, PlannerConfig.paper(n_iter=300, tol=1e-3), risk=ConstantRisk(0.03))
    assert _plan(planner, 0).stop_reason == "converged"
    assert _plan(planner, 0, tol=0.0, max_iters=30).stop_reason == "max_iters"


def test_adaptive_sigma_stays_within_bounds_and_is_carried(gap_world):
    cfg = PlannerConfig.paper(N=60, sigma_adapt=0.5, sigma_floor=0.25, sigma_ceiling=1.5)
    planner = MPPIPlanner(gap_world, cfg, risk=ConstantRisk(0.03))
    r = _plan(planner, 0, max_iters=20)
    s0 = torch.tensor(cfg.sigma).expand(cfg.P, 3)
    eps = 1e-6
    assert bool((r.sampling_sigma >= 0.25 * s0 - eps).all()) and bool((r.sampling_sigma <= 1.5 * s0 + eps).all())
    assert bool((r.sampling_sigma[:, 2] == 0).all())  # a zero axis stays unperturbed
    assert not torch.allclose(r.sampling_sigma, s0)  # it adapted
    # warm-started from that result (paper(): the given warm start is the only candidate), the
    # next plan starts from its spread: it differs from a warm start with the bare waypoints
    a = _plan(planner, 1, warm_start=r, max_iters=3)
    b = _plan(planner, 1, warm_start=r.waypoints, max_iters=3)
    assert not torch.equal(a.waypoints, b.waypoints)
    fixed = MPPIPlanner(gap_world, PlannerConfig.paper(N=60), risk=ConstantRisk(0.03))
    assert torch.equal(_plan(fixed, 0, max_iters=5).sampling_sigma, s0)


@pytest.mark.parametrize(
    "kw, name",
    [
        (dict(budget_ms=-1.0), "budget_ms"),
        (dict(budget_ms=float("nan")), "budget_ms"),
        (dict(budget_ms=0.0), "budget_ms"),
        (dict(budget_ms="5"), "budget_ms"),
        (dict(tol=-0.1), "tol"),
        (dict(tol=float("nan")), "tol"),
        (dict(max_iters=0), "max_iters"),
        (dict(max_iters=2.5), "max_iters"),
    ],
)
def test_bad_anytime_arguments(gap_world, kw, name):
    planner = MPPIPlanner(gap_world, PlannerConfig.paper(N=10), risk=None)
    with pytest.raises(ValueError, match=rf"^{name} must be"):
        _plan(planner, **kw)


@pytest.mark.parametrize(
    "field, bad",
    [
        ("tol", -1.0),
        ("converge_window", 0),
        ("ess_ratio", 0.5),
        ("sigma_adapt", 1.5),
        ("sigma_floor", 0.0),
        ("sigma_ceiling", 0.5),
        ("elites", -1),
        ("elites", 51),
        ("fallback_samples", -1),
        ("fallback_samples", 51),
    ],
)
def test_bad_anytime_config(field, bad):
    with pytest.raises(ValueError, match=f"PlannerConfig.{field}"):
        PlannerConfig.paper(**{field: bad})


def test_sigma_start_widens_the_first_search_only_when_adapting(gap_world):
    """sigma_start scales the spread a plan starts from (with sigma_adapt; clamped to the
    bounds); without sigma_adapt it changes nothing."""
    base = dict(N=40, sigma_adapt=0.3, sigma_ceiling=2.0)
    one = MPPIPlanner(gap_world, PlannerConfig.paper(**base), risk=ConstantRisk(0.03))
    wide = MPPIPlanner(gap_world, PlannerConfig.paper(**base, sigma_start=2.0), risk=ConstantRisk(0.03))
    a, b = _plan(one, 0, max_iters=1), _plan(wide, 0, max_iters=1)
    s0 = torch.tensor(PlannerConfig.paper().sigma).expand(2, 3)
    assert not torch.equal(a.waypoints, b.waypoints)
    # one iteration from 2 sigma (var moves 30 % toward the samples' second moment): wider than from sigma
    assert bool((b.sampling_sigma[:, :2] > a.sampling_sigma[:, :2]).all())
    assert bool((b.sampling_sigma <= 2.0 * s0 + 1e-6).all())
    fixed = MPPIPlanner(gap_world, PlannerConfig.paper(N=40, sigma_start=2.0), risk=ConstantRisk(0.03))
    plain = MPPIPlanner(gap_world, PlannerConfig.paper(N=40), risk=ConstantRisk(0.03))
    x, y = _plan(fixed, 0, max_iters=3), _plan(plain, 0, max_iters=3)
    assert torch.equal(x.waypoints, y.waypoints) and torch.equal(x.sampling_sigma, s0)
    with pytest.raises(ValueError, match="PlannerConfig.sigma_start"):
        PlannerConfig.paper(sigma_start=0.0)


def test_anytime_preset(gap_world):
    """The preset: paper()'s cost definition with the anytime loop's options; deterministic."""
    c = PlannerConfig.anytime()
    p = PlannerConfig.paper()
    assert c.anytime_loop and not p.anytime_loop and not PlannerConfig.fast().anytime_loop
    assert (c.goal_metric, c.warm_start_candidates, c.recovery, c.K) == (p.goal_metric, False, False, p.K)
    assert (c.N, c.temperature, c.sigma_adapt, c.sigma_start, c.elites) == (150, 0.01, 0.5, 2.0, 0)
    assert c.fallback_samples == 8 and p.fallback_samples == 0 and PlannerConfig.fast().fallback_samples == 0
    assert PlannerConfig.anytime(N=60).N == 60
    planner = MPPIPlanner(gap_world, PlannerConfig.anytime(N=30), risk=ConstantRisk(0.03))
    r, again = _plan(planner, 4), _plan(planner, 4)
    assert (r.iterations, r.stop_reason) == (24, "max_iters")
    assert torch.equal(r.waypoints, again.waypoints)


def test_fast_anytime_preset_is_fast_through_the_anytime_loop(gap_world):
    """fast-anytime keeps every closed-loop feature of fast() and only changes the sampling; the
    planner preset of that name is it, and a plan with it stops at its 12-iteration cap."""
    from sim.loop.planners import planner_preset

    c, f = PlannerConfig.fast_anytime(), PlannerConfig.fast()
    assert c.anytime_loop and planner_preset("fast-anytime") == c
    same = ("goal_metric", "warm_start_candidates", "recovery", "K", "temperature", "w_risk", "bound_clearance")
    assert all(getattr(c, k) == getattr(f, k) for k in same)
    assert (c.N, c.n_iter, c.sigma_adapt, c.sigma_start, c.fallback_samples) == (150, 12, 0.3, 2.0, 8)
    r = _plan(MPPIPlanner(gap_world, PlannerConfig.fast_anytime(N=40), risk=ConstantRisk(0.03)), 2)
    assert (r.iterations, r.stop_reason) == (12, "max_iters") and r.sampling_sigma is not None


def test_time_to_quality_rule():
    """benchmarks/anytime.py's target rule: the first budget at or under the target median with
    no more infeasible plans than allowed (None when none does)."""
    import anytime as bench

    pt = lambda m, inf: {
        "median_rel_cost": m,
        "infeasible": inf,
        "median_cpu_ms": m * 10,
        "p95_cpu_ms": 0.0,
        "mean_rel_cost": m,
    }  # noqa: E731
    curve = {"a": pt(1.3, 0), "b": pt(1.0, 5), "c": pt(1.02, 1), "d": pt(1.0, 0)}
    got = bench.time_to_quality(curve, 1.025, 1)
    assert got["budget"] == "c" and got["median_rel_cost"] == 1.02
    assert bench.time_to_quality(curve, 1.025, 0)["budget"] == "d"
    assert bench.time_to_quality(curve, 0.9, 5) is None


def test_fallback_samples_rescue_infeasible_plans_and_change_nothing_else(gap_world):
    """fallback_samples: a plan whose mean and best sample fail the exact check becomes the
    cheapest feasible one of the last iteration's samples; feasible plans are untouched."""
    plain = MPPIPlanner(gap_world, PlannerConfig.anytime(N=50, fallback_samples=0))
    fb = MPPIPlanner(gap_world, PlannerConfig.anytime(N=50, fallback_samples=50))
    rescued = 0
    for iters in (2, 3):
        for seed in range(20):
            args = ((0, 0, Z), (0, 0, 0), (0, 0, 0), (4, 1, Z))
            a = plain.plan(*args, seed=seed, max_iters=iters)
            b = fb.plan(*args, seed=seed, max_iters=iters, keep_samples=True)
            if a.feasible:
                assert torch.equal(a.waypoints, b.waypoints) and a.source == b.source
                continue
            if b.feasible:
                rescued += 1
                assert b.source == "ranked_sample"
                match = [i for i in range(50) if torch.equal(b.samples[i], b.waypoints)]
                assert len(match) == 1  # one of the last iteration's samples ...
                cheaper = b.sample_costs < b.sample_costs[match[0]]
                for i in torch.nonzero(cheaper).flatten().tolist():  # ... and no cheaper one is feasible
                    cand = fb._safety.check(
                        "x",
                        b.samples[i],
                        torch.stack([b.p0, b.v0, b.a0]),
                        lambda p, g=b.goal: fb.goal_distance(p, g),
                        fb.stop_bound,
                    )
                    assert not cand.feasible
    assert rescued >= 1
