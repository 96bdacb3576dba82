"""Planner speed benchmark (JSON output; never a timed test): issue #11's targets side by side.

Measures, in one process, for each thread count of ``--threads`` (default ``1,2``), on a
course-sized world (6 x 4 x 1.5 m) with 20 obstacles and the full cost:

* ``plan()`` latency (median, p95) at ``PlannerConfig.paper()`` (N = 50 x 200 iterations) and at
  ``PlannerConfig.fast()``, with a ``ConstantRisk`` and with the shipped MLP risk checkpoint
  (``checkpoints/crazyflie2_mlp``; ``--risk-checkpoint standin`` uses a random-weight 2 x 64
  stand-in); the 3-D-layer world (2 of 20 obstacles below the ceiling);
* (a) on scenes of ``benchmarks/planner_quality.py`` (in motion): the MLP planner's median
  latency and median reference cost (``PlannerConfig.paper()``'s total cost on its K = 51 batch)
  with ``paper()``, with ``paper()`` at fast()'s sampling budget (equal cost definition), with
  the default config and with ``fast()``;
* (b) trajectory evaluations per second (build the batch + total cost) at N in {50, 1000, 10000}
  with ConstantRisk and the MLP, at the paper's K and at fast()'s K;
* (c) the MLP / ConstantRisk ratio of (b) and of the plan latency;
* (d) construction time and the first plan after construction vs a warm plan;
* where CUDA is present: evaluations/s at N = 1e4 and 1e5 on the device (skipped cleanly otherwise).

Times are wall times; the thread CPU time is recorded next to them (the machine may be shared).

Usage::

    nice -n 10 python benchmarks/planner.py [--out benchmarks/results/planner.json] [--repeats 20] [--threads 1,2]
    python benchmarks/planner.py --ab --threads 1 --repeats 3 --out docs/results/issue27/planner_ab.json

``--ab`` runs only issue 27's paired A/B (:func:`paired_ab`): ``fast()`` against ``fast()`` with the
blind field, on the 12 in-motion scenes of ``planner_quality.py``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from _machine import machine_info
from scenes import random_world

from risk_models.files import write_json_atomic
from torch_mppi import tune_allocator
from torch_mppi.cost_model import CostModel
from torch_mppi.costs import ConstantRisk
from torch_mppi.planner import MPPIPlanner, PlannerConfig
from torch_mppi.trajectory import TrajectoryBatch
from torch_mppi.world import World

ROOT = Path(__file__).resolve().parents[1]


class MLPStandIn(torch.nn.Module):
    """A 2 x 64 MLP on 33 trajectory features (speed, thrust and jerk norms at 11 times): the
    cost of a learned risk estimator, with random weights."""

    def __init__(self, n_points: int = 11):
        super().__init__()
        self.n_points = n_points
        self.net = torch.nn.Sequential(
            torch.nn.Linear(3 * n_points, 64),
            torch.nn.ReLU(),
            torch.nn.Linear(64, 64),
            torch.nn.ReLU(),
            torch.nn.Linear(64, 1),
            torch.nn.Softplus(),
        )
        self._idx = None

    @torch.inference_mode()
    def forward(self, batch: TrajectoryBatch) -> torch.Tensor:
        if self._idx is None or self._idx[-1] != batch.t.shape[0] - 1:
            self._idx = torch.linspace(0, batch.t.shape[0] - 1, self.n_points).round().long()
        f = torch.cat(
            [batch.speed[:, self._idx], batch.thrust_norm[:, self._idx], batch.jerk_norm[:, self._idx]], dim=1
        )
        return self.net(f).squeeze(-1) * 0.02


def time_plans(planner: MPPIPlanner, repeats: int) -> dict:
    p0, goal = (0.5, 0.5, 0.75), (5.5, 3.5, 0.75)
    planner.plan(p0, (0, 0, 0), (0, 0, 0), goal, seed=0)  # warm-up
    times, cpu, feasible = [], [], 0
    for s in range(repeats):
        c0 = time.thread_time()
        r = planner.plan(p0, (0, 0, 0), (0, 0, 0), goal, seed=s)
        cpu.append((time.thread_time() - c0) * 1e3)
        times.append(r.wall_time_s * 1e3)
        feasible += r.feasible
    times.sort()
    return {
        "median_ms": statistics.median(times),
        "p95_ms": times[min(len(times) - 1, int(0.95 * len(times)))],
        "min_ms": times[0],
        "median_cpu_ms": statistics.median(cpu),
        "repeats": repeats,
        "feasible_fraction": feasible / repeats,
        "per_iteration_us": statistics.median(times) * 1e3 / planner.config.n_iter,
    }


BUDGET_FIELDS = ("N", "n_iter", "K", "sigma", "temperature")
# used only while PlannerConfig.fast() does not exist yet: the budget planner_quality.py chose
FAST_FALLBACK = dict(N=250, n_iter=16, temperature=0.01)


def fast_config(**overrides) -> PlannerConfig:
    """``PlannerConfig.fast()`` (or, before it exists, the default config at FAST_FALLBACK)."""
    if hasattr(PlannerConfig, "fast"):
        return PlannerConfig.fast(**overrides)
    return PlannerConfig(**{**FAST_FALLBACK, **overrides})


def fast_budget() -> dict:
    """fast()'s sampling budget (N, n_iter, K, sigma, lambda): to put on top of paper()."""
    f = fast_config()
    return {k: getattr(f, k) for k in BUDGET_FIELDS}


def evals_per_second(world: World, N: int, risk, repeats: int, config: PlannerConfig | None = None) -> dict:
    config = PlannerConfig.paper(N=N) if config is None else config
    planner = MPPIPlanner(world, config, risk=risk)
    start = torch.tensor([[0.5, 0.5, 0.75], [0.5, 0.0, 0.0], [0.0, 0.0, 0.0]])
    goal = torch.tensor([5.5, 3.5, 0.75])
    g = torch.Generator().manual_seed(0)
    R = torch.tensor([[2.5, 1.5, 0.75], [5.0, 3.0, 0.75]])
    samples = R + torch.randn(N, 2, 3, generator=g) * torch.tensor([0.15, 0.15, 0.0])
    cost = planner.plan_cost(planner.context(start, goal))  # built once per plan, as plan() does
    with torch.inference_mode():
        cost(samples)
        t, cpu = [], []
        for _ in range(repeats):
            c0, t0 = time.thread_time(), time.perf_counter()
            cost(samples)
            t.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
    med, cmed = statistics.median(t), statistics.median(cpu)
    return {
        "N": N,
        "K": config.K,
        "goal_metric": config.goal_metric,
        "median_s": med,
        "trajectories_per_s": N / med,
        "median_cpu_s": cmed,
        "trajectories_per_cpu_s": N / cmed if cmed > 0 else None,
    }


def evals_cuda(world: World, risk, Ns=(10_000, 100_000), repeats: int = 20) -> dict:
    """Evaluations/s on a CUDA device: one plan's cost (:class:`torch_mppi.cost_model.PlanCost`)
    built from the planner's public parts moved there (the sample map, the sample times and
    weights, the ESDF; the risk estimator if it is a module); ``{"skipped": reason}`` without
    CUDA. The planner itself runs on the CPU (it has no device option); this measures the batch."""
    if not torch.cuda.is_available():
        return {"skipped": "torch.cuda.is_available() is False"}
    dev = torch.device("cuda")
    out = {"device": torch.cuda.get_device_name(0), "rows": []}
    try:
        base = MPPIPlanner(world, PlannerConfig.paper(), risk=risk)
        if isinstance(risk, torch.nn.Module):
            risk.to(dev)
        start = torch.tensor([[0.5, 0.5, 0.75], [0.5, 0.0, 0.0], [0.0, 0.0, 0.0]], device=dev)
        goal = torch.tensor([5.5, 3.5, 0.75], device=dev)
        R = torch.tensor([[2.5, 1.5, 0.75], [5.0, 3.0, 0.75]], device=dev)
        ctx = base.context(None)
        t, w = base.sample_times.to(dev), base.quadrature_weights.to(dev)
        ctx = dataclasses.replace(ctx, t=t, weights=w, start=start, goal=goal)
        cost = CostModel(base.terms, w).bind(ctx, base.sample_map.to(dev), base.esdf.to(device=dev))
        for N in Ns:
            samples = R + torch.randn(N, 2, 3, device=dev) * torch.tensor([0.15, 0.15, 0.0], device=dev)
            with torch.inference_mode():
                cost(samples)
                torch.cuda.synchronize()
                times = []
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    cost(samples)
                    torch.cuda.synchronize()
                    times.append(time.perf_counter() - t0)
            med = statistics.median(times)
            out["rows"].append({"N": N, "median_s": med, "trajectories_per_s": N / med})
    except Exception as e:  # noqa: BLE001 - a device path that cannot run is recorded, not fatal
        out["error"] = repr(e)
    finally:
        if isinstance(risk, torch.nn.Module):
            risk.to("cpu")
    return out


def quality_scenes():
    """A small subset of benchmarks/planner_quality.py's scenes (all in motion)."""
    import planner_quality as pq

    return pq, [
        pq.random_scene(1),
        pq.gap_after_turn(),
        pq.narrow_slot(),
        pq.course_cut("forest", 0),
        pq.course_cut("city", 0),
    ]


def target_a(pq, scenes, risk, seeds: int) -> dict:
    """(a): the MLP planner's median latency and cost per config. Costs are scored with two fixed
    reference costs (K = 51): the paper's (Euclidean goal metric) and the default config's
    (geodesic), each as the median over plans of cost / the best cost any config found on that
    scene (equal cost definitions: compare paper with paper_at_fast_budget under the paper's
    reference, default with fast under the default's)."""
    configs = {
        "paper": PlannerConfig.paper,
        "paper_at_fast_budget": lambda: PlannerConfig.paper(**fast_budget()),
        "default": PlannerConfig,
        "fast": fast_config,
    }
    refs = {"paper_ref": pq.Reference(PlannerConfig.paper, risk), "default_ref": pq.Reference(PlannerConfig, risk)}
    out, plans = {}, []
    wall, cpu, infeasible = ({n: [] for n in configs} for _ in range(3))
    # interleaved: for every (scene, seed) each config plans in turn, so a slow spell of a
    # shared machine hits all configs alike (timing them in blocks biased the ratio by 2x)
    for sc in scenes:
        planners = {name: MPPIPlanner(sc.world, mk(), risk=risk) for name, mk in configs.items()}
        for planner in planners.values():
            planner.plan(sc.p0, sc.v0, sc.a0, sc.goal, seed=10**6)  # warm (and the cost-to-go cached)
        for s in range(seeds):
            for name, planner in planners.items():
                c0 = time.thread_time()
                r = planner.plan(sc.p0, sc.v0, sc.a0, sc.goal, seed=s)
                cpu[name].append((time.thread_time() - c0) * 1e3)
                wall[name].append(r.wall_time_s * 1e3)
                costs = {k: ref.cost(sc, r.waypoints) for k, ref in refs.items()}
                plans.append({"config": name, "scene": sc.name, **costs})
                infeasible[name].append(not r.feasible)
    for name in configs:
        out[name] = {
            "median_ms": statistics.median(wall[name]),
            "median_cpu_ms": statistics.median(cpu[name]),
            "infeasible": int(sum(infeasible[name])),
            "plans": len(wall[name]),
            # the median over (scene, seed) of the paired CPU-time ratio paper / this config
            "median_paired_cpu_speedup_vs_paper": statistics.median(p / q for p, q in zip(cpu["paper"], cpu[name])),
        }
    for k in refs:
        best = {sc.name: min(x[k] for x in plans if x["scene"] == sc.name) for sc in scenes}
        for name in configs:
            out[name][f"median_rel_cost_{k}"] = statistics.median(
                x[k] / best[x["scene"]] for x in plans if x["config"] == name
            )
    p = out["paper"]
    d = out["default"]["median_rel_cost_default_ref"]
    for r in out.values():
        r["speedup_vs_paper"] = p["median_ms"] / r["median_ms"]
        r["cpu_speedup_vs_paper"] = p["median_cpu_ms"] / r["median_cpu_ms"]
        for k in refs:
            r[f"cost_vs_paper_{k}"] = r[f"median_rel_cost_{k}"] / p[f"median_rel_cost_{k}"]
        r["cost_vs_default_default_ref"] = r["median_rel_cost_default_ref"] / d
    f, pf = out["fast"], out["paper_at_fast_budget"]
    return {
        "scenes": [s.name for s in scenes],
        "seeds": seeds,
        "configs": out,
        "met_fast": f["speedup_vs_paper"] >= 8 and f["cost_vs_default_default_ref"] <= 1.01,
        "met_paper_at_fast_budget": pf["speedup_vs_paper"] >= 8 and pf["cost_vs_paper_paper_ref"] <= 1.01,
    }


def first_plan(world_seed: int, config_fn, risk, repeats: int) -> dict:
    """(d): construction (a fresh world: its ESDF is built here), the first plan of the new
    planner (geodesic configs: it builds the goal's cost-to-go), and warm plans."""
    p0, goal = (0.5, 0.5, 0.75), (5.5, 3.5, 0.75)
    world = random_world(world_seed)
    t0 = time.perf_counter()
    planner = MPPIPlanner(world, config_fn(), risk=risk)
    construct = time.perf_counter() - t0
    first = planner.plan(p0, (0.5, 0.3, 0), (0, 0, 0), goal, seed=0).wall_time_s
    warm = statistics.median(
        planner.plan(p0, (0.5, 0.3, 0), (0, 0, 0), goal, seed=s).wall_time_s for s in range(1, repeats + 1)
    )
    return {
        "construct_ms": construct * 1e3,
        "first_plan_ms": first * 1e3,
        "warm_plan_median_ms": warm * 1e3,
        "first_over_warm": first / warm,
        "met": first <= 2 * warm,
    }


def run_threads(threads: int, args, world, mixed, mlp, pq, scenes) -> dict:
    torch.set_num_threads(threads)
    cr = ConstantRisk(0.03)
    rep = args.repeats
    plan = {
        "constant_risk": time_plans(MPPIPlanner(world, PlannerConfig.paper(), risk=cr), rep),
        "mlp_risk": time_plans(MPPIPlanner(world, PlannerConfig.paper(), risk=mlp), rep),
        "no_risk": time_plans(MPPIPlanner(world, PlannerConfig.paper(w_risk=0.0)), rep),
        "constant_risk_3d_layer": time_plans(MPPIPlanner(mixed, PlannerConfig.paper(), risk=cr), rep),
        "fast_constant_risk": time_plans(MPPIPlanner(world, fast_config(), risk=cr), rep),
        "fast_mlp_risk": time_plans(MPPIPlanner(world, fast_config(), risk=mlp), rep),
    }
    fK = fast_config().K
    evals = []
    for N in (50, 1000, 10000):
        r = max(5, rep if N < 10000 else rep // 4)
        for rname, risk in (("constant", cr), ("mlp", mlp)):
            evals.append({"risk": rname, **evals_per_second(world, N, risk, r)})
            if fK != PlannerConfig.paper().K:
                evals.append({"risk": rname, **evals_per_second(world, N, risk, r, PlannerConfig.paper(N=N, K=fK))})
    mlp_big = [e["trajectories_per_s"] for e in evals if e["risk"] == "mlp" and e["N"] >= 1000]
    mlp_big_cpu = [e["trajectories_per_cpu_s"] or 0.0 for e in evals if e["risk"] == "mlp" and e["N"] >= 1000]
    ratio_evals = {
        str(e["N"]): next(x["median_s"] for x in evals if x["risk"] == "mlp" and x["N"] == e["N"] and x["K"] == e["K"])
        / e["median_s"]
        for e in evals
        if e["risk"] == "constant" and e["K"] == PlannerConfig.paper().K
    }
    out = {"threads": torch.get_num_threads(), "plan": plan, "evaluations": evals}
    out["a_fast_vs_paper"] = target_a(pq, scenes, mlp, args.quality_seeds)
    out["d_first_plan"] = {
        "paper_mlp": first_plan(0, PlannerConfig.paper, mlp, 5),
        "fast_mlp": first_plan(0, fast_config, mlp, 5),
    }
    out["targets"] = {
        "a": {
            "want": "fast() MLP median latency >= 8x lower than paper(), at <= 1.01x median cost",
            "met": out["a_fast_vs_paper"]["met_fast"],
            "speedup": out["a_fast_vs_paper"]["configs"]["fast"]["speedup_vs_paper"],
            "cpu_speedup": out["a_fast_vs_paper"]["configs"]["fast"]["cpu_speedup_vs_paper"],
            "paired_cpu_speedup": out["a_fast_vs_paper"]["configs"]["fast"]["median_paired_cpu_speedup_vs_paper"],
            "cost_ratio_fast_vs_default_geodesic_ref": out["a_fast_vs_paper"]["configs"]["fast"][
                "cost_vs_default_default_ref"
            ],
            "equal_cost_definition": {
                "paper_at_fast_budget_speedup": out["a_fast_vs_paper"]["configs"]["paper_at_fast_budget"][
                    "speedup_vs_paper"
                ],
                "paper_at_fast_budget_cpu_speedup": out["a_fast_vs_paper"]["configs"]["paper_at_fast_budget"][
                    "cpu_speedup_vs_paper"
                ],
                "paper_at_fast_budget_cost_ratio": out["a_fast_vs_paper"]["configs"]["paper_at_fast_budget"][
                    "cost_vs_paper_paper_ref"
                ],
                "met": out["a_fast_vs_paper"]["met_paper_at_fast_budget"],
            },
        },
        "b": {
            "want": ">= 2e6 trajectory evaluations/s (batch + full cost, MLP risk) at N >= 1000",
            "best_mlp_trajectories_per_s": max(mlp_big),
            "best_mlp_trajectories_per_cpu_s": max(mlp_big_cpu),
            "met": max(mlp_big) >= 2e6,
        },
        "c": {
            "want": "MLP cost <= 1.3x ConstantRisk",
            "evals_time_ratio_mlp_over_constant": ratio_evals,
            "plan_ratio_paper": plan["mlp_risk"]["median_ms"] / plan["constant_risk"]["median_ms"],
            "plan_ratio_fast": plan["fast_mlp_risk"]["median_ms"] / plan["fast_constant_risk"]["median_ms"],
        },
        "d": {
            "want": "first plan after construction <= 2x a warm plan (or the compile cost stated)",
            "met": all(v["met"] for v in out["d_first_plan"].values()),
            "compile_cost": "none: the planner is eager (no torch.compile); construction builds the ESDF",
        },
    }
    t = out["targets"]["c"]
    t["met"] = max([*ratio_evals.values(), t["plan_ratio_paper"], t["plan_ratio_fast"]]) <= 1.3
    return out


#: issue 27's A/B: fast() against fast() before the interval clearance and the bound-clearance term
AB_CONFIGS = {
    "fast": lambda **kw: PlannerConfig.fast(**kw),
    "fast_blind": lambda **kw: PlannerConfig.fast(clearance="samples", w_bound=0.0, **kw),
}


def paired_ab(risk, seeds: int, threads: int) -> dict:
    """Paired A/B of ``fast()`` against ``fast()`` with the blind field (issue 27): on every
    in-motion scene of ``benchmarks/planner_quality.py`` (12) and ``seeds`` seeds, the two plan
    the same problem back to back (order alternating), so machine drift hits both alike. Per
    pair the ratio of thread CPU times; reported: the median ratio and the ratio of total CPU,
    with a bootstrap interval over pairs; once for the whole ``plan()`` (recovery included: a
    refused base run pays the ladder) and once with ``recovery=False`` (the cost's own price),
    with each side's feasible share and ladder entries."""
    import planner_quality as pq

    torch.set_num_threads(threads)
    out = {"threads": threads, "seeds": seeds, "configs": {k: repr(v()) for k, v in AB_CONFIGS.items()}}
    for label, extra in (("plan", {}), ("base_run_only", {"recovery": False})):
        rows = []
        for scene in pq.scenes():
            planners = {k: MPPIPlanner(scene.world, make(**extra), risk=risk) for k, make in AB_CONFIGS.items()}
            for p in planners.values():  # untimed first plan: first-call overheads
                p.plan(scene.p0, scene.v0, scene.a0, scene.goal, seed=10**6)
            for s in range(seeds):
                order = list(planners) if s % 2 == 0 else list(reversed(planners))
                row = {"scene": scene.name, "seed": s}
                for k in order:
                    c0 = time.thread_time()
                    r = planners[k].plan(scene.p0, scene.v0, scene.a0, scene.goal, seed=s)
                    row[k] = {
                        "cpu_ms": (time.thread_time() - c0) * 1e3,
                        "feasible": bool(r.feasible),
                        "recovery_entered": len(r.recovery_tried),
                        "failed_checks": list(r.failed_checks),
                    }
                rows.append(row)
        a = np.array([r["fast"]["cpu_ms"] for r in rows])
        b = np.array([r["fast_blind"]["cpu_ms"] for r in rows])
        rng = np.random.default_rng(0)
        idx = rng.integers(0, len(rows), (10000, len(rows)))
        med = np.median(a[idx] / b[idx], axis=1)
        tot = a[idx].sum(1) / b[idx].sum(1)
        out[label] = {
            "pairs": len(rows),
            "median_ratio_fast_over_blind": float(np.median(a / b)),
            "median_ratio_95ci": [float(x) for x in np.quantile(med, [0.025, 0.975])],
            "total_cpu_ratio": float(a.sum() / b.sum()),
            "total_cpu_ratio_95ci": [float(x) for x in np.quantile(tot, [0.025, 0.975])],
            "median_cpu_ms": {"fast": float(np.median(a)), "fast_blind": float(np.median(b))},
            "feasible": {k: sum(r[k]["feasible"] for r in rows) for k in AB_CONFIGS},
            "recovery_entered": {k: sum(r[k]["recovery_entered"] > 0 for r in rows) for k in AB_CONFIGS},
            "rows": rows,
        }
    return out


def main(argv=None) -> int:
    tune_allocator()  # the CLI's process setting: time what its users get (TORCH_MPPI_KEEP_HEAP=0: off)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/planner.json"))
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--threads", default="1,2", help="comma-separated torch.set_num_threads values, measured in turn")
    ap.add_argument("--quality-seeds", type=int, default=3, help="seeds per scene for target (a)")
    ap.add_argument(
        "--risk-checkpoint",
        default=str(ROOT / "checkpoints" / "crazyflie2_mlp"),
        help="risk_models checkpoint of the MLP risk ('standin': a random-weight 2 x 64 MLP)",
    )
    ap.add_argument(
        "--ab",
        action="store_true",
        help="only issue 27's paired A/B: fast() vs fast() with the blind field (--repeats seeds a scene)",
    )
    args = ap.parse_args(argv)
    threads = [int(t) for t in str(args.threads).split(",")]
    torch.manual_seed(0)
    if args.risk_checkpoint == "standin":
        mlp = MLPStandIn()
    else:
        import risk_models

        mlp = risk_models.load(args.risk_checkpoint)
    if args.ab:
        ab = {"benchmark": "planner --ab", "machine": machine_info(), "risk": str(args.risk_checkpoint)}
        ab["by_threads"] = {str(t): paired_ab(mlp, args.repeats, t) for t in threads}
        ab["machine"]["load_average_1min_end"] = os.getloadavg()[0]
        write_json_atomic(Path(args.out), ab)
        for t, r in ab["by_threads"].items():
            for part in ("plan", "base_run_only"):
                print(t, part, json.dumps({k: v for k, v in r[part].items() if k != "rows"}))
        return 0
    world = random_world(0)
    mixed = random_world(0, partial=2)
    pq, scenes = quality_scenes()
    f = fast_config()
    results = {
        "benchmark": "planner",
        "config": "PlannerConfig.paper(): P=2, T=2.5 s, N=50, n_iter=200, K=51",
        "fast": {
            "source": "PlannerConfig.fast()" if hasattr(PlannerConfig, "fast") else f"fallback {FAST_FALLBACK}",
            **{k: (list(v) if isinstance(v, tuple) else v) for k, v in fast_budget().items()},
            "goal_metric": f.goal_metric,
        },
        "risk": (
            "stand-in 2x64 MLP (random weights)" if args.risk_checkpoint == "standin" else str(args.risk_checkpoint)
        ),
        "world": "6 x 4 x 1.5 m, 20 obstacles (benchmarks/planner.py:random_world(seed=0))",
        "machine": machine_info(),
        "by_threads": {str(t): run_threads(t, args, world, mixed, mlp, pq, scenes) for t in threads},
    }
    torch.set_num_threads(threads[0])
    results["cuda"] = evals_cuda(world, mlp)
    results["machine"]["load_average_1min_end"] = os.getloadavg()[0]
    write_json_atomic(Path(args.out), results)
    print(json.dumps({t: r["targets"] for t, r in results["by_threads"].items()}, indent=2))
    print(json.dumps(results["cuda"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
