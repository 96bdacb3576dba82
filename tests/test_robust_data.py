"""Robustness of the data files (issue #12): checkpoint values validated at load and bound to the
weights, train keeps its outputs inside --out and never overwrites silently, datasets and shards
with damage give clear errors or are re-flown, orphaned collect workers exit."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

import train.collect as tc
from risk_models import Calibrated, FeatureSpec, MLPRisk, QuantileNet, VmaxLinear
from risk_models.checkpoint import load, metadata_sha256, read_metadata, save, upgrade
from risk_mppi_cli import collect as collect_cli
from torch_mppi.trajectory import TrajectoryBatch, min_jerk_coefficients
from train.risk import train

REPO = Path(__file__).resolve().parents[1]


# ------------------------------------------------------------------ checkpoints (#4)
def small_mlp(seed: int = 0) -> MLPRisk:
    spec = FeatureSpec(n_grid=2)
    g = torch.Generator().manual_seed(seed)
    net = QuantileNet(
        spec.n_features,
        (8,),
        (0.95,),
        torch.randn(spec.n_features, generator=g),
        torch.rand(spec.n_features, generator=g) + 0.5,
        0.02,
        generator=g,
    )
    return MLPRisk.from_net(net, spec)


def probe_batch(dtype=torch.float32) -> TrajectoryBatch:
    g = torch.Generator().manual_seed(1)
    z = torch.zeros(16, 3, dtype=torch.float64)
    wp = torch.cumsum(torch.randn(16, 2, 3, generator=g, dtype=torch.float64), 1)
    c = min_jerk_coefficients(z, torch.randn(16, 3, generator=g, dtype=torch.float64) * 0.5, z, wp, 2.5)
    return TrajectoryBatch.from_coefficients(c.to(dtype), 2.5, torch.linspace(0, 5, 51, dtype=dtype))


def rewrite(base: Path, new_tensors: dict | None = None, rebind: bool = True, **changes) -> None:
    """Rewrite a checkpoint pair with other tensors / JSON fields, hashes made consistent (so the
    value checks, not the hash checks, are what is tested)."""
    st_path, js_path = base.with_suffix(".safetensors"), base.with_suffix(".json")
    doc = json.loads(js_path.read_text())
    if new_tensors is not None:
        save_file(new_tensors, str(st_path))
        doc["safetensors_sha256"] = hashlib.sha256(st_path.read_bytes()).hexdigest()
        doc["tensors"] = {
            k: {"shape": list(v.shape), "dtype": str(v.dtype).removeprefix("torch.")} for k, v in new_tensors.items()
        }
    for path, value in changes.items():
        *head, last = path.split("__")
        d = doc
        for k in head:
            d = d[k]
        d[last] = value
    if rebind:
        doc["metadata_sha256"] = metadata_sha256(doc)
    js_path.write_text(json.dumps(doc, allow_nan=True))


@pytest.fixture()
def mlp_ckpt(tmp_path):
    base = tmp_path / "m"
    save(base, Calibrated(small_mlp(), 0.001, 0.05, 100), {"vehicle": "crazyflie2"})
    return base


@pytest.fixture()
def lin_ckpt(tmp_path):
    base = tmp_path / "lin"
    save(base, Calibrated(VmaxLinear(0.003, 0.014), -0.0001, 0.05, 100), {"vehicle": "crazyflie2"})
    return base


def test_valid_checkpoints_load(mlp_ckpt, lin_ckpt):
    b = probe_batch()
    assert bool((load(mlp_ckpt)(b) > 0).all()) and bool((load(lin_ckpt)(b) > 0).all())


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_weights_are_refused(mlp_ckpt, lin_ckpt, value):
    t = small_mlp().tensors()
    t["layers.0.weight"] = t["layers.0.weight"].clone()
    t["layers.0.weight"][3, 2] = value
    rewrite(mlp_ckpt, t)
    with pytest.raises(ValueError, match=r"m\.(json|safetensors).*finite"):
        load(mlp_ckpt)
    rewrite(lin_ckpt, {"coef": torch.tensor([value, 0.01], dtype=torch.float64)})
    with pytest.raises(ValueError, match=r"lin\.(json|safetensors).*finite"):
        load(lin_ckpt)


@pytest.mark.parametrize("std", [0.0, -1.0])
def test_non_positive_std_is_refused(mlp_ckpt, std):
    doc = json.loads(mlp_ckpt.with_suffix(".json").read_text())
    s = doc["config"]["normalisation"]["std"]
    rewrite(mlp_ckpt, config__normalisation__std=[std] + s[1:])
    with pytest.raises(ValueError, match=r"m\.json.*std"):
        load(mlp_ckpt)


@pytest.mark.parametrize("scale", [0.0, -0.01])
def test_non_positive_output_scale_is_refused(mlp_ckpt, scale):
    rewrite(mlp_ckpt, config__normalisation__output_scale=scale)
    with pytest.raises(ValueError, match=r"m\.json.*output_scale"):
        load(mlp_ckpt)


def test_offsets_and_intercepts_that_silence_the_risk_term_are_refused(mlp_ckpt, lin_ckpt):
    rewrite(lin_ckpt, conformal_offset=-1.0)  # max(0, line - 1 m) = 0 at any sane speed
    with pytest.raises(ValueError, match=r"lin\.json.*intercept \+ conformal_offset"):
        load(lin_ckpt)
    rewrite(lin_ckpt, {"coef": torch.tensor([-0.5, 0.01], dtype=torch.float64)}, conformal_offset=0.0)
    with pytest.raises(ValueError, match=r"lin\.json.*intercept"):
        load(lin_ckpt)
    rewrite(lin_ckpt, {"coef": torch.tensor([0.01, -0.01], dtype=torch.float64)})
    with pytest.raises(ValueError, match=r"lin\.json.*slope"):
        load(lin_ckpt)
    rewrite(mlp_ckpt, conformal_offset=-0.05)  # output scale 0.02
    with pytest.raises(ValueError, match=r"m\.json.*conformal_offset"):
        load(mlp_ckpt)
    with pytest.raises(ValueError, match="conformal_offset"):  # and save refuses to write one
        save(mlp_ckpt.with_name("x"), Calibrated(small_mlp(), -0.05))
    rewrite(mlp_ckpt, conformal_offset=-0.001)  # a small negative offset (over-covering raw bound) is fine
    assert load(mlp_ckpt).offset == -0.001


def test_tensor_dtypes_must_match_the_json_and_the_kind(mlp_ckpt, lin_ckpt):
    t = {k: (v > 0) for k, v in small_mlp().tensors().items()}  # bool tensors
    rewrite(mlp_ckpt, t)  # JSON says bool too
    with pytest.raises(ValueError, match=r"m\.safetensors.*dtype"):
        load(mlp_ckpt)
    rewrite(mlp_ckpt, {k: v.double() for k, v in small_mlp().tensors().items()})
    with pytest.raises(ValueError, match=r"m\.safetensors.*dtype"):
        load(mlp_ckpt)
    # tensors of the right dtype, but the JSON records another one
    shapes = {k: {"shape": list(v.shape), "dtype": "bool"} for k, v in small_mlp().tensors().items()}
    rewrite(mlp_ckpt, small_mlp().tensors(), tensors=shapes)
    with pytest.raises(ValueError, match=r"m\.safetensors.*recorded"):
        load(mlp_ckpt)
    rewrite(lin_ckpt, {"coef": torch.tensor([0.003, 0.014], dtype=torch.float32)})
    with pytest.raises(ValueError, match=r"lin\.safetensors.*dtype"):
        load(lin_ckpt)


def test_check_horizon(mlp_ckpt, lin_ckpt):
    m, lin = load(mlp_ckpt), load(lin_ckpt)
    m.check_horizon(5.0)
    lin.check_horizon(3.0)
    with pytest.raises(ValueError, match="5 s feature horizon.*4 s"):
        m.check_horizon(4.0)
    with pytest.raises(ValueError, match="5 s feature horizon"):
        m.estimator.check_horizon(6.0)
    with pytest.raises(ValueError, match="horizon_s"):
        lin.check_horizon(-1.0)


def test_metadata_is_bound_to_the_weights(mlp_ckpt, lin_ckpt):
    for base in (mlp_ckpt, lin_ckpt):
        rewrite(base, rebind=False, conformal_offset=0.5)
        with pytest.raises(ValueError, match=rf"{base.name}\.json.*metadata_sha256"):
            load(base)
    rewrite(mlp_ckpt, rebind=False, vehicle="other")  # any field, the caller's metadata too
    with pytest.raises(ValueError, match="metadata_sha256"):
        read_metadata(mlp_ckpt)


def test_version_1_is_refused_and_upgraded_loss_free(mlp_ckpt, lin_ckpt):
    for base in (mlp_ckpt, lin_ckpt):
        js = base.with_suffix(".json")
        v2_text, before = js.read_text(), load(base)(probe_batch())
        doc = json.loads(v2_text)
        del doc["metadata_sha256"]
        js.write_text(json.dumps({**doc, "format_version": 1}, indent=1) + "\n")
        with pytest.raises(ValueError, match=rf"{base.name}\.json.*format_version 1.*risk_models.checkpoint upgrade"):
            load(base)
        assert upgrade(base) is True and upgrade(base) is False
        assert js.read_text() == v2_text  # the same document as a fresh save
        assert torch.equal(load(base)(probe_batch()), before)


@pytest.mark.slow
def test_upgrade_command_line(tmp_path, lin_ckpt):
    doc = json.loads(lin_ckpt.with_suffix(".json").read_text())
    del doc["metadata_sha256"]
    lin_ckpt.with_suffix(".json").write_text(json.dumps({**doc, "format_version": 1}))
    r = subprocess.run(
        [sys.executable, "-m", "risk_models.checkpoint", "upgrade", str(lin_ckpt)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0 and "upgraded" in r.stdout, r.stderr
    assert r.stderr == ""  # no runpy RuntimeWarning (the package imported the module before running it)
    assert read_metadata(lin_ckpt)["format_version"] == 2


@pytest.mark.slow
def test_upgrade_command_line_error_is_one_line_without_a_runpy_warning(tmp_path):
    """Hostile pass #161-#163: every ``python -m risk_models.checkpoint`` began with runpy's
    ``RuntimeWarning: 'risk_models.checkpoint' found in sys.modules after import of package``
    (``risk_models/__init__`` imported it eagerly); the package's names now load on first use."""
    missing = tmp_path / "nothing"
    r = subprocess.run(
        [sys.executable, "-W", "default", "-m", "risk_models.checkpoint", "upgrade", str(missing)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "RuntimeWarning" not in r.stderr, r.stderr
    assert r.stderr.splitlines() == [
        f"python -m risk_models.checkpoint: error: risk-model checkpoint metadata {missing}.json does not exist"
    ]
    probe = "import sys, risk_models; print(sorted(m for m in sys.modules if m.startswith('risk_models')))"
    r = subprocess.run([sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.stdout.strip() == "['risk_models']", r.stdout + r.stderr  # no submodule until a name is used


def test_shipped_checkpoints_load():
    for name in ("mlp", "vmax_linear"):
        m = load(REPO / "checkpoints" / f"crazyflie2_{name}")
        m.check_horizon(5.0)
        assert bool((m(probe_batch()) > 0).all())


# ------------------------------------------------------------------ train (#2, #3, #10)
def synthetic(path: Path, M: int = 200, vehicle="testcopter", metadata=None, d_h=None) -> Path:
    rng = np.random.default_rng(0)
    z = np.zeros((M, 3))
    wps = np.cumsum(rng.normal(0, 1.0, (M, 2, 3)) * [1, 1, 0.2], axis=1)
    c = min_jerk_coefficients(torch.tensor(z), torch.tensor(z), torch.tensor(z), torch.tensor(wps), 2.5).numpy()
    d = 0.004 + 0.01 * np.abs(wps[:, 0, 0]) + rng.random(M) * 0.002 if d_h is None else d_h
    meta = json.dumps({"vehicle": vehicle}) if metadata is None else metadata
    arrays = dict(coefficients=c, T=np.array(2.5), d_hausdorff=d, d_window_directed=0.7 * d, group=np.arange(M) // 20)
    np.savez(path, **arrays, metadata=np.array(meta))
    return path


FAST = {"seed": 0, "resplits": 0, "max_epochs": 2, "patience": 1, "progress": False}


@pytest.mark.parametrize("vehicle", ["../../x", "ABS/x", "a/b", "..", ""])
def test_vehicle_names_from_the_dataset_cannot_escape_out(tmp_path, vehicle):
    vehicle = vehicle.replace("ABS", str(tmp_path / "abs"))  # an absolute path (inside tmp_path)
    data = synthetic(tmp_path / "d.npz", vehicle=vehicle)
    out = tmp_path / "deep" / "er" / "out"
    with pytest.raises(ValueError, match=r"d\.npz.*vehicle"):
        train(data, out, **FAST)
    with pytest.raises(ValueError, match="--vehicle"):
        train(synthetic(tmp_path / "ok.npz"), out, vehicle=vehicle, **FAST)
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == ["d.npz", "ok.npz"]


@pytest.mark.slow
def test_train_refuses_to_overwrite_without_force(tmp_path):
    data = synthetic(tmp_path / "d.npz")
    out = tmp_path / "out"
    out.mkdir()
    (out / "testcopter_mlp.json").write_text("{}")  # e.g. a shipped checkpoint
    with pytest.raises(ValueError, match="testcopter_mlp.json.*--force"):
        train(data, out, **FAST)
    assert (out / "testcopter_mlp.json").read_text() == "{}"
    m = train(data, out, force=True, **FAST)
    assert load(out / "testcopter_mlp").kind == "mlp" and m["n_trajectories"] == 200
    with pytest.raises(ValueError, match="--force"):  # a second run into the same folder
        train(data, out, **FAST)


def test_train_cli_has_force(tmp_path, capsys):
    from risk_mppi_cli.train import main  # python -m train.risk

    data = synthetic(tmp_path / "d.npz")
    out = tmp_path / "out"
    out.mkdir()
    (out / "testcopter_metrics.json").write_text("{}")
    assert main(["--data", str(data), "--out", str(out), "--max-epochs", "1", "--resplits", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "testcopter_metrics.json" in err and "--force" in err
    assert (out / "testcopter_metrics.json").read_text() == "{}"


def test_bad_datasets_are_value_errors_naming_the_file(tmp_path):
    good = synthetic(tmp_path / "good.npz")
    npy = tmp_path / "d.npy"
    np.save(npy, np.zeros(4))
    cases = {
        npy: "npy",
        synthetic(tmp_path / "badjson.npz", metadata="{not json"): "JSON",
        synthetic(tmp_path / "list.npz", metadata="[1, 2]"): "JSON object",
        synthetic(tmp_path / "zero.npz", d_h=np.zeros(200)): "d_hausdorff is 0",
        synthetic(tmp_path / "neg.npz", d_h=-np.ones(200)): "d_hausdorff must be >= 0",
        synthetic(tmp_path / "nan.npz", d_h=np.full(200, np.nan)): "finite",
    }
    for path, match in cases.items():
        with pytest.raises(ValueError, match=match) as e:
            train(path, tmp_path / "out", **FAST)
        assert path.name in str(e.value)
    raw = good.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="trunc.npz"):
        train(tmp_path / "trunc.npz", tmp_path / "out", **FAST)
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------ collect (#5, #10)
N, SHARD = 8, 4


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    out = tmp_path_factory.mktemp("c") / "d.npz"
    tc.collect(out, N, 5, workers=1, shard_size=SHARD, progress=False)
    return out


def _arrays(path):
    d = tc.load_dataset(path)
    d.pop("metadata"), d.pop("checksum", None)
    return d


def _same_arrays(a, b):
    da, db = _arrays(a), _arrays(b)
    return da.keys() == db.keys() and all(np.array_equal(da[k], db[k]) for k in da)


def _flip_inside(path: Path, member: str) -> None:
    """Flip one byte inside the data of ``member`` (stored, uncompressed) of the zip ``path``."""
    raw = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as zf:
        data = zf.read(member)
    i = raw.find(data[-64:]) + 10
    raw[i] ^= 0x40
    path.write_bytes(bytes(raw))


@pytest.mark.slow
def test_damaged_and_swapped_shards_are_flown_again_with_a_warning(collected, tmp_path):
    shards = tmp_path / "d.npz.shards"
    shutil.copytree(collected.with_name("d.npz.shards"), shards)
    out = tmp_path / "d.npz"
    _flip_inside(shards / "shard_00001.npz", "flown_pos.npy")
    with pytest.warns(RuntimeWarning, match=r"shard_00001\.npz.*flying shard 1 again") as rec:
        tc.collect(out, N, 5, workers=1, shard_size=SHARD, progress=False)
    assert not any("shard_00000" in str(w.message) for w in rec)
    assert _same_arrays(out, collected)
    # swapped files: both are re-flown
    a, b = shards / "shard_00000.npz", shards / "shard_00001.npz"
    tmp = shards / "swap"
    a.rename(tmp), b.rename(a), tmp.rename(b)
    with pytest.warns(RuntimeWarning) as rec:
        tc.collect(out, N, 5, workers=1, shard_size=SHARD, progress=False)
    msgs = " ".join(str(w.message) for w in rec)
    assert "shard_00000.npz" in msgs and "shard_00001.npz" in msgs and "swapped" in msgs
    assert _same_arrays(out, collected)


@pytest.mark.slow
def test_shard_with_edited_array_and_valid_zip_is_detected(collected, tmp_path):
    shards = tmp_path / "d.npz.shards"
    shutil.copytree(collected.with_name("d.npz.shards"), shards)
    f = shards / "shard_00000.npz"
    with np.load(f, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["d_hausdorff"] = arrays["d_hausdorff"] * 0.5  # a consistent zip, other content
    tc.save_npz(f, arrays)
    problem = tc.shard_problem(f, str(arrays["config_hash"]), SHARD, 0)
    assert problem and "checksum" in problem


@pytest.mark.slow
def test_dataset_checksum_is_verified(collected, tmp_path):
    with np.load(collected, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["v_max"] = arrays["v_max"] + 1.0
    tc.save_npz(tmp_path / "edited.npz", arrays)
    with pytest.raises(ValueError, match=r"edited\.npz.*checksum"):
        tc.load_dataset(tmp_path / "edited.npz")


@pytest.mark.slow
def test_collect_refuses_to_replace_a_foreign_npz_without_force(collected, tmp_path):
    out = tmp_path / "d.npz"
    shutil.copy(collected, out)  # no shards folder beside it
    before = out.read_bytes()
    with pytest.raises(ValueError, match=r"d\.npz exists.*--force"):
        tc.collect(out, 4, 5, workers=1, shard_size=SHARD, progress=False)
    assert out.read_bytes() == before and not (tmp_path / "d.npz.shards").exists()
    assert collect_cli.main(["--out", str(out), "--trajectories", "4", "--seed", "5", "--no-progress"]) == 2
    tc.collect(out, 4, 5, workers=1, shard_size=SHARD, progress=False, force=True)
    assert tc.load_dataset(out)["metadata"]["n_requested"] == 4


# ------------------------------------------------------------------ orphaned workers (#6)
def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] not in ("Z", "X")  # a zombie is dead


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs Linux /proc")
@pytest.mark.slow
def test_workers_exit_when_the_parent_is_killed(tmp_path):
    code = (
        f"import train.collect as tc; tc.collect({str(tmp_path / 'o.npz')!r}, 400, 0, workers=2, "
        f"shard_size=4, progress=False)"
    )
    parent = subprocess.Popen(
        [sys.executable, "-c", code], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and parent.poll() is None:
            workers = [c for c in _children(parent.pid) if "spawn_main" in _cmdline(c)]
            if len(workers) == 2 and list((tmp_path / "o.npz.shards").glob("shard_*.npz")):
                break  # both workers up and flying
            time.sleep(0.2)
        assert len(workers) == 2, "the collection did not start two workers"
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(_alive(w) for w in workers):
            time.sleep(0.1)
        assert not any(_alive(w) for w in workers), "orphaned collect workers are still running"
    finally:
        if parent.poll() is None:
            parent.kill()
        for w in workers:
            if _alive(w):
                os.kill(w, signal.SIGKILL)
