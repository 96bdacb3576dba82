"""Collect tracking-error data: commanded vs flown min-jerk trajectories and their Hausdorff distance.

    risk-mppi collect --out data/crazyflie2_24k.npz --trajectories 24000 --seed 0 [--workers 2]
    python -m train.collect --out ... (same arguments)

What is flown (the paper's Sec. IV-B, V): random 2-waypoint min-jerk trajectories (P = 2,
T = 2.5 s, stopping at the last waypoint: v_end = a_end = 0), B at a time through
:func:`sim.fly.fly` with the default odometry noise, recorded at 50 Hz over ``[0, P*T]``
(K = 251 samples; 50 Hz resolves the flown path to well under a millimetre of polyline error, see
:func:`polyline_hausdorff`, and keeps files small).

Sampling scheme of one batch (B trajectories; everything from one seeded generator):

1. **Peak speed.** A target ``v_max`` is drawn stratified in ``V_MAX_RANGE = [0.1, 3.0]`` m/s
   (one value in each of B equal bins, bins shuffled), so speeds are spread evenly up to the
   crazyflie2's limit.
2. **Hand-over state** (what a receding-horizon planner hands over, the closed loop replans every
   1 s): the state ``(v0, a0)`` at ``t_h ~ U[0.5, 1.5]`` s of a *previous* random 2-waypoint
   min-jerk trajectory from rest whose peak speed is ``rho * v_max``, ``rho ~ U[0, 1]``.
3. **Waypoints.** Steps ``g_p ~ N(0, diag(1, 1, 0.3^2))`` (mostly level flight, some 3-D spread)
   plus a continuation bias ``beta * v0/|v0|``, ``beta ~ U[0, 1.5]``; waypoints
   ``r_p = p0 + s * cumsum(g)_p``.
4. **Exact speed.** The spline is affine in ``s``: ``v(t) = v_h(t) + s v_u(t)`` (``v_h`` flies the
   hand-over state back to ``p0``). If ``max |v_h| > 0.9 v_max`` the hand-over state is scaled
   down (equivalently, a slower previous trajectory). ``s`` is then the smallest positive root of
   ``|v_h(t) + s v_u(t)| = v_max`` over a 401-point grid (closed form, per grid point), so the
   commanded peak speed equals the target; the stored ``v_max`` is re-evaluated on that grid.
5. **Initial state.** The vehicle starts *in* the hand-over state: true position ``p0``, velocity
   ``v0``, attitude with thrust axis along ``a0 + g e3`` and heading (ZYX yaw) 0 -- the only such
   attitude; it is what the controller's yaw-0 reference asks for up to a rotation about the
   thrust axis of at most a few degrees -- and zero body rates (motors start at hover thrust, a
   limitation of ``sim.fly``).

Dataset (``np.load(path, allow_pickle=False)``), M kept trajectories (diverged ones dropped and
counted in the metadata), K samples:

    t (K,) f8 [s]                 coefficients (M, P, 6, 3) f8     T () f8 [s]
    commanded_pos, commanded_vel, flown_pos (M, K, 3) f4 [m, m/s]
    v_max (M,) f8 [m/s]           d_hausdorff (M,) f8 [m]          d_hausdorff_points (M,) f8 [m]
    group (M,) i8 (one per simulated batch: split by it)          index (M,) i8 (position in the run)
    metadata () unicode: JSON (schema version, vehicle, controller gains, noise, sampling, seed, code)

``d_hausdorff`` (the label) is the symmetric Hausdorff distance between the two *polylines*
through the samples (each sample to the nearest point of the other polyline's segments), a
close approximation of the paper's continuous definition over ``[0, P*T]``. ``d_hausdorff_points``
is the plain point-set distance of the samples (what ``scipy.spatial.distance.directed_hausdorff``
both ways and ``sim.fly.symmetric_hausdorff`` give); it over-estimates by up to half the sample
spacing (3 cm at 3 m/s and 50 Hz), a bias that grows with speed -- don't train on it.

Storage: ``PATH.shards/`` holds ``manifest.json`` (the configuration; resuming with another one
is refused) and ``shard_XXXXX.npz`` files, each written atomically (temporary file in the same
directory + ``os.replace``). A shard's content depends only on (configuration, seed, shard index),
so an interrupted run resumes where it stopped, bit-identically, with any number of workers; the
merged ``PATH`` is written atomically at the end. The npz files are written with fixed zip
timestamps, so equal data gives byte-identical files.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import json
import math
import os
import subprocess
import sys
import zipfile
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from multiprocessing import get_context
from pathlib import Path

import numpy as np

__all__ = ["collect", "sample_batch", "simulate_batch", "polyline_hausdorff", "hover_quaternion",
           "load_dataset", "add_arguments", "run", "main", "SCHEMA_VERSION", "V_MAX_RANGE"]

SCHEMA_VERSION = 1
P = 2
T = 2.5
RECORD_RATE = 50.0
V_MAX_RANGE = (0.1, 3.0)
VERTICAL_SCALE = 0.3
HANDOVER_TIME = (0.5, 1.5)
HANDOVER_SPEED_FRACTION = (0.0, 1.0)
CONTINUATION_BIAS = (0.0, 1.5)
HANDOVER_SPEED_CAP = 0.9
START = (0.0, 0.0, 1.0)
SPEED_GRID = 401
DEFAULT_SHARD_SIZE = 512
DEFAULT_BATCH_SIZE = 512
ARRAYS = ("t", "coefficients", "T", "commanded_pos", "commanded_vel", "flown_pos", "v_max", "d_hausdorff",
          "d_hausdorff_points", "group", "index")
_REPO = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------- sampling
def hover_quaternion(acc: np.ndarray, gravity: float = 9.81) -> np.ndarray:
    """(B, 4) quaternions (w, x, y, z) whose body z axis is along ``acc (B, 3) + g e3`` and whose
    heading (ZYX yaw, ``atan2(R10, R00)``) is 0: ``b1 = e2 x b3 / |.|``, ``b2 = b3 x b1``."""
    from scipy.spatial.transform import Rotation

    b3 = np.asarray(acc, dtype=np.float64) + np.array([0.0, 0.0, gravity])
    b3 /= np.linalg.norm(b3, axis=1, keepdims=True)
    b1 = np.stack([b3[:, 2], np.zeros(len(b3)), -b3[:, 0]], axis=1)
    b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
    b2 = np.cross(b3, b1)
    R = np.stack([b1, b2, b3], axis=2)  # columns
    xyzw = Rotation.from_matrix(R).as_quat()
    q = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    return q * np.where(q[:, :1] < 0, -1.0, 1.0)


def _rng_pair(seed: int, group: int) -> tuple[np.random.Generator, int]:
    ss_sample, ss_noise = np.random.SeedSequence(int(seed), spawn_key=(int(group),)).spawn(2)
    return np.random.default_rng(ss_sample), int(ss_noise.generate_state(1, np.uint32)[0])


def sample_batch(seed: int, group: int, B: int) -> dict:
    """Sample batch ``group`` of seed ``seed`` (see the module doc): a dict of float64 arrays
    ``coefficients (B, P, 6, 3)``, ``v_max (B,)``, ``p0, v0, a0 (B, 3)``, ``quat (B, 4)`` and the
    int ``noise_seed`` for the simulator."""
    import torch
    from torch_mppi.trajectory import evaluate, min_jerk_coefficients

    rng, noise_seed = _rng_pair(seed, group)
    f64 = torch.float64
    tt = torch.from_numpy(np.linspace(0.0, P * T, SPEED_GRID))
    zero = torch.zeros(B, 3, dtype=f64)

    lo, hi = V_MAX_RANGE
    v_target = lo + (hi - lo) * (rng.permutation(B) + rng.random(B)) / B

    # hand-over state from a previous random trajectory from rest
    prev = rng.standard_normal((B, P, 3))
    prev[..., 2] *= VERTICAL_SCALE
    c_prev = min_jerk_coefficients(zero, zero, zero, torch.from_numpy(np.cumsum(prev, axis=1)), T)
    prev_peak = evaluate(c_prev, T, tt, 1)[1].norm(dim=-1).amax(-1).numpy()
    rho = rng.uniform(*HANDOVER_SPEED_FRACTION, B)
    t_h = rng.uniform(*HANDOVER_TIME, B)
    _, vh, ah = evaluate(c_prev, T, torch.from_numpy(t_h), 2)  # (B, B, 3): take the diagonal
    k = np.arange(B)
    scale_prev = (rho * v_target / prev_peak)[:, None]
    v0, a0 = vh.numpy()[k, k] * scale_prev, ah.numpy()[k, k] * scale_prev

    # waypoint steps with a continuation bias along v0
    steps = rng.standard_normal((B, P, 3))
    steps[..., 2] *= VERTICAL_SCALE
    speed0 = np.linalg.norm(v0, axis=1, keepdims=True)
    heading = np.divide(v0, speed0, out=np.zeros_like(v0), where=speed0 > 1e-9)
    steps += rng.uniform(*CONTINUATION_BIAS, B)[:, None, None] * heading[:, None, :]
    offsets = torch.from_numpy(np.cumsum(steps, axis=1))

    p0 = np.broadcast_to(np.asarray(START, dtype=np.float64), (B, 3)).copy()
    p0_t = torch.from_numpy(p0)
    c_u = min_jerk_coefficients(zero, zero, zero, offsets, T)
    V_u = evaluate(c_u, T, tt, 1)[1].numpy()  # (B, G, 3)

    def homogeneous(v0_, a0_):
        return min_jerk_coefficients(p0_t, torch.from_numpy(v0_), torch.from_numpy(a0_),
                                     p0_t[:, None].expand(B, P, 3), T)

    V_h = evaluate(homogeneous(v0, a0), T, tt, 1)[1].numpy()
    f0 = np.linalg.norm(V_h, axis=-1).max(-1)
    factor = np.minimum(1.0, HANDOVER_SPEED_CAP * v_target / np.maximum(f0, 1e-12))
    v0, a0 = v0 * factor[:, None], a0 * factor[:, None]
    V_h = V_h * factor[:, None, None]

    # smallest s > 0 with max_t |V_h + s V_u| = v_target (each |.|^2 is a convex quadratic in s,
    # below v_target^2 at s = 0)
    qa = (V_u * V_u).sum(-1)
    qb = (V_h * V_u).sum(-1)
    qc = (V_h * V_h).sum(-1) - v_target[:, None] ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        root = (-qb + np.sqrt(qb * qb - qa * qc)) / qa
    root = np.where(qa > 1e-18, root, np.inf)
    s = root.min(-1)

    wp = p0_t[:, None] + offsets * torch.from_numpy(s)[:, None, None]
    coeffs = min_jerk_coefficients(p0_t, torch.from_numpy(v0), torch.from_numpy(a0), wp, T)
    v_max = evaluate(coeffs, T, tt, 1)[1].norm(dim=-1).amax(-1).numpy()
    return {"coefficients": coeffs.numpy(), "v_max": v_max, "p0": p0, "v0": v0, "a0": a0,
            "quat": hover_quaternion(a0), "noise_seed": noise_seed}


def polyline_hausdorff(a, b, chunk: int = 16) -> np.ndarray:
    """Symmetric Hausdorff distance between the polylines through ``a (B, K, 3)`` and ``b (B, L, 3)``.

    Directed part: the largest distance from a vertex of one polyline to the nearest point on the
    *segments* of the other (exact point-segment distances). It is <= the point-set distance of
    the vertices and converges to the continuous curve distance as the sampling gets finer.
    Returns (B,) float64.
    """
    import torch

    a = torch.as_tensor(np.asarray(a, dtype=np.float64))
    b = torch.as_tensor(np.asarray(b, dtype=np.float64))
    if a.ndim != 3 or a.shape[-1] != 3 or b.ndim != 3 or b.shape[-1] != 3 or a.shape[0] != b.shape[0]:
        raise ValueError(f"a, b must have shapes (B, K, 3), (B, L, 3); got {tuple(a.shape)}, {tuple(b.shape)}")

    def directed(x, y):  # x (c, K, 3) vertices, y (c, L, 3) polyline
        if y.shape[1] == 1:
            return (x - y).norm(dim=-1).amax(-1)
        y0, d = y[:, :-1], y[:, 1:] - y[:, :-1]  # (c, L-1, 3)
        dd = (d * d).sum(-1).clamp_min(1e-30)  # (c, L-1)
        rel = x[:, :, None] - y0[:, None]  # (c, K, L-1, 3)
        u = ((rel * d[:, None]).sum(-1) / dd[:, None]).clamp(0.0, 1.0)
        dist = (rel - u[..., None] * d[:, None]).norm(dim=-1)
        return dist.amin(-1).amax(-1)

    out = np.empty(a.shape[0])
    for s in range(0, a.shape[0], chunk):
        x, y = a[s:s + chunk], b[s:s + chunk]
        out[s:s + chunk] = torch.maximum(directed(x, y), directed(y, x)).numpy()
    return out


def simulate_batch(seed: int, group: int, B: int, vehicle: str = "crazyflie2", noise=None) -> dict:
    """Sample and fly batch ``group``; returns the shard arrays (all B rows, diverged included,
    with a ``diverged (B,)`` mask), plus ``flown_vel`` and ``initial_quat`` for inspection."""
    from sim.fly import VehicleState, fly, symmetric_hausdorff
    from sim.sensors import OdometryNoise

    noise = OdometryNoise() if noise is None else noise
    smp = sample_batch(seed, group, B)
    state = VehicleState(smp["p0"], smp["v0"], smp["quat"], np.zeros((B, 3)))
    res = fly(smp["coefficients"], T, initial_state=state, noise=noise, seed=smp["noise_seed"], vehicle=vehicle,
              record_rate=RECORD_RATE)
    return {"t": res.t, "coefficients": smp["coefficients"], "commanded_pos": res.commanded_pos.astype(np.float32),
            "commanded_vel": res.commanded_vel.astype(np.float32), "flown_pos": res.flown_pos.astype(np.float32),
            "v_max": smp["v_max"], "d_hausdorff": polyline_hausdorff(res.commanded_pos, res.flown_pos),
            "d_hausdorff_points": symmetric_hausdorff(res.commanded_pos, res.flown_pos),
            "group": np.full(B, group, dtype=np.int64), "diverged": res.diverged.copy(),
            "messages": list(res.messages), "flown_vel": res.flown_vel, "initial_quat": smp["quat"]}


# ---------------------------------------------------------------------------- files
def _save_npz(path: Path, arrays: dict) -> None:
    """Write ``arrays`` as an (uncompressed) npz atomically, with fixed zip timestamps."""
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    try:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
            for name, value in arrays.items():
                info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.external_attr = 0o644 << 16
                with zf.open(info, "w", force_zip64=True) as fh:
                    np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def _write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def load_dataset(path) -> dict:
    """Load a collected dataset: its arrays (numpy) plus ``metadata`` parsed from JSON."""
    with np.load(path, allow_pickle=False) as z:
        out = {k: z[k] for k in z.files}
    out["metadata"] = json.loads(str(out["metadata"]))
    return out


def _shard_name(k: int) -> str:
    return f"shard_{k:05d}.npz"


def _run_shard(shards_dir: str, seed: int, shard: int, n: int, batch: int, vehicle: str, noise, config_hash: str,
               group0: int) -> tuple[int, int, int]:
    """Simulate shard ``shard`` (``n`` trajectories, batches of ``batch``) and write it atomically."""
    parts = [simulate_batch(seed, group0 + j, min(batch, n - j * batch), vehicle, noise)
             for j in range(math.ceil(n / batch))]
    arrays = {"t": parts[0]["t"], "config_hash": np.array(config_hash), "shard": np.array(shard)}
    for key in ("coefficients", "commanded_pos", "commanded_vel", "flown_pos", "v_max", "d_hausdorff",
                "d_hausdorff_points", "group", "diverged"):
        arrays[key] = np.concatenate([p[key] for p in parts])
    arrays["messages"] = np.array(json.dumps([m for p in parts for m in p["messages"]]))
    _save_npz(Path(shards_dir) / _shard_name(shard), arrays)
    return shard, n, int(arrays["diverged"].sum())


def _worker_init() -> None:
    import torch
    torch.set_num_threads(1)


@contextlib.contextmanager
def _single_threaded_env():
    """Child processes inherit one BLAS/OpenMP thread (set before they import numpy)."""
    keys = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    old = {k: os.environ.get(k) for k in keys}
    os.environ.update({k: "1" for k in keys})
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


# ---------------------------------------------------------------------------- configuration
def _code_fingerprint() -> str:
    """sha256 over the sources that determine a shard's content (the flight simulator, its
    parameters, the spline code and this file)."""
    files = [_REPO / "sim" / f"{m}.py" for m in ("fly", "controller", "sensors", "vehicle")]
    files += sorted((_REPO / "sim" / "params").glob("*.toml"))
    files += [_REPO / "torch_mppi" / "trajectory.py", Path(__file__).resolve()]
    h = hashlib.sha256()
    for f in files:
        if f.is_file():
            h.update(str(f.relative_to(_REPO)).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def _code_version() -> dict:
    try:
        from importlib.metadata import version
        package = version("risk-mppi")
    except Exception:
        package = None
    try:
        git = subprocess.run(["git", "-C", str(_REPO), "describe", "--always", "--dirty", "--tags"],
                             capture_output=True, text=True, timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        git = None
    return {"package": package, "git": git}


def _check_int(x, name: str, minimum: int) -> int:
    if isinstance(x, bool) or not isinstance(x, (int, np.integer)) or x < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {x!r}")
    return int(x)


def _check_out(out) -> Path:
    try:
        path = Path(os.fspath(out))
    except TypeError:
        raise ValueError(f"out must be a path, got {out!r}") from None
    if path.suffix != ".npz":
        raise ValueError(f"out must be a .npz file path, got {str(path)!r}")
    if path.is_dir():
        raise ValueError(f"out {str(path)!r} is a directory")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f"out {str(path)!r}: {str(parent)!r} is not a directory")
            break
    return path


def _config(seed, trajectories, shard_size, batch, vehicle, noise) -> dict:
    from sim.controller import load_gains
    from sim.vehicle import load_vehicle

    params = load_vehicle(vehicle)
    return {
        "schema_version": SCHEMA_VERSION, "seed": seed, "trajectories": trajectories, "shard_size": shard_size,
        "batch_size": batch, "vehicle": dataclasses.asdict(params), "controller": dataclasses.asdict(load_gains(params.name)),
        "noise": dataclasses.asdict(noise),
        "trajectory": {"P": P, "T": T, "v_end": 0.0, "a_end": 0.0, "record_rate_hz": RECORD_RATE,
                       "horizon_s": P * T},
        "sampling": {"v_max_range": list(V_MAX_RANGE), "v_max": "stratified uniform, one per B bins",
                     "vertical_scale": VERTICAL_SCALE, "handover_time_s": list(HANDOVER_TIME),
                     "handover_speed_fraction": list(HANDOVER_SPEED_FRACTION),
                     "continuation_bias": list(CONTINUATION_BIAS), "handover_speed_cap": HANDOVER_SPEED_CAP,
                     "start": list(START), "speed_grid": SPEED_GRID,
                     "initial_state": "true v0, thrust axis along a0 + g e3, ZYX yaw 0, zero body rates"},
        "code_fingerprint": _code_fingerprint(),
    }


def _prepare_shards_dir(shards: Path, config: dict) -> None:
    manifest = shards / "manifest.json"
    try:
        shards.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"cannot create shard directory {str(shards)!r}: {e.strerror or e}") from None
    if manifest.exists():
        try:
            old = json.loads(manifest.read_text())
        except (OSError, ValueError):
            raise ValueError(f"{manifest}: unreadable manifest; delete {shards} to start over") from None
        if old != config:
            keys = sorted(k for k in set(old) | set(config) if old.get(k) != config.get(k))
            raise ValueError(f"{shards} holds a collection with a different configuration (differs in: "
                             f"{', '.join(keys)}); delete it or choose another --out to start over")
    else:
        if any(shards.glob("shard_*.npz")):
            raise ValueError(f"{shards} holds shards but no manifest.json; delete it or choose another --out")
        _write_text_atomic(manifest, json.dumps(config, indent=1, sort_keys=True))
    for stale in shards.glob("*.tmp-*"):
        with contextlib.suppress(OSError):
            stale.unlink()


def _shard_ok(path: Path, config_hash: str, n: int) -> bool:
    try:
        with np.load(path, allow_pickle=False) as z:
            return str(z["config_hash"]) == config_hash and z["group"].shape == (n,)
    except Exception:
        return False


# ---------------------------------------------------------------------------- public entry point
def collect(out, trajectories: int, seed: int, workers: int | None = None, shard_size: int = DEFAULT_SHARD_SIZE,
            progress: bool = True, vehicle: str = "crazyflie2", noise=None, batch_size: int | None = None) -> Path:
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

    Returns:
        The output path. Raises ValueError on invalid arguments or a mismatched shard directory.
    """
    from sim.sensors import OdometryNoise
    from sim.vehicle import load_vehicle

    path = _check_out(out)
    M = _check_int(trajectories, "trajectories", 1)
    seed = _check_int(seed, "seed", 0)
    shard_size = _check_int(shard_size, "shard_size", 1)
    workers = min(2, os.cpu_count() or 1) if workers is None else _check_int(workers, "workers", 1)
    batch = min(DEFAULT_BATCH_SIZE, shard_size) if batch_size is None else _check_int(batch_size, "batch_size", 1)
    if shard_size % batch:
        raise ValueError(f"batch_size {batch} must divide shard_size {shard_size}")
    if noise is None:
        noise = OdometryNoise()
    elif not isinstance(noise, OdometryNoise):
        raise ValueError(f"noise must be a sim.sensors.OdometryNoise or None, got {noise!r}")
    try:
        load_vehicle(vehicle)
    except (OSError, KeyError) as e:
        raise ValueError(f"vehicle {vehicle!r}: {e}") from None

    config = json.loads(json.dumps(_config(seed, M, shard_size, batch, vehicle, noise)))  # as stored
    config_hash = hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()
    shards = path.with_name(path.name + ".shards")
    _prepare_shards_dir(shards, config)

    n_shards = math.ceil(M / shard_size)
    sizes = [min(shard_size, M - k * shard_size) for k in range(n_shards)]
    todo = [k for k in range(n_shards) if not _shard_ok(shards / _shard_name(k), config_hash, sizes[k])]
    jobs = [(str(shards), seed, k, sizes[k], batch, vehicle, noise, config_hash, k * (shard_size // batch))
            for k in todo]

    from tqdm import tqdm
    bar = tqdm(total=M, initial=M - sum(sizes[k] for k in todo), unit="traj", desc="collect",
               disable=not progress, dynamic_ncols=True, file=sys.stderr)
    try:
        if jobs:
            # always in spawned workers with one BLAS/torch thread each: the floating-point results
            # then do not depend on the caller's thread settings (they do, at the 1e-16 level)
            with _single_threaded_env(), ProcessPoolExecutor(min(workers, len(jobs)), mp_context=get_context("spawn"),
                                                             initializer=_worker_init) as pool:
                pending = {pool.submit(_run_shard, *job) for job in jobs}
                try:
                    while pending:
                        done, pending = wait(pending, return_when=FIRST_COMPLETED)
                        for f in done:
                            bar.update(f.result()[1])
                except BaseException:
                    for f in pending:
                        f.cancel()
                    raise
    finally:
        bar.close()
    _merge(path, shards, n_shards, config, seed)
    return path


def _merge(path: Path, shards: Path, n_shards: int, config: dict, seed: int) -> None:
    keys = ("coefficients", "commanded_pos", "commanded_vel", "flown_pos", "v_max", "d_hausdorff",
            "d_hausdorff_points", "group")
    parts = {k: [] for k in keys}
    diverged, messages, t = [], [], None
    for k in range(n_shards):
        with np.load(shards / _shard_name(k), allow_pickle=False) as z:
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
    meta.update({
        "batch_size": config["batch_size"], "n_requested": int(len(div)), "n_trajectories": int(keep.sum()),
        "n_diverged": int(div.sum()), "diverged_index": np.flatnonzero(div).tolist(),
        "diverged_messages": messages[:50], "n_groups": int(len(np.unique(np.concatenate(parts["group"])))),
        "code_version": _code_version(),
        "hausdorff": "d_hausdorff: symmetric polyline Hausdorff over [0, P*T] (label); d_hausdorff_points: "
                     "point-set Hausdorff of the samples (scipy directed_hausdorff both ways)",
        "units": {"t": "s", "T": "s", "positions": "m", "velocities": "m/s", "v_max": "m/s", "d_hausdorff": "m"},
        "coefficients": "paper convention tau(s) = sum_j c_j s^j / j!, per segment (torch_mppi.trajectory)",
        "seed": seed,
    })
    arrays["metadata"] = np.array(json.dumps(meta, sort_keys=True))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        _save_npz(path, arrays)
    except OSError as e:
        raise ValueError(f"cannot write {str(path)!r}: {e.strerror or e}") from None


# ---------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``collect`` options to ``parser`` (for registering it as a subcommand)."""
    parser.add_argument("--out", required=True, help="output .npz (shards go to OUT.shards/)")
    parser.add_argument("--trajectories", required=True, type=int, help="number of trajectories to fly")
    parser.add_argument("--seed", required=True, type=int, help="random seed (>= 0)")
    parser.add_argument("--workers", type=int, default=None,
                        help="local worker processes (default min(2, CPU count)); the data does not depend on it")
    parser.add_argument("--shard-size", type=int, default=DEFAULT_SHARD_SIZE,
                        help=f"trajectories per shard file (default {DEFAULT_SHARD_SIZE})")
    parser.add_argument("--batch-size", type=int, default=None,
                        help="vehicles simulated together, one 'group' (default min(512, shard size))")
    parser.add_argument("--vehicle", default="crazyflie2", help="vehicle name (sim/params)")
    parser.add_argument("--noise", default="default",
                        help="odometry noise table of sim/params/noise.toml, or 'none' (default: default)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def run(args: argparse.Namespace) -> int:
    """Run a parsed ``collect`` command; errors print one line to stderr and return 2."""
    prog = "risk-mppi collect"
    try:
        from sim.sensors import OdometryNoise
        noise = OdometryNoise.none() if args.noise == "none" else OdometryNoise.from_toml(args.noise)
        path = collect(args.out, args.trajectories, args.seed, workers=args.workers, shard_size=args.shard_size,
                       progress=not args.no_progress, vehicle=args.vehicle, noise=noise, batch_size=args.batch_size)
    except (ValueError, OSError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; finished shards are kept, rerun the same command to resume", file=sys.stderr)
        return 130
    meta = json.loads(str(np.load(path, allow_pickle=False)["metadata"]))
    print(f"wrote {path}: {meta['n_trajectories']} trajectories ({meta['n_diverged']} diverged and dropped)")
    return 0


class _OneLineParser(argparse.ArgumentParser):
    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def main(argv=None) -> int:
    """``python -m train.collect`` / ``risk-mppi collect`` entry point; returns the exit code."""
    parser = add_arguments(_OneLineParser(prog="risk-mppi collect", description=__doc__.split("\n\n")[0]))
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    from train.collect import main as _main  # so worker processes pickle train.collect, not __main__

    sys.exit(_main())
