"""Side by side with ``pytorch_mppi`` (issue #11, part 4; JSON output, never a timed test).

The peer (``pytorch-mppi==0.9.1``, the ``bench`` extra; not a runtime dependency) solves the same
problem in *control space*: a double integrator (state p, v; input the acceleration a, held
constant over each of ``H`` steps of ``dt = P*T / H``) over the same 5 s horizon, on the same
worlds, with the same cost -- goal, progress, obstacle, flatness and risk -- computed by
torch_mppi's own cost terms: the peer's rollouts become a :class:`TrajectoryBatch` (pos, vel, acc,
jerk of the double integrator at the planner's K = 51 times; jerk = the step change of a over
dt) and the reference planner's ``total_cost`` scores them (its terminal cost; no running cost).
Every final plan of either planner -- our waypoints, the peer's nominal control sequence -- is
scored with that one reference cost (``PlannerConfig.paper()``, K = 51, the shipped MLP risk).

Time to quality, per scene and seed:

* ours: ``plan()`` with the waypoint MPPI at ``N`` samples and budgets ``n_iter`` in
  ``--budgets`` (separate calls; each point is the plan's own time, exact check included);
* the peer: ``command(state, shift_nominal_trajectory=False)`` iterated, the cumulative time of
  the calls (the scoring of the nominal after each call is not timed).

Both give a best-so-far cost vs time curve. The target is ``1.1 x`` the best cost either planner
found on that scene and seed; the result is the first time each curve reaches it and their
ratio. Times are thread CPU times of one torch thread (the machine is shared; the wall times are
recorded next to them).

Fair tuning: the peer's lambda, noise, samples and horizon steps are swept on a tuning subset
(``--tune-scenes``) and the config with the lowest median final cost at a fixed time budget is
used; the whole sweep is in the JSON.

Usage::

    nice -n 10 python benchmarks/peer_mppi.py [--seeds 3] [--out benchmarks/results/peer_mppi.json]
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import statistics
import sys
import time
from pathlib import Path

import planner_quality as pq
import torch
from _machine import machine_info

from risk_models.files import write_json_atomic
from torch_mppi import tune_allocator
from torch_mppi.planner import MPPIPlanner, PlannerConfig
from torch_mppi.trajectory import TrajectoryBatch

ROOT = Path(__file__).resolve().parents[1]

SCENES = ("random1", "gap_after_turn", "narrow_slot", "forest0", "corridor0", "city0")
TUNE_SCENES = ("random1", "gap_after_turn")
PEER_SWEEP = dict(lambda_=(0.02, 0.2, 1.0), noise=(1.0, 3.0), samples=(200, 1000), steps=(25, 50))
U_MAX = 10.0  # |a| per axis [m/s^2] the peer may command (clamped)


class DoubleIntegratorCost:
    """The reference cost of a double-integrator rollout: pos/vel/acc/jerk at the planner's K
    times, the ESDF distance, ``planner.total_cost``."""

    def __init__(self, planner: MPPIPlanner, steps: int, start: torch.Tensor, goal: torch.Tensor):
        c = planner.config
        self.planner, self.goal = planner, goal
        self.dt = c.horizon / steps
        t = planner.sample_times.double()
        j = torch.clamp(torch.floor(t / self.dt).long(), max=steps - 1)
        self.j = j
        self.tau = (t - j.double() * self.dt).to(planner.dtype).view(1, -1, 1)
        self.x0 = torch.cat([start[0], start[1]]).to(planner.dtype)
        self.a_prev0 = start[2].to(planner.dtype)

    def batch(self, states: torch.Tensor, actions: torch.Tensor) -> TrajectoryBatch:
        """``states (N, H, 6)`` (after each step), ``actions (N, H, 3)`` -> a K-point batch."""
        N = states.shape[0]
        actions = _planar(actions)
        x = torch.cat([self.x0.expand(N, 1, 6), states[:, :-1]], dim=1)  # state at the start of each step
        a_prev = torch.cat([self.a_prev0.expand(N, 1, 3), actions[:, :-1]], dim=1)
        xs, a = x[:, self.j], actions[:, self.j]
        p, v = xs[..., :3], xs[..., 3:]
        tau = self.tau
        pos = p + v * tau + 0.5 * a * tau * tau
        vel = v + a * tau
        jerk = (a - a_prev[:, self.j]) / self.dt
        pl = self.planner
        pos = pos.contiguous()
        d = pl.esdf(pos)
        t, w = pl.sample_times, pl.quadrature_weights
        return TrajectoryBatch(pos=pos, vel=vel, acc=a.contiguous(), jerk=jerk, t=t, weights=w, distance=d)

    def __call__(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        # pytorch_mppi passes (M=1, N, H, nx) / (1, N, H, nu)
        return self.planner.total_cost(self.batch(states[0], actions[0]), self.goal)

    def rollout(self, U: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """States ``(1, H, 6)`` of one control sequence ``U (H, 3)``."""
        x, out = self.x0.clone(), []
        for u in U:
            x = dynamics(x.unsqueeze(0), u.unsqueeze(0), self.dt)[0]
            out.append(x)
        return torch.stack(out).unsqueeze(0), _planar(U).unsqueeze(0)

    def score(self, U: torch.Tensor) -> float:
        s, a = self.rollout(U.to(self.planner.dtype))
        return float(self.planner.total_cost(self.batch(s, a), self.goal)[0])


def _planar(u: torch.Tensor) -> torch.Tensor:
    """``(..., 2)`` horizontal accelerations -> ``(..., 3)`` with a_z = 0 (the paper's Sigma has no
    z noise, so neither planner moves vertically); ``(..., 3)`` passes through."""
    if u.shape[-1] == 3:
        return u
    return torch.cat([u, torch.zeros_like(u[..., :1])], dim=-1)


def dynamics(x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
    """Double integrator, exact for a constant acceleration over the step: ``x (N, 6)``, ``u (N, 2 or 3)``."""
    u = _planar(u)
    p, v = x[:, :3], x[:, 3:]
    return torch.cat([p + v * dt + (0.5 * dt * dt) * u, v + u * dt], dim=1)


@torch.inference_mode()
def peer_curve(scene, ref: MPPIPlanner, cfg: dict, seed: int, budget_s: float, max_iter: int = 400) -> dict:
    """The peer's best-so-far reference cost vs cumulative command() time."""
    from pytorch_mppi import MPPI

    start = scene.start
    goal = torch.tensor(scene.goal, dtype=ref.dtype)
    cost = DoubleIntegratorCost(ref, cfg["steps"], start, goal)
    dt = cost.dt
    torch.manual_seed(seed)  # pytorch_mppi samples from the global generator
    sig = torch.eye(2, dtype=ref.dtype) * cfg["noise"] ** 2  # planar input (a_x, a_y), as our Sigma
    ctrl = MPPI(
        lambda x, u: dynamics(x, u, dt),
        lambda x, u: torch.zeros(x.shape[0], dtype=x.dtype),
        6,
        sig,
        num_samples=cfg["samples"],
        horizon=cfg["steps"],
        lambda_=cfg["lambda_"],
        terminal_state_cost=cost,
        u_min=torch.full((2,), -U_MAX),
        u_max=torch.full((2,), U_MAX),
        U_init=torch.zeros(cfg["steps"], 2, dtype=ref.dtype),
    )
    state = cost.x0.clone()
    t_cpu = t_wall = 0.0
    best = float("inf")
    curve = []
    for k in range(max_iter):  # noqa: B007 - k is the iteration count after the loop
        c0, w0 = time.thread_time(), time.perf_counter()
        ctrl.command(state, shift_nominal_trajectory=False)
        t_cpu += time.thread_time() - c0
        t_wall += time.perf_counter() - w0
        best = min(best, cost.score(ctrl.U))
        curve.append((t_cpu, t_wall, best))
        if t_cpu >= budget_s:
            break
    return {"curve": curve, "iterations": k + 1, "final_cost": best}


def ours_curve(scene, ref: MPPIPlanner, risk, N: int, budgets, seed: int, base=PlannerConfig.paper) -> dict:
    """Our planner at ``N`` samples and increasing ``n_iter``: best-so-far cost vs plan time."""
    best, curve = float("inf"), []
    feas = []
    for b in budgets:
        planner = MPPIPlanner(scene.world, base(N=N, n_iter=b), risk=risk)
        planner.plan(scene.p0, scene.v0, scene.a0, scene.goal, seed=10**6)  # untimed warm-up
        c0 = time.thread_time()
        r = planner.plan(scene.p0, scene.v0, scene.a0, scene.goal, seed=seed)
        cpu = time.thread_time() - c0
        rc = _ref_cost(ref, scene, r.waypoints)
        best = min(best, rc)
        feas.append(bool(r.feasible))
        curve.append((cpu, r.wall_time_s, best))
    return {"curve": curve, "budgets": list(budgets), "feasible": feas, "final_cost": best}


@torch.inference_mode()
def _ref_cost(ref: MPPIPlanner, scene, waypoints) -> float:
    goal = torch.tensor(scene.goal, dtype=ref.dtype)
    return float(ref.total_cost(ref.trajectories(waypoints.unsqueeze(0), scene.start), goal)[0])


def time_to(curve, target: float, col: int = 0):
    for row in curve:
        if row[2] <= target:
            return row[col]
    return None


def main(argv=None) -> int:
    tune_allocator()  # the CLI's process setting: time what its users get (TORCH_MPPI_KEEP_HEAP=0: off)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--risk", choices=("mlp", "constant"), default="mlp")
    ap.add_argument(
        "--ours-config",
        choices=("paper", "anytime"),
        default="paper",
        help="our preset: paper() at --ours-N / --ours-temperature, or the anytime() preset (issue 22; "
        "its adaptive loop, n_iter = the budget as its iteration cap)",
    )
    ap.add_argument(
        "--ours-N",
        type=int,
        default=None,
        help="our samples per iteration (default: 250, fast()'s; anytime: its preset's 150)",
    )
    ap.add_argument(
        "--ours-temperature", type=float, default=None, help="our lambda (default 0.01: fast()'s and anytime()'s)"
    )
    ap.add_argument("--budgets", default="1,2,4,8,16,32,64")
    ap.add_argument("--peer-budget-s", type=float, default=0.5, help="CPU seconds per peer run")
    ap.add_argument("--tune-budget-s", type=float, default=0.25, help="CPU seconds per peer run in the sweep")
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--tune-scenes", default=",".join(TUNE_SCENES))
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/peer_mppi.json"))
    ap.add_argument("--resummarise", action="store_true", help="recompute the summary of --out's rows only")
    args = ap.parse_args(argv)
    if args.ours_N is None:
        args.ours_N = PlannerConfig.anytime().N if args.ours_config == "anytime" else 250
    if args.ours_temperature is None:
        args.ours_temperature = 0.01
    if args.ours_N < 1 or not args.ours_temperature > 0:
        ap.error(f"--ours-N must be >= 1 and --ours-temperature > 0, got {args.ours_N}, {args.ours_temperature}")
    preset = PlannerConfig.anytime if args.ours_config == "anytime" else PlannerConfig.paper
    if args.resummarise:
        d = json.loads(Path(args.out).read_text())
        d["summary"] = summary(d["rows"])
        write_json_atomic(Path(args.out), d)
        print(json.dumps(d["summary"], indent=1))
        return 0
    torch.set_num_threads(1)
    import pytorch_mppi

    risk = pq.make_risk(args.risk)
    want = args.scenes.split(",")
    tune = args.tune_scenes.split(",")
    allsc = {s.name: s for s in pq.scenes()}
    refs = {n: MPPIPlanner(allsc[n].world, PlannerConfig.paper(), risk=risk) for n in set(want) | set(tune)}
    out = {
        "benchmark": "peer_mppi",
        "peer": f"pytorch_mppi {getattr(pytorch_mppi, '__version__', '0.9.1')}",
        "risk": args.risk,
        "threads": 1,
        "seeds": args.seeds,
        "reference_cost": "PlannerConfig.paper() total_cost, K=51 (goal, progress, obstacle, flatness, risk)",
        "peer_problem": "double integrator, state (p, v), input (a_x, a_y) (a_z = 0, like our Sigma_z = 0), "
        "H steps over 5 s, u clamped to +-10 m/s^2",
        "ours": f"PlannerConfig.{args.ours_config}(N={args.ours_N}, temperature={args.ours_temperature}, n_iter=b), "
        f"b in {args.budgets}",
        "time": "thread CPU time of one torch thread (wall time recorded next to it)",
        "machine": machine_info(),
    }
    # fair tuning: the sweep
    sweep = []
    for lam, noise, n, h in itertools.product(*PEER_SWEEP.values()):
        cfg = dict(lambda_=lam, noise=noise, samples=n, steps=h)
        costs = [peer_curve(allsc[s], refs[s], cfg, 0, args.tune_budget_s)["final_cost"] for s in tune]
        sweep.append({**cfg, "final_costs": dict(zip(tune, costs))})
        print("[sweep]", json.dumps(sweep[-1]), file=sys.stderr, flush=True)
    # rank by the mean over tuning scenes of cost / the best cost any config reached there
    best_t = {s: min(r["final_costs"][s] for r in sweep) for s in tune}
    for r in sweep:
        r["score"] = statistics.fmean(r["final_costs"][s] / best_t[s] for s in tune)
    peer_cfg = min(sweep, key=lambda r: r["score"])
    peer_cfg = {k: peer_cfg[k] for k in PEER_SWEEP}
    out["peer_sweep"] = {
        "grid": {k: list(v) for k, v in PEER_SWEEP.items()},
        "budget_cpu_s": args.tune_budget_s,
        "scenes": tune,
        "rows": sweep,
        "chosen": peer_cfg,
    }
    budgets = [int(b) for b in args.budgets.split(",")]
    rows = []
    for name in want:
        sc = allsc[name]
        for seed in range(args.seeds):
            ours = ours_curve(
                sc,
                refs[name],
                risk,
                args.ours_N,
                budgets,
                seed,
                base=lambda **kw: preset(temperature=args.ours_temperature, **kw),
            )
            peer = peer_curve(sc, refs[name], peer_cfg, seed, args.peer_budget_s)
            best = min(ours["final_cost"], peer["final_cost"])
            target = 1.1 * best
            to, tp = time_to(ours["curve"], target), time_to(peer["curve"], target)
            rows.append(
                {
                    "scene": name,
                    "seed": seed,
                    "best_cost": best,
                    "target": target,
                    "ours_final": ours["final_cost"],
                    "peer_final": peer["final_cost"],
                    "ours_time_to_target_s": to,
                    "peer_time_to_target_s": tp,
                    "ours_wall_to_target_s": time_to(ours["curve"], target, 1),
                    "peer_wall_to_target_s": time_to(peer["curve"], target, 1),
                    "ratio_peer_over_ours": (tp / to) if (to and tp) else None,
                    "ours_curve": ours["curve"],
                    "ours_feasible": ours["feasible"],
                    "peer_curve": peer["curve"],
                    "peer_iterations": peer["iterations"],
                }
            )
            print(
                "[run]",
                json.dumps({k: v for k, v in rows[-1].items() if not k.endswith("curve")}),
                file=sys.stderr,
                flush=True,
            )
    out["rows"] = rows
    out["summary"] = summary(rows)
    out["machine"]["load_average_1min_end"] = os.getloadavg()[0]
    write_json_atomic(Path(args.out), out)
    print(json.dumps({"peer_chosen": peer_cfg, "summary": out["summary"]}, indent=1))
    return 0


def summary(rows: list[dict]) -> dict:
    """Medians over runs; a planner that never reaches the target within its budget is censored:
    ``median_ratio_lower_bound`` counts a run the peer never finished as peer budget / our time
    (a lower bound of its ratio) and a run we never finished as 0 (conservative)."""
    ratios = [r["ratio_peer_over_ours"] for r in rows if r["ratio_peer_over_ours"] is not None]
    lb = []
    for r in rows:
        to, tp = r["ours_time_to_target_s"], r["peer_time_to_target_s"]
        if to is None:
            lb.append(0.0)
        elif tp is None:
            lb.append(r["peer_curve"][-1][0] / to)
        else:
            lb.append(tp / to)
    return {
        "runs": len(rows),
        "ours_reached": sum(r["ours_time_to_target_s"] is not None for r in rows),
        "peer_reached": sum(r["peer_time_to_target_s"] is not None for r in rows),
        "median_ours_time_to_target_s": _med([r["ours_time_to_target_s"] for r in rows]),
        "median_peer_time_to_target_s": _med([r["peer_time_to_target_s"] for r in rows]),
        "median_ratio_peer_over_ours_both_reached": statistics.median(ratios) if ratios else None,
        "both_reached": len(ratios),
        "median_ratio_lower_bound": statistics.median(lb) if lb else None,
        "median_cost_ratio_peer_over_ours": statistics.median(r["peer_final"] / r["ours_final"] for r in rows),
        "per_scene_median_cost_ratio_peer_over_ours": {
            n: statistics.median(r["peer_final"] / r["ours_final"] for r in rows if r["scene"] == n)
            for n in dict.fromkeys(r["scene"] for r in rows)
        },
        "note": "time = thread CPU s; a planner that never reaches the target within its budget has time None "
        "(peer: --peer-budget-s of command() calls; ours: the largest --budgets)",
    }


def _med(xs):
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


if __name__ == "__main__":
    sys.exit(main())
