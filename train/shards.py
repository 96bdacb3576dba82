"""The files of a sharded collection, shared by the open-loop (:mod:`train.collect`) and the
closed-loop (:mod:`train.closed_loop`) collectors: pickle-free npz files written atomically with
content checksums, the shard folder with its manifest, the code fingerprint that binds a shard to
the code that flew it, and the fan-out of shard tasks over a backend.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import subprocess
import zipfile
from pathlib import Path

import numpy as np

from risk_models.files import atomic_write, write_text_atomic

__all__ = [
    "REPO",
    "write_npz",
    "save_npz",
    "content_hash",
    "read_npz",
    "checksum_problem",
    "load_dataset",
    "shard_name",
    "shard_problem",
    "fan_out_shards",
    "code_fingerprint",
    "code_version",
    "check_npz_out",
    "prepare_shards_dir",
    "shard_folder",
]

#: the repository root (the code fingerprint's files are named relative to it)
REPO = Path(__file__).resolve().parents[1]


def write_npz(file, arrays: dict) -> None:
    """``arrays`` as an uncompressed npz with fixed zip timestamps (equal data, equal bytes)."""
    with zipfile.ZipFile(file, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, value in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o644 << 16
            with zf.open(info, "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)


def save_npz(path: Path, arrays: dict) -> None:
    """The arrays (no pickles) as an npz at ``path``, atomically (an interrupted write leaves any
    earlier file intact)."""
    atomic_write(path, lambda tmp: write_npz(tmp, arrays))


def content_hash(arrays: dict) -> str:
    """SHA-256 hex digest over the names, dtypes, shapes and bytes of ``arrays`` (sorted by name),
    the ``checksum`` entry excluded."""
    h = hashlib.sha256()
    for k in sorted(arrays):
        if k == "checksum":
            continue
        a = np.ascontiguousarray(np.asarray(arrays[k]))
        h.update(f"{k}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def read_npz(path: Path) -> dict:
    """All arrays of the ``.npz`` file ``path``; ValueError naming the file for anything that is
    not a readable, pickle-free npz (a ``.npy`` array, damaged bytes, ...)."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: dataset not found (make one with `risk-mppi collect`)")
    with open(path, "rb") as fh:  # numpy's hint for a foreign file (allow_pickle=...) would mislead
        head = fh.read(6)
    if not head.startswith((b"PK", b"\x93NUMPY")):
        raise ValueError(
            f"{path}: not an .npz dataset (not a zip archive: starts with {head!r}); make one with "
            f"`risk-mppi collect` or `risk-mppi import-log`"
        )
    try:
        z = np.load(path, allow_pickle=False)
    except Exception as e:  # a file-format boundary: any parse failure is bad input
        raise ValueError(f"{path}: not a readable .npz dataset ({type(e).__name__}: {e})") from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: a single .npy array, not an .npz dataset (make one with `risk-mppi collect`)")
    try:
        with z:
            return {k: z[k] for k in z.files}
    except Exception as e:
        raise ValueError(f"{path}: not a readable .npz dataset ({type(e).__name__}: {e})") from None


def checksum_problem(arrays: dict) -> str | None:
    c = arrays.get("checksum")
    if c is None:
        return None
    if c.shape != () or c.dtype.kind != "U":
        return "its checksum is not a string"
    return None if str(c) == content_hash(arrays) else "its checksum does not match its contents"


def load_dataset(path) -> dict:
    """Load a collected dataset: its arrays (numpy) plus ``metadata`` parsed from JSON (a dict;
    ``{}`` when the file has none).  The ``checksum`` is verified when present.

    Raises:
        FileNotFoundError: no such file. ValueError: naming the file, for anything else (not an
            npz, damaged, a checksum mismatch, metadata that is not a JSON object).
    """
    path = Path(os.fspath(path))
    out = read_npz(path)
    problem = checksum_problem(out)
    if problem:
        raise ValueError(f"{path}: {problem}: the file was damaged or edited after collection")
    meta = out.get("metadata")
    if meta is None:
        out["metadata"] = {}
        return out
    if meta.shape != () or meta.dtype.kind != "U":
        raise ValueError(
            f"{path}: metadata must be a JSON string (0-d unicode array), got dtype {meta.dtype} shape {meta.shape}"
        )
    try:
        doc = json.loads(str(meta))
    except (ValueError, RecursionError) as e:
        raise ValueError(f"{path}: metadata is not valid JSON ({e})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: metadata must be a JSON object, got {type(doc).__name__}")
    out["metadata"] = doc
    return out


def shard_name(k: int) -> str:
    return f"shard_{k:05d}.npz"


def fan_out_shards(shards_dir: Path, jobs: list, workers: int, on_done, fn, backend=None) -> None:
    """Run the shard task ``fn(*job)`` (it returns a shard's arrays: :func:`train.collect.shard_arrays`,
    :mod:`train.closed_loop`'s) for every job on ``backend`` (a :mod:`sim.backends` backend;
    default: ``workers`` spawned local processes, one BLAS/torch thread each, that exit with
    this process), write each shard file here, in the driver, and call ``on_done((shard, n,
    n_diverged))`` as each finishes (``fn``: another shard task returning such arrays, e.g.
    :mod:`train.closed_loop`'s). A job carries its seeds, so where it runs (or reruns, after
    its worker died) does not change its bytes."""
    from sim.loop.backends import make_backend

    # always in spawned workers (also for workers == 1): the floating-point results then do not
    # depend on the caller's thread settings (they do, at the 1e-16 level)
    own = backend is None
    with make_backend(workers, in_process=False) if own else contextlib.nullcontext(backend) as b:
        for _, arrays in b.imap_unordered(fn, jobs):
            shard = int(arrays["shard"])
            save_npz(Path(shards_dir) / shard_name(shard), arrays)
            on_done((shard, len(arrays["group"]), int(arrays["diverged"].sum()) if "diverged" in arrays else 0))


def code_fingerprint() -> str:
    """sha256 over the sources that determine a shard's content (the flight simulator, its
    parameters, the spline code, the sampling, the distance labels and this file)."""
    files = [REPO / "sim" / f"{m}.py" for m in ("fly", "mjbatch", "reference", "controller", "sensors", "vehicle")]
    files += sorted((REPO / "sim" / "params").glob("*.toml"))
    files += [
        REPO / "torch_mppi" / "trajectory.py",
        REPO / "train" / "collect.py",
        REPO / "train" / "sampling.py",
        REPO / "risk_models" / "hausdorff.py",
    ]
    h = hashlib.sha256()
    for f in files:
        if f.is_file():
            h.update(str(f.relative_to(REPO)).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def code_version() -> dict:
    try:
        from importlib.metadata import version

        package = version("risk-mppi")
    except Exception:
        package = None
    try:
        git = (
            subprocess.run(
                ["git", "-C", str(REPO), "describe", "--always", "--dirty", "--tags"],
                capture_output=True,
                text=True,
                timeout=10,
            ).stdout.strip()
            or None
        )
    except (OSError, subprocess.SubprocessError):
        git = None
    return {"package": package, "git": git}


def check_npz_out(out) -> Path:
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


def prepare_shards_dir(shards: Path, config: dict) -> None:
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
            raise ValueError(
                f"{shards} holds a collection with a different configuration (differs in: "
                f"{', '.join(keys)}); delete it or choose another --out to start over"
            )
    else:
        if any(shards.glob("shard_*.npz")):
            raise ValueError(f"{shards} holds shards but no manifest.json; delete it or choose another --out")
        write_text_atomic(manifest, json.dumps(config, indent=1, sort_keys=True))
    for stale in [*shards.glob(".*.tmp"), *shards.glob("*.tmp-*")]:  # interrupted writes (and the old naming)
        with contextlib.suppress(OSError):
            stale.unlink()


def shard_problem(path: Path, config_hash: str, n: int | None, shard: int) -> str | None:
    """Why the existing shard file ``path`` cannot be used as shard ``shard`` (``n`` rows of the
    configuration ``config_hash``; ``None``: any number), or None when it can."""
    try:
        z = read_npz(path)
    except (OSError, ValueError) as e:
        return f"unreadable ({e})"
    try:
        problem = checksum_problem(z) if "checksum" in z else "it has no checksum"
        if problem:
            return problem
        if str(z["config_hash"]) != config_hash:
            return "it belongs to another configuration"
        if z["shard"].shape != () or int(z["shard"]) != shard:
            return f"it holds shard {z['shard'].tolist()!r}, not {shard} (a swapped file)"
        if n is not None and z["group"].shape != (n,):
            return f"it holds {z['group'].shape} rows, not {n}"
    except (KeyError, TypeError, ValueError) as e:
        return f"incomplete ({type(e).__name__}: {e})"
    return None


def shard_folder(path: Path, force: bool) -> Path:
    """``PATH.shards``; refuses (ValueError) an existing ``path`` without one unless ``force``."""
    shards = path.with_name(path.name + ".shards")
    if path.exists() and not shards.exists() and not force:
        raise ValueError(
            f"{path} exists and has no shard folder {shards.name}/ (not a collection to resume); "
            f"pass --force to replace it, or choose another --out"
        )
    return shards
