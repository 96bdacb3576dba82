"""Does one ``(F*N)`` sample batch pay for the planners a suite flies together? (issue 31, item 3;
JSON output, never a timed test)

A suite's lockstep group is one course's *different* planners (``risk``, ``no-risk``,
``vmax-linear``, ...), so their cost terms, estimators and goal fields differ and only the
planner-independent part of a cost call can be shared: the samples (one ``(3, 4K, P+3) @ (P+3,
F*N)`` product with per-flight start rows) and the clearance the terms read
(:class:`~torch_mppi.clearance.IntervalClearance`, each column refined below its own planner's
need). This script times, for the planners of ``--planners`` on one course (each its own start,
goal, noise seed and need, drawn as :mod:`benchmarks.fused_planning` draws them), interleaved in
one process (in a shuffled order each round):

* ``separate``: each flight's samples and clearance, as its planner computes them
  (:func:`torch_mppi.cost_model.build_samples` with the plan's need);
* ``fused``: what a fused cost call would do -- one product of all flights' samples with
  per-column starts, each flight's block copied out contiguously (its own cost terms read it: a
  strided view would change the bits of their vectorised loops, ``fused_planning.md``), each
  flight's need computed on its block, one clearance call with per-column needs, each flight's
  distances copied out;
* ``fused, ideal``: the fused product and clearance alone, the needs given, nothing copied (a
  lower bound of what fusing costs);
* ``cost calls``: each flight's whole cost call (samples, clearance and its terms), for scale.

It also checks that the fused distances equal each flight's own, column by column (bitwise, or
the largest difference). Usage::

    PYTHONPATH=. python benchmarks/fused_mixed.py [--course tests/data/small_loop.toml]
        [--planners risk,no-risk,vmax-linear,inflate,risk-rescaled,speed-tube] [--reps 60]
        [--out docs/results/issue31/fused_mixed.json]
"""

from __future__ import annotations

import argparse
import os
import platform
import random
import statistics
import sys
import time
from pathlib import Path

import torch

from torch_mppi.samples import Samples

ROOT = Path(__file__).resolve().parents[1]


class Mixed(Samples):
    """Every flight's samples side by side (columns ``o_f .. o_f + N_f``), each block from its own
    flight's start: the sample product and the grid coordinates with per-column start rows."""

    @classmethod
    def of(cls, costs, waypoints) -> Mixed:
        c0 = costs[0].context
        Ns = [w.shape[0] for w in waypoints]
        W = torch.cat(waypoints)
        N, P = W.shape[0], W.shape[1]
        A = costs[0]._A  # the planner's float32 sample map (equal for every planner of one config)
        B = torch.empty(3, P + 3, N, dtype=W.dtype)
        for (o, n), c in zip(_blocks(Ns), costs):
            B[:, :3, o : o + n] = c.context.start.t().unsqueeze(-1)
        B[:, 3:] = W.permute(2, 1, 0)
        s = cls(torch.bmm(A.expand(3, -1, -1), B), W, None, A, c0.t, c0.weights)
        s.starts, s.Ns = [c.context.start for c in costs], Ns
        return s

    def grid_coords(self, scale, offset):
        d, P, N = scale.shape[0], self.waypoints.shape[1], self.N
        B = self.X.new_empty((P + 3, N, d))
        for (o, n), st in zip(_blocks(self.Ns), self.starts):
            sp = st[:, :d] * scale
            sp[0] += offset
            B[:3, o : o + n] = sp.unsqueeze(1)
        torch.addcmul(offset, self.waypoints[:, :, :d].transpose(0, 1), scale, out=B[3:])
        return torch.mm(self._A[: self.K], B.view(P + 3, N * d)).view(self.K, N, d)


def _blocks(Ns):
    """``(offset, size)`` of each flight's columns."""
    o = 0
    for n in Ns:
        yield o, n
        o += n


def _need(cost, samples, n: int) -> torch.Tensor:
    """A flight's need on its own samples as an ``(n,)`` tensor (what its clearance refines below)."""
    need = cost._need(samples) if cost._need is not None else cost._esdf.radius + cost._esdf.refine_below
    return need if torch.is_tensor(need) else torch.full((n,), float(need), dtype=samples.X.dtype)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--course", default=str(ROOT / "tests" / "data" / "small_loop.toml"))
    ap.add_argument("--planners", default="risk,no-risk,vmax-linear,inflate,risk-rescaled,speed-tube")
    ap.add_argument("--reps", type=int, default=60)
    ap.add_argument("--out", default=str(ROOT / "docs" / "results" / "issue31" / "fused_mixed.json"))
    args = ap.parse_args(argv)

    from fused_planning import flights  # the sibling script (benchmarks/ is on sys.path)

    from risk_models.files import write_json_atomic
    from sim.courses import load
    from sim.loop.planners import make_planner
    from torch_mppi.cost_model import build_samples
    from torch_mppi.planner import PlannerConfig

    torch.set_num_threads(1)
    course = load(args.course)
    names = [n for n in args.planners.split(",") if n]
    planners = [make_planner(n, course, PlannerConfig.fast()) for n in names]
    drawn = [flights(course, p, 1, 1, seed0=7 + i)[0] for i, p in enumerate(planners)]
    costs, W = [c for c, _ in drawn], [w[0] for _, w in drawn]
    Ns = [w.shape[0] for w in W]

    def separate():
        return [
            build_samples(c._A, c._esdf, c.context.start, w, c.context.t, c.context.weights, c._workspace, c._need)
            for c, w in zip(costs, W)
        ]

    def fused():
        """What a fused cost call would do: one product, each flight's block copied out (its own
        terms read it), its need on that block, one clearance, each flight's distances copied out."""
        s = Mixed.of(costs, W)
        own = [
            Samples(s.X[:, :, o : o + n].contiguous(), w, c.context.start, c._A, c.context.t, c.context.weights)
            for (o, n), c, w in zip(_blocks(Ns), costs, W)
        ]
        need = torch.cat([_need(c, f, n) for c, f, n in zip(costs, own, Ns)])
        s.distance = costs[0]._esdf.time_major(s, need)
        for f, (o, n) in zip(own, _blocks(Ns)):
            f.distance = s.distance[:, o : o + n].contiguous()
        return s

    given = {}  # the needs, computed once outside the clock (the ideal case below)

    def fused_ideal():
        """The fused product and clearance alone: needs given, nothing copied (a lower bound)."""
        s = Mixed.of(costs, W)
        s.distance = costs[0]._esdf.time_major(s, given["need"])
        return s

    def cost_calls():
        return [c(w) for c, w in zip(costs, W)]

    with torch.inference_mode():
        alone = [s.distance.clone() for s in separate()]
        together = fused().distance
        given["need"] = torch.cat(
            [
                _need(c, Samples.build(c._A, c.context.start, w, c.context.t, c.context.weights), n)
                for c, w, n in zip(costs, W, Ns)
            ]
        )
        worst, same = 0.0, True
        for d, (o, n) in zip(alone, _blocks(Ns)):
            part = together[:, o : o + n]
            same = same and torch.equal(part, d)
            worst = max(worst, float((part.double() - d.double()).abs().max()))
        runs = {"separate": separate, "fused": fused, "fused, ideal": fused_ideal, "cost calls": cost_calls}
        times = {k: [] for k in runs}
        load0 = os.getloadavg()[0]
        order = random.Random(0)  # a shuffled order each round: no variant always follows another
        for _ in range(args.reps):
            keys = list(runs)
            order.shuffle(keys)
            for k in keys:
                fn = runs[k]
                t = time.perf_counter()
                fn()
                times[k].append(time.perf_counter() - t)
    med = {k: statistics.median(v) * 1e3 for k, v in times.items()}
    doc = {
        "command": "PYTHONPATH=. python benchmarks/fused_mixed.py " + " ".join(argv or sys.argv[1:]),
        "machine": f"{platform.machine()}, torch {torch.__version__}, 1 torch thread",
        "load_average_1min_before_after": [load0, os.getloadavg()[0]],
        "course": args.course,
        "planners": names,
        "samples_per_flight": Ns[0],
        "median_ms": {k: round(v, 3) for k, v in med.items()},
        "speedup_fused_vs_separate": round(med["separate"] / med["fused"], 3),
        "speedup_fused_ideal_vs_separate": round(med["separate"] / med["fused, ideal"], 3),
        "share_of_cost_calls_in_samples_and_clearance": round(med["separate"] / med["cost calls"], 3),
        "fused_distances_bitwise_equal": bool(same),
        "fused_distances_max_abs_difference_m": worst,
    }
    for k, v in med.items():
        print(f"{k:>14}: {v:.3f} ms", file=sys.stderr)
    write_json_atomic(args.out, doc)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
