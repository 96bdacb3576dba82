"""Memory is bounded (issue #12, fault 8): a 1000-obstacle course in a 20 x 20 m volume plans
under an address-space limit of (idle import) + 2 GB, and its peak RSS stays below 2 GB.

The case runs in a subprocess so the limit and the peak RSS are its own: the peak is the child's
``VmHWM`` (its own address space), not ``ru_maxrss``, which Linux carries over from the forking
test process through ``execve`` (a pytest process holding 2 GB made a 340 MB child read 2.4 GB).
Before the ESDF was
built in tiles with culling it needed > 10 GB for this volume (131 072 grid points x 1000
obstacles x float64 temporaries at once).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
GB = 1 << 30

CHILD = r"""
import json, resource, sys, time
import numpy as np, torch
torch.set_num_threads(1)
from torch_mppi.planner import MPPIPlanner, PlannerConfig
from torch_mppi.world import Box, Cylinder, World

def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1]) * 1024

def vsz():
    return status("VmSize")

base = vsz()  # address space of an idle import (torch maps large libraries)
limit = base + int(sys.argv[1])
resource.setrlimit(resource.RLIMIT_AS, (limit, resource.getrlimit(resource.RLIMIT_AS)[1]))

rng = np.random.default_rng(0)
size, h, start, goal = 20.0, 1.5, np.array([0.5, 0.5, 0.5]), np.array([19.5, 19.5, 0.5])
obstacles = []
while len(obstacles) < 1000:  # a forest: full-height trees, clear of start and goal
    x, y = rng.uniform(0.0, size, 2)
    if min(np.hypot(x - start[0], y - start[1]), np.hypot(x - goal[0], y - goal[1])) < 0.8:
        continue
    if rng.random() < 0.5:
        obstacles.append(Cylinder(center=(x, y, h / 2), radius=rng.uniform(0.05, 0.2), height=h))
    else:
        obstacles.append(Box(center=(x, y, h / 2), size=(*rng.uniform(0.1, 0.4, 2), h), yaw=rng.uniform(0, 3)))
world = World(obstacles, ((0.0, 0.0, 0.0), (size, size, h)))
t = time.perf_counter()
planner = MPPIPlanner(world, PlannerConfig(N=50, n_iter=5))
build_s = time.perf_counter() - t
zero = torch.zeros(3)
result = planner.plan(torch.tensor(start, dtype=torch.float32), zero, zero, torch.tensor(goal, dtype=torch.float32))
print(json.dumps({"idle_vsz": base, "limit": limit, "build_s": build_s, "esdf_bytes": world.esdf.nbytes,
                  "cost": float(result.cost), "maxrss": status("VmHWM")}))
"""


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs /proc (Linux)")
@pytest.mark.slow
def test_1000_obstacles_in_20x20_m_plan_within_2_gb():
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, str(2 * GB)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["maxrss"] < 2 * GB, out
    assert out["esdf_bytes"] < 64 << 20, out  # a 2-D layer at 1 cm: 2022 x 2022 float32
    assert out["cost"] == out["cost"], out  # a finite plan came back (NaN != NaN)


def test_memory_limit_is_real():
    """The limit the test sets does stop a process that allocates beyond it."""
    code = (
        "import resource, numpy as np\n"
        "resource.setrlimit(resource.RLIMIT_AS, (1 << 30, resource.getrlimit(resource.RLIMIT_AS)[1]))\n"
        "np.ones(1 << 28)\n"
    )  # 2 GB of float64 in a 1 GB address space
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0 and "MemoryError" in proc.stderr
