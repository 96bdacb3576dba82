"""ESDF build time and peak memory on large volumes and many obstacles (issue #12, fault 8).

Each case runs in its own subprocess (so ``ru_maxrss`` is its own), single-threaded, under an
address-space limit of (idle import) + ``--limit-gb``, with a wall-clock timeout:

* ``empty150``: an empty 150 x 150 x 1.5 m volume at the default resolution (0.02 m) -- now
  refused up front -- and ``empty150_5cm`` at 0.05 m (2-D layer coarsened to fit its cap);
* ``room3_1000``: 1000 obstacles (10 % spheres, the rest full-height boxes/cylinders) in 3 x 3 m;
* ``course20_1000``: a 1000-tree forest in 20 x 20 m (the case of ``tests/test_memory.py``);
* ``course20_1000_mixed``: the same with 10 % spheres (a 3-D layer, coarsened to fit its cap).

``--root`` runs another checkout's ``torch_mppi`` (e.g. a copy of the code before the change).

Usage::

    python benchmarks/esdf_memory.py [--out benchmarks/results/esdf_memory.json] [--cases ...]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CASES = ("empty150", "empty150_5cm", "room3_1000", "course20_1000", "course20_1000_mixed")

CHILD = r"""
import json, resource, sys, time
import numpy as np, torch
torch.set_num_threads(1)
from torch_mppi.world import Box, Cylinder, Sphere, World

def vsz():
    for line in open("/proc/self/status"):
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024

base = vsz()
limit = base + int(float(sys.argv[2]) * 2**30)
resource.setrlimit(resource.RLIMIT_AS, (limit, resource.getrlimit(resource.RLIMIT_AS)[1]))

def scatter(n, size, partial, h=1.5, seed=0):
    rng = np.random.default_rng(seed)
    start, goal = np.array([0.5, 0.5]), np.array([size - 0.5, size - 0.5])
    obs = []
    while len(obs) < n:
        x, y = rng.uniform(0, size, 2)
        if size > 5 and min(np.hypot(*(np.array([x, y]) - start)), np.hypot(*(np.array([x, y]) - goal))) < 0.8:
            continue
        u = rng.random()
        if u < partial:
            obs.append(Sphere(center=(x, y, rng.uniform(0.2, h - 0.2)), radius=rng.uniform(0.05, 0.2)))
        elif u < (1 + partial) / 2:
            obs.append(Cylinder(center=(x, y, h / 2), radius=rng.uniform(0.05, 0.2), height=h))
        else:
            obs.append(Box(center=(x, y, h / 2), size=(*rng.uniform(0.1, 0.4, 2), h), yaw=rng.uniform(0, 3)))
    return World(obs, ((0.0, 0.0, 0.0), (size, size, h)))

case = sys.argv[1]
if case == "empty150":
    world = World([], ((0, 0, 0), (150, 150, 1.5)))
elif case == "empty150_5cm":
    world = World([], ((0, 0, 0), (150, 150, 1.5)), esdf_resolution=0.05)
elif case == "room3_1000":
    world = scatter(1000, 3.0, 0.1)
elif case == "course20_1000":
    world = scatter(1000, 20.0, 0.0)
else:
    world = scatter(1000, 20.0, 0.1)
out = {"case": case, "idle_vsz_bytes": base}
t = time.perf_counter()
try:
    e = world.esdf
    out.update(status="built", grid_bytes=sum(g.grid.numel() * 4 for g in (e.layer2d, e.layer3d) if g is not None),
               resolution2d=getattr(e, "resolution2d", None), resolution3d=getattr(e, "resolution3d", None))
except (ValueError, MemoryError, RuntimeError) as exc:
    out.update(status=type(exc).__name__, message=str(exc)[:300])
out["build_s"] = time.perf_counter() - t
out["peak_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
print(json.dumps(out))
"""


def _hwm_mb(pid: int) -> float | None:
    """Peak resident set size [MB] of a running process (``VmHWM``), or None when gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def run_case(case: str, root: Path, limit_gb: float, timeout: float) -> dict:
    """One case in a subprocess; on timeout the row still has the peak RSS seen so far."""
    env = {**os.environ, "PYTHONPATH": str(root)}
    t = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, case, str(limit_gb)],
        cwd=root,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    peak = 0.0
    while proc.poll() is None and time.perf_counter() - t < timeout:
        peak = max(peak, _hwm_mb(proc.pid) or 0.0)
        time.sleep(0.25)
    if proc.poll() is None:
        proc.kill()
        proc.communicate()
        return {"case": case, "status": f"timeout after {timeout:g} s", "peak_rss_mb_so_far": round(peak, 1)}
    out, err = proc.communicate()
    if proc.returncode != 0 or not out.strip():
        return {
            "case": case,
            "status": f"exit {proc.returncode}",
            "stderr_tail": err[-500:],
            "wall_s": time.perf_counter() - t,
            "peak_rss_mb_so_far": round(peak, 1),
        }
    row = json.loads(out.strip().splitlines()[-1])
    row["peak_rss_mb"] = round(row.pop("peak_rss_bytes") / 2**20, 1)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "esdf_memory.json")
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=CASES)
    ap.add_argument("--root", type=Path, default=ROOT, help="checkout whose torch_mppi is measured")
    ap.add_argument("--limit-gb", type=float, default=12.0, help="address space above the idle import [GiB]")
    ap.add_argument("--timeout", type=float, default=300.0, help="per case [s]")
    args = ap.parse_args(argv)
    rows = []
    for case in args.cases:
        rows.append(run_case(case, args.root.resolve(), args.limit_gb, args.timeout))
        print(json.dumps(rows[-1]), flush=True)
    from risk_models.files import write_json_atomic

    write_json_atomic(
        args.out,
        {"benchmark": "esdf_memory", "root": str(args.root), "limit_gb": args.limit_gb, "threads": 1, "cases": rows},
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
