"""The replay file of a closed-loop run: what ``risk-mppi render`` needs to show a flight again.

:func:`sim.experiments.evaluate.evaluate` writes ``replay_<planner>.npz`` beside ``results.json``
and ``series_<planner>.npz`` (atomically, before the planner's summary enters ``results.json``,
so a planner recorded as finished there always has its replay file). ``results.json`` does not
grow: everything below lives in the ``.npz``. Schema (version :data:`REPLAY_VERSION`; world frame
ENU z-up, SI units; ``M`` record samples, ``Q`` commanded plans, ``L`` path points, ``E`` collision
events)::

    version          ()        int32    REPLAY_VERSION
    t                (M,)      float64  run clock [s] at the record rate (as the series' ``t``)
    pos              (M, 3)    float32  true position [m]
    quat             (M, 4)    float32  true attitude, (w, x, y, z), body -> world
    cmd_pos          (M, 3)    float32  commanded reference position [m]
    clearance        (M,)      float32  signed clearance of the collision sphere [m] (as the series')
    lap              (M,)      int32    lap index (0-based, as results.json's "lap")
    plan_t           (Q,)      float64  takeover time of each commanded plan [s] (increasing)
    plan_d_hat       (Q,)      float32  the bound the plan was made with [m]; NaN without a risk model
    plan_offsets     (Q + 1,)  int64    plan q's path is plan_path[plan_offsets[q]:plan_offsets[q + 1]]
    plan_path        (L, 3)    float32  each plan's whole commanded path [m], every ``path_dt`` from
                                        its takeover (its full horizon P * T)
    path_dt          ()        float64  [s] spacing of plan_path (:data:`PATH_DT`)
    collision_t      (E,)      float64  time the vehicle entered each contact [s]
    collision_pos    (E, 3)    float32  true position at that time [m]
    collision_depth  (E,)      float32  deepest penetration of that contact [m]

The plan commanded at sample ``k`` is the last one taken over before ``t[k]``
(:func:`plan_at`); a stall keeps the previous plan, as the loop does. About 60 bytes per record
sample plus 12 bytes per path point (paper_sim, 5 laps: a few hundred kB, compressed).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from risk_models import files
from torch_mppi.trajectory import evaluate

__all__ = [
    "REPLAY_VERSION",
    "REPLAY_KEYS",
    "PATH_DT",
    "replay_arrays",
    "save_replay",
    "load_replay",
    "replay_path",
    "replay_complete",
    "plan_at",
]

REPLAY_VERSION = 1
#: [s] spacing of a plan's path in the replay (a render draws one tube piece per interval)
PATH_DT = 0.05

#: every array of a replay file, with its dtype and shape (``None``: any length; ``"M"``... named)
REPLAY_KEYS = {
    "version": (np.int32, ()),
    "t": (np.float64, ("M",)),
    "pos": (np.float32, ("M", 3)),
    "quat": (np.float32, ("M", 4)),
    "cmd_pos": (np.float32, ("M", 3)),
    "clearance": (np.float32, ("M",)),
    "lap": (np.int32, ("M",)),
    "plan_t": (np.float64, ("Q",)),
    "plan_d_hat": (np.float32, ("Q",)),
    "plan_offsets": (np.int64, ("Q1",)),
    "plan_path": (np.float32, ("L", 3)),
    "path_dt": (np.float64, ()),
    "collision_t": (np.float64, ("E",)),
    "collision_pos": (np.float32, ("E", 3)),
    "collision_depth": (np.float32, ("E",)),
}


def replay_path(planner_dir, planner: str) -> Path:
    """``planner_dir/replay_<planner>.npz``."""
    return Path(planner_dir) / f"replay_{planner}.npz"


def _plan_path(plan: dict, dt: float) -> np.ndarray:
    """``(n, 3)`` the plan's position every ``dt`` over its horizon (both ends included)."""
    c = torch.tensor(np.asarray(plan["coefficients"], dtype=float))  # a copy: Ray hands read-only arrays
    horizon = c.shape[0] * float(plan["T"])
    t = torch.linspace(0.0, horizon, max(2, int(math.ceil(horizon / dt - 1e-9)) + 1), dtype=torch.float64)
    return evaluate(c, float(plan["T"]), t, derivatives=0)[0].numpy()


def replay_arrays(result) -> dict[str, np.ndarray]:
    """The replay arrays (module doc) of a :class:`~sim.loop.closed_loop.ClosedLoopResult`."""
    s = result.series
    plans = list(result.plans)
    paths = [_plan_path(p, PATH_DT) for p in plans]
    offsets = np.zeros(len(paths) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(p) for p in paths])
    ev = result.events
    return {
        "version": np.int32(REPLAY_VERSION),
        "t": np.asarray(s["t"], dtype=np.float64),
        "pos": np.asarray(s["pos"], dtype=np.float32),
        "quat": np.asarray(s["quat"], dtype=np.float32),
        "cmd_pos": np.asarray(s["cmd_pos"], dtype=np.float32),
        "clearance": np.asarray(s["clearance"], dtype=np.float32),
        "lap": np.asarray(s["lap"], dtype=np.int32),
        "plan_t": np.array([p["t"] for p in plans], dtype=np.float64),
        "plan_d_hat": np.array([np.nan if p["d_hat"] is None else p["d_hat"] for p in plans], dtype=np.float32),
        "plan_offsets": offsets,
        "plan_path": (np.concatenate(paths) if paths else np.zeros((0, 3))).astype(np.float32),
        "path_dt": np.float64(PATH_DT),
        "collision_t": np.array([e.time for e in ev], dtype=np.float64),
        "collision_pos": np.array([e.position for e in ev], dtype=np.float32).reshape(-1, 3),
        "collision_depth": np.array([e.depth for e in ev], dtype=np.float32),
    }


def save_replay(path, result) -> Path:
    """:func:`replay_arrays` of ``result`` (or such a dict) as a compressed ``.npz``, atomically."""
    arrays = result if isinstance(result, dict) else replay_arrays(result)
    return files.save_npz_atomic(path, arrays)


def _check(path: Path, arrays: dict) -> dict:
    """``arrays`` checked against :data:`REPLAY_KEYS`; ``ValueError`` naming the file and key."""
    missing = [k for k in REPLAY_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"{path}: not a replay file (missing {', '.join(missing)})")
    if int(arrays["version"]) != REPLAY_VERSION:
        raise ValueError(f"{path}: replay version {int(arrays['version'])}, this code reads {REPLAY_VERSION}")
    sizes: dict = {}
    out = {}
    for k, (dtype, shape) in REPLAY_KEYS.items():
        a = np.asarray(arrays[k])
        if a.ndim != len(shape):
            raise ValueError(f"{path}: {k} must have {len(shape)} dimension(s), got shape {a.shape}")
        for dim, n in zip(shape, a.shape):
            if isinstance(dim, int):
                if n != dim:
                    raise ValueError(f"{path}: {k} must have shape {shape}, got {a.shape}")
            elif sizes.setdefault(dim, n) != n:
                raise ValueError(f"{path}: {k} has {n} rows, other arrays {sizes[dim]} ({dim})")
        if a.dtype.kind not in "fiu":
            raise ValueError(f"{path}: {k} must be numeric, got dtype {a.dtype}")
        out[k] = a.astype(dtype, copy=False)
    if sizes.get("Q1", 1) != sizes.get("Q", 0) + 1:
        raise ValueError(f"{path}: plan_offsets must have one entry more than plan_t")
    off = out["plan_offsets"]
    if off[0] != 0 or off[-1] != len(out["plan_path"]) or (np.diff(off) < 2).any():
        raise ValueError(f"{path}: plan_offsets must rise from 0 to len(plan_path) by >= 2 points per plan")
    for k in ("t", "pos", "quat", "cmd_pos", "plan_t", "plan_path", "collision_t", "collision_pos"):
        if not np.isfinite(out[k]).all():
            raise ValueError(f"{path}: {k} must be finite")
    if (np.diff(out["t"]) < 0).any() or (np.diff(out["plan_t"]) < 0).any():
        raise ValueError(f"{path}: t and plan_t must be in time order")
    if not out["path_dt"] > 0:
        raise ValueError(f"{path}: path_dt must be > 0, got {out['path_dt']}")
    return out


def load_replay(path) -> dict[str, np.ndarray]:
    """The checked arrays of a replay file (never unpickled); ``ValueError`` naming the file if
    it is missing, unreadable or not of this schema."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no replay file")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - truncated, not a zip, an object array: one line
        raise ValueError(f"{path}: cannot be read as a replay file ({type(e).__name__}: {e})") from None
    return _check(path, arrays)


def replay_complete(path) -> bool:
    """``path`` is a complete, readable replay file (what :func:`save_replay` wrote)."""
    try:
        load_replay(path)
    except ValueError:
        return False
    return True


def plan_at(replay: dict, t) -> np.ndarray:
    """Index of the plan commanded at times ``t`` (the last one taken over strictly before;
    ``-1`` before the first)."""
    return np.searchsorted(replay["plan_t"], np.asarray(t, dtype=float), side="left") - 1
