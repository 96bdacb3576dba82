"""Quality vs CPU time of the planners (issue #22; JSON + plot, never a timed test).

On ``benchmarks/planner_quality.py``'s 12 in-motion scenes x ``--seeds`` seeds (paired: every
method plans the same (scene, seed) problems), with the shipped MLP risk and one torch thread,
every returned plan is scored with ONE reference cost -- ``PlannerConfig.paper()``'s
``total_cost`` on its K = 51 batch, as in planner_quality -- and divided by the reference cost
of a *long reference run* on the same problem (``REFERENCE``: fast()'s sampling at 10x its
iterations, 40 000 evaluations, on the paper's cost definition). For each method and budget the
JSON has the median (and mean, p95) of that relative cost, the infeasible count and the median /
p95 thread CPU time of ``plan()``; the plot draws median relative cost against median CPU time.

Methods (``--part profile``):

* ``paper()``: ``PlannerConfig.paper(n_iter=b)``, the paper's own loop (b = 200 is the preset);
* ``fast()``: ``PlannerConfig.fast(n_iter=b)`` as shipped (geodesic goal metric, warm-start
  candidates, recovery: it optimises another cost definition than the reference's, so its curve
  is offset; b = 16 is the preset); ``fast() budget, paper cost`` is its sampling budget on the
  paper's cost definition (planner_quality's ``N250x16_l0.01``);
* ``anytime``: ``PlannerConfig.anytime()`` (paper cost definition; the anytime loop) at
  iteration caps ``max_iters`` (deterministic), at CPU budgets ``budget_ms`` and with the
  convergence stop ``tol``;
* ``pytorch_mppi``: the ``bench`` extra's control-space MPPI as in ``benchmarks/peer_mppi.py``,
  only if it is installed (otherwise the JSON says so and the curve is left out).

``--part ablation`` measures the sample-efficiency options of issue #22 one at a time on the same
problems (each at iteration caps): fixed vs adaptive spread, elites (importance-sampling reuse),
fewer cost sample times K (the exact python-fcl check of the returned plan is unchanged), the
previous plan's final spread as the warm start of the next plan (a replan 0.1 s along the first
plan). ``--part rejection`` measures the share of samples in collision per iteration and the
share of an evaluation's time after the ESDF lookup: the most early rejection could save.
``--part candidate`` compares ``fast_anytime()`` (the closed-loop candidate) with ``fast()``.
``--part paired`` times paper() and the anytime points problem by problem, back to back, for
the CPU ratio (a slow spell of the shared machine hits them alike). ``--part sweep`` (a tuning
run, not in ``all``; give it its own seeds with ``--seed-offset``) compares sampling settings by
time to the target. ``--part family`` grid-searches every waypoint pair of ``gap_after_turn``:
the best cost the paper's two-segment family can reach there. ``--part overhead`` splits a
plan's CPU time into its parts and counts the torch ops of one cost evaluation.

The target of issue #22: the least CPU time whose median relative cost is <= 1.01 x paper()'s
(at its 200 iterations), with no more infeasible plans than paper().

Usage (one thread; the CPU is shared)::

    nice -n 10 python benchmarks/anytime.py [--seeds 3] [--seed-offset 0]
        [--part profile|ablation|rejection|paired|candidate|sweep|family|overhead|all] [--out-dir docs/results/issue22]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from functools import partial
from pathlib import Path

import planner_quality as pq
import torch
from _machine import machine_info

from risk_models.files import atomic_write, write_json_atomic
from torch_mppi import tune_allocator
from torch_mppi.planner import MPPIPlanner, PlannerConfig

ROOT = Path(__file__).resolve().parents[1]

REFERENCE = dict(N=250, n_iter=160, temperature=0.01)  # the long run: paper(**REFERENCE), paper loop
QUALITY = 1.01  # the target: median relative cost <= QUALITY x paper()'s
CAPS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32)


def _pct(xs, q: float) -> float:
    xs = sorted(xs)
    if not xs:
        return float("nan")
    i = min(len(xs) - 1, max(0, int(round(q * (len(xs) - 1)))))
    return xs[i]


class Problems:
    """The (scene, seed) problems, one planner per (scene, config key), and the reference cost."""

    def __init__(self, seeds: int, risk, seed_offset: int = 0):
        self.scenes = pq.scenes()
        self.seeds, self.risk = range(seed_offset, seed_offset + seeds), risk
        self.ref = pq.Reference(PlannerConfig.paper, risk)
        self._long: dict = {}

    def planner(self, scene, config: PlannerConfig, **warm_kw) -> MPPIPlanner:
        p = MPPIPlanner(scene.world, config, risk=self.risk)
        p.plan(scene.p0, scene.v0, scene.a0, scene.goal, seed=10**6, **warm_kw)
        return p  # one untimed plan: first-call overheads are planner.py's (d), not this profile's

    def long_cost(self, scene, seed: int) -> float:
        """The reference cost of the long reference run's plan of this problem."""
        key = (scene.name, seed)
        if key not in self._long:
            p = MPPIPlanner(scene.world, PlannerConfig.paper(**REFERENCE), risk=self.risk)
            r = p.plan(scene.p0, scene.v0, scene.a0, scene.goal, seed=seed)
            self._long[key] = self.ref.cost(scene, r.waypoints)
        return self._long[key]


def timed_plan(planner: MPPIPlanner, scene, seed: int, **kw):
    c0 = time.thread_time()
    r = planner.plan(scene.p0, scene.v0, scene.a0, scene.goal, seed=seed, **kw)
    return r, (time.thread_time() - c0) * 1e3


def row(probs: Problems, scene, seed: int, r, cpu_ms: float, start=None) -> dict:
    cost = probs.ref.cost(scene, r.waypoints) if start is None else _ref_cost_from(probs, scene, start, r.waypoints)
    return {
        "scene": scene.name,
        "seed": seed,
        "cpu_ms": cpu_ms,
        "iterations": r.iterations,
        "evaluations": r.evaluations,
        "stop_reason": r.stop_reason,
        "feasible": bool(r.feasible),
        "ref_cost": cost,
    }


@torch.inference_mode()
def _ref_cost_from(probs: Problems, scene, start: torch.Tensor, waypoints) -> float:
    p = probs.ref.planner(scene)
    goal = torch.tensor(scene.goal, dtype=p.dtype)
    return float(p.total_cost(p.trajectories(waypoints.to(p.dtype).unsqueeze(0), start.to(p.dtype)), goal)[0])


def summarise_point(rows: list[dict], long: dict) -> dict:
    rel = [r["ref_cost"] / long[(r["scene"], r["seed"])] for r in rows]
    for r, x in zip(rows, rel):
        r["rel_cost"] = x
    cpu = [r["cpu_ms"] for r in rows]
    gap = [r["ref_cost"] for r in rows if r["scene"] == "gap_after_turn"]
    return {
        "median_rel_cost": statistics.median(rel),
        "mean_rel_cost": statistics.fmean(rel),
        "p95_rel_cost": _pct(rel, 0.95),
        "infeasible": sum(not r["feasible"] for r in rows),
        "median_cpu_ms": statistics.median(cpu),
        "p95_cpu_ms": _pct(cpu, 0.95),
        "median_iterations": statistics.median(r["iterations"] for r in rows),
        "median_evaluations": statistics.median(r["evaluations"] for r in rows),
        "gap_after_turn_median_cost": statistics.median(gap) if gap else None,
        "plans": len(rows),
    }


def run_method(probs: Problems, name: str, points: list[tuple[str, PlannerConfig, dict]], log=True) -> dict:
    """``points``: (label, config, plan kwargs) in increasing budget; one planner per (scene,
    config) (a config shared by several points is planned with one planner)."""
    out = {}
    cache: dict = {}
    for label, cfg, kw in points:
        rows = []
        for scene in probs.scenes:
            key = (scene.name, id(cfg))
            if key not in cache:
                cache[key] = probs.planner(scene, cfg, **({"max_iters": 1} if "max_iters" in kw else {}))
            for seed in probs.seeds:
                r, cpu = timed_plan(cache[key], scene, seed, **kw)
                rows.append(row(probs, scene, seed, r, cpu))
        long = {(s.name, k): probs.long_cost(s, k) for s in probs.scenes for k in probs.seeds}
        out[label] = {"budget": label, "plan_kwargs": kw, **summarise_point(rows, long), "rows": rows}
        if log:
            t = out[label]
            print(
                f"[{name}] {label}: median rel {t['median_rel_cost']:.4f} mean {t['mean_rel_cost']:.4f} "
                f"infeasible {t['infeasible']} cpu {t['median_cpu_ms']:.2f} ms (p95 {t['p95_cpu_ms']:.2f}) "
                f"gap {t['gap_after_turn_median_cost']:.3f}",
                file=sys.stderr,
                flush=True,
            )
    return out


def time_to_quality(curve: dict, target_rel: float, max_infeasible: int) -> dict | None:
    """The first point (in budget order) at median relative cost <= ``target_rel`` with no more
    infeasible plans than ``max_infeasible``."""
    for label, t in curve.items():
        if t["median_rel_cost"] <= target_rel and t["infeasible"] <= max_infeasible:
            return {
                "budget": label,
                "median_cpu_ms": t["median_cpu_ms"],
                "p95_cpu_ms": t["p95_cpu_ms"],
                "median_rel_cost": t["median_rel_cost"],
                "mean_rel_cost": t["mean_rel_cost"],
                "infeasible": t["infeasible"],
            }
    return None


def strip_rows(d: dict) -> dict:
    return {k: {kk: vv for kk, vv in v.items() if kk != "rows"} for k, v in d.items()}


def anytime_points(cfg: PlannerConfig, caps=CAPS, budgets_ms=(), tols=()) -> list:
    pts = [(f"max_iters={k}", cfg, dict(max_iters=k)) for k in caps]
    pts += [(f"budget_ms={b:g}", cfg, dict(budget_ms=b, max_iters=1000)) for b in budgets_ms]
    pts += [(f"tol={t:g}", cfg, dict(tol=t, max_iters=64)) for t in tols]
    return pts


def profile(probs: Problems, args) -> dict:
    methods = {
        "paper()": [(f"n_iter={b}", PlannerConfig.paper(n_iter=b), {}) for b in (12, 25, 50, 100, 200)],
        "fast()": [(f"n_iter={b}", PlannerConfig.fast(n_iter=b), {}) for b in (2, 4, 8, 16)],
        "fast() budget, paper cost": [
            (f"n_iter={b}", PlannerConfig.paper(N=250, temperature=0.01, n_iter=b), {}) for b in (2, 4, 8, 16, 32)
        ],
        "anytime": anytime_points(PlannerConfig.anytime(), budgets_ms=(4.0, 5.0, 8.0, 12.0), tols=(1e-3, 1e-2)),
    }
    curves = {name: run_method(probs, name, pts) for name, pts in methods.items()}
    try:
        import pytorch_mppi  # noqa: F401

        peer = "installed but not run here: benchmarks/peer_mppi.py measures it"
    except ImportError:
        peer = "not installed in this venv (the `bench` extra, pytorch-mppi==0.9.1): curve left out"
    paper = curves["paper()"]["n_iter=200"]
    target = QUALITY * paper["median_rel_cost"]
    ttq = {n: time_to_quality(c, target, paper["infeasible"]) for n, c in curves.items()}
    any_ttq = ttq["anytime"]
    return {
        "curves": curves,
        "pytorch_mppi": peer,
        "paper_preset": strip_rows({"n_iter=200": paper})["n_iter=200"],
        "target_median_rel_cost": target,
        "time_to_quality": ttq,
        "anytime_cpu_ratio_vs_paper": (paper["median_cpu_ms"] / any_ttq["median_cpu_ms"]) if any_ttq else None,
        "anytime_config": _config_dict(PlannerConfig.anytime()),
    }


def paired_times(probs: Problems, points: dict) -> dict:
    """``name -> [CPU ms]``: every (scene, seed) planned by each point ``name -> (config, plan
    kwargs)`` back to back, so that a slow spell of the shared machine hits them alike."""
    times: dict = {n: [] for n in points}
    for scene in probs.scenes:
        planners = {n: probs.planner(scene, c, **({"max_iters": 1} if kw else {})) for n, (c, kw) in points.items()}
        for seed in probs.seeds:
            for n, (_, kw) in points.items():
                times[n].append(timed_plan(planners[n], scene, seed, **kw)[1])
    return times


def paired_timing(probs: Problems, points=None) -> dict:
    """The CPU-time ratio to ``paper()`` measured problem by problem: every (scene, seed) is
    planned by each point back to back (a slow spell of the shared machine hits all alike); the
    median over problems of ``paper()``'s time / the point's."""
    if points is None:
        points = {
            "paper()": (PlannerConfig.paper(), {}),
            "anytime max_iters=6": (PlannerConfig.anytime(), dict(max_iters=6)),
            "anytime max_iters=8": (PlannerConfig.anytime(), dict(max_iters=8)),
            "fast() budget, paper cost, n_iter=8": (PlannerConfig.paper(N=250, temperature=0.01, n_iter=8), {}),
        }
    times = paired_times(probs, points)
    base = times["paper()"]
    out = {}
    for n, ts in times.items():
        ratio = [b / t for b, t in zip(base, ts)]
        out[n] = {
            "median_cpu_ms": statistics.median(ts),
            "p95_cpu_ms": _pct(ts, 0.95),
            "median_ratio_paper_over_this": statistics.median(ratio),
        }
        print(f"[paired] {n}: {json.dumps(out[n])}", file=sys.stderr, flush=True)
    return out


def candidate(probs: Problems) -> dict:
    """The closed-loop candidate ``fast_anytime()`` against ``fast()`` on the same problems: the
    relative cost under the reference cost, infeasible plans and CPU time of each, and the median
    over problems of the CPU-time ratio fast() / fast_anytime() (each problem planned by both)."""
    res = run_method(
        probs, "candidate", [("fast()", PlannerConfig.fast(), {}), ("fast_anytime()", PlannerConfig.fast_anytime(), {})]
    )
    a, b = res["fast()"]["rows"], res["fast_anytime()"]["rows"]
    ratio = [x["cpu_ms"] / y["cpu_ms"] for x, y in zip(a, b)]
    cost = [y["rel_cost"] / x["rel_cost"] for x, y in zip(a, b)]
    out = strip_rows(res)
    out["median_cpu_ratio_fast_over_candidate"] = statistics.median(ratio)
    out["median_cost_ratio_candidate_over_fast"] = statistics.median(cost)
    out["candidate_config"] = _config_dict(PlannerConfig.fast_anytime())
    print(f"[candidate] {json.dumps({k: v for k, v in out.items() if k.startswith('median')})}", file=sys.stderr)
    return out


def _config_dict(c: PlannerConfig) -> dict:
    keys = ("N", "n_iter", "temperature", "sigma", "K", "sigma_adapt", "sigma_start", "sigma_floor", "sigma_ceiling")
    keys += ("elites", "tol", "fallback_samples")
    return {k: getattr(c, k) for k in keys}


def ablation(probs: Problems, args) -> dict:
    base = dict(N=100, temperature=0.01)
    caps = (2, 4, 6, 8, 12, 16, 24)
    variants = {
        "fixed sigma": PlannerConfig.paper(**base),
        "adaptive sigma 0.3": PlannerConfig.paper(**base, sigma_adapt=0.3),
        "adaptive sigma 0.3, start 2x": PlannerConfig.paper(**base, sigma_adapt=0.3, sigma_start=2.0),
        "elites 10": PlannerConfig.paper(**base, elites=10),
        "adaptive 0.3 + elites 10": PlannerConfig.paper(**base, sigma_adapt=0.3, elites=10),
        "adaptive 0.3, start 2x + elites 10 (N=100)": PlannerConfig.anytime(N=100, elites=10),
        "anytime() + elites 10": PlannerConfig.anytime(elites=10),
        "anytime()": PlannerConfig.anytime(),
        "anytime() + elites 10, K=26": PlannerConfig.anytime(elites=10, K=26),
        "anytime() + elites 10, K=34": PlannerConfig.anytime(elites=10, K=34),
        "anytime() + elites 10, N=250": PlannerConfig.anytime(elites=10, N=250),
    }
    # the fixed-sigma base must use the anytime loop too (per-iteration noise): max_iters does that
    curves = {
        n: run_method(probs, n, [(f"max_iters={k}", c, dict(max_iters=k)) for k in caps]) for n, c in variants.items()
    }
    out = {"variants": {n: _config_dict(c) for n, c in variants.items()}, "curves": curves}
    out["warm_start"] = warm_start_carry(probs)
    out["collision_share"] = collision_share(probs)
    return out


SWEEP_CAPS = (2, 3, 4, 5, 6, 8, 10, 12, 16)


def sweep_variants() -> dict:
    """The sampling settings ``--part sweep`` compares: samples per iteration, start spread, spread
    adaptation rate and temperature, one at a time around anytime()'s settings before the sweep, each
    without and with ``fallback_samples = 8`` (the last iteration's samples checked in cost order
    when the mean and the best sample are infeasible)."""
    v = {}
    # the settings of anytime() before the sweep, spelled out: the sweep does not move with the preset
    base = dict(N=150, n_iter=24, temperature=0.01, sigma_adapt=0.3, sigma_start=2.0)
    for fb in (0, 8):
        tag = f", fallback {fb}" if fb else ""

        def cfg(fb=fb, **kw):
            return PlannerConfig.paper(**{**base, **kw, "fallback_samples": fb})

        for n in (75, 100, 150, 200, 300, 400):
            v[f"N={n}{tag}"] = cfg(N=n)
        for n in (150, 300):
            v[f"N={n}, sigma_start 1.5{tag}"] = cfg(N=n, sigma_start=1.5)
            v[f"N={n}, sigma_start 3{tag}"] = cfg(N=n, sigma_start=3.0)
            v[f"N={n}, sigma_adapt 0.5{tag}"] = cfg(N=n, sigma_adapt=0.5)
        v[f"N=150, lambda 0.003{tag}"] = cfg(temperature=0.003)
        v[f"N=150, lambda 0.03{tag}"] = cfg(temperature=0.03)
        v[f"N=150, elites 10{tag}"] = cfg(elites=10)
    v["N=150, fallback 16"] = PlannerConfig.paper(**{**base, "fallback_samples": 16})
    return v


def sweep(probs: Problems) -> dict:
    """The time (CPU and evaluations) to the target quality of each :func:`sweep_variants` setting
    (iteration caps ``SWEEP_CAPS``), with ``paper()``'s 200 iterations on the same problems as the
    target. Meant for a block of seeds the evaluation does not use (``--seed-offset``)."""
    paper = run_method(probs, "paper()", [("n_iter=200", PlannerConfig.paper(), {})])["n_iter=200"]
    target = QUALITY * paper["median_rel_cost"]
    variants = sweep_variants()
    out = {"paper_preset": strip_rows({"p": paper})["p"], "target_median_rel_cost": target, "variants": {}}
    for name, cfg in variants.items():
        curve = run_method(probs, name, [(f"max_iters={k}", cfg, dict(max_iters=k)) for k in SWEEP_CAPS])
        out["variants"][name] = {
            "config": _config_dict(cfg),
            "time_to_quality": time_to_quality(curve, target, paper["infeasible"]),
            "curve": strip_rows(curve),
        }
    out.update(sweep_summary(out["variants"]))
    out["paired_at_quality"] = sweep_paired(probs, variants, out["variants"])
    print(f"[sweep] {json.dumps(sweep_summary(out['variants']))}", file=sys.stderr, flush=True)
    return out


def sweep_paired(probs: Problems, configs: dict, results: dict) -> dict:
    """The settings that reach the target, each at its own iteration cap, timed problem by
    problem back to back (the robust ranking on a shared machine): median CPU time and the median
    over problems of its time / the fastest setting's; ``best`` is the lowest median ratio."""
    caps = {n: int(v["time_to_quality"]["budget"].split("=")[1]) for n, v in results.items() if v["time_to_quality"]}
    if not caps:
        return {}
    times = paired_times(probs, {n: (configs[n], dict(max_iters=k)) for n, k in caps.items()})
    fastest = min(times, key=lambda n: statistics.median(times[n]))
    out = {
        n: {
            "max_iters": caps[n],
            "median_cpu_ms": statistics.median(ts),
            "median_ratio_to_fastest": statistics.median(a / b for a, b in zip(ts, times[fastest])),
        }
        for n, ts in times.items()
    }
    best = min(out, key=lambda n: out[n]["median_ratio_to_fastest"])
    return {"best": best, "settings": out}


def sweep_summary(variants: dict) -> dict:
    """The settings that reach the target: the fastest by median CPU time (noisy on a shared
    machine) and those with the fewest evaluations to it (deterministic; what the preset follows)."""
    reached = {n: v for n, v in variants.items() if v["time_to_quality"]}
    if not reached:
        return {"fastest": None, "fewest_evaluations": [], "evaluations_to_quality": {}}
    evals = {n: v["curve"][v["time_to_quality"]["budget"]]["median_evaluations"] for n, v in reached.items()}
    least = min(evals.values())
    return {
        "fastest": min(reached, key=lambda n: reached[n]["time_to_quality"]["median_cpu_ms"]),
        "fewest_evaluations": sorted(n for n, e in evals.items() if e == least),
        "evaluations_to_quality": evals,
    }


@torch.inference_mode()
def family_grid(probs: Problems, step: float = 0.05) -> dict:
    """Is ``gap_after_turn``'s ~1.55 a local minimum of our optimiser or the best of the paper's
    trajectory family? Every pair of waypoints on a ``step`` grid -- r1 over x 0.5-2.5, y 1.5-3.8
    (the turn, the gap and beyond), r2 over x 1.0-2.2, y 2.8-3.8 (around the goal), z at the
    flight height -- scored with the reference cost in batches: the grid's minimum, against what
    ``anytime()`` and ``paper()`` end at on the same scene and seeds."""
    scene = next(s for s in probs.scenes if s.name == "gap_after_turn")
    p = probs.ref.planner(scene)
    start = torch.tensor([scene.p0, scene.v0, scene.a0], dtype=p.dtype)
    goal = torch.tensor(scene.goal, dtype=p.dtype)

    def axis(a, b):
        return torch.arange(a, b + 1e-9, step, dtype=p.dtype)

    r1 = torch.stack(torch.meshgrid(axis(0.5, 2.5), axis(1.5, 3.8), indexing="ij"), -1).reshape(-1, 2)
    r2 = torch.stack(torch.meshgrid(axis(1.0, 2.2), axis(2.8, 3.8), indexing="ij"), -1).reshape(-1, 2)
    best, best_w = float("inf"), None
    W = torch.full((len(r1), 2, 3), float(scene.p0[2]), dtype=p.dtype)
    W[:, 0, :2] = r1
    for j in range(len(r2)):
        W[:, 1, :2] = r2[j]
        c = p.total_cost(p.trajectories(W, start), goal)
        i = int(c.argmin())
        if float(c[i]) < best:
            best, best_w = float(c[i]), W[i].clone()
    ours = {}
    for name, cfg, kw in (
        ("anytime()", PlannerConfig.anytime(), dict(max_iters=24)),
        ("paper()", PlannerConfig.paper(), {}),
    ):
        planner = MPPIPlanner(scene.world, cfg, risk=probs.risk)
        ours[name] = [
            probs.ref.cost(scene, planner.plan(scene.p0, scene.v0, scene.a0, scene.goal, seed=k, **kw).waypoints)
            for k in probs.seeds
        ]
    out = {
        "scene": "gap_after_turn",
        "grid_step_m": step,
        "evaluations": len(r1) * len(r2),
        "grid_best_cost": best,
        "grid_best_waypoints": best_w.tolist(),
        "final_costs": ours,
    }
    print(f"[family] {json.dumps({k: v for k, v in out.items() if k != 'grid_best_waypoints'})}", file=sys.stderr)
    return out


#: the parts of ``plan()`` that ``--part overhead`` times: (owner, attribute, label)
PHASES = (
    ("planner", "_inputs", "input checks"),
    ("MPPIPlanner", "plan_cost", "cost binding (MLP folded into the plan)"),
    ("planner", "anytime_mppi", "MPPI iterations"),
    ("SafetyCheck", "first_feasible", "exact check"),
    ("MPPIPlanner", "_result", "result assembly"),
)


#: the first pass's anytime() settings, spelled out: valid at every commit since the anytime loop
OVERHEAD_CONFIG = dict(N=150, n_iter=24, temperature=0.01, sigma_adapt=0.3, sigma_start=2.0)


def overhead(probs: Problems, max_iters: int = 8) -> dict:
    """Where a plan's CPU time goes: ``OVERHEAD_CONFIG`` at ``max_iters`` on every problem, each
    part of ``plan()`` (``PHASES``) timed by wrapping it (thread CPU time), per plan; and the
    torch ops one N = 150 cost evaluation dispatches (counted, not timed). The same file runs
    against an older checkout (``PYTHONPATH``) to compare commits."""
    from torch.utils._python_dispatch import TorchDispatchMode

    import torch_mppi.planner as planner_mod

    owners = {"planner": planner_mod, "MPPIPlanner": planner_mod.MPPIPlanner, "SafetyCheck": planner_mod.SafetyCheck}
    spent = {label: 0.0 for *_, label in PHASES}
    saved = []
    for owner, attr, label in PHASES:
        obj = owners[owner]
        f = getattr(obj, attr)
        saved.append((obj, attr, f))

        def timed(*a, _f=f, _label=label, **kw):
            c0 = time.thread_time()
            try:
                return _f(*a, **kw)
            finally:
                spent[_label] += time.thread_time() - c0

        setattr(obj, attr, timed)
    cfg = PlannerConfig.paper(**OVERHEAD_CONFIG)
    try:
        planners = {s.name: probs.planner(s, cfg, max_iters=1) for s in probs.scenes}
        for k in spent:
            spent[k] = 0.0
        total, n = 0.0, 0
        for scene in probs.scenes:
            for seed in probs.seeds:
                total += timed_plan(planners[scene.name], scene, seed, max_iters=max_iters)[1]
                n += 1
    finally:
        for obj, attr, f in saved:
            setattr(obj, attr, f)

    class Count(TorchDispatchMode):
        ops = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            Count.ops += 1
            return func(*args, **(kwargs or {}))

    scene = probs.scenes[0]
    p = planners[scene.name]
    start = scene.start.to(p.dtype)
    cost = p.plan_cost(p.context(start, torch.tensor(scene.goal, dtype=p.dtype), None))
    R = torch.randn(cfg.N, cfg.P, 3, generator=torch.Generator().manual_seed(0)) * 0.1 + cost.context.start[0]
    out = torch.empty(cfg.N)
    with torch.inference_mode():
        cost(R, out=out)
        with Count():
            cost(R, out=out)
    res = {
        "config": f"PlannerConfig.paper(**{OVERHEAD_CONFIG})",
        "max_iters": max_iters,
        "plans": n,
        "mean_total_cpu_ms": total / n,
        "mean_cpu_ms_per_plan": {k: v * 1e3 / n for k, v in spent.items()},
        "torch_ops_per_cost_evaluation": Count.ops,
    }
    print(f"[overhead] {json.dumps(res)}", file=sys.stderr, flush=True)
    return res


def warm_start_carry(probs: Problems, caps=(1, 2, 4, 8)) -> dict:
    """A replan 0.1 s along a first plan (anytime(), 8 iterations), warm-started with the first
    plan's waypoints and (a) its final sampling spread (``warm_start=result``) or (b) the
    start spread ``sigma_start x sigma`` (``warm_start=result.waypoints``)."""
    cfg = PlannerConfig.anytime()
    res: dict = {"carried spread": {}, "start spread": {}}
    rows = {k: {c: [] for c in caps} for k in res}
    for scene in probs.scenes:
        p = probs.planner(scene, cfg, max_iters=1)
        for seed in probs.seeds:
            first = p.plan(scene.p0, scene.v0, scene.a0, scene.goal, seed=seed, max_iters=8)
            b = p.trajectories(first.waypoints.unsqueeze(0), scene.start.to(p.dtype))
            start = torch.stack([b.pos[0, 1], b.vel[0, 1], b.acc[0, 1]]).to(p.dtype)
            for kind, warm in (("carried spread", first), ("start spread", first.waypoints)):
                for c in caps:
                    c0 = time.thread_time()
                    r = p.plan(start[0], start[1], start[2], scene.goal, warm_start=warm, seed=seed + 100, max_iters=c)
                    cpu = (time.thread_time() - c0) * 1e3
                    rows[kind][c].append(row(probs, scene, seed, r, cpu, start=start))
    for kind in res:
        for c in caps:
            rs = rows[kind][c]
            res[kind][f"max_iters={c}"] = {
                "median_ref_cost": statistics.median(r["ref_cost"] for r in rs),
                "mean_ref_cost": statistics.fmean(r["ref_cost"] for r in rs),
                "infeasible": sum(not r["feasible"] for r in rs),
                "median_cpu_ms": statistics.median(r["cpu_ms"] for r in rs),
            }
        # paired: the share of problems where the carried spread gave the lower cost
    for c in caps:
        a, b = rows["carried spread"][c], rows["start spread"][c]
        res.setdefault("paired_carried_better_share", {})[f"max_iters={c}"] = sum(
            x["ref_cost"] < y["ref_cost"] for x, y in zip(a, b)
        ) / len(a)
        res.setdefault("paired_median_cost_ratio_carried_over_start", {})[f"max_iters={c}"] = statistics.median(
            x["ref_cost"] / y["ref_cost"] for x, y in zip(a, b)
        )
    for kind, d in res.items():
        if kind in ("carried spread", "start spread"):
            print(f"[warm start] {kind}: {json.dumps(d)}", file=sys.stderr, flush=True)
    return res


@torch.inference_mode()
def collision_share(probs: Problems, iters: int = 16) -> dict:
    """The share of anytime()'s samples whose trajectory touches an inflated obstacle (the
    indicator term's integrand nonzero at any sample time), per iteration: the evaluations that
    early rejection could at most skip (after the ESDF lookup it needs anyway)."""
    from torch_mppi.costs import ObstacleCost

    cfg = PlannerConfig.anytime()
    per_iter = [[] for _ in range(iters)]
    for scene in probs.scenes:
        p = MPPIPlanner(scene.world, cfg, risk=probs.risk)
        obst = next(t for t in p.terms if isinstance(t, ObstacleCost))
        start = scene.start.to(p.dtype)
        goal = torch.tensor(scene.goal, dtype=p.dtype)
        cost = p.plan_cost(p.context(start, goal))
        seen = []

        def spy(pts, out=None, cost=cost, seen=seen, obst=obst):
            s = cost.samples(pts)
            hit = obst.time_major(s, None).amax(0) > 0
            seen.append(float(hit.double().mean()))
            return cost(pts, out=out)

        from torch_mppi.mppi import Adapt, Stop, anytime_mppi

        for seed in probs.seeds:
            seen.clear()
            g = torch.Generator().manual_seed(seed)
            R0 = _straight_start(p, scene)
            adapt = Adapt(cfg.sigma_adapt, cfg.sigma_floor, cfg.sigma_ceiling) if cfg.sigma_adapt > 0 else None
            s0 = p._sigma.to(p.dtype).expand(cfg.P, 3) * cfg.sigma_start
            anytime_mppi(spy, R0, g, cfg.N, p._sigma, cfg.temperature, Stop(iters), adapt, cfg.elites, s0)
            for k, x in enumerate(seen):
                per_iter[k].append(x)
    med = [statistics.median(x) for x in per_iter]
    return {
        "median_share_per_iteration": med,
        "mean_share_all_iterations": statistics.fmean(x for xs in per_iter for x in xs),
        "note": "share of N samples whose trajectory enters an obstacle inflated by radius + margin, anytime() from "
        "the paper's warm start",
    }


def _cpu_ms_per_call(f, repeats: int) -> float:
    f()
    c0 = time.thread_time()
    for _ in range(repeats):
        f()
    return (time.thread_time() - c0) / repeats * 1e3


@torch.inference_mode()
def evaluation_split(probs: Problems, repeats: int = 200) -> dict:
    """Thread CPU time of one cost evaluation of anytime()'s N samples on every scene: the
    samples and their ESDF lookup (what a cheap first pass of early rejection needs anyway) vs the
    whole cost; the rest is what rejecting a colliding sample could at most save."""
    from torch_mppi.cost_model import build_samples
    from torch_mppi.samples import Workspace

    cfg = PlannerConfig.anytime()
    first, total = [], []
    for scene in probs.scenes:
        p = MPPIPlanner(scene.world, cfg, risk=probs.risk)
        start = scene.start.to(p.dtype)
        goal = torch.tensor(scene.goal, dtype=p.dtype)
        cost = p.plan_cost(p.context(start, goal))
        g = torch.Generator().manual_seed(0)
        pts = _straight_start(p, scene) + 0.15 * torch.randn(cfg.N, cfg.P, 3, generator=g, dtype=p.dtype)
        pts[..., 2] = _straight_start(p, scene)[..., 2]
        ws, ctx = Workspace(), cost.context
        out = torch.empty(cfg.N, dtype=p.dtype)
        first.append(
            _cpu_ms_per_call(partial(build_samples, p._A, p._esdf, ctx.start, pts, ctx.t, ctx.weights, ws), repeats)
        )
        total.append(_cpu_ms_per_call(partial(cost, pts, out=out), repeats))
    a, b = statistics.median(first), statistics.median(total)
    return {
        "N": cfg.N,
        "median_samples_and_esdf_ms": a,
        "median_full_cost_ms": b,
        "share_after_esdf": (b - a) / b,
        "note": "per evaluation of N samples, median over scenes; early rejection could at most save "
        "share_after_esdf x the colliding share of the samples, before the cost of compacting the batch",
    }


def _straight_start(p: MPPIPlanner, scene) -> torch.Tensor:
    """The initial waypoints ``plan()`` starts from without a warm start (its candidates' pick)."""
    from torch_mppi.warm_start import pick

    start = scene.start.to(p.dtype)
    goal = torch.tensor(scene.goal, dtype=p.dtype)
    candidates, _ = p._warm.candidates(None, start, goal, p._goal_field(goal))
    return pick(p.plan_cost(p.context(start, goal)), candidates)[1]


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    styles = {"paper()": "o-", "fast()": "s-", "fast() budget, paper cost": "^--", "anytime": "D-"}
    for name, curve in result["curves"].items():
        pts = [(t["median_cpu_ms"], t["median_rel_cost"]) for k, t in curve.items() if k.startswith(("n_iter", "max"))]
        if pts:
            ax.plot(*zip(*pts), styles.get(name, "x-"), label=name, ms=4)
        bud = [(t["median_cpu_ms"], t["median_rel_cost"]) for k, t in curve.items() if k.startswith("budget")]
        if bud:
            ax.plot(*zip(*bud), "k*", ms=9, label=f"{name}, budget_ms = 4/5/8/12")
        tol = [(t["median_cpu_ms"], t["median_rel_cost"]) for k, t in curve.items() if k.startswith("tol")]
        if tol:
            ax.plot(*zip(*tol), "bP", ms=8, label=f"{name}, tol = 1e-3 / 1e-2")
    ax.axhline(result["target_median_rel_cost"], color="grey", lw=0.8, ls=":", label="1.01 x paper()'s median")
    ax.axvline(5.0, color="red", lw=0.8, ls=":", label="5 ms target")
    ax.set_xscale("log")
    ax.set_xlabel("median CPU time per plan() [ms] (one thread)")
    ax.set_ylabel("median cost / long reference run's")
    ax.set_ylim(0.98, 1.35)
    ax.set_title(
        f"planner_quality scenes x {result['seeds']} seeds, shipped MLP risk; pytorch_mppi: not installed"
        if "not installed" in result["pytorch_mppi"]
        else "planner_quality scenes, shipped MLP risk",
        fontsize=9,
    )
    ax.grid(True, which="both", lw=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110))
    plt.close(fig)


def main(argv=None) -> int:
    tune_allocator()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument(
        "--part",
        choices=("profile", "ablation", "rejection", "paired", "candidate", "sweep", "family", "overhead", "all"),
        default="profile",
    )
    ap.add_argument(
        "--seed-offset",
        type=int,
        default=0,
        help="first seed of the problems (default 0; the sweep's tuning block uses 100 so that no setting is "
        "chosen on the seeds the other parts report)",
    )
    ap.add_argument("--out-dir", default=str(ROOT / "docs/results/issue22"))
    args = ap.parse_args(argv)
    if args.seeds < 1:
        ap.error(f"--seeds must be >= 1, got {args.seeds}")
    if not 0 <= args.seed_offset <= 10**6:
        ap.error(f"--seed-offset must be in [0, 1000000], got {args.seed_offset}")
    torch.set_num_threads(1)
    t0, c0 = time.perf_counter(), time.process_time()
    probs = Problems(args.seeds, pq.make_risk("mlp"), args.seed_offset)
    head = {
        "benchmark": "anytime",
        "seeds": args.seeds,
        "seed_offset": args.seed_offset,
        "scenes": [s.name for s in probs.scenes],
        "risk": "mlp (checkpoints/crazyflie2_mlp)",
        "threads": torch.get_num_threads(),
        "reference_cost": "PlannerConfig.paper() total_cost, K=51",
        "long_reference_run": f"PlannerConfig.paper(**{REFERENCE}) (paper loop)",
        "time": "thread CPU time of plan() (time.thread_time), one torch thread",
        "machine": machine_info(),
    }
    out = Path(args.out_dir)
    if args.part in ("ablation", "all"):
        res = {**head, **ablation(probs, args)}
        res["total_cpu_s"] = time.process_time() - c0
        write_json_atomic(out / "ablation.json", res)
    if args.part in ("rejection", "all"):
        res = {**head, "evaluation_split": evaluation_split(probs), "collision_share": collision_share(probs)}
        write_json_atomic(out / "rejection.json", res)
        print(json.dumps(res["evaluation_split"], indent=1))
    if args.part in ("paired", "all"):
        res = {**head, "paired_timing": paired_timing(probs)}
        res["machine"]["load_average_1min_end"] = os.getloadavg()[0]
        write_json_atomic(out / "paired_timing.json", res)
    if args.part in ("candidate", "all"):
        res = {**head, "candidate": candidate(probs)}
        res["machine"]["load_average_1min_end"] = os.getloadavg()[0]
        write_json_atomic(out / "candidate.json", res)
    if args.part in ("overhead", "all"):
        res = {**head, "overhead": overhead(probs)}
        write_json_atomic(out / "overhead.json", res)
    if args.part in ("family", "all"):
        res = {**head, "family": family_grid(probs)}
        write_json_atomic(out / "gap_after_turn_family.json", res)
    if args.part == "sweep":  # not in "all": a tuning run, on its own seed block
        res = {**head, **sweep(probs)}
        res["total_cpu_s"] = time.process_time() - c0
        res["machine"]["load_average_1min_end"] = os.getloadavg()[0]
        write_json_atomic(out / f"sweep_seeds{args.seed_offset}.json", res)
    if args.part in ("profile", "all"):
        res = {**head, **profile(probs, args)}
        res["total_cpu_s"] = time.process_time() - c0
        res["total_wall_s"] = time.perf_counter() - t0
        res["machine"]["load_average_1min_end"] = os.getloadavg()[0]
        write_json_atomic(out / "anytime.json", res)
        plot(res, out / "anytime.png")
        print(
            json.dumps(
                {k: res[k] for k in ("time_to_quality", "target_median_rel_cost", "anytime_cpu_ratio_vs_paper")},
                indent=1,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
