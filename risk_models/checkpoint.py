"""Risk-model checkpoints: ``PATH.safetensors`` (tensors) + ``PATH.json`` (everything else).

JSON fields: ``format`` (``"risk-mppi/risk-model"``), ``format_version`` (2), ``kind``
(``"mlp"`` | ``"vmax_linear"`` | ``"mlp_tube"`` | ``"speed_tube"``, :mod:`risk_models.tube`),
``config`` (architecture, feature spec, normalisation, quantiles), ``quantile``, ``alpha``,
``conformal_offset`` (and optionally ``conformal_by_window``: ``window_s_edges`` and one offset
per window-length bin, :class:`~risk_models.Calibrated`), ``n_calibration``, ``tensors``
(name -> shape, dtype), ``safetensors_sha256`` (ties the pair together and detects corruption),
``metadata_sha256`` (SHA-256 over the canonical JSON of every other field, the tensor hash
included: binds the metadata -- an edited offset, say -- to the weights), plus the caller's
metadata (``dataset_hash``, ``metrics``, ``vehicle``, ...). A checkpoint of ``risk-mppi train``
also has ``train_run`` (the run's id, its metrics file, its command): it is complete only with
that metrics file next to it, of the same run (its ``run_id``), and refused otherwise, with the
command that rebuilds it (checkpoints of earlier versions have no ``train_run``).

Loading never unpickles: the JSON is parsed with ``json``, the tensors with
``safetensors.torch.load_file`` after the file's SHA-256 matched the JSON.  Every value is
validated at load (and at save): finite weights of the recorded dtypes, ``std > 0``,
``output_scale > 0``, levels in (0, 1), and a calibrated bound that is not silently zero (a
``VmaxLinear`` line ``intercept + offset >= 0`` with ``slope >= 0``, not both zero; an MLP offset
``> -output_scale``).  Any problem (a missing or corrupt file, a foreign format, a wrong
version, a binding or hash mismatch, a bad value) raises ``ValueError`` naming the file.

Version 1 files (no ``metadata_sha256``) are refused with a message; upgrade them loss-free with
``python -m risk_models.checkpoint upgrade PATH [PATH ...]`` (load, re-save the same tensors and
values, check identical outputs on a fixed batch).

Writes are atomic as a pair: both files are written under temporary names and moved into place
together (:func:`risk_models.files.staged_files`), so a failure or a Ctrl-C leaves the old pair
(or none); only a ``kill -9`` between the two renames can leave a pair whose hash mismatch is
reported.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from torch_mppi import validate

from .conformal import Calibrated
from .files import atomic_write, errors_named, staged_files
from .linear import VmaxLinear
from .mlp import MLPRisk
from .tube import SpeedTube, TubeMLP

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "save",
    "load",
    "checkpoint_paths",
    "read_metadata",
    "metadata_sha256",
    "check_calibration",
    "upgrade",
]

FORMAT = "risk-mppi/risk-model"
FORMAT_VERSION = 2
_KINDS = {"mlp": MLPRisk, "vmax_linear": VmaxLinear, "mlp_tube": TubeMLP, "speed_tube": SpeedTube}
# every tensor of a kind
_DTYPES = {"mlp": torch.float32, "vmax_linear": torch.float64, "mlp_tube": torch.float32, "speed_tube": torch.float64}
_RESERVED = {
    "format",
    "format_version",
    "kind",
    "config",
    "quantile",
    "alpha",
    "conformal_offset",
    "scale",
    "conformal_by_window",
    "n_calibration",
    "tensors",
    "safetensors_sha256",
    "metadata_sha256",
}
_REQUIRED = (
    "kind",
    "config",
    "quantile",
    "conformal_offset",
    "alpha",
    "n_calibration",
    "tensors",
    "safetensors_sha256",
)
_UPGRADE = "python -m risk_models.checkpoint upgrade"


def checkpoint_paths(path) -> tuple[Path, Path]:
    """``(PATH.safetensors, PATH.json)`` for ``PATH``, ``PATH.json`` or ``PATH.safetensors``."""
    try:
        p = Path(os.fspath(path))
    except TypeError:
        raise ValueError(f"checkpoint path must be a path, got {path!r}") from None
    if p.suffix in (".json", ".safetensors"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".safetensors"), p.with_name(p.name + ".json")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def metadata_sha256(doc: dict) -> str:
    """SHA-256 of the canonical JSON (sorted keys, no spaces, ASCII) of ``doc`` less its
    ``metadata_sha256`` field."""
    body = {k: v for k, v in doc.items() if k != "metadata_sha256"}
    return hashlib.sha256(
        json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False).encode("ascii")
    ).hexdigest()


def check_calibration(estimator, offset: float) -> None:
    """Refuse a calibrated bound that is silently zero (module doc); ValueError."""
    offset = validate.number(offset, "conformal_offset")
    if isinstance(estimator, VmaxLinear):
        if estimator.slope < 0:
            validate.fail("VmaxLinear.slope", ">= 0 (a bound that falls with speed)", estimator.slope)
        at0 = estimator.intercept + offset
        if at0 < 0 or (at0 == 0 and estimator.slope == 0):
            raise ValueError(
                f"VmaxLinear intercept + conformal_offset must be >= 0 (and the line not identically "
                f"0), got {estimator.intercept!r} + {offset!r}: the bound would be 0 at low speed, so "
                f"the risk term would silently vanish"
            )
    elif isinstance(estimator, SpeedTube):
        if estimator.a + offset <= 0 and estimator.b == 0 and estimator.c == 0:
            raise ValueError(
                f"SpeedTube a + conformal_offset must be > 0 when b = c = 0, got {estimator.a!r} + {offset!r}: "
                f"the bound would be 0 everywhere, so the risk term would silently vanish"
            )
    elif isinstance(estimator, MLPRisk):
        if not offset > -estimator.scale:
            raise ValueError(
                f"conformal_offset must be > -output_scale = {-estimator.scale!r}, got {offset!r}: the "
                f"bound of a typical trajectory would be 0, so the risk term would silently vanish"
            )


def _split(model):
    if isinstance(model, Calibrated):
        return model.estimator, model.offset, model.alpha, model.n_calibration, model.scale
    return model, 0.0, None, None, 1.0


def _window_bins(model) -> dict:
    """The per-window offsets of a calibrated model as the JSON field ``conformal_by_window``."""
    if not isinstance(model, Calibrated) or model.window_offsets is None:
        return {}
    return {"conformal_by_window": {"window_s_edges": list(model.window_edges), "offsets": list(model.window_offsets)}}


def save(path, model, metadata: dict | None = None) -> tuple[Path, Path]:
    """Write ``model`` (a :class:`Calibrated` around ``MLPRisk`` / ``VmaxLinear``, or a bare one:
    offset 0, alpha null) to ``PATH.safetensors`` + ``PATH.json``.  Returns both paths.

    Args:
        path: ``PATH`` without extension (``.json`` / ``.safetensors`` are stripped).
        metadata: JSON-serialisable extras (``dataset_hash``, ``metrics``, ``vehicle``, ...);
            keys may not collide with the reserved fields of the module docstring.
    Raises ValueError for values that :func:`load` would refuse.
    """
    metadata = dict(metadata or {})
    clash = _RESERVED & set(metadata)
    if clash:
        raise ValueError(f"metadata may not set the reserved keys {sorted(clash)}")
    est, offset, alpha, n_cal, scale = _split(model)
    kind = est.kind if isinstance(est, tuple(_KINDS.values())) else None
    if kind not in _KINDS or not isinstance(est, _KINDS[kind]):
        raise ValueError(
            f"model must be one of {', '.join(c.__name__ for c in _KINDS.values())} (optionally Calibrated), "
            f"got {type(est).__name__}"
        )
    check_calibration(est, offset)
    bins = _window_bins(model)
    for o in bins.get("conformal_by_window", {}).get("offsets", []):
        check_calibration(est, o)
    tensors = {k: v.detach().cpu().contiguous() for k, v in est.tensors().items()}
    st_path, js_path = checkpoint_paths(path)
    with staged_files((st_path, js_path)) as (tmp_st, tmp_js):  # the pair is put in place together
        with errors_named(st_path, tmp_st):  # no space left: the error names the checkpoint, not a temporary
            save_file(tensors, str(tmp_st), metadata={"format": FORMAT})
        doc = _document(est, kind, offset, alpha, n_cal, scale, bins, tensors, _sha256(tmp_st), metadata)
        with errors_named(js_path, tmp_js):
            tmp_js.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    return st_path, js_path


def _document(est, kind, offset, alpha, n_cal, scale, bins, tensors, sha, metadata) -> dict:
    """The checkpoint's JSON document (module doc), ``metadata_sha256`` included."""
    doc = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "config": est.config(),
        "quantile": est.level,
        "alpha": alpha,
        "conformal_offset": offset,
        "n_calibration": n_cal,
        **({"scale": scale} if scale != 1.0 else {}),  # v0.3's files have none: 1
        **bins,
        "tensors": {
            k: {"shape": list(v.shape), "dtype": str(v.dtype).removeprefix("torch.")} for k, v in tensors.items()
        },
        "safetensors_sha256": sha,
        **metadata,
    }
    doc["metadata_sha256"] = metadata_sha256(doc)
    return doc


def _no_constant(name):
    raise ValueError(f"non-standard JSON constant {name}")


def _read_doc(path, allow_v1: bool = False) -> dict:
    _, js_path = checkpoint_paths(path)
    if not js_path.is_file():
        given = Path(os.fspath(path))
        if given.exists() and not given.is_dir() and given.suffix not in (".json", ".safetensors"):  # not a pair
            raise ValueError(
                f"{given} is not a risk-model checkpoint: a checkpoint is a pair NAME.json + NAME.safetensors "
                f"(give NAME or either file of the pair)"
            )
        raise ValueError(f"risk-model checkpoint metadata {js_path} does not exist")
    try:
        doc = json.loads(js_path.read_bytes().decode("utf-8"), parse_constant=_no_constant)
    except (UnicodeDecodeError, ValueError, RecursionError) as e:  # JSONDecodeError is a ValueError
        raise ValueError(f"{js_path} is not a valid risk-model checkpoint JSON file ({e})") from None
    except OSError as e:
        raise ValueError(f"{js_path}: cannot read ({e.strerror or e})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ValueError(f"{js_path} is not a risk-model checkpoint (format must be {FORMAT!r})")
    version = doc.get("format_version")
    if version == 1 and not allow_v1:
        raise ValueError(
            f"{js_path} has format_version 1 (no metadata_sha256 binding the metadata to the weights); "
            f"upgrade it loss-free with `{_UPGRADE} {checkpoint_paths(path)[1].with_suffix('')}`"
        )
    if type(version) is not int or version not in ((1, FORMAT_VERSION) if allow_v1 else (FORMAT_VERSION,)):
        raise ValueError(
            f"{js_path} has format_version {version!r}; this code reads version {FORMAT_VERSION} "
            f"(regenerate the checkpoint)"
        )
    missing = [k for k in _REQUIRED + (("metadata_sha256",) if version == FORMAT_VERSION else ()) if k not in doc]
    if missing:
        raise ValueError(f"{js_path} lacks the fields {missing}")
    if version == FORMAT_VERSION:
        try:
            expect = metadata_sha256(doc)
        except (ValueError, RecursionError) as e:
            raise ValueError(f"{js_path}: {e}") from None
        if doc["metadata_sha256"] != expect:
            raise ValueError(
                f"{js_path}: metadata_sha256 does not match its contents: the metadata was edited or "
                f"damaged after saving (offset, config, ...); retrain or restore the file"
            )
    try:
        _check_fields(doc)
    except (ValueError, TypeError, KeyError, AttributeError) as e:
        raise ValueError(f"{js_path}: {e}") from None
    if "train_run" in doc:
        _check_run(js_path, doc["train_run"])
    return doc


def _check_run(js_path: Path, run) -> None:
    """A checkpoint of a ``risk-mppi train`` run (metadata ``train_run``: the run's ``id``, the
    name of its ``metrics`` file and the ``command`` that made it) is complete only with that
    metrics file next to it, of the same run (its ``run_id``); ValueError naming the file and the
    command that rebuilds it otherwise (a run that stopped midway, a metrics file deleted or
    replaced by another run's, a checkpoint copied without it)."""
    if not (
        isinstance(run, dict)
        and all(isinstance(run.get(k), str) and run[k] for k in ("id", "metrics", "command"))
        and Path(run["metrics"]).name == run["metrics"]
        and run["metrics"] not in (".", "..")
    ):
        raise ValueError(f"{js_path}: train_run must hold the run's id, its metrics file name and command")
    metrics = js_path.parent / run["metrics"]
    rebuild = f"rebuild it with `{run['command']} --force`, or copy {run['metrics']} of its run next to it"
    if not metrics.is_file():
        raise ValueError(
            f"{js_path}: incomplete: the `risk-mppi train` run that wrote it left no {run['metrics']} next to it "
            f"(a run is complete only with its metrics); {rebuild}"
        )
    try:
        got = json.loads(metrics.read_bytes().decode("utf-8"), parse_constant=_no_constant)
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as e:
        raise ValueError(f"{js_path}: its metrics {metrics} cannot be read ({e}); {rebuild}") from None
    theirs = got.get("run_id") if isinstance(got, dict) else None
    if theirs != run["id"]:
        raise ValueError(
            f"{js_path}: incomplete: {metrics.name} next to it is of another `risk-mppi train` run (run_id "
            f"{str(theirs)[:12]}, this checkpoint's {run['id'][:12]}: the run that wrote it did not finish); {rebuild}"
        )


def _check_fields(doc: dict) -> None:
    if doc["kind"] not in _KINDS:
        raise ValueError(f"unknown model kind {doc['kind']!r} (expected one of {sorted(_KINDS)})")
    if not isinstance(doc["config"], dict):
        validate.fail("config", "a JSON object", doc["config"])
    q = validate.number(doc["quantile"], "quantile")
    if not 0.0 < q < 1.0:
        validate.fail("quantile", "in (0, 1)", doc["quantile"])
    validate.number(doc["conformal_offset"], "conformal_offset")
    if doc["alpha"] is not None:
        a = validate.number(doc["alpha"], "alpha")
        if not 0.0 < a < 1.0:
            validate.fail("alpha", "in (0, 1) or null", doc["alpha"])
    if doc["n_calibration"] is not None:
        validate.integer(doc["n_calibration"], "n_calibration", min=1)
    sha = doc["safetensors_sha256"]
    if not (isinstance(sha, str) and len(sha) == 64 and all(c in "0123456789abcdef" for c in sha)):
        validate.fail("safetensors_sha256", "64 lowercase hex digits", sha)
    tensors = doc["tensors"]
    if not isinstance(tensors, dict):
        validate.fail("tensors", "a JSON object of name -> {shape, dtype}", tensors)
    for name, t in tensors.items():
        if not (isinstance(t, dict) and isinstance(t.get("shape"), list) and isinstance(t.get("dtype"), str)):
            validate.fail(f"tensors[{name!r}]", "{shape: [...], dtype: '...'}", t)
        for i, s in enumerate(t["shape"]):
            validate.integer(s, f"tensors[{name!r}].shape[{i}]", min=0)


def read_metadata(path) -> dict:
    """The validated JSON document of a checkpoint (no tensors loaded)."""
    return _read_doc(path)


def _load(path, allow_v1: bool = False) -> tuple[Calibrated, dict]:
    st_path, js_path = checkpoint_paths(path)
    doc = _read_doc(path, allow_v1)
    if not st_path.is_file():
        raise ValueError(f"risk-model checkpoint tensors {st_path} do not exist")
    if _sha256(st_path) != doc["safetensors_sha256"]:
        raise ValueError(
            f"{st_path} does not match the SHA-256 recorded in {js_path.name}: the file is corrupt, "
            f"tampered with, or from another save"
        )
    try:
        tensors = load_file(str(st_path))  # safetensors: a header + raw bytes, no pickle
    except (SafetensorError, OSError, ValueError, RuntimeError, TypeError) as e:
        raise ValueError(f"{st_path} is not a valid safetensors file ({e})") from None
    kind = doc["kind"]
    cls = _KINDS[kind]
    cfg = doc["config"]
    try:
        expected = cls.expected_shapes(cfg)
    except (KeyError, TypeError, ValueError, AttributeError, OverflowError) as e:
        raise ValueError(f"{js_path}: invalid model config ({e!r})") from None
    got = {k: tuple(v.shape) for k, v in tensors.items()}
    if got != expected:
        raise ValueError(f"{st_path}: tensor shapes {got} do not match the architecture in {js_path.name} {expected}")
    recorded = {k: (tuple(v["shape"]), v["dtype"]) for k, v in doc["tensors"].items()}
    actual = {k: (tuple(v.shape), str(v.dtype).removeprefix("torch.")) for k, v in tensors.items()}
    if recorded != actual:
        raise ValueError(f"{st_path}: tensors {actual} differ from those recorded in {js_path.name} {recorded}")
    want = _DTYPES[kind]
    for k, v in tensors.items():
        if v.dtype != want:
            raise ValueError(
                f"{st_path}: tensor {k} has dtype {v.dtype}, a {kind} checkpoint holds "
                f"{str(want).removeprefix('torch.')}"
            )
        if not bool(torch.isfinite(v).all()):
            raise ValueError(f"{st_path}: tensor {k} has {int((~torch.isfinite(v)).sum())} non-finite entries")
    try:
        model = cls.from_tensors(tensors, cfg)
        level = model.level
        if level != doc["quantile"]:
            raise ValueError(f"quantile {doc['quantile']!r} does not match the model's level {level!r}")
        check_calibration(model, doc["conformal_offset"])
        scale = validate.number(doc.get("scale", 1.0), "scale", positive=True)
        bins = doc.get("conformal_by_window")
        edges = offsets = None
        if bins is not None:
            if not isinstance(bins, dict) or set(bins) != {"window_s_edges", "offsets"}:
                raise ValueError("conformal_by_window must hold window_s_edges and offsets")
            edges, offsets = bins["window_s_edges"], bins["offsets"]
            for o in offsets:
                check_calibration(model, o)
        return Calibrated(
            model, doc["conformal_offset"], doc["alpha"], doc["n_calibration"], scale, edges, offsets
        ), doc
    except (KeyError, TypeError, ValueError, AttributeError, IndexError, OverflowError) as e:
        raise ValueError(f"{js_path}: invalid checkpoint ({e})") from None


def load(path) -> Calibrated:
    """Load ``PATH`` (or ``PATH.json`` / ``PATH.safetensors``) as a calibrated ``RiskEstimator``
    (``Calibrated(model, offset)``; callable on a ``TrajectoryBatch``, returns ``(N,)`` [m]).
    Check it against the planner with ``estimator.check_horizon(planner_config.horizon)``.

    Raises:
        ValueError: naming the file, for a missing/corrupt file, a foreign format, a wrong
            version, a hash or binding mismatch, or any invalid value (module doc).
    """
    return _load(path)[0]


# ---------------------------------------------------------------------------- upgrade
def _probe(model: Calibrated) -> torch.Tensor:
    """Bounds of a fixed, seeded batch of 2-segment min-jerk trajectories over the model's horizon."""
    from torch_mppi.trajectory import TrajectoryBatch

    horizon = model.estimator.spec.horizon if isinstance(model.estimator, MLPRisk) else 5.0
    g = torch.Generator().manual_seed(0)
    coeffs = (
        torch.randn(64, 2, 6, 3, generator=g, dtype=torch.float64)
        * torch.tensor([1.0, 1.0, 1.0, 0.5, 0.2, 0.1], dtype=torch.float64)[:, None]
    )
    t = torch.linspace(0.0, horizon, 51, dtype=torch.float64)
    return torch.cat(
        [
            model(TrajectoryBatch.from_coefficients(coeffs.to(dt), horizon / 2, t.to(dt))).double()
            for dt in (torch.float32, torch.float64)
        ]
    )


def upgrade(path) -> bool:
    """Rewrite a version-1 checkpoint as version 2, loss-free: same tensors, same values, plus
    ``metadata_sha256``; verified by identical JSON values and identical outputs on a fixed
    batch before the files are replaced.  Returns False when ``path`` already is version 2.

    The new JSON is written through :func:`risk_models.files.atomic_write`: an interrupted
    upgrade leaves the version-1 file as it was (and no temporary file)."""
    st_path, js_path = checkpoint_paths(path)
    model, doc = _load(path, allow_v1=True)
    if doc["format_version"] == FORMAT_VERSION:
        return False
    extras = {k: v for k, v in doc.items() if k not in _RESERVED}
    tmp = js_path.with_name(f".{js_path.stem}.upgrade")
    tmp_st, tmp_js = checkpoint_paths(tmp)
    try:
        save(tmp, model, extras)
        new, new_doc = _load(tmp)
        same_values = {k: v for k, v in new_doc.items() if k not in ("format_version", "metadata_sha256")} == {
            k: v for k, v in doc.items() if k != "format_version"
        }
        if (
            not same_values
            or not torch.equal(_probe(new), _probe(model))
            or tmp_st.read_bytes() != st_path.read_bytes()
        ):
            raise ValueError(f"{js_path}: the upgraded checkpoint would differ from the original; left unchanged")
        # the tensor file is byte-identical: only the JSON changes, to the verified bytes
        atomic_write(js_path, lambda dst: shutil.copyfile(tmp_js, dst))
    finally:
        for p in (tmp_st, tmp_js):
            p.unlink(missing_ok=True)
    return True


if __name__ == "__main__":  # the command line lives in risk_mppi_cli
    from risk_mppi_cli.checkpoint import main

    sys.exit(main())
