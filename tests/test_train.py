"""train/risk.py end to end on a small synthetic dataset: checkpoints, metrics, figure, reload."""

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

import risk_models
from torch_mppi.trajectory import TrajectoryBatch, min_jerk_coefficients
from train.risk import train


def synthetic_dataset(path, M: int, seed: int):
    """``M`` random 2-waypoint trajectories in groups of 20; d_H grows with v_max (plus noise) as
    in the simulator."""
    rng = np.random.default_rng(seed)
    p0 = np.zeros((M, 3))
    v0 = rng.normal(0, 0.5, (M, 3)) * [1, 1, 0.2]
    wps = np.cumsum(rng.normal(0, 1.2, (M, 2, 3)) * [1, 1, 0.2], axis=1)
    c = min_jerk_coefficients(
        torch.tensor(p0), torch.tensor(v0), torch.zeros(M, 3, dtype=torch.float64), torch.tensor(wps), 2.5
    )
    t = torch.linspace(0, 5, 101, dtype=torch.float64)
    b = TrajectoryBatch.from_coefficients(c, 2.5, t)
    v_max = b.speed.max(dim=1).values.numpy()
    d_h = 0.004 + 0.012 * v_max + np.abs(rng.normal(0, 0.002 + 0.002 * v_max))
    np.savez(
        path,
        coefficients=c.numpy(),
        T=np.array(2.5),
        t=t.numpy(),
        v_max=v_max,
        d_hausdorff=d_h,
        d_window_directed=0.6 * d_h,  # the directed part: never above the symmetric distance
        group=np.arange(M) // 20,
        metadata=np.array(json.dumps({"vehicle": "testcopter", "seed": seed})),
    )
    return path


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return synthetic_dataset(tmp_path_factory.mktemp("data") / "synthetic.npz", 1200, 0)


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("ckpt")
    return out, train(dataset, out, seed=0, resplits=3, max_epochs=60, progress=False)


def test_writes_checkpoints_metrics_and_figure(trained):
    out, m = trained
    for name in ("testcopter_mlp", "testcopter_vmax_linear"):
        assert (out / f"{name}.safetensors").is_file() and (out / f"{name}.json").is_file()
    assert (out / "testcopter_dh_vs_vmax.png").stat().st_size > 10_000
    on_disk = json.loads((out / "testcopter_metrics.json").read_text())
    assert on_disk["models"].keys() == {"mlp", "vmax_linear"}
    assert sum(on_disk["split"].values()) == 1200
    for k in ("coverage", "mean_bound", "tightness", "pinball", "false_safe_rate", "conformal_offset_m"):
        assert k in on_disk["models"]["mlp"]
    for name in ("mlp", "vmax_linear"):
        assert len(on_disk["models"][name]["coverage_resplits"]["values"]) == 3
    # the label it was trained on, in the metrics and in every checkpoint's metadata
    assert on_disk["label"] == "window_directed"
    for name in ("testcopter_mlp", "testcopter_vmax_linear"):
        assert risk_models.read_metadata(out / name)["label"] == "window_directed"


def test_the_paper_label_and_old_datasets(dataset, tmp_path):
    """``label="paper_symmetric"`` trains on d_hausdorff (Fig. 3b) and says so; a dataset without
    the window label is refused with the way out; the shipped (v0.3) checkpoints name no label and
    read as the paper's."""
    from risk_models.hausdorff import checkpoint_label

    m = train(dataset, tmp_path / "p", seed=0, resplits=0, max_epochs=5, progress=False, label="paper_symmetric")
    assert m["label"] == "paper_symmetric"
    assert risk_models.read_metadata(tmp_path / "p" / "testcopter_mlp")["label"] == "paper_symmetric"
    z = dict(np.load(dataset))
    del z["d_window_directed"]
    old = tmp_path / "old.npz"
    np.savez(old, **z)
    with pytest.raises(ValueError, match=r"old.npz: no d_window_directed .*--label paper"):
        train(old, tmp_path / "q", progress=False)
    with pytest.raises(ValueError, match="label must be one of"):
        train(dataset, tmp_path / "r", progress=False, label="symmetric")
    shipped = risk_models.read_metadata("checkpoints/crazyflie2_mlp_paper")
    assert "label" not in shipped and checkpoint_label(shipped) == "paper_symmetric"
    assert checkpoint_label({"label": "window_directed"}) == "window_directed"


def coverage_band(n: int, m: int, alpha: float, level: float = 0.999) -> tuple[float, float]:
    """Central ``level`` interval of the held-out coverage of a split-conformal bound.

    With ``n`` calibration and ``m`` test points, exchangeable, continuous scores and rank
    ``k = ceil((n + 1)(1 - alpha))``, the coverage given the calibration set is
    ``C ~ Beta(k, n + 1 - k)`` (mean ``k / (n + 1)``, in ``[1 - alpha, 1 - alpha + 1/(n + 1)]``),
    and the number of covered test points is ``Binomial(m, C)``: marginally BetaBinomial(m, k,
    n + 1 - k).  Its interval is a little wider than Binomial(m, 1 - alpha)'s widened by
    ``1/(n + 1)``, because the calibration set is random too.
    """
    from scipy.stats import betabinom

    k = risk_models.conformal_rank(n, alpha)
    lo, hi = betabinom.interval(level, m, k, n + 1 - k)
    return lo / m, hi / m


@pytest.fixture(scope="module")
def trained_large(tmp_path_factory):
    """6000 trajectories (300 groups): calibration and test splits of ~1200 each. Coverage does
    not depend on how well the model fits, so a few epochs suffice."""
    data = synthetic_dataset(tmp_path_factory.mktemp("data") / "large.npz", 6000, 1)
    return train(data, tmp_path_factory.mktemp("ckpt"), seed=0, resplits=3, max_epochs=4, progress=False)


def test_held_out_coverage_lies_in_the_finite_sample_band(trained_large):
    """Split-conformal coverage, checked against its finite-sample distribution (not ">= 0.9").

    Band: :func:`coverage_band`, the central 99.9% interval of the test-split coverage for the
    split's sizes: n = 1200 calibration and m = 1200 test points at alpha = 0.05 give
    [0.9175, 0.9758] (the guarantee: 0.95 <= E[coverage] <= 0.95 + 1/(n + 1) = 0.9508). Checked
    for both calibrated models on the main split and on each of the 3 calibration/test resplits
    of the held-out groups (halves of 1200 and 1200). Coverage of about 0.90 (a bound calibrated
    at alpha = 0.1) or 0.98 (alpha = 0.02, or an offset far too large) falls outside the band.
    """
    m = trained_large
    n, n_test = m["split"]["calibration"], m["split"]["test"]
    assert n == n_test == 1200  # 300 groups of 20 split 60/20/20
    lo, hi = coverage_band(n, n_test, m["alpha"])
    assert 0.91 < lo < 0.95 < hi < 0.98  # the band is informative at these sizes
    for name in ("mlp", "vmax_linear"):
        r = m["models"][name]
        assert r["n"] == n_test
        assert lo <= r["coverage"] <= hi, (name, r["coverage"], (lo, hi))
        for cov in r["coverage_resplits"]["values"]:  # halves of the 2400 held-out points
            assert lo <= cov <= hi, (name, cov, (lo, hi))


def test_checkpoints_reload_and_match_the_reported_bound(trained, dataset):
    out, m = trained
    mlp = risk_models.load(out / "testcopter_mlp")
    lin = risk_models.load(out / "testcopter_vmax_linear")
    meta = risk_models.read_metadata(out / "testcopter_mlp")
    assert meta["dataset_hash"] == m["dataset_hash"] and meta["alpha"] == 0.05
    z = np.load(dataset, allow_pickle=False)
    c = torch.tensor(z["coefficients"][:64], dtype=torch.float32)
    b = TrajectoryBatch.from_coefficients(c, 2.5, torch.linspace(0, 5, 51))
    d_mlp, d_lin = mlp(b), lin(b)
    assert d_mlp.shape == (64,) and bool((d_mlp >= 0).all())
    # the linear bound is the fitted line plus the conformal offset
    v = b.speed.max(dim=1).values
    expected = lin.estimator.intercept + lin.estimator.slope * v + lin.offset
    torch.testing.assert_close(d_lin, expected.clamp_min(0), atol=1e-6, rtol=1e-5)


def test_same_seed_same_metrics(dataset, tmp_path, trained):
    _, m = trained
    again = train(dataset, tmp_path, seed=0, resplits=3, max_epochs=60, progress=False)
    assert again["models"]["mlp"]["mean_bound"] == m["models"]["mlp"]["mean_bound"]
    assert again["models"]["vmax_linear"]["conformal_offset_m"] == m["models"]["vmax_linear"]["conformal_offset_m"]


def test_bad_dataset_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="dataset not found"):
        train(tmp_path / "missing.npz", tmp_path)
    bad = tmp_path / "bad.npz"
    np.savez(bad, coefficients=np.zeros((10, 2, 6, 3)))
    with pytest.raises(ValueError, match="missing arrays"):
        train(bad, tmp_path)


# ------------------------------------------------------------------ checkpoint upgrade: atomic JSON write
def version_1_checkpoint(base):
    """A VmaxLinear checkpoint at ``base`` rewritten as format version 1 (no metadata_sha256);
    returns the version-1 JSON bytes."""
    from risk_models.checkpoint import save
    from risk_models.linear import VmaxLinear

    save(base, VmaxLinear(0.004, 0.012, 0.95), {"vehicle": "testcopter"})
    js = base.with_suffix(".json")
    doc = json.loads(js.read_text())
    del doc["metadata_sha256"]
    js.write_text(json.dumps({**doc, "format_version": 1}, indent=1) + "\n")
    return js.read_bytes()


def _interrupt_copy(src, dst):
    """Writes half of ``src`` to ``dst``, then fails: an upgrade interrupted while writing its JSON."""
    with open(src, "rb") as f:
        data = f.read()
    with open(dst, "wb") as f:
        f.write(data[: len(data) // 2])
    raise KeyboardInterrupt


def _failing_file_dump(real):
    """``json.dumps`` that fails for the checkpoint file's document (``indent=1``) only."""

    def dumps(obj, *args, **kwargs):
        if kwargs.get("indent") == 1:
            raise OSError(28, "No space left on device")
        return real(obj, *args, **kwargs)

    return dumps


@pytest.mark.parametrize("where", ["final JSON write", "temporary checkpoint's JSON"])
def test_interrupted_upgrade_leaves_the_old_file_intact(tmp_path, monkeypatch, where):
    """An upgrade that fails midway -- while writing the upgraded JSON over the old one, or while
    saving the temporary checkpoint it verifies first -- leaves the version-1 pair byte-identical
    and no temporary file; a later upgrade then succeeds."""
    import risk_models.checkpoint as ckpt

    base = tmp_path / "m"
    v1 = version_1_checkpoint(base)
    tensors = base.with_suffix(".safetensors").read_bytes()
    with monkeypatch.context() as mp:
        if where == "final JSON write":
            mp.setattr(ckpt.shutil, "copyfile", _interrupt_copy)
            error = KeyboardInterrupt
        else:
            mp.setattr(ckpt.json, "dumps", _failing_file_dump(json.dumps))
            error = OSError
        with pytest.raises(error):
            ckpt.upgrade(base)
    assert base.with_suffix(".json").read_bytes() == v1
    assert base.with_suffix(".safetensors").read_bytes() == tensors
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json", "m.safetensors"]  # no temporary file
    assert ckpt.upgrade(base) is True and ckpt.read_metadata(base)["format_version"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json", "m.safetensors"]


# ------------------------------------------------------------------ issue 30: each flight once
def _rows(src, dst, keep=None, **extra):
    """The arrays of ``src`` (rows ``keep``: a mask) written to ``dst`` with the metadata updated
    by ``extra`` (another file: another checksum, the same flights)."""
    z = dict(np.load(src))
    M = len(z["group"])
    if keep is not None:
        z = {k: (v[keep] if v.ndim and v.shape[0] == M else v) for k, v in z.items()}
    z["metadata"] = np.array(json.dumps({**json.loads(str(z["metadata"])), **extra}))
    np.savez(dst, **z)
    return dst


def test_a_file_given_twice_or_copied_is_refused_naming_the_files(dataset, tmp_path, capsys):
    """`train --data a.npz a.npz` (or the same file by two names, or a copy) would train on every
    flight twice and put its copies in train, calibration and test: refused, one line naming the
    files, before anything is written."""
    import shutil

    import risk_mppi_cli as cli

    out = tmp_path / "ck"
    with pytest.raises(ValueError, match=r"--data: .*synthetic.npz is given twice"):
        train([dataset, dataset], out, progress=False)
    link = tmp_path / "link.npz"
    link.symlink_to(dataset)
    with pytest.raises(ValueError, match=r"synthetic.npz and .*link.npz are the same file"):
        train([dataset, link], out, progress=False)
    copy = tmp_path / "copy.npz"
    shutil.copy(dataset, copy)  # no checksum in this file: found by its flights
    with pytest.raises(ValueError, match=r"synthetic.npz and .*copy.npz share 60 of their flights \(group 0, 1, 2"):
        train([dataset, copy], out, progress=False)
    code = cli.main(["train", "--data", str(dataset), str(dataset), "--out", str(out)])
    lines = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
    assert code == 2 and len(lines) == 1 and f"{dataset} is given twice" in lines[0], lines
    assert not out.exists() or list(out.iterdir()) == []


def test_two_files_with_one_checksum_are_refused_as_copies(dataset, tmp_path):
    """A collected file carries the SHA-256 of its arrays (``checksum``): two files with the same
    one are copies, whatever their names."""
    from train.shards import content_hash, save_npz

    z = dict(np.load(dataset))
    z["checksum"] = np.array(content_hash(z))
    a, b = tmp_path / "a.npz", tmp_path / "sub" / "b.npz"
    save_npz(a, z)
    save_npz(b, z)
    same = r"a.npz and .*b.npz hold the same data \(SHA-256 " + z["checksum"].item()[:16]
    with pytest.raises(ValueError, match=same):
        train([a, b], tmp_path / "ck", progress=False)


def test_flights_shared_by_two_files_are_refused_and_distinct_files_train_together(dataset, tmp_path):
    """Two collections that share flights (the same seed: part of a collection re-merged under
    another name, another metadata and checksum) are refused naming the shared groups; two
    distinct ones train together, each file's flights kept apart."""
    g = np.load(dataset)["group"]
    part = _rows(dataset, tmp_path / "part.npz", keep=(g >= 50), note="re-merged")
    with pytest.raises(ValueError, match=r"share 10 of their flights \(group 50, 51, 52, 53, 54, \.\.\. of "):
        train([dataset, part], tmp_path / "ck", progress=False)
    other = synthetic_dataset(tmp_path / "other.npz", 600, 7)
    m = train([part, other], tmp_path / "ok", seed=0, resplits=0, max_epochs=2, progress=False)
    assert m["n_trajectories"] == 200 + 600 and (tmp_path / "ok" / "testcopter_metrics.json").is_file()


def test_two_imports_of_one_flight_log_are_refused(dataset, tmp_path):
    """Two `import-log` outputs of one log (the same ``file_sha256`` in their metadata) cut the same
    flight, whatever their --segment / --stride: no row is shared byte for byte (here: disjoint
    groups), yet their segments overlap in time. Refused, naming both files; other logs train."""
    g = np.load(dataset)["group"]
    log = "ab" * 32
    a = _rows(dataset, tmp_path / "a.npz", keep=(g < 25), file_sha256=log)
    b = _rows(dataset, tmp_path / "b.npz", keep=(g >= 25), file_sha256=log, segment_s=1.5)
    with pytest.raises(ValueError, match=r"a.npz and .*b.npz are imported from one flight log \(file_sha256 abab"):
        train([a, b], tmp_path / "ck", progress=False)
    assert not (tmp_path / "ck").exists()
    c = _rows(dataset, tmp_path / "c.npz", keep=(g >= 25), file_sha256="cd" * 32)
    from train.sources import check_distinct

    check_distinct([{**np.load(p), "metadata": json.loads(str(np.load(p)["metadata"]))} for p in (a, c)], [a, c])


def test_rescale_refuses_a_file_given_twice(dataset, tmp_path):
    """The same check in `python -m train.rescale --data` (it puts its files together as train does)."""
    from train.rescale import rescale

    out = tmp_path / "r" / "rescaled"
    with pytest.raises(ValueError, match=r"synthetic.npz is given twice"):
        rescale([dataset, dataset], "checkpoints/crazyflie2_mlp_paper", out)
    assert not out.parent.exists()


# ------------------------------------------------------------------ issue 30: a run is all or nothing
@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """600 trajectories (30 groups): the cheapest dataset train accepts, for runs that fail."""
    return synthetic_dataset(tmp_path_factory.mktemp("data") / "small.npz", 600, 3)


def _quick(data, out, **kw):
    return train(data, out, seed=0, resplits=0, max_epochs=2, progress=False, **kw)


def _failing(where: str, monkeypatch):
    """Make the run fail at ``where``: the second checkpoint's save refused (as a calibration that
    would make the bound vanish is), the figure (a full disk) or the metrics JSON (Ctrl-C)."""
    import train.risk as risk

    if where == "calibration":
        real = risk.save

        def save(path, model, meta):
            if "vmax_linear" in str(path):
                raise ValueError("VmaxLinear intercept + conformal_offset must be >= 0")
            return real(path, model, meta)

        monkeypatch.setattr(risk, "save", save)
        return ValueError
    if where == "figure":

        def fig(*a, **k):
            raise OSError(28, "No space left on device")

        monkeypatch.setattr(risk, "_fig", fig)
        return OSError

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(risk, "write_json_atomic", interrupted)
    return KeyboardInterrupt


@pytest.mark.parametrize("where", ["calibration", "figure", "metrics"])
def test_a_run_that_fails_after_fitting_leaves_nothing_and_a_rerun_is_accepted(small, tmp_path, monkeypatch, where):
    """A train that fails anywhere after it started writing -- a checkpoint refused, the figure,
    a Ctrl-C while the metrics are written -- leaves --out as it was: no checkpoint without its
    metrics, no temporary folder; the same command then runs (nothing "already holds")."""
    out = tmp_path / "ck"
    with monkeypatch.context() as mp:
        error = _failing(where, mp)
        with pytest.raises(error):
            _quick(small, out)
    assert list(out.iterdir()) == []
    m = _quick(small, out)
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(
        ["testcopter_dh_vs_vmax.png", "testcopter_metrics.json"]
        + [f"testcopter_{n}.{e}" for n in ("mlp", "vmax_linear") for e in ("json", "safetensors")]
    )
    assert risk_models.read_metadata(out / "testcopter_mlp")["train_run"]["id"] == m["run_id"]


def test_leftovers_of_an_unfinished_run_are_named_as_such_and_force_replaces_them(small, tmp_path, capsys):
    """The orphans an earlier version left (checkpoints, no metrics JSON): the rerun's refusal says
    they are a run that did not finish (exit 2, one line); with --force the run replaces them."""
    import risk_mppi_cli as cli

    out = tmp_path / "ck"
    out.mkdir()
    for f in ("testcopter_mlp.json", "testcopter_mlp.safetensors"):
        (out / f).write_text("{}")
    cmd = ["train", "--data", str(small), "--out", str(out), "--resplits", "0", "--max-epochs", "2"]
    assert cli.main(cmd) == 2
    lines = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
    assert len(lines) == 1 and "already holds testcopter_mlp.safetensors, testcopter_mlp.json" in lines[0], lines
    assert "left by a run that did not finish: no testcopter_metrics.json" in lines[0] and "--force" in lines[0]
    assert cli.main([*cmd, "--force"]) == 0
    m = json.loads((out / "testcopter_metrics.json").read_text())
    assert risk_models.read_metadata(out / "testcopter_mlp")["train_run"]["id"] == m["run_id"]


def test_a_failed_forced_rerun_leaves_the_earlier_run_intact(small, tmp_path, monkeypatch):
    """--force over a complete run, failing midway: the earlier run's files, byte for byte, still
    loadable (before, the first checkpoints were already replaced: a mix of two runs)."""
    out = tmp_path / "ck"
    _quick(small, out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with monkeypatch.context() as mp:
        error = _failing("calibration", mp)
        with pytest.raises(error):
            train(small, out, seed=1, resplits=0, max_epochs=2, progress=False, force=True)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    risk_models.load(out / "testcopter_mlp")


def test_a_checkpoint_without_its_runs_metrics_is_refused_with_the_command_to_rebuild_it(small, tmp_path, capsys):
    """A checkpoint whose metrics JSON is missing (a run killed between its renames, a file
    deleted or left behind by a copy) or of another run (a mix of two runs) is refused by the
    loader, evaluate and the planners, with the command that rebuilds it; shipped checkpoints
    (no train_run) still load."""
    import shutil

    import risk_mppi_cli as cli
    from sim.courses import load as load_course
    from sim.loop.planners import make_planner

    out = tmp_path / "ck"
    _quick(small, out, vehicle="copter")
    risk_models.load(out / "copter_mlp")
    other = tmp_path / "other"
    _quick(small, other, vehicle="copter", alpha=0.1)
    shutil.copy(other / "copter_metrics.json", out / "copter_metrics.json")  # another run's metrics
    with pytest.raises(ValueError, match=r"copter_mlp.json: incomplete: copter_metrics.json next to it is of another"):
        risk_models.load(out / "copter_mlp")
    (out / "copter_metrics.json").unlink()
    rebuild = f"risk-mppi train --data {small} --out {out} --seed 0 --vehicle copter --resplits 0 --max-epochs 2"
    rebuild += " --force"
    with pytest.raises(ValueError, match=r"incomplete: the `risk-mppi train` run that wrote it left no copter_metrics"):
        risk_models.read_metadata(out / "copter_vmax_linear")
    with pytest.raises(ValueError, match=re.escape(rebuild)):
        make_planner("risk", load_course("paper_sim"), checkpoints={"mlp": out / "copter_mlp"})
    ev = ["--out", str(tmp_path / "ev"), "--no-progress"]
    code = cli.main(["evaluate", "--course", "paper_sim", "--laps", "1", "--planners", "risk",
                     "--checkpoint-mlp", str(out / "copter_mlp"), *ev])  # fmt: skip
    lines = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
    assert code == 2 and len(lines) == 1 and "incomplete" in lines[0] and rebuild in lines[0], lines
    for p in Path("checkpoints").glob("*.safetensors"):  # the shipped ones: no train_run, loaded as before
        assert "train_run" not in risk_models.read_metadata(p) and risk_models.load(p) is not None


def test_a_killed_runs_private_folder_is_removed_by_the_next_run(small, tmp_path):
    """`kill -9` during a run leaves only its private folder (never a file in place); the next run
    into that folder removes it (its process is gone) and leaves a live process's alone."""
    import os

    out = tmp_path / "ck"
    dead = out / ".train-999999999.abc.tmp"
    live = out / f".train-{os.getpid()}.abc.tmp"
    for d in (dead, live):
        d.mkdir(parents=True)
        (d / "testcopter_mlp.json").write_text("{}")
    _quick(small, out)
    assert not dead.exists() and live.is_dir()


# ------------------------------------------------------------------ issue 30, hostile pass 2: a full disk
def _no_space(where: str, monkeypatch) -> str:
    """Make the run's write of ``where`` find no space left as the machine reports it: safetensors
    in words (its ``SafetensorError``), Python's ``write`` with no file name, ``savefig`` naming
    its temporary file; returns the name of the file the error must name."""
    import errno

    import matplotlib.figure
    from safetensors import SafetensorError

    import risk_models.checkpoint as ckpt

    if where == "safetensors":

        def save_file(*a, **k):
            raise SafetensorError("Error while serializing: I/O error: No space left on device (os error 28)")

        monkeypatch.setattr(ckpt, "save_file", save_file)
        return "testcopter_mlp.safetensors"
    if where == "json":

        def write_text(self, *a, **k):
            raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(Path, "write_text", write_text)
        return "testcopter_mlp.json"

    def savefig(self, fname, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(fname))

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", savefig)
    return "testcopter_dh_vs_vmax.png"


@pytest.mark.slow
@pytest.mark.parametrize("where", ["safetensors", "json", "figure"])
def test_train_on_a_full_disk_names_the_file_of_out_that_failed(small, tmp_path, monkeypatch, capsys, where):
    """Hostile pass #134: `risk-mppi train` on a full disk said only 'No space left on device'.
    Now one line naming the file of --out that could not be written (never the temporary one nor
    the run's private folder), exit 2, and --out left as it was (here: not made)."""
    import risk_mppi_cli as cli

    out = tmp_path / "ck"
    name = _no_space(where, monkeypatch)
    cmd = ["train", "--data", str(small), "--out", str(out), "--resplits", "0", "--max-epochs", "2"]
    assert cli.main(cmd) == 2
    lines = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
    assert lines == [f"risk-mppi: error: {out / name}: No space left on device"], lines
    assert not out.exists() or list(out.iterdir()) == []


# ------------------------------------------------------------------ issue 30, hostile pass 2: rescale
def closed_loop_like(path, M: int, seed: int):
    """A small closed-loop collection (schema 4, every segment a planner flight's, 3 segments a
    flight) built from :func:`synthetic_dataset`'s trajectories: what `python -m train.rescale` reads."""
    from train.closed_loop import CLOSED_LOOP_SCHEMA

    z = dict(np.load(synthetic_dataset(path, M, seed)))
    rng = np.random.default_rng(seed)
    meta = {"vehicle": "testcopter", "seed": seed, "source": "closed_loop", "schema_version": CLOSED_LOOP_SCHEMA}
    np.savez(
        path,
        coefficients=z["coefficients"],
        T=z["T"],
        d_window_directed=z["d_window_directed"],
        group=np.arange(M) // 3,
        plan_inputs=rng.normal(0, 0.01, (M, 7)),
        source=np.ones(M, dtype=np.int64),
        flown_t=np.tile(np.linspace(0, 1, 5), (M, 1)),
        d_window_t=np.tile(z["d_window_directed"][:, None], (1, 5)),
        metadata=np.array(json.dumps(meta)),
    )
    return path


BASE = "checkpoints/crazyflie2_mlp_paper"


def test_rescale_pools_its_data_files_as_train_does(tmp_path):
    """Hostile pass #167: `python -m train.rescale --data` judged each file on its own ('a.npz: too
    small dataset (M = 24 < 50)') where train pools them; now three files of 45 segments are one
    set of 135 (flights kept apart), and the record names them all."""
    from train.rescale import rescale

    paths = [closed_loop_like(tmp_path / f"cl{i}.npz", 45, 10 + i) for i in range(3)]
    rec = rescale(paths, BASE, tmp_path / "rs")
    assert rec["dataset"] == ",".join(map(str, paths))
    assert rec["n_calibration"] + rec["n_test"] >= 20 and rec["factor"] > 0
    assert risk_models.load(tmp_path / "rs").scale == pytest.approx(rec["factor"])


def test_rescale_judges_the_size_of_its_files_together_and_names_a_file_of_another_kind(dataset, tmp_path):
    """Too small together: the message says so and how to add data; a file that is no closed-loop
    collection is named itself (not the joined paths), and nothing is written."""
    from train.rescale import rescale

    a, b = (closed_loop_like(tmp_path / f"cl{i}.npz", 20, 20 + i) for i in range(2))
    out = tmp_path / "r" / "rs"
    with pytest.raises(ValueError, match=r"too small dataset \(M = 40 < 50 segments in the 2 files together; .*--data"):
        rescale([a, b], BASE, out)
    with pytest.raises(ValueError, match=r"datasets of different kinds"):
        rescale([a, dataset], BASE, out)
    with pytest.raises(ValueError, match=rf"^{re.escape(str(dataset))}: a dataset, not a closed-loop collection"):
        rescale([dataset], BASE, out)
    assert not out.parent.exists()


def test_rescale_says_how_many_planner_flights_calibration_needs(tmp_path):
    """Second hostile pass: "too few planner segments to calibrate on (18 / 0)" named neither the
    numbers nor a way out; now the split, the need and the collect flag with a count."""
    from train.rescale import rescale

    paths = [closed_loop_like(tmp_path / f"cl{i}.npz", 30, 40 + i) for i in range(2)]  # 20 flights of 3
    with pytest.raises(ValueError) as e:
        rescale(paths, BASE, tmp_path / "rs")
    msg = str(e.value)
    assert "of the 60 planner segments (20 planner flights) in calibration" in msg, msg
    assert "rescale needs >= 20 and >= 1" in msg and "--planner-flights N`, about 34 in all" in msg, msg
    assert not (tmp_path / "rs.json").exists()


def test_rescale_checks_its_arguments_before_reading_any_data(tmp_path, capsys):
    """Hostile pass #169: `--alpha 2` was refused only after the data was read (and here, a missing
    file, it was not reached at all); the flags, then --base, are checked first, each named."""
    from risk_mppi_cli.rescale import main
    from train.rescale import rescale

    missing = str(tmp_path / "absent.npz")
    for flags, named in (
        (["--alpha", "2"], "--alpha must be in (0, 1), got 2.0"),
        (["--alpha", "nan"], "--alpha"),
        (["--seed", "-1"], "--seed must be an integer >= 0"),
        (["--base", str(tmp_path / "nope")], str(tmp_path / "nope")),
    ):
        assert main(["--data", missing, "--out", str(tmp_path / "rs"), *flags]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and named in err and "absent.npz" not in err, err
    with pytest.raises(ValueError, match=r"alpha must be in \(0, 1\)"):
        rescale([missing], BASE, tmp_path / "rs", alpha=1.0)
    assert main(["--data", missing, "--out", str(tmp_path / "rs")]) == 2
    assert "absent.npz" in capsys.readouterr().err  # the data is read once the arguments are fine
    assert not (tmp_path / "rs.json").exists()


# ------------------------------------------------------------------ issue 30, hostile pass 2: SIGTERM, Ctrl-C
def _train_cli(small, out) -> list[str]:
    return ["train", "--data", str(small), "--out", str(out), "--resplits", "0", "--max-epochs", "2"]


@pytest.mark.slow
@pytest.mark.parametrize("how", ["SIGTERM", "Ctrl-C"])
def test_an_interrupted_train_says_nothing_was_written_and_leaves_out_as_it_was(
    small, tmp_path, monkeypatch, capsys, how
):
    """Hostile pass #208: SIGTERM during train printed only 'risk-mppi: SIGTERM: interrupted'. Now,
    as Ctrl-C, one line saying what was kept -- nothing: --out as it was, an earlier run's files
    byte for byte -- exit 143 (SIGTERM) or 130 (Ctrl-C); the handler is restored."""
    import os
    import signal
    import time

    import risk_mppi_cli as cli
    import train.risk as risk

    out = tmp_path / "ck"
    _quick(small, out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def interrupted(*a, **k):  # in place of the fitting
        if how == "SIGTERM":
            os.kill(os.getpid(), signal.SIGTERM)  # the CLI's handler raises KeyboardInterrupt here
            time.sleep(5)
        raise KeyboardInterrupt

    monkeypatch.setattr(risk, "_fit", interrupted)
    handler = signal.getsignal(signal.SIGTERM)
    code = cli.main([*_train_cli(small, out), "--force", "--seed", "1"])
    lines = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
    prefix = "risk-mppi: SIGTERM: " if how == "SIGTERM" else "risk-mppi: "
    assert (code, lines) == (
        143 if how == "SIGTERM" else 130,
        [
            f"{prefix}interrupted; nothing was written: --out {str(out)!r} is left as it was (an earlier run's "
            "files too); rerun the same command to train again"
        ],
    )
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert signal.getsignal(signal.SIGTERM) == handler


@pytest.mark.slow
def test_a_sigterm_as_the_files_are_put_in_place_says_the_run_was_written(small, tmp_path, monkeypatch, capsys):
    """A SIGTERM held back while the run's files are moved into place is delivered once the last
    one is there: the message says the run is written (not 'nothing was written'), exit 143."""
    import os
    import signal

    import risk_mppi_cli as cli
    from risk_models import files

    out = tmp_path / "ck"
    real = files.os.replace
    calls = []

    def replace(a, b):
        if Path(b).parent == out:  # the run's files, out of its private folder
            calls.append(b)
            if len(calls) == 1:
                os.kill(os.getpid(), signal.SIGTERM)
        real(a, b)

    monkeypatch.setattr(files.os, "replace", replace)
    code = cli.main(_train_cli(small, out))
    assert len(calls) == 6  # the signal came after the first of them
    lines = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
    assert code == 143 and lines == [
        f"risk-mppi: SIGTERM: interrupted once the run was written: its files are all in place in {str(out)!r} "
        "(testcopter_metrics.json last); nothing to rerun"
    ], lines
    m = json.loads((out / "testcopter_metrics.json").read_text())
    assert risk_models.read_metadata(out / "testcopter_mlp")["train_run"]["id"] == m["run_id"]
