"""Can F flights' MPPI samples be costed as one ``(F*N)`` batch, bit for bit? (issue 31, item 3 probe)

For each planner of ``--planners`` this builds F plans on one course (different starts, goals and
noise seeds), each with its own :class:`~torch_mppi.cost_model.PlanCost` (its start, goal, risk
fold), and draws each flight's ``N`` waypoint samples as :func:`torch_mppi.mppi.mppi` does
(straight-line mean plus ``sigma``-scaled noise, sample 0 the mean). Then, per flight ``f``:

* **alone**: ``cost_f(W_f)``, the planner's hot path on the flight's ``(N, P, 3)`` samples;
* **fused**: ``cost_f(W)`` on all F flights' samples concatenated, ``(F*N, P, 3)``, sliced back to
  the flight's rows ``f*N:(f+1)*N`` (the other rows are costed under ``f``'s context and
  ignored). Every per-plan input (start, goal, fold) enters the hot path as a per-column value,
  so a fused implementation that substitutes each flight's values column by column runs the
  same ops on the same numbers; what this isolates is whether any op's result for a column
  depends on the batch's size or on the column's offset in it.

Finding on this machine (docs/results/issue31/fused_planning.md): bitwise equal except with the
``risk`` planner's MLP, whose output ``softplus`` (a transcendental: vectorised body, scalar
tail) rounds a flight's last few samples differently when they sit inside the fused vector body;
one ``softplus`` call per flight's row block restores bit identity.

The per-sample costs are compared bitwise; where they differ the script compares the stages
(the sample product, the clearance, each integrand group, the quadrature product) to name the
first op that differs, and bounds the difference (max abs / rel). It also checks the MPPI update
of a fused batch (softmax per flight over ``(F, N)``, the weighted noise sum as one ``bmm``) and
times F separate cost calls against one fused call, interleaved, in one process. Usage::

    PYTHONPATH=. python benchmarks/fused_planning.py [--course tests/data/small_loop.toml]
        [--planners risk,no-risk,vmax-linear,inflate] [--flights 2,3,4,5,6,7,8] [--timing 1,2,4,8]
        [--draws 4] [--reps 30] [--out docs/results/issue31/fused_planning.json]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
STARTS = [(0.5, 0.5, 0.5), (2.5, 0.5, 0.6), (2.5, 2.5, 0.4), (0.5, 2.5, 0.5), (1.5, 0.4, 0.5), (2.6, 1.5, 0.7)]
STARTS += [(1.5, 2.6, 0.3), (0.4, 1.5, 0.8)]


def flights(course, planner, F: int, draws: int, seed0: int):
    """F flights: ``(cost, waypoints (draws, N, P, 3))`` with distinct starts, goals and seeds."""
    c = planner.config
    goals = [torch.tensor(g, dtype=planner.dtype) for g in course.goals]
    out = []
    for f in range(F):
        g = torch.Generator().manual_seed(seed0 + f)
        p0 = torch.tensor(STARTS[f % len(STARTS)], dtype=planner.dtype)
        v0 = torch.randn(3, generator=g, dtype=planner.dtype) * 0.5
        a0 = torch.randn(3, generator=g, dtype=planner.dtype) * 0.5
        goal = goals[(f + 1) % len(goals)]
        start = torch.stack([p0, v0, a0])
        cost = planner.plan_cost(planner.context(start, goal))
        s = torch.linspace(1.0 / c.P, 1.0, c.P, dtype=planner.dtype).unsqueeze(1)
        R0 = p0 + s * (goal - p0)  # (P, 3) the straight line
        eps = torch.randn(draws, c.N, c.P, 3, generator=g, dtype=planner.dtype) * torch.tensor(c.sigma)
        eps[:, 0] = 0.0
        out.append((cost, R0 + eps))
    return out


def stages(cost, waypoints: torch.Tensor) -> dict[str, torch.Tensor]:
    """The hot path's stages of ``waypoints`` as sample-major ``(N, ...)`` tensors (copies)."""
    s = cost.samples(waypoints)
    out = {"samples (bmm A@B)": s.X.permute(2, 0, 1).clone(), "clearance": s.distance.t().clone()}
    for i, (rep, _) in enumerate(cost.model.groups):
        I = rep.prepare(cost.context)(s)
        out[f"integrand {i} ({rep.name})"] = I.t().clone()
    out["total (mv)"] = cost.total(s).clone()
    return out


def diff(a: torch.Tensor, b: torch.Tensor) -> dict:
    """Bitwise equality and the max abs / rel difference of ``a`` and ``b``."""
    same = bool(torch.equal(a, b)) or bool(((a == b) | (a.isnan() & b.isnan())).all())
    d = (a.double() - b.double()).abs()
    d = torch.where(a.isfinite() & b.isfinite(), d, torch.zeros_like(d))
    rel = d / b.double().abs().clamp(min=1e-30)
    return {"bitwise": same, "max_abs": float(d.max()), "max_rel": float(rel.max()), "n_diff": int((a != b).sum())}


def compare(course, planner, F: int, draws: int) -> dict:
    """Alone vs fused per-sample costs (and stages where they differ) for F flights."""
    fl = flights(course, planner, F, draws, seed0=100 * F)
    N = planner.config.N
    worst = {"bitwise": True, "max_abs": 0.0, "max_rel": 0.0, "n_diff": 0}
    first_op, rows = None, set()
    for k in range(draws):
        W = torch.cat([w[k] for _, w in fl])
        for f, (cost, w) in enumerate(fl):
            alone = cost(w[k]).clone()
            fused = cost(W)[f * N : (f + 1) * N].clone()
            d = diff(fused, alone)
            rows.update((fused != alone).nonzero().flatten().tolist())
            worst = {
                "bitwise": worst["bitwise"] and d["bitwise"],
                "max_abs": max(worst["max_abs"], d["max_abs"]),
                "max_rel": max(worst["max_rel"], d["max_rel"]),
                "n_diff": worst["n_diff"] + d["n_diff"],
            }
            if not d["bitwise"] and first_op is None:
                sa, sf = stages(cost, w[k]), stages(cost, W)
                for name in sa:
                    if not diff(sf[name][f * N : (f + 1) * N], sa[name])["bitwise"]:
                        first_op = name
                        break
    return {
        "planner": planner_name(planner),
        "F": F,
        "N": N,
        "draws": draws,
        **worst,
        "first_differing_op": first_op,
        "differing_sample_indices": sorted(rows),
    }


def update_check(F: int, N: int, P: int, temperature: float, seed: int) -> dict:
    """The MPPI update of a fused batch: softmax over ``(F, N)`` per row and the weighted noise
    sum as one ``bmm``, against each flight's own ``softmax`` and ``w @ eps`` (mppi.py)."""
    g = torch.Generator().manual_seed(seed)
    S = torch.rand(F, N, generator=g) * 50.0
    eps = torch.randn(F, N, P * 3, generator=g) * 0.15
    inv_lam = -1.0 / temperature
    wf = torch.softmax(S * inv_lam, dim=1)
    uf = torch.bmm(wf.unsqueeze(1), eps).squeeze(1)
    w_same = all(torch.equal(wf[f], torch.softmax(S[f] * inv_lam, dim=0)) for f in range(F))
    u_alone = torch.stack([torch.softmax(S[f] * inv_lam, dim=0) @ eps[f] for f in range(F)])
    return {"F": F, "softmax_bitwise": w_same, "update_bmm": diff(uf, u_alone)}


def gemm_check(F: int, N: int, k: int, H: int, seed: int) -> dict:
    """``addmm(b, A, B)`` of ``A (F*N, k)`` against each ``(N, k)`` block alone: the rows (index
    within a block) whose results differ bitwise (the MLP's layers are such products)."""
    g = torch.Generator().manual_seed(seed)
    A, B, b = torch.randn(F * N, k, generator=g), torch.randn(k, H, generator=g), torch.randn(H, generator=g)
    big = torch.addmm(b, A, B)
    rows: set[int] = set()
    for f in range(F):
        alone = torch.addmm(b, A[f * N : (f + 1) * N], B)
        rows.update((alone != big[f * N : (f + 1) * N]).any(1).nonzero().flatten().tolist())
    return {"F": F, "N": N, "k": k, "H": H, "bitwise": not rows, "differing_rows": sorted(rows)}


def softplus_calls(fn, *args):
    """``fn(*args)`` with every ``torch.nn.functional.softplus`` call recorded: ``[(input, kwargs,
    result)]`` (copies)."""
    calls, softplus = [], torch.nn.functional.softplus

    def recording(x, **kw):
        out = softplus(x, **kw)
        calls.append((x.clone(), kw, out.clone()))
        return out

    torch.nn.functional.softplus = recording
    try:
        fn(*args)
    finally:
        torch.nn.functional.softplus = softplus
    return calls


def softplus_check(course, planner, F: int, seed0: int) -> dict:
    """In situ, the MLP's output ``softplus`` (the op that breaks bit identity, module doc) on a
    flight's samples alone and inside the fused batch (building the samples folds ``d_hat``: the
    clearance's need reads it): whether its inputs agree, the sample rows whose outputs differ
    fused (sliced), and with one call per flight's row block of the fused input."""
    fl = flights(course, planner, F, 1, seed0)
    N = planner.config.N
    W = torch.cat([w[0] for _, w in fl])
    rows = []
    for f, (cost, w) in enumerate(fl):
        alone, fused = softplus_calls(cost.samples, w[0]), softplus_calls(cost.samples, W)
        for (x, kw, r), (fx, _, fr) in zip(alone, fused):
            block = torch.nn.functional.softplus(fx[f * N : (f + 1) * N], **kw)
            rows.append(
                {
                    "flight": f,
                    "shape": list(x.shape),
                    "inputs_equal": bool(torch.equal(x, fx[f * N : (f + 1) * N])),
                    "fused_differing_rows": (fr[f * N : (f + 1) * N] != r).any(1).nonzero().flatten().tolist(),
                    "per_block_differing_rows": (block != r).any(1).nonzero().flatten().tolist(),
                    "max_rel": diff(fr[f * N : (f + 1) * N], r)["max_rel"],
                }
            )
    return {"F": F, "N": N, "calls": rows}


def timing(course, planner, Fs, reps: int) -> list[dict]:
    """Median time of F separate ``(N,)`` cost calls vs one ``(F*N,)`` call (interleaved)."""
    rows = []
    N = planner.config.N
    for F in Fs:
        fl = flights(course, planner, F, 1, seed0=7)
        W = torch.cat([w[0] for _, w in fl])
        outs = [torch.empty(N) for _ in fl]
        out_all = torch.empty(F * N)
        fused_cost = fl[0][0]
        for cost, w in fl:  # warm the buffers
            cost(w[0], out=outs[0])
        fused_cost(W, out=out_all)
        sep, fus = [], []
        for _ in range(reps):
            t0 = time.perf_counter()
            for (cost, w), o in zip(fl, outs):
                cost(w[0], out=o)
            t1 = time.perf_counter()
            fused_cost(W, out=out_all)
            t2 = time.perf_counter()
            sep.append(t1 - t0)
            fus.append(t2 - t1)
        ms, mf = statistics.median(sep) * 1e3, statistics.median(fus) * 1e3
        rows.append(
            {"planner": planner_name(planner), "F": F, "N": N, "separate_ms": ms, "fused_ms": mf, "speedup": ms / mf}
        )
    return rows


_NAMES: dict[int, str] = {}


def planner_name(planner) -> str:
    return _NAMES.get(id(planner), repr(planner))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--course", default=str(ROOT / "tests" / "data" / "small_loop.toml"))
    ap.add_argument("--planners", default="risk,no-risk,vmax-linear,inflate")
    ap.add_argument("--flights", default="2,3,4,5,6,7,8")
    ap.add_argument("--timing", default="1,2,4,8")
    ap.add_argument("--draws", type=int, default=4)
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--out", default=str(ROOT / "docs" / "results" / "issue31" / "fused_planning.json"))
    args = ap.parse_args(argv)

    from risk_models.files import write_json_atomic
    from sim.courses import load
    from sim.loop.planners import make_planner
    from torch_mppi.planner import PlannerConfig

    torch.set_num_threads(1)
    course = load(args.course)
    config = PlannerConfig.fast()
    parity, times, updates, gemms, heads = [], [], [], [], []
    with torch.inference_mode():
        for name in [p for p in args.planners.split(",") if p]:
            planner = make_planner(name, course, config)
            _NAMES[id(planner)] = name
            for F in [int(f) for f in args.flights.split(",") if f]:
                parity.append(compare(course, planner, F, args.draws))
                print(parity[-1], flush=True)
            if name == "risk":
                heads += [softplus_check(course, planner, F, seed0=100 * F) for F in (3, 8)]
            times += timing(course, planner, [int(f) for f in args.timing.split(",") if f], args.reps)
            print(times[-len(args.timing.split(",")) :], flush=True)
        for F in [int(f) for f in args.flights.split(",") if f]:
            updates.append(update_check(F, config.N, config.P, config.temperature, seed=F))
            for k, H in ((121, 64), (64, 64), (64, 6), (64, 1), (64, 16)):
                gemms.append(gemm_check(F, config.N, k, H, seed=F))
    doc = {
        "command": " ".join(
            ["PYTHONPATH=. python benchmarks/fused_planning.py", *(sys.argv[1:] if argv is None else argv)]
        ),
        "course": Path(args.course).name,
        "config": "PlannerConfig.fast()",
        "machine": {"platform": platform.platform(), "torch": torch.__version__, "threads": 1},
        "load_average_at_end": list(os.getloadavg()),
        "parity": parity,
        "update": updates,
        "gemm": gemms,
        "softplus": heads,
        "timing": times,
    }
    write_json_atomic(args.out, doc)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
