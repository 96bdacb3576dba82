"""Regenerate ``issue22_reference.json``: the planner's output *before* issue 22 (``paper()`` and
``fast()``, seeds 0 and 3, on ``tests/test_anytime.py``'s gap world), as hex floats.

Bit-exact float32 results depend on the torch build and the CPU's vector units (the reduction
order of a vectorised sum), so the reference is made on the machine and venv the tests run on,
from the code before issue 22::

    git archive befe11e | tar -x -C /tmp/pre22
    cp tests/data/make_issue22_reference.py /tmp/pre22/tests/data/
    cd /tmp/pre22 && OMP_NUM_THREADS=1 python tests/data/make_issue22_reference.py OUT.json

and OUT.json is copied over ``tests/data/issue22_reference.json`` (made on AVX2) or saved beside
it for another build (``issue22_reference_avx512.json``; listed in ``test_anytime.REFERENCES``).
``test_anytime.py`` then checks that the current code with no anytime option returns exactly the
reference of its build.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

import risk_models  # noqa: E402
from torch_mppi.costs import ConstantRisk  # noqa: E402
from torch_mppi.planner import MPPIPlanner, PlannerConfig  # noqa: E402
from torch_mppi.world import Box, World  # noqa: E402

Z = 0.75
BOUNDS = ((-1.0, -2.0, 0.0), (6.0, 3.0, 1.5))
START = ((0.0, 0.0, Z), (1.0, 0.5, 0.0), (0.0, 0.0, 0.0))
GOAL = (4.0, 1.0, Z)


def _hex(t) -> list[str]:
    return [x.hex() for x in t.double().reshape(-1).tolist()]


def main(out: str) -> None:
    torch.set_num_threads(1)
    world = World(
        [Box(center=(2.0, -0.6, Z), size=(0.2, 2.8, 1.5)), Box(center=(2.0, 2.35, Z), size=(0.2, 1.3, 1.5))],
        bounds=BOUNDS,
        esdf_resolution=0.05,
    )
    mlp = risk_models.load(str(ROOT / "checkpoints" / "crazyflie2_mlp"))
    plans = []
    for name in ("paper_constant", "paper_mlp", "fast_mlp"):
        cfg = PlannerConfig.fast() if name.startswith("fast") else PlannerConfig.paper()
        planner = MPPIPlanner(world, cfg, risk=mlp if name.endswith("mlp") else ConstantRisk(0.03))
        for seed in (0, 3):
            r = planner.plan(*START, GOAL, seed=seed)
            plans.append(
                {
                    "name": name,
                    "seed": seed,
                    "waypoints": _hex(r.waypoints),
                    "cost": r.cost.hex(),
                    "history": _hex(r.cost_history),
                    "ess": r.ess.hex(),
                    "source": r.source,
                    "feasible": bool(r.feasible),
                }
            )
    doc = {
        "note": "planner output before issue 22 (commit befe11e): hex floats; made by "
        "tests/data/make_issue22_reference.py on torch "
        f"{torch.__version__}, {platform.machine()}, {os.cpu_count()} CPUs",
        "torch": torch.__version__,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        # MKL's code path depends on the vendor too (tests/test_anytime.py::_cpu_vendor)
        "cpu_vendor": next(
            (ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("vendor_id")), "unknown"
        ),
        "plans": plans,
    }
    path = Path(out)
    with tempfile.NamedTemporaryFile("w", dir=path.parent, delete=False, suffix=".tmp") as f:
        json.dump(doc, f, indent=0)
        f.write("\n")
    os.replace(f.name, path)


if __name__ == "__main__":
    main(sys.argv[1])
