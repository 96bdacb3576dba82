"""train/logs.py: flight-log CSV import (segments, labels, features, bad input, CLI functions)."""

import argparse
import json

import numpy as np
import pytest
import torch

from risk_models.features import FeatureSpec, dataset_features
from torch_mppi.estimator import RiskEstimator
from torch_mppi.planner import PlannerConfig
from torch_mppi.trajectory import TrajectoryBatch, evaluate
from train import logs

GAP = 1.0  # [s] between flights in a written log (> 2 sample periods: a gap)


def write_csv(path, t, pos, vel, acc, meas, jerk=None, shuffle_seed=None, extra=True, fmt="%.17g"):
    """A flight-log CSV; columns optionally shuffled, plus an ignored extra column."""
    cols = {
        "t": t[:, None],
        "cmd_x": pos[:, :1],
        "cmd_y": pos[:, 1:2],
        "cmd_z": pos[:, 2:],
        "cmd_vx": vel[:, :1],
        "cmd_vy": vel[:, 1:2],
        "cmd_vz": vel[:, 2:],
        "cmd_ax": acc[:, :1],
        "cmd_ay": acc[:, 1:2],
        "cmd_az": acc[:, 2:],
        "x": meas[:, :1],
        "y": meas[:, 1:2],
        "z": meas[:, 2:],
    }
    if jerk is not None:
        cols.update({"cmd_jx": jerk[:, :1], "cmd_jy": jerk[:, 1:2], "cmd_jz": jerk[:, 2:]})
    if extra:
        cols["battery_v"] = np.full((len(t), 1), 3.7)
    names = list(cols)
    if shuffle_seed is not None:
        names = [names[i] for i in np.random.default_rng(shuffle_seed).permutation(len(names))]
    np.savetxt(path, np.hstack([cols[n] for n in names]), delimiter=",", header=",".join(names), comments="", fmt=fmt)
    return path


def flights_to_log(t, coeffs, T, cmd_pos, cmd_vel, flown):
    """Concatenate B flights (each sampled at ``t``) into one log, separated by GAP-second gaps;
    commanded acc/jerk from the splines."""
    B = cmd_pos.shape[0]
    _, _, acc, jerk = (x.numpy() for x in evaluate(torch.from_numpy(coeffs), T, torch.from_numpy(t), 3))
    span = t[-1] + GAP
    tt = np.concatenate([b * span + t for b in range(B)])
    cat = lambda x: np.asarray(x, dtype=np.float64).reshape(-1, 3)
    return tt, cat(cmd_pos), cat(cmd_vel), cat(acc), cat(flown), cat(jerk)


@pytest.fixture(scope="module")
def simulated():
    """The collector's own flights and labels (50 Hz) for 6 trajectories, and the same flights
    recorded at 100 Hz."""
    from sim.fly import VehicleState, fly
    from sim.sensors import OdometryNoise
    from train.collect import RECORD_RATE, simulate_batch
    from train.sampling import T, sample_batch

    B = 6
    col = simulate_batch(3, 0, B)
    assert not col["diverged"].any()
    smp = sample_batch(3, 0, B)
    state = VehicleState(smp["p0"], smp["v0"], smp["quat"], np.zeros((B, 3)))
    fast = fly(
        smp["coefficients"],
        T,
        initial_state=state,
        noise=OdometryNoise(),
        seed=smp["noise_seed"],
        record_rate=2 * RECORD_RATE,
    )
    return col, fast, T


def test_simulated_log_reproduces_collector_labels(simulated, tmp_path):
    col, _, T = simulated
    tt, pos, vel, acc, meas, jerk = flights_to_log(
        col["t"], col["coefficients"], T, col["commanded_pos"], col["commanded_vel"], col["flown_pos"]
    )
    csv = write_csv(tmp_path / "sim.csv", tt, pos, vel, acc, meas, jerk, shuffle_seed=1)
    out = logs.import_log(csv, tmp_path / "sim.npz")
    with np.load(out, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    assert len(data["d_hausdorff"]) == 6 and data["group"].tolist() == list(range(6))  # one piece per flight
    # the collector's label is computed in float64, its stored paths (our CSV) are float32: 1e-6 m
    np.testing.assert_allclose(data["d_hausdorff"], col["d_hausdorff"], rtol=0, atol=2e-6)
    assert np.ptp(col["d_hausdorff"]) > 1e-3  # the labels differ from each other: the match is not trivial
    # and the window label (issue #19): the directed part, flown -> commanded
    np.testing.assert_allclose(data["d_window_directed"], col["d_window_directed"], rtol=0, atol=2e-6)
    assert (col["d_window_directed"] <= col["d_hausdorff"]).all() and np.ptp(col["d_window_directed"]) > 1e-3
    np.testing.assert_allclose(data["v_max"], col["v_max"], rtol=2e-3)  # collect: 401-point grid
    assert data["row_start"].tolist() == [2 + 251 * b for b in range(6)]
    meta = json.loads(str(data["metadata"]))
    assert meta["n_pieces"] == 6 and meta["jerk"] == "from the log" and abs(meta["rate_hz"] - 50) < 1e-6


def test_label_at_a_finer_rate_within_polyline_resampling_error(simulated, tmp_path):
    """The same flights logged at 100 Hz: the label moves from the collector's (50 Hz) by no
    more than the polylines' chord error at 50 Hz, h^2/8 max|acc| for each path (h = 20 ms)."""
    col, fast, T = simulated
    assert np.allclose(fast.commanded_pos[:, ::2], col["commanded_pos"], atol=1e-6)  # the same flights
    assert np.allclose(fast.flown_pos[:, ::2], col["flown_pos"], atol=1e-5)
    tt, pos, vel, acc, meas, _ = flights_to_log(
        fast.t, col["coefficients"], T, fast.commanded_pos, fast.commanded_vel, fast.flown_pos
    )
    data = logs.from_arrays(tt, pos, vel, acc, meas)
    h = 1.0 / 50
    a_cmd = np.linalg.norm(acc.reshape(6, -1, 3), axis=-1).max(-1)
    a_flown = np.linalg.norm(np.diff(fast.flown_pos, 2, axis=1), axis=-1).max(-1) / (h / 2) ** 2
    bound = h * h / 8 * (a_cmd + a_flown)
    diff = np.abs(data["d_hausdorff"] - col["d_hausdorff"])
    assert np.all(diff <= bound + 2e-6), (diff, bound)
    assert bound.max() < 2e-3  # the bound is tight enough to mean something (labels are ~1-3 cm)


def test_features_match_the_planners_from_coefficients(simulated, tmp_path):
    """Stored samples -> features equal the coefficient path's (``train.risk`` on collected data);
    jerk differentiated from 50 Hz acceleration within its documented error."""
    col, _, T = simulated
    tt, pos, vel, acc, meas, jerk = flights_to_log(
        col["t"], col["coefficients"], T, col["commanded_pos"], col["commanded_vel"], col["flown_pos"]
    )
    cfg = PlannerConfig.paper()
    spec = FeatureSpec(horizon=cfg.horizon)
    t = torch.linspace(0.0, cfg.horizon, cfg.K)
    X_ref = dataset_features(col["coefficients"], T, t, spec)
    ref = TrajectoryBatch.from_coefficients(torch.from_numpy(col["coefficients"]), T, t.double())
    with_jerk = logs.from_arrays(tt, pos, vel, acc, meas, jerk)
    X, v = logs.planner_features(with_jerk, "log", spec, cfg)
    np.testing.assert_allclose(X.numpy(), X_ref.numpy(), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(v, ref.vel.norm(dim=-1).amax(-1).numpy(), rtol=1e-5)
    no_jerk = logs.from_arrays(tt, pos, vel, acc, meas)
    err = np.abs(no_jerk["commanded_jerk"] - ref.jerk.numpy())
    scale = np.abs(ref.jerk.numpy()).max()
    assert err.max() < 2e-3 and scale > 1.0, (err.max(), scale)  # module doc: measured 8e-4 m/s^3
    assert json.loads(str(no_jerk["metadata"]))["jerk"].startswith("central differences")


def synthetic_log(n_pieces=3, seconds=21.0, rate=100.0, seed=0, offset=0.01):
    """Analytic commanded paths (sums of sines) with the measured path = commanded + a known
    constant offset: each segment's label is exactly ``offset`` (as polylines)."""
    rng = np.random.default_rng(seed)
    ts, P, V, A, J = [], [], [], [], []
    for p in range(n_pieces):
        t = np.arange(0.0, seconds + 1e-9, 1.0 / rate)
        w, ph, amp = rng.uniform(0.3, 1.0, 3), rng.uniform(0, 6, 3), rng.uniform(0.2, 1.0, 3)
        s = t[:, None]
        P.append(amp * np.sin(w * s + ph))
        V.append(amp * w * np.cos(w * s + ph))
        A.append(-amp * w**2 * np.sin(w * s + ph))
        J.append(-amp * w**3 * np.cos(w * s + ph))
        ts.append(t + p * (seconds + 3.0))
    t, pos, vel, acc, jerk = (np.concatenate(x) for x in (ts, P, V, A, J))
    return t, pos, vel, acc, pos + np.array([offset, 0.0, 0.0]), jerk


@pytest.mark.slow
def test_segments_never_span_a_gap_and_groups_are_pieces():
    t, pos, vel, acc, meas, jerk = synthetic_log()
    d = logs.from_arrays(t, pos, vel, acc, meas, jerk)
    assert len(d["d_hausdorff"]) == 3 * 4  # floor(21 / 5) per piece
    np.testing.assert_allclose(d["d_hausdorff"], 0.01, atol=1e-12)
    assert d["group"].tolist() == [0] * 4 + [1] * 4 + [2] * 4
    for g in range(3):
        lo, hi = g * 24.0, g * 24.0 + 21.0
        s = d["t_start"][d["group"] == g]
        assert np.all(s >= lo - 1e-9) and np.all(s + 5.0 <= hi + 1e-9)
    np.testing.assert_allclose(d["t"], np.linspace(0, 5, 51))
    # overlapping segments (stride 1 s): 17 per piece, all inside the pieces
    d2 = logs.from_arrays(t, pos, vel, acc, meas, jerk, stride=1.0)
    assert len(d2["group"]) == 3 * 17
    # a resampled sample equals the analytic one (100 Hz log, 0.1 s grid: on samples)
    k = 7
    i = int(np.searchsorted(t, d["t_start"][k] + 1.0 - 1e-9))  # grid point 10: 1 s into the segment
    assert abs(t[i] - d["t_start"][k] - 1.0) < 1e-9
    np.testing.assert_allclose(d["commanded_vel"][k, 10], vel[i], rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_an_imported_log_trains_without_coefficients(tmp_path):
    """``risk-mppi train`` on an imported log: the samples path of train/risk.py."""
    import risk_models
    import train.risk as tr

    t, pos, vel, acc, _, jerk = synthetic_log(n_pieces=40, seconds=15.0, seed=1)
    speed = np.linalg.norm(vel, axis=-1)
    meas = pos + (0.004 + 0.01 * speed)[:, None] * np.array([0.0, 0.0, 1.0])
    csv = write_csv(tmp_path / "log.csv", t, pos, vel, acc, meas, jerk)
    data = logs.import_log(csv, tmp_path / "log.npz")
    assert "coefficients" not in tr.load_dataset(data)
    m = tr.train(data, tmp_path / "ckpt", seed=0, resplits=1, max_epochs=3, progress=False)
    assert m["n_trajectories"] == 120 and m["vehicle"] == "log"  # the CSV's stem
    est = risk_models.load(tmp_path / "ckpt" / "log_mlp")
    with np.load(data) as z:  # the checkpoint reads the planner's batch: the stored samples are one
        b = TrajectoryBatch(
            *(torch.from_numpy(z[k][:4]) for k in logs.SAMPLE_ARRAYS[1:]), t=torch.from_numpy(z["t"]).float()
        )
    assert est(b).shape == (4,) and torch.all(est(b) >= 0)
    # a dataset with neither splines nor samples: the error names both schemas
    with np.load(data) as z:
        np.savez(tmp_path / "neither.npz", **{k: z[k] for k in z.files if k not in ("commanded_jerk", "checksum")})
    with pytest.raises(ValueError, match=r"missing arrays \['coefficients', 'T'\] .*import-log"):
        tr.load_dataset(tmp_path / "neither.npz")


@pytest.mark.slow
def test_check_sample_dataset():
    t, pos, vel, acc, meas, jerk = synthetic_log(n_pieces=2, seconds=31.0)
    d = logs.from_arrays(t, pos, vel, acc, meas, jerk, stride=0.5)
    assert logs.check_sample_dataset(d, "x.npz") is d
    with pytest.raises(ValueError, match=r"x.npz: too small dataset \(M = 12 < 50 segments"):
        logs.check_sample_dataset(logs.from_arrays(t, pos, vel, acc, meas, jerk), "x.npz")
    bad = dict(d, commanded_acc=d["commanded_acc"][:, :5])
    with pytest.raises(ValueError, match=r"x.npz: commanded_acc must have shape \(106, 51, 3\)"):
        logs.check_sample_dataset(bad, "x.npz")
    with pytest.raises(ValueError, match="x.npz: d_hausdorff is 0 for every segment"):
        logs.check_sample_dataset(dict(d, d_hausdorff=np.zeros(106)), "x.npz")
    with pytest.raises(ValueError, match="x.npz: missing array 'group'"):
        logs.check_sample_dataset({k: v for k, v in d.items() if k != "group"}, "x.npz")


def test_a_model_that_needs_coefficients_gets_a_clear_error():
    t, pos, vel, acc, meas, jerk = synthetic_log(n_pieces=1)
    d = logs.from_arrays(t, pos, vel, acc, meas, jerk)

    class SplineModel(RiskEstimator):
        kind = "spline_thing"
        needs = ("coefficients", "T")

    logs.require_arrays(d, ["mlp", "vmax_linear"], "log.npz")  # the shipped models: fine
    with pytest.raises(
        ValueError,
        match=r"log.npz: the spline_thing risk model's features need spline "
        r"coefficients \(array 'coefficients'\)",
    ):
        logs.require_arrays(d, [SplineModel()], "log.npz")
    with pytest.raises(ValueError, match="array 'commanded_jerk'"):
        logs.require_arrays({k: v for k, v in d.items() if k != "commanded_jerk"}, ["mlp"], "log.npz")


# ---------------------------------------------------------------------------- bad input
@pytest.fixture()
def good_csv(tmp_path):
    t, pos, vel, acc, meas, _ = synthetic_log(n_pieces=1, seconds=6.0, rate=50.0)
    return write_csv(tmp_path / "f.csv", t, pos, vel, acc, meas, extra=False, fmt="%.10g")


def edit(path, fn):
    lines = path.read_text().splitlines()
    fn(lines)
    path.write_text("\n".join(lines) + "\n")
    return path


def col_index(path, name):
    return path.read_text().splitlines()[0].split(",").index(name)


def set_field(lines, row, j, value):  # row: 1-based CSV row (1 = header)
    f = lines[row - 1].split(",")
    f[j] = value
    lines[row - 1] = ",".join(f)


def test_good_csv_imports(good_csv, tmp_path):
    out = logs.import_log(good_csv, tmp_path / "ok.npz")
    with np.load(out) as z:
        assert z["d_hausdorff"].shape == (1,) and "coefficients" not in z.files


@pytest.mark.parametrize(
    "case, pattern",
    [
        ("missing", r"f\.csv: row 1, column cmd_vz: missing from the header"),
        ("nan", r"f\.csv: row 12, column cmd_ay: not a finite number \('nan'\)"),
        ("text", r"f\.csv: row 40, column x: not a number \('abc'\)"),
        ("backwards", r"f\.csv: row 30, column t: time .* is not after the previous sample's .* \(t must increase"),
        ("slow", r"f\.csv: row 3, column t: sample rate 25 Hz .* below the minimum 50 Hz"),
        ("short_row", r"f\.csv: row 7, column \w+: 4 fields, the header has 13"),
        ("half_jerk", r"f\.csv: row 1, column cmd_jy: missing from the header \(jerk columns"),
    ],
)
def test_bad_input_is_one_line_naming_file_row_column(good_csv, case, pattern, tmp_path):
    p = good_csv
    if case == "missing":
        j = col_index(p, "cmd_vz")
        edit(
            p,
            lambda L: [
                L.__setitem__(i, ",".join(x for k, x in enumerate(L[i].split(",")) if k != j)) for i in range(len(L))
            ],
        )
    elif case == "nan":
        edit(p, lambda L: set_field(L, 12, col_index(p, "cmd_ay"), "nan"))
    elif case == "text":
        edit(p, lambda L: set_field(L, 40, col_index(p, "x"), "abc"))
    elif case == "backwards":
        edit(p, lambda L: set_field(L, 30, 0, L[27].split(",")[0]))  # row 30 gets row 28's time
    elif case == "slow":
        edit(p, lambda L: L.__setitem__(slice(1, None), L[1::2]))  # every other row: 25 Hz
    elif case == "short_row":
        edit(p, lambda L: L.__setitem__(6, ",".join(L[6].split(",")[:4])))
    elif case == "half_jerk":
        edit(p, lambda L: [L.__setitem__(i, L[i] + (",cmd_jx" if i == 0 else ",0")) for i in range(len(L))])
    with pytest.raises(ValueError, match=pattern) as e:
        logs.import_log(p, tmp_path / "bad.npz")
    assert "\n" not in str(e.value)
    assert not (tmp_path / "bad.npz").exists()


def test_no_segment_fits_and_from_arrays_errors():
    t, pos, vel, acc, meas, _ = synthetic_log(n_pieces=1, seconds=4.0)
    with pytest.raises(ValueError, match=r"from_arrays: sample 0, column t: no segment of 5 s fits: the longest"):
        logs.from_arrays(t, pos, vel, acc, meas)
    meas[17, 1] = np.inf
    with pytest.raises(ValueError, match=r"from_arrays: sample 17, column y: not a finite number"):
        logs.from_arrays(t, pos, vel, acc, meas, segment=2.0)
    with pytest.raises(ValueError, match=r"cmd_vel must be of shape"):
        logs.from_arrays(t, pos, vel[:, :2], acc, meas)
    with pytest.raises(ValueError, match="segment must be > 0"):
        logs.from_arrays(t, pos, vel, acc, meas, segment=0.0)


def test_cli_functions(good_csv, tmp_path, capsys):
    from risk_mppi_cli import describe_error
    from risk_mppi_cli import import_log as cli

    ap = cli.add_arguments(argparse.ArgumentParser())
    args = ap.parse_args(["--in", str(good_csv), "--out", str(tmp_path / "cli.npz"), "--segment", "5"])
    assert cli.run(args) == 0
    assert "1 segments of 5 s" in capsys.readouterr().out and (tmp_path / "cli.npz").is_file()
    bad = ap.parse_args(["--in", str(tmp_path / "nope.csv"), "--out", str(tmp_path / "x.npz")])
    with pytest.raises(ValueError) as e:
        cli.run(bad)
    code, line = describe_error(e.value)
    assert code == 2 and "nope.csv" in line
    assert cli.main(["--in", str(tmp_path / "nope.csv"), "--out", str(tmp_path / "x.npz")]) == 2  # python -m train.logs
    assert "nope.csv': no such file or folder" in capsys.readouterr().err


def test_as_a_risk_mppi_subcommand(good_csv, tmp_path, capsys):
    """``risk-mppi import-log`` (:mod:`risk_mppi_cli.import_log`): bad input is one line on stderr
    and exit 2."""
    import risk_mppi_cli

    assert risk_mppi_cli.main(["import-log", "--in", str(good_csv), "--out", str(tmp_path / "ok.npz")]) == 0
    edit(good_csv, lambda L: set_field(L, 5, col_index(good_csv, "cmd_z"), ""))
    capsys.readouterr()
    assert risk_mppi_cli.main(["import-log", "--in", str(good_csv), "--out", str(tmp_path / "bad.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "f.csv: row 5, column cmd_z: not a number ('')" in err[0], err


def test_a_jittery_50_hz_log_passes_and_a_48_hz_one_is_refused():
    """A nominal 50 Hz logger's median step is rarely exactly 20 ms: up to RATE_SLACK (2 %) above
    it passes, with the labels still exact; 48 Hz (20.8 ms) is refused naming the limit."""
    for rate in (49.75, 49.1):  # median periods 20.1 and 20.37 ms
        t, pos, vel, acc, meas, jerk = synthetic_log(n_pieces=1, seconds=11.0, rate=rate)
        t = t + np.random.default_rng(3).uniform(-1e-4, 1e-4, t.shape)  # 0.1 ms of clock jitter
        d = logs.from_arrays(t, pos, vel, acc, meas, jerk)
        assert len(d["d_hausdorff"]) == 2
        np.testing.assert_allclose(d["d_hausdorff"], 0.01, atol=1e-12)
    t, pos, vel, acc, meas, jerk = synthetic_log(n_pieces=1, seconds=11.0, rate=48.0)
    with pytest.raises(ValueError, match=r"sample rate 48 Hz .* below the minimum 50 Hz \(median period <= 20.4 ms\)"):
        logs.from_arrays(t, pos, vel, acc, meas, jerk)


# ---------------------------------------------------------------------------- issue 30
def _cli(argv, capsys):
    """``risk-mppi import-log ARGV``: (exit code, stderr)."""
    import risk_mppi_cli

    rc = risk_mppi_cli.main(["import-log", *map(str, argv)])
    return rc, capsys.readouterr().err


@pytest.mark.slow
def test_in_must_be_a_regular_file_or_a_bag_folder(good_csv, tmp_path, capsys):
    """Issue 30: ``--in /dev/zero --format csv`` hung; a device, a FIFO, a folder and ``-`` are
    refused at once, in one line."""
    import os
    import subprocess
    import sys

    cases = [
        (["--in", "/dev/zero", "--format", "csv"], "'/dev/zero': a character device, not a regular file"),
        (["--in", "/dev/zero"], "'/dev/zero': a character device, not a regular file"),
        (["--in", "-"], "--in -: reading a log from standard input is not supported"),
        (["--in", tmp_path, "--format", "csv"], "is a folder; --format csv reads a file"),
        (["--in", tmp_path / "missing.csv"], "missing.csv': no such file or folder"),
    ]
    fifo = tmp_path / "pipe.csv"
    os.mkfifo(fifo)
    cases.append((["--in", fifo, "--format", "csv"], "pipe.csv': a FIFO (named pipe), not a regular file"))
    for argv, want in cases:
        rc, err = _cli([*argv, "--out", tmp_path / "x.npz"], capsys)
        assert rc == 2 and want in err and len(err.strip().splitlines()) == 1, (argv, err)
    # in a process of its own, so that a regression hangs there (killed), not here
    argv = ["import-log", "--in", str(fifo), "--out", "y.npz"]
    code = f"import sys, risk_mppi_cli; sys.exit(risk_mppi_cli.main({argv!r}))"
    run = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "a FIFO (named pipe)" in run.stderr, run.stderr
    assert not any(tmp_path.glob("*.npz"))
    rc, _ = _cli(["--in", good_csv, "--out", tmp_path / "ok.npz"], capsys)  # a symbolic link to a file is a file
    link = tmp_path / "link.csv"
    link.symlink_to(good_csv)
    assert rc == 0 and _cli(["--in", link, "--out", tmp_path / "ok2.npz"], capsys)[0] == 0


@pytest.mark.slow
def test_two_imports_into_one_out_the_second_is_refused(good_csv, tmp_path, capsys):
    """Issue 30: import-log had no output lock: two at once into one --out, and the second
    silently replaced the first. The second is refused at once while the first holds it."""
    import subprocess
    import sys

    out = tmp_path / "d.npz"
    hold = (
        "import sys, time; from risk_models.files import lock_output_file\n"
        f"with lock_output_file({str(out)!r}):\n    print('held', flush=True); sys.stdin.read()\n"
    )
    holder = subprocess.Popen([sys.executable, "-c", hold], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        for extra in ([], ["--force"]):
            rc, err = _cli(["--in", good_csv, "--out", out, *extra], capsys)
            assert rc == 2 and f"--out {str(out)!r} is in use by another risk-mppi process (PID {holder.pid}" in err
        assert not out.exists()
    finally:
        holder.communicate("", timeout=30)
    assert _cli(["--in", good_csv, "--out", out], capsys)[0] == 0 and out.exists()
    assert not (tmp_path / ".d.npz.lock").exists()  # released with the run
    rc, err = _cli(["--in", good_csv, "--out", out], capsys)
    assert rc == 2 and "exists; pass --force" in err
    # of my own: a refused import into folders that do not exist yet leaves none of them behind
    bad = tmp_path / "bad.csv"
    bad.write_text("t,cmd_x\n0,1\n")
    rc, err = _cli(["--in", bad, "--out", tmp_path / "new" / "sub" / "d.npz"], capsys)
    assert rc == 2 and "missing from the header" in err and not (tmp_path / "new").exists()


def test_the_note_says_how_much_more_data_train_needs(tmp_path, capsys):
    """Issue 30: 55 overlapping segments from one log were refused by train ("1 group < 3")
    though the README promised 50 segments; the rule (whole pieces of log in each split part) is
    now said at import time, with how much more is needed."""
    t, pos, vel, acc, meas, _ = synthetic_log(n_pieces=1, seconds=15.8, rate=50.0)
    one = write_csv(tmp_path / "one.csv", t, pos, vel, acc, meas)
    rc, err = _cli(["--in", one, "--out", tmp_path / "one.npz", "--stride", "0.2"], capsys)
    assert rc == 0 and "would refuse this dataset on its own: 1 group(s) are too few" in err
    assert "need >= 3 independent groups, got 1" in err and "record 2 more flight(s)" in err, err
    with np.load(tmp_path / "one.npz") as z:
        assert len(z["d_hausdorff"]) == 55
    # of my own: 5 pieces of 11 segments (55 in all): enough groups, too few for calibration
    t, pos, vel, acc, meas, _ = synthetic_log(n_pieces=5, seconds=7.0, rate=50.0)
    five = write_csv(tmp_path / "five.csv", t, pos, vel, acc, meas)
    rc, err = _cli(["--in", five, "--out", tmp_path / "five.npz", "--stride", "0.2"], capsys)
    assert rc == 0 and "the calibration split holds 11 segments, alpha = 0.05 needs at least n = 19" in err
    assert "(about 95 segments in all, got 55: about 40 more" in err, err
    assert "a longer log or a shorter --stride" in err  # 7 s pieces: a finer stride adds segments
    # pieces of exactly one 5 s segment: no --stride adds one, and the note does not advise one
    t, pos, vel, acc, meas, _ = synthetic_log(n_pieces=6, seconds=5.0, rate=50.0)
    six = write_csv(tmp_path / "six.csv", t, pos, vel, acc, meas)
    rc, err = _cli(["--in", six, "--out", tmp_path / "six.npz", "--stride", "0.02"], capsys)
    assert rc == 0 and "M = 6 segments < 50 (a longer log: no piece of this one is longer than a segment" in err, err
    assert "shorter --stride" not in err
    # enough of both: no note
    t, pos, vel, acc, meas, _ = synthetic_log(n_pieces=10, seconds=7.0, rate=50.0)
    ten = write_csv(tmp_path / "ten.csv", t, pos, vel, acc, meas)
    rc, err = _cli(["--in", ten, "--out", tmp_path / "ten.npz", "--stride", "0.2"], capsys)
    assert rc == 0 and "would refuse" not in err, err


@pytest.mark.slow
@pytest.mark.parametrize("stride", [None, 0.02, 0.1])
def test_labels_of_overlapping_segments_match_the_direct_ones_to_the_bit(tmp_path, stride):
    """Issue 30: the vectorised labels (train.log_labels, the band method where segments overlap)
    are the per-segment polyline distances of risk_models.hausdorff to the last bit."""
    from risk_models.hausdorff import point_polyline_distances, polyline_hausdorff
    from train import log_labels

    t, pos, vel, acc, meas, _ = synthetic_log(n_pieces=2, seconds=6.0, rate=50.0, offset=0.0)
    meas = meas + 0.02 * np.sin(3.0 * t[:, None] + np.arange(3))  # labels that vary along the path
    data = logs.from_arrays(t, pos, vel, acc, meas, stride=stride)
    t0 = data["t_start"]
    t1 = t0 + 5.0
    i_in, i_out = log_labels.window_indices(t, t0, t1, 0.02)
    for w in range(0, len(t0), 5):
        idx = np.arange(i_in[w], i_out[w])

        def close(x, idx=idx, ab=(t0[w], t1[w])):  # the samples inside, closed by points at the ends
            ends = np.array([[np.interp(tt, t, x[:, c]) for c in range(3)] for tt in ab])
            return np.concatenate([ends[:1], x[idx], ends[1:]])[None]

        wc, wm = close(pos), close(meas)
        per_point = point_polyline_distances(wm, wc)[0]
        assert data["d_window_directed"][w] == per_point.max()
        assert data["d_hausdorff"][w] == polyline_hausdorff(wc, wm)[0]
        np.testing.assert_array_equal(data["d_window_t"][w, : len(idx) + 2], per_point.astype(np.float32))
    band, direct = (log_labels.window_distances(meas, pos, t, t0, t1, 0.02, m) for m in ("band", "direct"))
    np.testing.assert_array_equal(band, direct)
