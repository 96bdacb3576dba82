"""Tracking-data collection (train.collect): schema, sampling, initial state, Hausdorff, determinism,
resume, validation, and the paper's speed dependence on a small sample."""

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.distance import directed_hausdorff
from scipy.stats import spearmanr

import train.collect as tc
from risk_models.hausdorff import polyline_hausdorff, symmetric_hausdorff
from risk_mppi_cli import collect as collect_cli
from torch_mppi.trajectory import evaluate
from train.sampling import V_MAX_RANGE

M, SHARD, SEED = 64, 32, 3


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _same(a, b):
    """Identical arrays and metadata (the code version aside: others may commit meanwhile); when the
    code version is unchanged too, the files are byte-identical."""
    da, db = tc.load_dataset(a), tc.load_dataset(b)
    ma, mb = da.pop("metadata"), db.pop("metadata")
    same_code = all(ma[k] == mb[k] for k in ("code_version", "code_fingerprint"))
    if same_code and _sha(a) != _sha(b):
        return False
    for m, d in ((ma, da), (mb, db)):
        m.pop("code_version"), m.pop("code_fingerprint")
        d.pop("checksum")  # covers the metadata, so the code version too
    return ma == mb and da.keys() == db.keys() and all(np.array_equal(da[k], db[k]) for k in da)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("collect") / "d.npz"
    tc.collect(out, M, SEED, workers=1, shard_size=SHARD, progress=False)
    return out


def test_schema_dtypes_and_metadata(dataset):
    with np.load(dataset, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    meta = json.loads(str(d["metadata"]))
    n, K = meta["n_trajectories"], 251
    assert n + meta["n_diverged"] == M and n == len(d["v_max"]) and n >= M - 2
    expect = {
        "t": ((K,), np.float64),
        "coefficients": ((n, 2, 6, 3), np.float64),
        "T": ((), np.float64),
        "commanded_pos": ((n, K, 3), np.float32),
        "commanded_vel": ((n, K, 3), np.float32),
        "flown_pos": ((n, K, 3), np.float32),
        "v_max": ((n,), np.float64),
        "d_hausdorff": ((n,), np.float64),
        "d_hausdorff_points": ((n,), np.float64),
        "d_window_directed": ((n,), np.float64),
        "group": ((n,), np.int64),
        "index": ((n,), np.int64),
    }
    for key, (shape, dtype) in expect.items():
        assert d[key].shape == shape and d[key].dtype == dtype, key
    assert d["metadata"].shape == () and d["metadata"].dtype.kind == "U"
    assert d["checksum"].shape == () and str(d["checksum"]) == tc.content_hash(d)
    assert float(d["T"]) == 2.5 and d["t"][0] == 0.0 and d["t"][-1] == pytest.approx(5.0)
    assert np.allclose(np.diff(d["t"]), 0.02)
    assert set(np.unique(d["group"])) == {0, 1}  # shard_size 32 -> batches of 32, one group each
    for key in (
        "schema_version",
        "vehicle",
        "controller",
        "noise",
        "seed",
        "code_version",
        "n_diverged",
        "sampling",
        "trajectory",
    ):
        assert key in meta, key
    assert meta["seed"] == SEED and meta["vehicle"]["name"] == "crazyflie2" and meta["noise"]["position"] > 0
    assert np.isfinite(d["flown_pos"]).all() and (d["d_hausdorff"] > 0).all()
    # the window label: the directed part of the symmetric distance (flown -> commanded)
    assert (d["d_window_directed"] > 0).all() and (d["d_window_directed"] <= d["d_hausdorff"]).all()
    assert meta["schema_version"] == 2


def test_v_max_spread_evenly_and_equals_commanded_peak_speed(dataset):
    s = tc.sample_batch(0, 0, 200)
    counts, _ = np.histogram(s["v_max"], bins=10, range=V_MAX_RANGE)
    assert counts.min() >= 19 and counts.max() <= 21  # stratified: 20 per bin up to grid rounding
    fine = torch.linspace(0.0, 5.0, 5001, dtype=torch.float64)
    peak = evaluate(torch.from_numpy(s["coefficients"]), 2.5, fine, 1)[1].norm(dim=-1).amax(-1).numpy()
    np.testing.assert_allclose(peak, s["v_max"], rtol=1e-4)
    assert (np.linalg.norm(s["v0"], axis=1) <= 0.9 * s["v_max"] + 1e-9).all()
    assert np.ptp(s["coefficients"][:, 1, 0, 2]) > 0.3  # some vertical spread
    with np.load(dataset, allow_pickle=False) as z:  # the stored 50 Hz commanded speed, float32
        sampled = np.linalg.norm(z["commanded_vel"], axis=-1).max(-1)
        v = z["v_max"]
    assert (sampled <= v * (1 + 1e-4)).all() and (sampled >= v * (1 - 5e-3)).all()


def test_vehicle_starts_in_the_commanded_state(dataset):
    with np.load(dataset, allow_pickle=False) as z:
        np.testing.assert_allclose(z["flown_pos"][:, 0], z["commanded_pos"][:, 0], atol=1e-6)
        np.testing.assert_allclose(z["commanded_vel"][:, 0], z["coefficients"][:, 0, 1], atol=1e-6)
    r = tc.simulate_batch(5, 0, 8)
    c = r["coefficients"]
    np.testing.assert_allclose(r["flown_vel"][:, 0], c[:, 0, 1], atol=1e-12)  # true v0
    assert np.abs(r["flown_vel"][:, 1] - r["commanded_vel"][:, 1]).max() < 0.05  # no jolt after 20 ms
    assert np.abs(r["flown_pos"][:, 1] - r["commanded_pos"][:, 1]).max() < 2e-3
    q = r["initial_quat"]
    w, x, y, zq = q.T
    b3 = np.stack([2 * (x * zq + w * y), 2 * (y * zq - w * x), 1 - 2 * (x * x + y * y)], axis=1)
    thrust = c[:, 0, 2] + [0.0, 0.0, 9.81]
    np.testing.assert_allclose(b3, thrust / np.linalg.norm(thrust, axis=1, keepdims=True), atol=1e-9)
    yaw = np.arctan2(2 * (w * zq + x * y), 1 - 2 * (y * y + zq * zq))
    np.testing.assert_allclose(yaw, 0.0, atol=1e-12)
    assert (np.linalg.norm(c[:, 0, 1], axis=1) > 0.01).sum() >= 6  # a real hand-over, not hover


def _dense(poly, n=40):
    s = np.linspace(0.0, 1.0, n, endpoint=False)[None, :, None]
    seg = poly[:-1, None] + s * (poly[1:] - poly[:-1])[:, None]
    return np.concatenate([seg.reshape(-1, 3), poly[-1:]])


def test_hausdorff_against_scipy(dataset):
    with np.load(dataset, allow_pickle=False) as z:
        a, b = z["commanded_pos"].astype(np.float64), z["flown_pos"].astype(np.float64)
        d_pts, d_poly = z["d_hausdorff_points"], z["d_hausdorff"]
    ref = np.array([max(directed_hausdorff(a[i], b[i])[0], directed_hausdorff(b[i], a[i])[0]) for i in range(len(a))])
    np.testing.assert_allclose(d_pts, ref, rtol=1e-4, atol=1e-6)  # stored arrays are float32
    np.testing.assert_allclose(polyline_hausdorff(a, b), d_poly, rtol=1e-4, atol=1e-6)
    assert (d_poly <= d_pts + 1e-9).all()
    for i in range(0, len(a), 8):  # vertices vs finely resampled polylines -> the polyline distance
        ad, bd = _dense(a[i]), _dense(b[i])
        dense = max(directed_hausdorff(a[i], bd)[0], directed_hausdorff(b[i], ad)[0])
        spacing = max(
            np.linalg.norm(np.diff(ad, axis=0), axis=1).max(), np.linalg.norm(np.diff(bd, axis=0), axis=1).max()
        )
        assert d_poly[i] - 1e-6 <= dense <= d_poly[i] + spacing / 2 + 1e-6
    # parallel lines 0.1 m apart, interior samples staggered by half a step: the curves are 0.1 m
    # apart, the sample sets sqrt(0.05^2 + 0.1^2)
    s = np.linspace(0.0, 1.0, 11)
    sb = np.r_[0.0, s[:-1] + 0.05, 1.0]
    line_a = np.stack([s, 0 * s, 0 * s], 1)[None]
    line_b = np.stack([sb, 0 * sb + 0.1, 0 * sb], 1)[None]
    assert polyline_hausdorff(line_a, line_b)[0] == pytest.approx(0.1)
    assert symmetric_hausdorff(line_a, line_b)[0] == pytest.approx(np.hypot(0.05, 0.1))


def test_hausdorff_grows_with_v_max(dataset):
    with np.load(dataset, allow_pickle=False) as z:
        rho = spearmanr(z["v_max"], z["d_hausdorff"]).statistic
    assert rho > 0.5


@pytest.mark.slow
def test_workers_resume_and_determinism(dataset, tmp_path):
    out = tmp_path / "w2.npz"
    tc.collect(out, M, SEED, workers=2, shard_size=SHARD, progress=False)
    assert _same(out, dataset)  # identical for 1 and 2 workers

    shards = tmp_path / "w2.npz.shards"
    first, second = shards / "shard_00000.npz", shards / "shard_00001.npz"
    mtime = first.stat().st_mtime_ns
    second.unlink()
    out.unlink()
    (shards / "shard_00000.npz.tmp-999").write_bytes(b"partial")  # interrupted writes (old and
    (shards / ".shard_00001.npz.x1y2.tmp").write_bytes(b"partial")  # risk_models.files naming)
    tc.collect(out, M, SEED, workers=1, shard_size=SHARD, progress=False)
    assert first.stat().st_mtime_ns == mtime and second.exists()  # only the missing shard was redone
    assert not list(shards.glob("*.tmp-*")) and not list(shards.glob(".*.tmp"))
    assert _same(out, dataset)

    broken = tmp_path / "broken.npz"  # a truncated shard does not count as done
    broken.write_bytes(second.read_bytes()[:1000])
    meta = tc.load_dataset(out)
    n = SHARD
    config_hash = str(np.load(second, allow_pickle=False)["config_hash"])
    assert tc.shard_problem(second, config_hash, n, 1) is None
    assert "unreadable" in tc.shard_problem(broken, config_hash, n, 1)
    assert "another configuration" in tc.shard_problem(second, "other", n, 1)
    assert "not 0" in tc.shard_problem(second, config_hash, n, 0) and meta["metadata"]["n_requested"] == M


def test_refuses_to_resume_a_different_configuration(dataset, tmp_path):
    shards = tmp_path / "x.npz.shards"
    shutil.copytree(dataset.with_name(dataset.name + ".shards"), shards)
    with pytest.raises(ValueError, match="different configuration.*seed"):
        tc.collect(tmp_path / "x.npz", M, SEED + 1, workers=1, shard_size=SHARD, progress=False)
    with pytest.raises(ValueError, match="different configuration.*trajectories"):
        tc.collect(tmp_path / "x.npz", M + 1, SEED, workers=1, shard_size=SHARD, progress=False)
    (shards / "manifest.json").unlink()
    with pytest.raises(ValueError, match="no manifest"):
        tc.collect(tmp_path / "x.npz", M, SEED, workers=1, shard_size=SHARD, progress=False)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"trajectories": 0}, "trajectories"),
        ({"trajectories": -5}, "trajectories"),
        ({"trajectories": True}, "trajectories"),
        ({"trajectories": 2.5}, "trajectories"),
        ({"seed": -1}, "seed"),
        ({"workers": 0}, "workers"),
        ({"shard_size": 0}, "shard_size"),
        ({"shard_size": 10, "batch_size": 4}, "divide"),
        ({"noise": "loud"}, "noise"),
    ],
)
def test_invalid_arguments(tmp_path, kwargs, match):
    args = {"out": tmp_path / "d.npz", "trajectories": 4, "seed": 0, "progress": False} | kwargs
    with pytest.raises((ValueError, TypeError), match=match):  # TypeError: a wrong type (bool, float, str)
        tc.collect(**args)


def test_invalid_paths(tmp_path):
    (tmp_path / "file").write_text("x")
    (tmp_path / "dir.npz").mkdir()
    for out, match in [
        (tmp_path / "d.txt", ".npz"),
        (tmp_path / "dir.npz", "directory"),
        (tmp_path / "file" / "d.npz", "not a directory"),
    ]:
        with pytest.raises(ValueError, match=match):
            tc.collect(out, 4, 0, progress=False)


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert collect_cli.main(["--out", str(tmp_path / "d.npz"), "--trajectories", "0", "--seed", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "trajectories" in err and "Traceback" not in err
    with pytest.raises(SystemExit) as e:
        collect_cli.main(["--out", str(tmp_path / "d.npz"), "--trajectories", "many", "--seed", "0"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and "--trajectories" in err
    assert collect_cli.main(["--out", str(tmp_path / "d.txt"), "--trajectories", "4", "--seed", "0"]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_cli_a_full_disk_is_one_line_naming_the_shard_and_what_was_kept(tmp_path, monkeypatch, capsys):
    """Hostile pass #135/#141: a shard write that found no space printed Python's raw
    '[Errno 28] No space left on device: '...''; now the form of every command (FILE: reason),
    saying that the finished shards are kept for a rerun; exit 2."""
    import errno

    from risk_models.files import atomic_write
    from train.shards import shard_name

    def no_space(tmp):
        raise OSError(errno.ENOSPC, "No space left on device")  # as a write reports it: no file name

    finished = []  # the shards done before the disk fills

    def fan_out(shards_dir, jobs, workers, on_done, fn, backend=None):
        for k in finished:
            (Path(shards_dir) / shard_name(k)).write_bytes(b"done")
        atomic_write(Path(shards_dir) / shard_name(len(finished)), no_space)

    monkeypatch.setattr(tc, "fan_out_shards", fan_out)
    out = tmp_path / "c.npz"
    assert collect_cli.main(["--out", str(out), "--trajectories", "4", "--seed", "0", "--no-progress"]) == 2
    lines = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
    # (second hostile pass) none finished: it said "the finished shards are kept" all the same
    assert lines == [
        f"risk-mppi collect: error: {out}.shards/shard_00000.npz: No space left on device (no shard was "
        "finished: free some space and rerun the same command)"
    ], lines
    finished[:] = [0]
    out = tmp_path / "d.npz"
    assert collect_cli.main(["--out", str(out), "--trajectories", "4", "--seed", "0", "--no-progress"]) == 2
    lines = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
    assert lines == [
        f"risk-mppi collect: error: {out}.shards/shard_00001.npz: No space left on device (1 finished shard(s) "
        "are kept: free some space and rerun the same command to resume)"
    ], lines


def test_cli_an_os_error_outside_the_shards_names_its_file_without_a_resume_hint(tmp_path, monkeypatch, capsys):
    """An OSError of another file (here the odometry noise table, unreadable) reads FILE: reason,
    and promises no shards."""
    import errno

    from sim.sensors import OdometryNoise

    def unreadable(name):
        raise PermissionError(errno.EACCES, "Permission denied", "/etc/noise.toml")

    monkeypatch.setattr(OdometryNoise, "from_toml", staticmethod(unreadable))
    args = ["--out", str(tmp_path / "c.npz"), "--trajectories", "4", "--seed", "0", "--noise", "x"]
    assert collect_cli.main(args) == 2
    assert capsys.readouterr().err == "risk-mppi collect: error: /etc/noise.toml: Permission denied\n"
