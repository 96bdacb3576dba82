"""Time to quality of planner configurations (JSON output; never a timed test).

Issue #11, part 1: a fixed scene set, every scene starting *in motion*:

* ``random<s>``: the 6 x 4 x 1.5 m worlds of ``benchmarks/planner.py`` (20 obstacles), flying at
  1 m/s toward the far corner;
* ``gap_after_turn``: flying +x at 1.5 m/s along a wall whose only 0.4 m gap is behind the
  vehicle's left shoulder; the goal lies beyond the wall;
* ``narrow_slot``: flying at 1 m/s toward a wall with a 0.26 m full-height slot, goal behind it;
* ``<family><seed>``: cut from the generated dev courses
  (``sim.courses.generate.generate_course(family, seed, 0.5)``): the course world, a start
  sampled along the cost-to-go route of one leg (``world.cost_to_go(goal).route(leg start)``)
  with a velocity along the route, toward the leg's goal.

For each candidate configuration it plans every scene from several seeds and reports the median
final cost *relative to the best known for the scene*, the infeasible fraction and the median
wall time of ``plan()`` (and its thread CPU time: the preset is chosen by CPU time, which on a
shared machine is what the wall time would be alone). Every final plan is scored with ONE fixed
reference cost -- the reference planner's ``total_cost`` on its K = 51 batch (``PlannerConfig.paper()`` for the
paper-metric block, ``PlannerConfig()`` for the default/geodesic block) -- so configurations with
a different ``K`` (a different quadrature of their own cost) stay comparable. Candidates of one
block differ only in sampling budget (N, n_iter), sigma, lambda and K.

A candidate qualifies in a block when its median relative cost is <= 1.01 x the block baseline's
(``paper`` / ``default``), its infeasible fraction is no higher, and -- the tail, which the median
hides -- its mean relative cost is <= 1.01 x the baseline's. ``chosen`` is the qualifying
candidate of the paper block with the least median CPU time; ``chosen_both_blocks`` the one that
qualifies in both blocks with the least summed CPU time: what ``PlannerConfig.fast()`` ships (its
sampling budget on top of the defaults). ``fast()`` itself, once it exists, joins the default
block. Four rounds of candidates led there (``benchmarks/results/planner_quality_round*.json``).

Usage (one thread; CPU is shared)::

    nice -n 10 python benchmarks/planner_quality.py [--seeds 3] [--risk mlp|constant]
        [--out benchmarks/results/planner_quality.json] [--candidates NAME,NAME,..]
        [--default-candidates NAME,..] [--no-default-block]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from _machine import machine_info
from scenes import random_world

from risk_models.files import write_json_atomic
from torch_mppi import tune_allocator
from torch_mppi.costs import ConstantRisk
from torch_mppi.planner import MPPIPlanner, PlannerConfig
from torch_mppi.world import Box, World

ROOT = Path(__file__).resolve().parents[1]

MLP_CHECKPOINT = ROOT / "checkpoints" / "crazyflie2_mlp"
COURSE_CUTS = (
    ("forest", 0),
    ("forest", 1),
    ("corridor", 0),
    ("corridor", 1),
    ("gates", 0),
    ("gates", 1),
    ("city", 0),
    ("city", 1),
)
CLEAR = 0.06 + 0.02 + 0.05  # a sampled start keeps this clearance [m] (vehicle radius + margin + slack)


@dataclass(frozen=True)
class Scene:
    """One planning problem: a world and a start state in motion toward ``goal``."""

    name: str
    world: World
    p0: tuple
    v0: tuple
    a0: tuple
    goal: tuple

    @property
    def start(self) -> torch.Tensor:
        return torch.tensor([self.p0, self.v0, self.a0], dtype=torch.float32)


def _t(v) -> tuple:
    return tuple(round(float(x), 4) for x in v)


def random_scene(seed: int) -> Scene:
    world = random_world(seed)
    p0, goal = np.array([0.5, 0.5, 0.75]), np.array([5.5, 3.5, 0.75])
    v = (goal - p0) / np.linalg.norm(goal - p0)
    return Scene(f"random{seed}", world, _t(p0), _t(v * 1.0), (0.0, 0.0, 0.0), _t(goal))


def gap_after_turn() -> Scene:
    """Flying +x at 1.5 m/s at y = 1 beside a wall at y = 2 (0.2 m thick) whose 0.4 m gap is
    at x = 1.6, just behind-left of the vehicle at x = 1.2: it must turn left at once."""
    bounds = ((0.0, 0.0, 0.0), (5.0, 4.0, 1.5))
    gx, w = 1.6, 0.4
    left = gx - w / 2
    right = 5.0 - (gx + w / 2)
    world = World(
        [
            Box(center=(left / 2, 2.0, 0.75), size=(left, 0.2, 1.5)),
            Box(center=(gx + w / 2 + right / 2, 2.0, 0.75), size=(right, 0.2, 1.5)),
        ],
        bounds,
    )
    return Scene("gap_after_turn", world, (1.2, 1.0, 0.75), (1.5, 0.0, 0.0), (0.0, 0.0, 0.0), (1.6, 3.3, 0.75))


def narrow_slot() -> Scene:
    """Flying +x at 1 m/s toward a wall at x = 2.5 with a 0.26 m full-height slot at y = 1.3
    (the vehicle is at y = 1.0: off the slot's axis); goal 1.5 m behind the wall."""
    bounds = ((0.0, 0.0, 0.0), (5.0, 3.0, 1.5))
    sy, w = 1.3, 0.26
    lo, hi = sy - w / 2, 3.0 - (sy + w / 2)
    world = World(
        [
            Box(center=(2.5, lo / 2, 0.75), size=(0.2, lo, 1.5)),
            Box(center=(2.5, sy + w / 2 + hi / 2, 0.75), size=(0.2, hi, 1.5)),
        ],
        bounds,
    )
    return Scene("narrow_slot", world, (0.8, 1.0, 0.75), (1.0, 0.0, 0.0), (0.0, 0.0, 0.0), (4.0, 1.5, 0.75))


def course_cut(family: str, seed: int, difficulty: float = 0.5) -> Scene:
    """A scene cut from dev course ``(family, seed)``: leg ``i`` (drawn from the seed), a start
    at 20-60 % of the leg's cost-to-go route with speed U(0.5, 1.5) m/s along the route."""
    from sim.courses.generate import generate_course

    course = generate_course(family, seed, difficulty)
    goals = np.asarray(course.goals, dtype=float)
    rng = np.random.default_rng([11, seed, len(family)])
    world = course.world
    for _ in range(20):
        i = int(rng.integers(len(goals)))
        a = np.asarray(course.start.position, dtype=float) if i == 0 else goals[i - 1]
        goal = goals[i]
        route = world.cost_to_go(tuple(goal)).route(a)
        seg = np.linalg.norm(np.diff(route, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        if cum[-1] < 1.0:
            continue
        s = rng.uniform(0.2, 0.6) * cum[-1]
        p0 = np.array([np.interp(s, cum, route[:, k]) for k in range(3)])
        ahead = np.array([np.interp(min(s + 0.1, cum[-1]), cum, route[:, k]) for k in range(3)])
        d = ahead - p0
        if np.linalg.norm(d) < 1e-6:
            continue
        if float(world.signed_distance(torch.tensor(p0, dtype=torch.float64))) < CLEAR:
            continue
        v0 = d / np.linalg.norm(d) * rng.uniform(0.5, 1.5)
        return Scene(f"{family}{seed}", world, _t(p0), _t(v0), (0.0, 0.0, 0.0), _t(goal))
    raise RuntimeError(f"no start found on course {family} {seed}")


def scenes(n_random: int = 2, cuts=COURSE_CUTS) -> list[Scene]:
    """The fixed scene set (12 scenes by default)."""
    out = [random_scene(s) for s in range(1, n_random + 1)]
    out += [gap_after_turn(), narrow_slot()]
    out += [course_cut(f, s) for f, s in cuts]
    return out


def make_risk(kind: str):
    if kind == "constant":
        return ConstantRisk(0.03)
    import risk_models

    return risk_models.load(str(MLP_CHECKPOINT))


# ---------------------------------------------------------------- candidates
# sampling budget / sigma / lambda / K over a base config; names are stable (they key the JSON)
CANDIDATES: dict[str, dict] = {
    "paper": {},
    "N100x50": dict(N=100, n_iter=50),
    "N200x20": dict(N=200, n_iter=20),
    "N250x16": dict(N=250, n_iter=16),
    "N500x8": dict(N=500, n_iter=8),
    "N500x12": dict(N=500, n_iter=12),
    "N1000x6": dict(N=1000, n_iter=6),
    "N1000x10": dict(N=1000, n_iter=10),
    "N2000x5": dict(N=2000, n_iter=5),
    "N500x8_s0.25": dict(N=500, n_iter=8, sigma=(0.25, 0.25, 0.0)),
    "N500x8_s0.10": dict(N=500, n_iter=8, sigma=(0.10, 0.10, 0.0)),
    "N500x8_l0.05": dict(N=500, n_iter=8, temperature=0.05),
    "N500x8_l0.01": dict(N=500, n_iter=8, temperature=0.01),
    "N500x8_K26": dict(N=500, n_iter=8, K=26),
    "N1000x10_K26": dict(N=1000, n_iter=10, K=26),
    "N1000x6_K26": dict(N=1000, n_iter=6, K=26),
    # round 2 (round 1: lambda 0.01 was the only change that kept the quality at 8 iterations)
    "N250x8_l0.01": dict(N=250, n_iter=8, temperature=0.01),
    "N300x6_l0.01": dict(N=300, n_iter=6, temperature=0.01),
    "N500x6_l0.01": dict(N=500, n_iter=6, temperature=0.01),
    "N500x4_l0.01": dict(N=500, n_iter=4, temperature=0.01),
    "N1000x4_l0.01": dict(N=1000, n_iter=4, temperature=0.01),
    "N250x12_l0.01": dict(N=250, n_iter=12, temperature=0.01),
    "N500x8_l0.005": dict(N=500, n_iter=8, temperature=0.005),
    "N500x8_l0.01_s0.2": dict(N=500, n_iter=8, temperature=0.01, sigma=(0.2, 0.2, 0.0)),
    # round 4 (round 3: at 8 iterations the default config's warm-start + geodesic planner misses
    # gap_after_turn by 40-95 %; more iterations at the same evaluation count)
    "N250x16_l0.01": dict(N=250, n_iter=16, temperature=0.01),
    "N500x12_l0.01": dict(N=500, n_iter=12, temperature=0.01),
    "N300x12_l0.01": dict(N=300, n_iter=12, temperature=0.01),
    "N2x1": dict(N=2, n_iter=1),  # the floor: a plan's fixed cost (validation, exact check, breakdown)
}


# the time a preset is chosen by: the thread's CPU time of plan() (one torch thread), which on a
# shared machine is the wall time the plan would take alone; the wall time is reported next to it
TIME_KEY = "median_cpu_ms"


class Reference:
    """The fixed reference cost of a block: ``ref_config``'s planner ``total_cost`` on its K = 51
    batch, one planner per scene (cached)."""

    def __init__(self, make_config, risk):
        self.make_config, self.risk, self._p = make_config, risk, {}

    def planner(self, scene: Scene) -> MPPIPlanner:
        if scene.name not in self._p:
            self._p[scene.name] = MPPIPlanner(scene.world, self.make_config(), risk=self.risk)
        return self._p[scene.name]

    @torch.inference_mode()
    def cost(self, scene: Scene, waypoints: torch.Tensor) -> float:
        p = self.planner(scene)
        goal = torch.tensor(scene.goal, dtype=p.dtype)
        batch = p.trajectories(waypoints.to(p.dtype).unsqueeze(0), scene.start.to(p.dtype))
        return float(p.total_cost(batch, goal)[0])


def run_candidate(name: str, make_config, sc: list[Scene], seeds: int, risk, ref: Reference) -> list[dict]:
    rows = []
    for i, scene in enumerate(sc):
        planner = MPPIPlanner(scene.world, make_config(), risk=risk)
        if i == 0:  # one untimed plan per candidate: first-call overheads are part of planner.py's (d)
            planner.plan(scene.p0, scene.v0, scene.a0, scene.goal, seed=10**6)
        for s in range(seeds):
            c0 = time.thread_time()
            r = planner.plan(scene.p0, scene.v0, scene.a0, scene.goal, seed=s)
            cpu = time.thread_time() - c0
            rows.append(
                {
                    "candidate": name,
                    "scene": scene.name,
                    "seed": s,
                    "wall_ms": r.wall_time_s * 1e3,
                    "cpu_ms": cpu * 1e3,
                    "feasible": bool(r.feasible),
                    "own_cost": r.cost,
                    "ref_cost": ref.cost(scene, r.waypoints),
                }
            )
    return rows


def summarise(rows: list[dict], names: list[str], baseline: str) -> dict:
    """Per-candidate medians; relative costs are to the best feasible reference cost seen for
    each scene over all candidates and seeds of the block (all plans if none was feasible)."""
    best: dict[str, float] = {}
    for r in rows:
        key = r["scene"]
        feas_best = [x["ref_cost"] for x in rows if x["scene"] == key and x["feasible"]]
        best[key] = min(feas_best) if feas_best else min(x["ref_cost"] for x in rows if x["scene"] == key)
    for r in rows:
        b = best[r["scene"]]
        r["rel_cost"] = r["ref_cost"] / b if b > 0 else float("nan")
    table = {}
    for n in names:
        rs = [r for r in rows if r["candidate"] == n]
        if not rs:
            continue
        table[n] = {
            "median_rel_cost": statistics.median(r["rel_cost"] for r in rs),
            "mean_rel_cost": statistics.fmean(r["rel_cost"] for r in rs),
            "infeasible_fraction": sum(not r["feasible"] for r in rs) / len(rs),
            "median_wall_ms": statistics.median(r["wall_ms"] for r in rs),
            "median_cpu_ms": statistics.median(r["cpu_ms"] for r in rs),
            "plans": len(rs),
        }
    base = table[baseline]
    for t in table.values():
        t["rel_to_baseline_cost"] = t["median_rel_cost"] / base["median_rel_cost"]
        t["speedup_vs_baseline"] = base["median_wall_ms"] / t["median_wall_ms"]
        t["cpu_speedup_vs_baseline"] = base["median_cpu_ms"] / t["median_cpu_ms"]
        t["qualifies"] = (
            t["median_rel_cost"] <= 1.01 * base["median_rel_cost"]
            and t["infeasible_fraction"] <= base["infeasible_fraction"]
        )
        # the tail: the median hides a scene the candidate gets badly wrong (round 3: gap_after_turn)
        t["qualifies_tail"] = t["qualifies"] and t["mean_rel_cost"] <= 1.01 * base["mean_rel_cost"]
    return {"best_ref_cost_per_scene": best, "table": table}


def choose(*tables: dict) -> str | None:
    """The candidate that qualifies (median and tail) in every given block with the least total
    median CPU time over them."""
    ok = [n for n in tables[0] if all(n in t and t[n]["qualifies_tail"] for t in tables)]
    return min(ok, key=lambda n: sum(t[n][TIME_KEY] for t in tables)) if ok else None


def main(argv=None) -> int:
    tune_allocator()  # the CLI's process setting: time what its users get (TORCH_MPPI_KEEP_HEAP=0: off)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--risk", choices=("mlp", "constant"), default="mlp")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--candidates", default=None, help="comma-separated subset of CANDIDATES (paper always included)")
    ap.add_argument("--no-default-block", action="store_true", help="skip the default-config (geodesic) block")
    ap.add_argument(
        "--default-candidates",
        default=None,
        help="comma-separated candidates of the default block (default: the chosen one, N500x8, N1000x10)",
    )
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/planner_quality.json"))
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    names = list(CANDIDATES)
    if args.candidates is not None:
        names = ["paper"] + [n for n in args.candidates.split(",") if n != "paper"]
    for n in names + (
        []
        if args.default_candidates is None
        else [n for n in args.default_candidates.split(",") if n not in ("default", "fast()")]
    ):
        if n not in CANDIDATES:
            ap.error(f"unknown candidate {n!r}; known: {', '.join(CANDIDATES)}")
    risk = make_risk(args.risk)
    t0 = time.perf_counter()
    sc = scenes()
    setup_s = time.perf_counter() - t0
    out = {
        "benchmark": "planner_quality",
        "risk": args.risk,
        "seeds": args.seeds,
        "threads": torch.get_num_threads(),
        "scenes": [
            {"name": s.name, "p0": s.p0, "v0": s.v0, "goal": s.goal, "obstacles": len(s.world.obstacles)} for s in sc
        ],
        "scene_setup_s": setup_s,
        "machine": machine_info(),
        "candidates": {
            n: {k: list(v) if isinstance(v, tuple) else v for k, v in CANDIDATES[n].items()} for n in CANDIDATES
        },
    }

    # block 1: the paper's cost definition (Euclidean goal metric, no warm-start candidates, no recovery)
    ref = Reference(PlannerConfig.paper, risk)
    rows = []
    for n in names:
        rows += run_candidate(n, lambda o=CANDIDATES[n]: PlannerConfig.paper(**o), sc, args.seeds, risk, ref)
        print(f"[paper block] {n}: done", file=sys.stderr, flush=True)
    summary = summarise(rows, names, "paper")
    out["paper_block"] = {
        "base": "PlannerConfig.paper(**candidate)",
        "reference_cost": "PlannerConfig.paper() K=51",
        **summary,
        "rows": rows,
    }
    chosen = choose(summary["table"])
    out["chosen"] = {
        "candidate": chosen,
        "overrides": out["candidates"].get(chosen) if chosen else None,
        "rule": f"least {TIME_KEY} with median rel cost <= 1.01 x paper's, infeasible "
        "fraction <= paper's and mean rel cost <= 1.01 x paper's (the tail)",
    }

    # block 2: the default config (geodesic goal metric, warm-start candidates, recovery) with the same budgets
    if not args.no_default_block:
        extra = (chosen, "N500x8", "N1000x10")
        if args.default_candidates is not None:
            extra = args.default_candidates.split(",")
        dnames = ["default"] + [n for n in extra if n and n not in ("paper", "default", "fast()")]
        dnames = list(dict.fromkeys(dnames))
        if hasattr(PlannerConfig, "fast"):
            dnames.append("fast()")
        dref = Reference(PlannerConfig, risk)
        drows = []
        for n in dnames:
            if n == "default":
                mk = PlannerConfig
            elif n == "fast()":
                mk = PlannerConfig.fast
            else:
                mk = lambda o=CANDIDATES[n]: PlannerConfig(**o)  # noqa: E731
            try:
                drows += run_candidate(n, mk, sc, args.seeds, risk, dref)
            except Exception as e:  # the default planner is being changed concurrently: record, go on
                out.setdefault("default_block_errors", {})[n] = repr(e)
            print(f"[default block] {n}: done", file=sys.stderr, flush=True)
        if any(r["candidate"] == "default" for r in drows):
            out["default_block"] = {
                "base": "PlannerConfig(**candidate)",
                "reference_cost": "PlannerConfig() K=51",
                **summarise(drows, dnames, "default"),
                "rows": drows,
            }
            both = choose(summary["table"], out["default_block"]["table"])
            out["chosen_both_blocks"] = {
                "candidate": both,
                "overrides": out["candidates"].get(both) if both else None,
                "rule": f"qualifies (median and tail) in both blocks, least summed {TIME_KEY}",
            }
    out["machine"]["load_average_1min_end"] = os.getloadavg()[0]
    out["total_s"] = time.perf_counter() - t0
    write_json_atomic(Path(args.out), out)
    print(
        json.dumps(
            {
                "paper_block": out["paper_block"]["table"],
                "chosen": out["chosen"],
                "chosen_both_blocks": out.get("chosen_both_blocks"),
                "default_block": out.get("default_block", {}).get("table"),
            },
            indent=1,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
