"""Property-based fuzzing of the files the project reads: checkpoint JSON and tensors, dataset
``.npz`` files and course TOML files.  Every input either loads or raises ``ValueError`` naming
the file -- never any other exception.  Bounded: ~50 examples per property."""

from __future__ import annotations

import copy
import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from safetensors.torch import save_file

import sim.courses as courses
import train.collect as tc
import train.risk as tr
from risk_models import Calibrated, FeatureSpec, MLPRisk, QuantileNet, VmaxLinear
from risk_models.checkpoint import load, metadata_sha256, save
from torch_mppi.trajectory import min_jerk_coefficients

REPO = Path(__file__).resolve().parents[1]
FUZZ = settings(
    max_examples=50,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)

json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(10**20), 10**20)
    | st.sampled_from([0, 1, -1, 0.0, -1e-9, 1e300])
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=6),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c, max_size=4),
    max_leaves=8,
)


def _paths(x, prefix=()):
    """Every location in a JSON document: tuples of keys / indices."""
    out = [prefix]
    if isinstance(x, dict):
        for k, v in x.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(x, list):
        for i, v in enumerate(x):
            out += _paths(v, prefix + (i,))
    return out


def _mutate(doc, where, value, delete: bool):
    if not where:
        return value
    d = doc
    for k in where[:-1]:
        d = d[k]
    if delete:
        del d[where[-1]]
    else:
        d[where[-1]] = value
    return doc


def _assert_names(err: ValueError, *paths: Path) -> None:
    assert any(p.name in str(err) for p in paths), str(err)
    event(f"ValueError: {str(err).split(': ', 1)[-1][:40]}")


def _bytes_mutations():
    return st.lists(
        st.tuples(st.sampled_from(["flip", "cut", "insert", "delete"]), st.floats(0, 1), st.integers(1, 255)),
        min_size=1,
        max_size=3,
    )


def _apply_bytes(raw: bytes, ops) -> bytes:
    b = bytearray(raw)
    for op, where, x in ops:
        i = min(int(where * len(b)), max(len(b) - 1, 0))
        if not b:
            break
        if op == "flip":
            b[i] ^= x
        elif op == "cut":
            del b[i:]
        elif op == "insert":
            b[i:i] = bytes([x]) * (x % 7 + 1)
        else:
            del b[i : i + x % 16 + 1]
    return bytes(b)


# ------------------------------------------------------------------ checkpoints
@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    spec = FeatureSpec(n_grid=2)
    net = QuantileNet(
        spec.n_features,
        (6,),
        (0.5, 0.95),
        torch.zeros(spec.n_features),
        torch.ones(spec.n_features),
        0.02,
        generator=torch.Generator().manual_seed(0),
    )
    save(d / "mlp", Calibrated(MLPRisk.from_net(net, spec), 0.001, 0.05, 50), {"vehicle": "x", "metrics": {"a": 1}})
    save(d / "vmax_linear", Calibrated(VmaxLinear(0.003, 0.014), -0.0001, 0.05, 50), {"vehicle": "x"})
    return d


def _fresh(checkpoints: Path, kind: str, tmp: Path) -> tuple[Path, Path, Path]:
    base = tmp / kind
    for ext in (".json", ".safetensors"):
        shutil.copy(checkpoints / f"{kind}{ext}", base.with_suffix(ext))
    return base, base.with_suffix(".json"), base.with_suffix(".safetensors")


def _load_ok_or_named(base, *paths):
    try:
        load(base)
        event("loaded")
    except ValueError as e:
        _assert_names(e, *paths)


@FUZZ
@given(
    kind=st.sampled_from(["mlp", "vmax_linear"]),
    pick=st.integers(0, 10**6),
    value=json_values,
    delete=st.booleans(),
    rebind=st.booleans(),
)
@pytest.mark.slow
def test_checkpoint_json_values(checkpoints, tmp_path_factory, kind, pick, value, delete, rebind):
    base, js, stf = _fresh(checkpoints, kind, tmp_path_factory.mktemp("j"))
    doc = json.loads(js.read_text())
    where = _paths(doc)[pick % len(_paths(doc))]
    doc = _mutate(copy.deepcopy(doc), where, value, delete and bool(where))
    if rebind and isinstance(doc, dict):  # so the value checks, not only the binding, are exercised
        doc["metadata_sha256"] = metadata_sha256(doc)
    js.write_text(json.dumps(doc))
    _load_ok_or_named(base, js, stf)


@FUZZ
@given(kind=st.sampled_from(["mlp", "vmax_linear"]), ops=_bytes_mutations(), which=st.sampled_from(["json", "st"]))
def test_checkpoint_bytes(checkpoints, tmp_path_factory, kind, ops, which):
    base, js, stf = _fresh(checkpoints, kind, tmp_path_factory.mktemp("b"))
    f = js if which == "json" else stf
    f.write_bytes(_apply_bytes(f.read_bytes(), ops))
    _load_ok_or_named(base, js, stf)


@FUZZ
@given(
    kind=st.sampled_from(["mlp", "vmax_linear"]),
    pick=st.integers(0, 100),
    dtype=st.sampled_from(
        [torch.float32, torch.float64, torch.float16, torch.bfloat16, torch.int64, torch.uint8, torch.bool]
    ),
    shape=st.sampled_from(["same", "flat", "extra", "empty"]),
    fill=st.sampled_from(["keep", "nan", "inf", "zero", "huge", "negative"]),
    record=st.booleans(),
)
def test_checkpoint_tensors(checkpoints, tmp_path_factory, kind, pick, dtype, shape, fill, record):
    base, js, stf = _fresh(checkpoints, kind, tmp_path_factory.mktemp("t"))
    from safetensors.torch import load_file

    tensors = load_file(str(stf))
    name = sorted(tensors)[pick % len(tensors)]
    t = tensors[name].clone()
    t = {
        "keep": t,
        "nan": torch.full_like(t, float("nan")),
        "inf": torch.full_like(t, float("inf")),
        "zero": torch.zeros_like(t),
        "huge": torch.full_like(t, 1e38),
        "negative": -t.abs() - 1,
    }[fill]
    t = {"same": t, "flat": t.reshape(-1), "extra": t.unsqueeze(0), "empty": t.reshape(-1)[:0]}[shape]
    tensors[name] = t.to(dtype).contiguous()
    save_file(tensors, str(stf))
    doc = json.loads(js.read_text())
    doc["safetensors_sha256"] = hashlib.sha256(stf.read_bytes()).hexdigest()
    if record:
        doc["tensors"] = {
            k: {"shape": list(v.shape), "dtype": str(v.dtype).removeprefix("torch.")} for k, v in tensors.items()
        }
    doc["metadata_sha256"] = metadata_sha256(doc)
    js.write_text(json.dumps(doc))
    _load_ok_or_named(base, js, stf)


# ------------------------------------------------------------------ datasets
def _dataset_arrays(M: int = 60) -> dict:
    rng = np.random.default_rng(0)
    z = np.zeros((M, 3))
    wps = np.cumsum(rng.normal(0, 1.0, (M, 2, 3)), axis=1)
    c = min_jerk_coefficients(torch.tensor(z), torch.tensor(z), torch.tensor(z), torch.tensor(wps), 2.5).numpy()
    return {
        "coefficients": c,
        "T": np.array(2.5),
        "d_hausdorff": 0.005 + rng.random(M) * 0.01,
        "group": np.arange(M) // 10,
        "metadata": np.array(json.dumps({"vehicle": "testcopter"})),
    }


def _weird_array(kind: str, shape: tuple, fill: str) -> np.ndarray:
    dtype = {
        "f8": np.float64,
        "f4": np.float32,
        "i8": np.int64,
        "bool": np.bool_,
        "U": "U5",
        "c16": np.complex128,
        "u1": np.uint8,
    }[kind]
    if kind == "U":
        return np.full(shape, "ab", dtype=dtype)
    base = {"zero": 0, "one": 1, "nan": np.nan, "inf": np.inf, "neg": -1}[fill]
    with np.errstate(invalid="ignore"):
        if kind in ("i8", "u1", "bool") and fill in ("nan", "inf"):
            base = 1
        return np.full(shape, base).astype(dtype)


@FUZZ
@given(
    key=st.sampled_from(["coefficients", "T", "d_hausdorff", "group", "metadata", "t", "checksum"]),
    op=st.sampled_from(["replace", "delete", "metadata"]),
    kind=st.sampled_from(["f8", "f4", "i8", "bool", "U", "c16", "u1"]),
    shape=st.sampled_from([(), (60,), (59,), (60, 2, 6, 3), (60, 3), (0,), (60, 1, 6, 3)]),
    fill=st.sampled_from(["zero", "one", "nan", "inf", "neg"]),
    meta=json_values,
    raw_meta=st.text(max_size=12),
)
def test_dataset_arrays(tmp_path_factory, key, op, kind, shape, fill, meta, raw_meta):
    arrays = _dataset_arrays()
    if op == "delete":
        arrays.pop(key, None)
    elif op == "metadata":
        arrays["metadata"] = np.array(json.dumps(meta) if fill != "zero" else raw_meta)
    else:
        arrays[key] = _weird_array(kind, shape, fill)
    path = tmp_path_factory.mktemp("d") / "data.npz"
    np.savez(path, **arrays)
    for fn in (tr.load_dataset, tc.load_dataset):
        try:
            fn(path)
            event("loaded")
        except ValueError as e:
            _assert_names(e, path)


@pytest.fixture(scope="module")
def dataset_bytes(tmp_path_factory):
    path = tmp_path_factory.mktemp("db") / "data.npz"
    arrays = _dataset_arrays()
    arrays["checksum"] = np.array(tc.content_hash(arrays))
    tc.save_npz(path, arrays)
    return path.read_bytes()


@FUZZ
@given(ops=_bytes_mutations())
def test_dataset_bytes(tmp_path_factory, dataset_bytes, ops):
    path = tmp_path_factory.mktemp("b") / "data.npz"
    path.write_bytes(_apply_bytes(dataset_bytes, ops))
    for fn in (tr.load_dataset, tc.load_dataset):
        try:
            fn(path)
            event("loaded")
        except ValueError as e:
            _assert_names(e, path)


# ------------------------------------------------------------------ course files
COURSE = (REPO / "tests" / "data" / "small_loop.toml").read_text()
_LINES = COURSE.splitlines()
toml_values = st.sampled_from(
    [
        "0",
        "-1",
        "1e9",
        "nan",
        "inf",
        "-0.0",
        '"x"',
        '""',
        "true",
        "[]",
        "[1, 2]",
        "[0.0, 0.0, 0.0]",
        "[[1.0, 1.0, 1.0]]",
        "{a = 1}",
        '"box"',
        '"cylinder"',
        "3",
        "[1e400, 0, 0]",
        '"../x"',
    ]
)


@FUZZ
@given(
    ops=st.lists(
        st.tuples(
            st.sampled_from(["value", "drop", "dup", "char"]),
            st.integers(0, 10**6),
            toml_values,
            st.characters(codec="utf-8"),
        ),
        min_size=1,
        max_size=3,
    )
)
def test_course_toml(tmp_path_factory, ops):
    lines = list(_LINES)
    for op, i, value, ch in ops:
        j = i % len(lines)
        if op == "value" and "=" in lines[j]:
            lines[j] = lines[j].split("=", 1)[0] + "= " + value
        elif op == "drop":
            del lines[j]
        elif op == "dup":
            lines.insert(j, lines[j])
        elif op == "char" and lines[j]:
            k = i % len(lines[j])
            lines[j] = lines[j][:k] + ch + lines[j][k + 1 :]
        if not lines:
            lines = [""]
    path = tmp_path_factory.mktemp("c") / "course.toml"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8", errors="surrogatepass")
    try:
        courses.load(path)
        event("loaded")
    except ValueError as e:
        _assert_names(e, path)
