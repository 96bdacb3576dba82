"""Risk-model checkpoints: ``PATH.safetensors`` (tensors) + ``PATH.json`` (everything else).

JSON fields: ``format`` (``"risk-mppi/risk-model"``), ``format_version``, ``kind``
(``"mlp"`` | ``"vmax_linear"``), ``config`` (architecture, feature spec, normalisation,
quantiles), ``quantile``, ``alpha``, ``conformal_offset``, ``n_calibration``, ``tensors``
(name -> shape, dtype), ``safetensors_sha256`` (ties the pair together and detects corruption),
plus the caller's metadata (``dataset_hash``, ``metrics``, ``vehicle``, ...).

Loading never unpickles: the JSON is parsed with ``json``, the tensors with
``safetensors.torch.load_file`` after the file's SHA-256 matched the JSON.  Any problem (a
missing or corrupt file, a foreign format, a wrong version, shapes that do not fit the
architecture) raises ``ValueError`` naming the file.  Writes are atomic
(:func:`risk_models.files.atomic_write`), the tensors first, so a crash leaves either the old
pair or a pair whose hash mismatch is reported.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from torch_mppi import validate

from .conformal import Calibrated
from .files import atomic_write, write_text_atomic
from .linear import VmaxLinear
from .mlp import MLPRisk

__all__ = ["FORMAT", "FORMAT_VERSION", "save", "load", "checkpoint_paths", "read_metadata"]

FORMAT = "risk-mppi/risk-model"
FORMAT_VERSION = 1
_KINDS = {"mlp": MLPRisk, "vmax_linear": VmaxLinear}
_RESERVED = {"format", "format_version", "kind", "config", "quantile", "alpha", "conformal_offset",
             "n_calibration", "tensors", "safetensors_sha256"}


def checkpoint_paths(path) -> tuple[Path, Path]:
    """``(PATH.safetensors, PATH.json)`` for ``PATH``, ``PATH.json`` or ``PATH.safetensors``."""
    p = Path(os.fspath(path))
    if p.suffix in (".json", ".safetensors"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".safetensors"), p.with_name(p.name + ".json")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save(path, model, metadata: dict | None = None) -> tuple[Path, Path]:
    """Write ``model`` (a :class:`Calibrated` around ``MLPRisk`` / ``VmaxLinear``, or a bare one:
    offset 0, alpha null) to ``PATH.safetensors`` + ``PATH.json``.  Returns both paths.

    Args:
        path: ``PATH`` without extension (``.json`` / ``.safetensors`` are stripped).
        metadata: JSON-serialisable extras (``dataset_hash``, ``metrics``, ``vehicle``, ...);
            keys may not collide with the reserved fields of the module docstring.
    """
    metadata = dict(metadata or {})
    clash = _RESERVED & set(metadata)
    if clash:
        raise ValueError(f"metadata may not set the reserved keys {sorted(clash)}")
    if isinstance(model, Calibrated):
        est, offset, alpha, n_cal = model.estimator, model.offset, model.alpha, model.n_calibration
    else:
        est, offset, alpha, n_cal = model, 0.0, None, None
    kind = getattr(est, "kind", None)
    if kind not in _KINDS or not isinstance(est, _KINDS[kind]):
        raise ValueError(f"model must be an MLPRisk or VmaxLinear (optionally Calibrated), got {type(est).__name__}")
    tensors = {k: v.detach().cpu().contiguous() for k, v in est.tensors().items()}
    st_path, js_path = checkpoint_paths(path)
    atomic_write(st_path, lambda tmp: save_file(tensors, tmp, metadata={"format": FORMAT}))
    cfg = est.config()
    doc = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "config": cfg,
        "quantile": getattr(est, "level", getattr(est, "quantile", None)),
        "alpha": alpha,
        "conformal_offset": offset,
        "n_calibration": n_cal,
        "tensors": {k: {"shape": list(v.shape), "dtype": str(v.dtype).removeprefix("torch.")} for k, v in tensors.items()},
        "safetensors_sha256": _sha256(st_path),
        **metadata,
    }
    write_text_atomic(js_path, json.dumps(doc, indent=1, allow_nan=False) + "\n")
    return st_path, js_path


def read_metadata(path) -> dict:
    """The validated JSON document of a checkpoint (no tensors loaded)."""
    _, js_path = checkpoint_paths(path)
    if not js_path.is_file():
        raise ValueError(f"risk-model checkpoint metadata {js_path} does not exist")
    try:
        doc = json.loads(js_path.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{js_path} is not a valid risk-model checkpoint JSON file ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ValueError(f"{js_path} is not a risk-model checkpoint (format must be {FORMAT!r})")
    if doc.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{js_path} has format_version {doc.get('format_version')!r}; this code reads "
                         f"version {FORMAT_VERSION} (regenerate the checkpoint)")
    missing = {"kind", "config", "conformal_offset", "alpha", "tensors", "safetensors_sha256"} - set(doc)
    if missing:
        raise ValueError(f"{js_path} lacks the fields {sorted(missing)}")
    if doc["kind"] not in _KINDS:
        raise ValueError(f"{js_path}: unknown model kind {doc['kind']!r} (expected one of {sorted(_KINDS)})")
    return doc


def load(path) -> Calibrated:
    """Load ``PATH`` (or ``PATH.json`` / ``PATH.safetensors``) as a calibrated ``RiskEstimator``
    (``Calibrated(model, offset)``; callable on a ``TrajectoryBatch``, returns ``(N,)`` [m]).

    Raises:
        ValueError: naming the file, for a missing/corrupt file, a foreign format, a wrong
            version, a hash mismatch or tensors whose shapes do not fit the architecture.
    """
    st_path, js_path = checkpoint_paths(path)
    doc = read_metadata(path)
    if not st_path.is_file():
        raise ValueError(f"risk-model checkpoint tensors {st_path} do not exist")
    if _sha256(st_path) != doc["safetensors_sha256"]:
        raise ValueError(f"{st_path} does not match the SHA-256 recorded in {js_path.name}: the file is corrupt, "
                         f"tampered with, or from another save")
    try:
        tensors = load_file(str(st_path))  # safetensors: a header + raw bytes, no pickle
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise ValueError(f"{st_path} is not a valid safetensors file ({e})") from None
    cls = _KINDS[doc["kind"]]
    cfg = doc["config"]
    try:
        expected = cls.expected_shapes(cfg)
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{js_path}: invalid model config ({e!r})") from None
    got = {k: tuple(v.shape) for k, v in tensors.items()}
    if got != expected:
        raise ValueError(f"{st_path}: tensor shapes {got} do not match the architecture in {js_path.name} "
                         f"{expected}")
    try:
        model = cls.from_tensors(tensors, cfg)
        offset = validate.number(doc["conformal_offset"], "conformal_offset")
        return Calibrated(model, offset, doc["alpha"], doc.get("n_calibration"))
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{js_path}: invalid checkpoint ({e})") from None
