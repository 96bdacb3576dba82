"""Collect tracking-error data: commanded vs flown min-jerk trajectories and their Hausdorff distance.

    risk-mppi collect --out data/crazyflie2_24k.npz --trajectories 24000 --seed 0 [--workers 2]
    python -m train.collect --out ... (same arguments)

What is flown (the paper's Sec. IV-B, V): random 2-waypoint min-jerk trajectories
(:mod:`train.sampling`: P = 2, T = 2.5 s, stopping at the last waypoint), B at a time through
:func:`sim.fly.fly` with the default odometry noise, recorded at 50 Hz over ``[0, P*T]``
(K = 251 samples; 50 Hz resolves the flown path to well under a millimetre of polyline error and
keeps files small).

Dataset (``np.load(path, allow_pickle=False)``), M kept trajectories (diverged ones dropped and
counted in the metadata), K samples:

    t (K,) f8 [s]                 coefficients (M, P, 6, 3) f8     T () f8 [s]
    commanded_pos, commanded_vel, flown_pos (M, K, 3) f4 [m, m/s]
    v_max (M,) f8 [m/s]           d_hausdorff (M,) f8 [m]          d_hausdorff_points (M,) f8 [m]
    d_window_directed (M,) f8 [m]
    group (M,) i8 (one per simulated batch: split by it)          index (M,) i8 (position in the run)
    metadata () unicode: JSON (schema version, vehicle, controller gains, noise, sampling, seed, code)

``d_window_directed`` (the label ``risk-mppi train`` fits by default, ``--label window``) is the
directed distance from the flown samples to the commanded *polyline*, the quantity that keeps the
vehicle out of obstacles (:func:`risk_models.hausdorff.directed_polyline_distance`; here the
window is the whole plan, flown from the commanded start). ``d_hausdorff`` (the paper's label,
``--label paper``) is the symmetric Hausdorff distance between the two polylines;
``d_hausdorff_points`` the point-set distance of the samples, which over-estimates with speed --
don't train on it. All come from :mod:`risk_models.hausdorff`, where the differences are
documented.

Storage: ``PATH.shards/`` holds ``manifest.json`` (the configuration; resuming with another one
is refused) and ``shard_XXXXX.npz`` files, each written atomically
(:func:`risk_models.files.atomic_write`: temporary file in the same directory + ``os.replace``).
A shard's content depends only on (configuration, seed, shard index), so an interrupted run
resumes where it stopped, bit-identically, with any number of workers; the
merged ``PATH`` is written atomically at the end. The npz files are written with fixed zip
timestamps, so equal data gives byte-identical files.

Integrity: every shard and the merged dataset hold ``checksum`` () unicode, the SHA-256 of the
names, dtypes, shapes and bytes of all their other arrays (:func:`content_hash`); a shard also
records its ``config_hash`` and ``shard`` index. On a rerun a shard that is unreadable, has
another checksum, configuration or index (a damaged or swapped file) is flown again, with a
warning that names it. :func:`load_dataset` checks the dataset's checksum when it has one.
An existing ``PATH`` without a shard folder (not a resumable collection) is replaced only with
``force``.

Workers exit when their parent dies (``PR_SET_PDEATHSIG`` on Linux, plus a watchdog thread that
polls ``os.getppid()``: :func:`sim.backends.exit_with_parent`), so a killed collection leaves no
processes behind. ``--ray [ADDRESS]`` flies the shards on a Ray cluster instead (one task per
shard, :mod:`sim.backends`); the driver alone writes the files, so the data is byte-identical.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import sys
import warnings
from pathlib import Path

import numpy as np

from torch_mppi import validate
from train.sampling import P, T, sample_batch, sampling_config
from train.shards import (
    check_npz_out,
    code_fingerprint,
    code_version,
    content_hash,
    fan_out_shards,
    load_dataset,
    prepare_shards_dir,
    save_npz,
    shard_folder,
    shard_name,
    shard_problem,
)

__all__ = [
    "collect",
    "sample_batch",
    "simulate_batch",
    "shard_arrays",
    "shard_problem",
    "save_npz",
    "load_dataset",
    "content_hash",
    "SCHEMA_VERSION",
]

SCHEMA_VERSION = 2  # 2: d_window_directed
RECORD_RATE = 50.0
DEFAULT_SHARD_SIZE = 512
DEFAULT_BATCH_SIZE = 512
MAX_TRAJECTORIES = 10_000_000  # an upper bound on --trajectories and --shard-size (a typo would fly for weeks)
ARRAYS = (
    "t",
    "coefficients",
    "T",
    "commanded_pos",
    "commanded_vel",
    "flown_pos",
    "v_max",
    "d_hausdorff",
    "d_hausdorff_points",
    "d_window_directed",
    "group",
    "index",
)
#: the per-trajectory arrays of :data:`ARRAYS` (in its order): what a shard holds (besides
#: ``diverged``) and the merge concatenates
_SAMPLE_ARRAYS = tuple(k for k in ARRAYS if k not in ("t", "T", "index"))


# ---------------------------------------------------------------------------- flying
def simulate_batch(seed: int, group: int, B: int, vehicle: str = "crazyflie2", noise=None) -> dict:
    """Sample and fly batch ``group``; returns the shard arrays (all B rows, diverged included,
    with a ``diverged (B,)`` mask), plus ``flown_vel`` and ``initial_quat`` for inspection."""
    from risk_models.hausdorff import directed_polyline_distance, polyline_hausdorff, symmetric_hausdorff
    from sim.fly import VehicleState, fly
    from sim.sensors import OdometryNoise

    noise = OdometryNoise() if noise is None else noise
    smp = sample_batch(seed, group, B)
    state = VehicleState(smp["p0"], smp["v0"], smp["quat"], np.zeros((B, 3)))
    res = fly(
        smp["coefficients"],
        T,
        initial_state=state,
        noise=noise,
        seed=smp["noise_seed"],
        vehicle=vehicle,
        record_rate=RECORD_RATE,
    )
    return {
        "t": res.t,
        "coefficients": smp["coefficients"],
        "commanded_pos": res.commanded_pos.astype(np.float32),
        "commanded_vel": res.commanded_vel.astype(np.float32),
        "flown_pos": res.flown_pos.astype(np.float32),
        "v_max": smp["v_max"],
        "d_hausdorff": polyline_hausdorff(res.commanded_pos, res.flown_pos),
        "d_hausdorff_points": symmetric_hausdorff(res.commanded_pos, res.flown_pos),
        "d_window_directed": directed_polyline_distance(res.flown_pos, res.commanded_pos),
        "group": np.full(B, group, dtype=np.int64),
        "diverged": res.diverged.copy(),
        "messages": list(res.messages),
        "flown_vel": res.flown_vel,
        "initial_quat": smp["quat"],
    }


def shard_arrays(seed: int, shard: int, n: int, batch: int, vehicle: str, noise, config_hash: str, group0: int) -> dict:
    """Simulate shard ``shard`` (``n`` trajectories, batches of ``batch``) and return its arrays
    (a :mod:`sim.backends` task: it writes nothing, the driver writes the shard file).

    The arguments are one job of :func:`collect`: its ``seed``, the shard's index and size, the
    batch size, the vehicle name, the odometry noise, the configuration's hash (stored in the
    shard) and the group index of the shard's first batch. A job carries its seeds, so the
    arrays do not depend on where or how often it runs."""
    parts = [
        simulate_batch(seed, group0 + j, min(batch, n - j * batch), vehicle, noise) for j in range(math.ceil(n / batch))
    ]
    arrays = {"t": parts[0]["t"], "config_hash": np.array(config_hash), "shard": np.array(shard)}
    for key in (*_SAMPLE_ARRAYS, "diverged"):
        arrays[key] = np.concatenate([p[key] for p in parts])
    arrays["messages"] = np.array(json.dumps([m for p in parts for m in p["messages"]]))
    arrays["checksum"] = np.array(content_hash(arrays))
    return arrays


# ---------------------------------------------------------------------------- configuration
def _config(seed, trajectories, shard_size, batch, vehicle, noise) -> dict:
    from sim.controller import load_gains
    from sim.vehicle import load_vehicle

    params = load_vehicle(vehicle)
    return {
        "schema_version": SCHEMA_VERSION,
        "seed": seed,
        "trajectories": trajectories,
        "shard_size": shard_size,
        "batch_size": batch,
        "vehicle": dataclasses.asdict(params),
        "controller": dataclasses.asdict(load_gains(params.name)),
        "noise": dataclasses.asdict(noise),
        "trajectory": {"P": P, "T": T, "v_end": 0.0, "a_end": 0.0, "record_rate_hz": RECORD_RATE, "horizon_s": P * T},
        "sampling": sampling_config(),
        "code_fingerprint": code_fingerprint(),
    }


def _todo(shards: Path, sizes: list, config_hash: str) -> list:
    """Indices of the shards to fly: missing ones, and damaged ones (warned about, by name)."""
    todo = []
    for k, n in enumerate(sizes):
        f = shards / shard_name(k)
        if not f.exists():
            todo.append(k)
            continue
        problem = shard_problem(f, config_hash, n, k)
        if problem:
            warnings.warn(f"{f}: bad shard, {problem}; flying shard {k} again", RuntimeWarning, stacklevel=3)
            todo.append(k)
    return todo


# ---------------------------------------------------------------------------- public entry point
def collect(
    out,
    trajectories: int,
    seed: int,
    workers: int | None = None,
    shard_size: int = DEFAULT_SHARD_SIZE,
    progress: bool = True,
    vehicle: str = "crazyflie2",
    noise=None,
    batch_size: int | None = None,
    force: bool = False,
    backend=None,
) -> Path:
    """Collect ``trajectories`` commanded/flown pairs into ``out`` (.npz); see the module doc.

    Args:
        out: output path (``.npz``); shards go to ``out + ".shards/"`` (kept for resuming).
        trajectories: number of trajectories to fly (M before dropping diverged ones), >= 1.
        seed: integer >= 0. workers: local worker processes (default ``min(2, os.cpu_count())``),
            spawned, one thread each. The result does not depend on it.
        shard_size: trajectories per shard file (resume unit). batch_size: vehicles simulated
            together (one ``group``), default ``min(512, shard_size)``; must divide shard_size.
        progress: tqdm bar on stderr. vehicle: ``sim.vehicle.load_vehicle`` name.
        noise: ``sim.sensors.OdometryNoise`` (default: ``OdometryNoise()``).
        force: replace an existing ``out`` that has no shard folder (else ValueError).
        backend: where the shards are flown (a :mod:`sim.backends` backend, e.g. a
            ``RayBackend``; one task per shard; the caller closes it); default: the local pool of
            ``workers``. The data does not depend on it.

    Returns:
        The output path. Raises ValueError (TypeError for a wrong type) on invalid arguments, or
        ValueError for a mismatched shard directory.
    """
    path = check_npz_out(out)
    M, seed, shard_size, workers, batch, noise = _checked_arguments(
        trajectories, seed, workers, shard_size, batch_size, vehicle, noise
    )
    force = validate.boolean(force, "force")
    config = json.loads(json.dumps(_config(seed, M, shard_size, batch, vehicle, noise)))  # as stored
    config_hash = hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()
    shards = shard_folder(path, force)
    prepare_shards_dir(shards, config)
    n_shards = math.ceil(M / shard_size)
    sizes = [min(shard_size, M - k * shard_size) for k in range(n_shards)]
    todo = _todo(shards, sizes, config_hash)
    jobs = [(seed, k, sizes[k], batch, vehicle, noise, config_hash, k * (shard_size // batch)) for k in todo]
    _fly_shards(shards, jobs, M - sum(sizes[k] for k in todo), M, workers, progress, backend)
    _merge(path, shards, n_shards, config, seed)
    return path


def _checked_arguments(trajectories, seed, workers, shard_size, batch_size, vehicle, noise) -> tuple:
    """:func:`collect`'s arguments checked, defaults filled in: ``(M, seed, shard_size, workers,
    batch, noise)``; ``vehicle`` must load."""
    from sim.sensors import OdometryNoise
    from sim.vehicle import load_vehicle

    M = validate.integer(trajectories, "trajectories", min=1, max=MAX_TRAJECTORIES)
    seed = validate.integer(seed, "seed", min=0, max=2**32 - 1)
    shard_size = validate.integer(shard_size, "shard_size", min=1, max=MAX_TRAJECTORIES)
    workers = min(2, os.cpu_count() or 1) if workers is None else validate.integer(workers, "workers", min=1, max=256)
    batch = (
        min(DEFAULT_BATCH_SIZE, shard_size)
        if batch_size is None
        else validate.integer(batch_size, "batch_size", min=1, max=100_000)
    )
    if shard_size % batch:
        raise ValueError(f"batch_size {batch} must divide shard_size {shard_size}")
    if noise is None:
        noise = OdometryNoise()
    elif not isinstance(noise, OdometryNoise):
        validate.fail("noise", "a sim.sensors.OdometryNoise or None", noise, TypeError)
    try:
        load_vehicle(vehicle)
    except (OSError, KeyError) as e:
        raise ValueError(f"vehicle {vehicle!r}: {e}") from None
    return M, seed, shard_size, workers, batch, noise


def _fly_shards(shards: Path, jobs: list, done: int, total: int, workers: int, progress: bool, backend) -> None:
    """Fly the shard ``jobs`` (:func:`fan_out_shards`) under a tqdm bar on stderr that starts at the
    ``done`` of ``total`` trajectories already on disk."""
    from tqdm import tqdm

    bar = tqdm(
        total=total,
        initial=done,
        unit="traj",
        desc="collect",
        disable=not progress,
        dynamic_ncols=True,
        file=sys.stderr,
    )
    try:
        if jobs:
            fan_out_shards(shards, jobs, workers, lambda result: bar.update(result[1]), shard_arrays, backend)
    finally:
        bar.close()


def _merge(path: Path, shards: Path, n_shards: int, config: dict, seed: int) -> None:
    keys = _SAMPLE_ARRAYS
    parts = {k: [] for k in keys}
    diverged, messages, t = [], [], None
    for k in range(n_shards):
        with np.load(shards / shard_name(k), allow_pickle=False) as z:
            t = z["t"]
            for key in keys:
                parts[key].append(z[key])
            diverged.append(z["diverged"])
            messages += json.loads(str(z["messages"]))
    div = np.concatenate(diverged)
    keep = ~div
    arrays = {"t": t, "T": np.array(T)}
    for key in keys:
        arrays[key] = np.concatenate(parts[key])[keep]
    arrays["index"] = np.flatnonzero(keep).astype(np.int64)
    meta = {k: v for k, v in config.items() if k not in ("shard_size", "batch_size")}
    meta.update(
        {
            "batch_size": config["batch_size"],
            "n_requested": int(len(div)),
            "n_trajectories": int(keep.sum()),
            "n_diverged": int(div.sum()),
            "diverged_index": np.flatnonzero(div).tolist(),
            "diverged_messages": messages[:50],
            "n_groups": int(len(np.unique(np.concatenate(parts["group"])))),
            "code_version": code_version(),
            "hausdorff": "d_window_directed: directed polyline distance flown -> commanded over [0, P*T] (label "
            "window_directed); d_hausdorff: symmetric polyline Hausdorff over [0, P*T] (label paper_symmetric); "
            "d_hausdorff_points: "
            "point-set Hausdorff of the samples (scipy directed_hausdorff both ways)",
            "units": {"t": "s", "T": "s", "positions": "m", "velocities": "m/s", "v_max": "m/s", "d_hausdorff": "m"},
            "coefficients": "paper convention tau(s) = sum_j c_j s^j / j!, per segment (torch_mppi.trajectory)",
            "seed": seed,
        }
    )
    arrays["metadata"] = np.array(json.dumps(meta, sort_keys=True))
    arrays["checksum"] = np.array(content_hash(arrays))
    try:
        save_npz(path, arrays)
    except OSError as e:
        raise ValueError(f"cannot write {str(path)!r}: {e.strerror or e}") from None


if __name__ == "__main__":
    # the command line lives in risk_mppi_cli; it imports train.collect itself, so worker
    # processes pickle train.collect, not __main__
    from risk_mppi_cli.collect import main

    sys.exit(main())
