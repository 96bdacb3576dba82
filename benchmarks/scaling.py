"""Scale-out of ``collect`` and ``evaluate`` over the execution backends (:mod:`sim.loop.backends`) -> JSON.

    nice -n 10 .venv/bin/python benchmarks/scaling.py [--out benchmarks/results/scaling.json]
        [--trajectories 64] [--shard-size 16] [--course tests/data/small_loop.toml] [--laps 1]
        [--planners no-risk,risk,vmax-linear,inflate] [--lap-timeout 8] [--n-iter 100] [--repeat 1]

Four ways to run the same seeded work on this machine: the existing local process pool with 1 and
2 workers (``--workers``; for ``evaluate`` one worker means in this process, the default) and a
fresh local Ray instance with 1 and 2 CPUs (``--ray``; ``ray.init(num_cpus=k)``, its start-up
timed separately as ``ray_start_s``, not in ``wall_s``). ``wall_s`` includes starting the worker
processes and their imports. ``speedup_vs_pool_1`` = wall of ``pool-1`` / wall; the runs also
record that the outputs are the same (collect: byte-identical dataset; evaluate: results.json
equal except timing fields). A Ray instance starts its worker processes (not their imports)
during ``ray_start_s``; a local pool spawns them inside ``wall_s``. Small on purpose: a shared
2-core machine gives noisy ratios (the load average is recorded); on a real cluster the same
tasks spread over its nodes.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

from risk_models.files import write_json_atomic
from torch_mppi import tune_allocator

ROOT = Path(__file__).resolve().parents[1]

MODES = ("pool-1", "pool-2", "ray-1", "ray-2")


def _backend(mode: str, timings: dict):
    """``(backend or None, workers)`` for ``mode``; a Ray mode starts a fresh local instance."""
    kind, k = mode.split("-")
    if kind == "pool":
        return None, int(k)
    import ray

    from sim.loop.backends import RayBackend

    t0 = time.perf_counter()
    ray.init(
        address="local",
        num_cpus=int(k),
        include_dashboard=False,
        log_to_driver=False,
        runtime_env={"env_vars": {v: "1" for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}},
    )
    b = RayBackend("auto")  # joins the instance just started (and leaves it to us)
    timings["ray_start_s"] = time.perf_counter() - t0
    timings["resources"] = b.describe()
    return b, 1


def _stop(backend) -> None:
    if backend is not None:
        import ray

        backend.close()
        ray.shutdown()


def run_collect(mode: str, args, tmp: Path) -> dict:
    from train.collect import collect

    row = {"mode": mode}
    backend, workers = _backend(mode, row)
    try:
        path = tmp / f"collect_{mode}.npz"
        t0 = time.perf_counter()
        collect(
            path,
            args.trajectories,
            seed=0,
            workers=workers,
            shard_size=args.shard_size,
            progress=False,
            backend=backend,
        )
        row["wall_s"] = time.perf_counter() - t0
    finally:
        _stop(backend)
    row["tasks"] = -(-args.trajectories // args.shard_size)
    row["sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    return row


def run_evaluate(mode: str, args, tmp: Path) -> dict:
    from sim.courses import load
    from sim.experiments.evaluate import evaluate
    from sim.experiments.report import without_timing
    from sim.loop.closed_loop import ClosedLoopConfig
    from torch_mppi.planner import PlannerConfig

    row = {"mode": mode}
    course = load(args.course)
    backend, workers = _backend(mode, row)
    try:
        out = tmp / f"evaluate_{mode}"
        t0 = time.perf_counter()
        evaluate(
            course,
            args.laps,
            args.planners,
            seed=0,
            out=out,
            config=PlannerConfig.paper(n_iter=args.n_iter),
            loop=ClosedLoopConfig(lap_timeout=args.lap_timeout),
            figures=False,
            workers=workers,
            backend=backend,
        )
        row["wall_s"] = time.perf_counter() - t0
    finally:
        _stop(backend)
    row["tasks"] = len(args.planners)
    row["results"] = without_timing(json.loads((out / "results.json").read_text()))
    return row


def _summarise(rows: list[dict], same_key: str) -> dict:
    base = next(r["wall_s"] for r in rows if r["mode"] == "pool-1")
    by = {r["mode"]: r for r in rows}
    for r in rows:
        r["speedup_vs_pool_1"] = base / r["wall_s"]
    ratios = {
        "ray_2_vs_ray_1": by["ray-1"]["wall_s"] / by["ray-2"]["wall_s"],
        "ray_2_vs_pool_2": by["pool-2"]["wall_s"] / by["ray-2"]["wall_s"],
        "pool_2_vs_pool_1": base / by["pool-2"]["wall_s"],
    }
    same = all(r[same_key] == rows[0][same_key] for r in rows)
    for r in rows:
        r.pop("results", None)
    return {"runs": rows, "ratios": ratios, "identical_outputs": same}


def main(argv=None) -> int:
    tune_allocator()  # the CLI's process setting: time what its users get (TORCH_MPPI_KEEP_HEAP=0: off)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "scaling.json"))
    ap.add_argument("--trajectories", type=int, default=64)
    ap.add_argument("--shard-size", type=int, default=16)
    ap.add_argument("--course", default=str(ROOT / "tests" / "data" / "small_loop.toml"))
    ap.add_argument("--laps", type=int, default=1)
    ap.add_argument("--planners", default="no-risk,risk,vmax-linear,inflate")
    ap.add_argument("--lap-timeout", type=float, default=8.0)
    ap.add_argument("--n-iter", type=int, default=100, help="planner iterations per plan (PlannerConfig.paper)")
    ap.add_argument("--only", choices=["collect", "evaluate"], default=None)
    ap.add_argument("--repeat", type=int, default=1, help="runs per mode; the fastest counts (wall_s_all: all)")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)  # as the CLI does: the in-process run is single-threaded like the workers
    args.planners = [p for p in args.planners.split(",") if p]
    load0 = os.getloadavg()[0]
    result = {
        "benchmark": "scaling",
        "modes": list(MODES),
        "settings": {k: v for k, v in vars(args).items() if k != "out"},
    }
    with tempfile.TemporaryDirectory() as tmp:
        for what, fn, key in (("collect", run_collect, "sha256"), ("evaluate", run_evaluate, "results")):
            if args.only not in (None, what):
                continue
            rows = []
            for mode in MODES:
                runs = [fn(mode, args, Path(tempfile.mkdtemp(dir=tmp))) for _ in range(max(1, args.repeat))]
                best = min(runs, key=lambda r: r["wall_s"])
                best["wall_s_all"] = [r["wall_s"] for r in runs]
                rows.append(best)
                print(what, mode, " ".join(f"{w:.1f}" for w in best["wall_s_all"]), "s", flush=True)
            result[what] = _summarise(rows, key)
    result["machine"] = {
        "cpus": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "load_average_1min": {"start": load0, "end": os.getloadavg()[0]},
    }
    out = write_json_atomic(args.out, result)
    print(json.dumps({k: result[k]["ratios"] for k in ("collect", "evaluate") if k in result}, indent=1))
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
