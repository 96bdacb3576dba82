"""How long ``risk-mppi import-log`` takes on overlapping segments (issue 30): a synthetic log.

    python benchmarks/import_log_speed.py [--seconds 60] [--rate 50] [--stride 0.02] [--repeat 1]
        [--out benchmarks/results/import_log_speed.json]

A smooth commanded path (sums of sines, 60 s at 50 Hz by default) and a measured one that lags
and wanders off it by a few centimetres, written as a flight-log CSV and imported with
:func:`train.logs.import_log` at ``--stride`` (one sample period: the most overlap there is).
Reported (JSON, stdout and ``--out``): the wall time of each import, the segments made, and a
SHA-256 of the label arrays (``d_hausdorff``, ``d_window_directed``, ``v_max``, ``flown_t``,
``d_window_t``), so that two versions of the code can be compared for the same labels as well as
the time.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from risk_models.files import write_json_atomic  # noqa: E402
from train import logs  # noqa: E402

LABELS = ("d_hausdorff", "d_window_directed", "v_max", "flown_t", "d_window_t")


def synthetic_csv(path: Path, seconds: float, rate: float, seed: int = 0) -> Path:
    """A flight-log CSV (:mod:`train.logs`): commanded sums of sines, measured lagging by 30 ms
    plus a slow wander and 2 mm noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(round(seconds * rate)) + 1) / rate
    w = rng.uniform(0.2, 1.2, (3, 3))  # [rad/s] three sines per axis
    a = rng.uniform(0.5, 2.0, (3, 3))
    ph = rng.uniform(0, 2 * np.pi, (3, 3))

    def path_at(tt, k):
        arg = w[None] * tt[:, None, None] + ph[None]
        return (a[None] * w[None] ** k * np.sin(arg + k * np.pi / 2)).sum(-1)

    pos, vel, acc = (path_at(t, k) for k in range(3))
    wander = 0.03 * np.sin(0.7 * t[:, None] + np.arange(3)[None])
    meas = path_at(t - 0.03, 0) + wander + rng.normal(0, 0.002, pos.shape)
    names = ["t", "cmd_x", "cmd_y", "cmd_z", "cmd_vx", "cmd_vy", "cmd_vz", "cmd_ax", "cmd_ay", "cmd_az", "x", "y", "z"]
    np.savetxt(path, np.hstack([t[:, None], pos, vel, acc, meas]), delimiter=",", header=",".join(names), comments="")
    return path


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    except OSError:
        return "unknown"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--stride", type=float, default=0.02)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/import_log_speed.json"))
    args = ap.parse_args(argv)
    runs = []
    with tempfile.TemporaryDirectory(prefix="import-log-speed-") as d:
        csv = synthetic_csv(Path(d) / "flight.csv", args.seconds, args.rate)
        for r in range(args.repeat):
            out = Path(d) / f"out{r}.npz"
            t0 = time.perf_counter()
            logs.import_log(csv, out, stride=args.stride)
            wall = time.perf_counter() - t0
            with np.load(out, allow_pickle=False) as z:
                h = hashlib.sha256()
                for k in LABELS:
                    h.update(np.ascontiguousarray(z[k]).tobytes())
                runs.append(
                    {"wall_s": round(wall, 3), "segments": int(len(z["d_hausdorff"])), "labels_sha256": h.hexdigest()}
                )
    doc = {
        "benchmark": "import_log_speed",
        "commit": _commit(),
        "log": {"seconds": args.seconds, "rate_hz": args.rate, "stride_s": args.stride, "format": "csv"},
        "machine": {"python": platform.python_version(), "processor": platform.machine()},
        "runs": runs,
        "best_wall_s": min(r["wall_s"] for r in runs),
    }
    write_json_atomic(Path(args.out), doc)
    print(json.dumps(doc, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
