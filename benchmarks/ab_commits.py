"""Paired A/B of ``plan()`` between two checkouts of this repository (a refactor must be no slower).

    git worktree add /tmp/base <commit>
    python benchmarks/ab_commits.py --a /tmp/base --b . --rounds 12 --plans 20 --out ab.json

Each round runs, in a fresh process per checkout and in alternating order (ABBA...), the same
``plans`` plans of the ``risk`` planner (``fast()``, the shipped tube, one thread) on the
benchmarks' random world from the same starts and seeds, and records each plan's CPU time
(``time.thread_time``: another process's load barely moves it). The result is the median over
rounds of the per-round ratio of median plan times (B / A), with a percentile bootstrap over
rounds, and whether both checkouts gave the same plans (a hash of the waypoints).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

CHILD = r"""
import hashlib, json, sys, time
import numpy as np, torch
torch.set_num_threads(1)
sys.path.insert(0, "benchmarks")
try:
    from scenes import random_world
except ImportError:  # a checkout from before benchmarks/scenes.py
    from planner import random_world
import risk_models
from torch_mppi.planner import MPPIPlanner, PlannerConfig
world = random_world(0)
risk = risk_models.load("checkpoints/crazyflie2_mlp")
planner = MPPIPlanner(world, PlannerConfig.fast(), risk=risk)
rng = np.random.default_rng(1)
starts = [(0.5 + 0.3 * rng.random(), 0.5 + 0.3 * rng.random(), 0.75) for _ in range(PLANS)]
planner.plan(starts[0], (0, 0, 0), (0, 0, 0), (5.5, 3.5, 0.75), seed=0)  # warm-up: the goal's field
times, h = [], hashlib.sha256()
for i, s in enumerate(starts):
    t0 = time.thread_time()
    r = planner.plan(s, (0.5, 0.2, 0.0), (0, 0, 0), (5.5, 3.5, 0.75), seed=i)
    times.append(time.thread_time() - t0)
    h.update(r.waypoints.numpy().tobytes())
print(json.dumps({"times": times, "hash": h.hexdigest()[:16]}))
"""


def _run(root: Path, plans: int) -> dict:
    env = {**os.environ, "PYTHONPATH": str(root), "OMP_NUM_THREADS": "1"}
    code = CHILD.replace("PLANS", str(plans))
    out = subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--a", type=Path, required=True, help="the baseline checkout")
    ap.add_argument("--b", type=Path, default=Path("."), help="the checkout under test (default: this one)")
    ap.add_argument("--rounds", type=int, default=12)
    ap.add_argument("--plans", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    ratios, hashes, med = [], set(), {"a": [], "b": []}
    for k in range(args.rounds):
        order = ("a", "b") if k % 2 == 0 else ("b", "a")
        got = {}
        for side in order:
            got[side] = _run(getattr(args, side).resolve(), args.plans)
            med[side].append(float(np.median(got[side]["times"])))
            hashes.add((side, got[side]["hash"]))
        ratios.append(med["b"][-1] / med["a"][-1])
        print(f"round {k}: a {med['a'][-1] * 1e3:.1f} ms, b {med['b'][-1] * 1e3:.1f} ms, b/a {ratios[-1]:.3f}")
    r = np.asarray(ratios)
    rng = np.random.default_rng(args.seed)
    boot = np.median(rng.choice(r, size=(10_000, len(r)), replace=True), axis=1)
    same = len({h for _, h in hashes}) == 1
    doc = {
        "command": "python benchmarks/ab_commits.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "a": str(args.a),
        "b": str(args.b),
        "rounds": args.rounds,
        "plans_per_round": args.plans,
        "median_plan_cpu_ms": {"a": float(np.median(med["a"]) * 1e3), "b": float(np.median(med["b"]) * 1e3)},
        "ratio_b_over_a": float(np.median(r)),
        "ci95": [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))],
        "same_plans": same,
    }
    print(json.dumps(doc, indent=1))
    if args.out:
        tmp = args.out.with_suffix(args.out.suffix + ".tmp")
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
        tmp.replace(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
