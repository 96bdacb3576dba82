"""Does ``torch.compile`` help the planner's hot path, and which CPU GEMM kernels serve its small
products? (JSON output; never a timed test.)

Times one full cost evaluation (samples + every cost term, shipped MLP risk, ``PlannerConfig.paper(N=N)``,
the 20-obstacle world of ``benchmarks/planner.py``) eagerly and compiled with ``torch.compile``
(inductor, its C++ CPU backend; needs a C++ compiler), and records the compile time and the
largest difference between the two results. The planner ships no compile path; this is the
measurement behind that choice (docs/results/README.md, "Speed"). It also times the same evaluation with torch's
oneDNN (mkldnn) CPU kernels switched off (``torch.backends.mkldnn.flags(enabled=False)``), and the
shipped MLP's 64 x 64 layer alone as ``addmm`` and as ``F.linear``.

Usage::

    python benchmarks/compile.py [--N 1000] [--repeats 200] [--out benchmarks/results/compile.json]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

from risk_models.files import write_json_atomic
from torch_mppi import tune_allocator

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    tune_allocator()  # the CLI's process setting: time what its users get (TORCH_MPPI_KEEP_HEAP=0: off)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--N", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/compile.json"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from scenes import random_world

    import risk_models
    from torch_mppi.planner import MPPIPlanner, PlannerConfig

    mlp = risk_models.load(str(ROOT / "checkpoints" / "crazyflie2_mlp"))
    pl = MPPIPlanner(random_world(0), PlannerConfig.paper(N=args.N), risk=mlp)
    start = torch.tensor([[0.5, 0.5, 0.75], [0.5, 0.0, 0.0], [0.0, 0.0, 0.0]])
    goal = torch.tensor([5.5, 3.5, 0.75])
    g = torch.Generator().manual_seed(0)
    R = torch.tensor([[2.5, 1.5, 0.75], [5.0, 3.0, 0.75]]) + torch.randn(args.N, 2, 3, generator=g) * torch.tensor(
        [0.15, 0.15, 0.0]
    )
    plan_cost = pl.plan_cost(pl.context(start, goal))  # built once per plan, as plan() does

    def cost(Rs):
        return plan_cost(Rs)

    def timed(fn):
        for _ in range(10):
            fn(R)
        t = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            fn(R)
            t.append(time.perf_counter() - t0)
        return statistics.median(t)

    out = {"benchmark": "compile", "N": args.N, "torch": torch.__version__, "python": platform.python_version()}
    with torch.no_grad():
        ref = cost(R)
        out["eager_ms"] = 1e3 * timed(cost)
        try:
            t0 = time.perf_counter()
            compiled = torch.compile(cost, dynamic=False)
            res = compiled(R)
            out["compile_s"] = time.perf_counter() - t0
            out["max_rel_diff"] = float((res - ref).abs().max() / ref.abs().max())
            out["compiled_ms"] = 1e3 * timed(compiled)
            out["speedup"] = out["eager_ms"] / out["compiled_ms"]
        except Exception as e:  # noqa: BLE001 - a compile that fails is the result
            out["error"] = repr(e)[:500]
        with torch.backends.mkldnn.flags(enabled=False):
            out["eager_ms_mkldnn_off"] = 1e3 * timed(cost)
        h, W, b = torch.randn(args.N, 64), torch.randn(64, 64), torch.randn(64)
        out["mlp_layer_addmm_us"] = 1e6 * timed(lambda _: torch.addmm(b, h, W))
        out["mlp_layer_linear_us"] = 1e6 * timed(lambda _: torch.nn.functional.linear(h, W.t(), b))
        with torch.backends.mkldnn.flags(enabled=False):
            out["mlp_layer_addmm_us_mkldnn_off"] = 1e6 * timed(lambda _: torch.addmm(b, h, W))
    write_json_atomic(Path(args.out), out)
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
