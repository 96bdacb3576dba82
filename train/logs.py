"""Import flight logs: commanded vs measured positions -> a tracking-error dataset.

    risk-mppi import-log --in FLIGHT.csv --out DATA.npz [--segment SECONDS] [--stride SECONDS] [--vehicle NAME]
    risk-mppi import-log --in FLIGHT.ulg --out DATA.npz [--actual-topic T] [--instance I]     (PX4 ULog)
    risk-mppi import-log --in BAG --out DATA.npz --commanded-topic T --actual-topic T [--time header|receive]
    python -m train.logs --in ... (same arguments)
    train.logs.from_arrays(t, cmd_pos, cmd_vel, cmd_acc, measured_pos, cmd_jerk=None, ...)  (Python)

``--format csv|ulog|rosbag2|rosbag1`` names the log's format; without it the format comes from
the content (:func:`train.log_formats.detect_format`). This module documents the CSV; PX4 ULog
and ROS bags (their topics, the NED -> ENU frame change, dropped messages, and how two streams
are put on one clock) are documented in :mod:`train.log_formats`. Every format is cut and
labelled the same way (:func:`from_arrays`, below).

The result trains with ``risk-mppi train --data DATA.npz`` like a simulated collection
(:mod:`train.collect`), through the *samples* path: a log holds samples, not spline coefficients.

CSV format
----------
A header row, then one row per sample (comma separated; column order free; extra columns ignored):

    t                     time [s], strictly increasing
    cmd_x, cmd_y, cmd_z   commanded position [m]
    cmd_vx, cmd_vy, cmd_vz  commanded velocity [m/s]
    cmd_ax, cmd_ay, cmd_az  commanded acceleration [m/s^2]
    cmd_jx, cmd_jy, cmd_jz  commanded jerk [m/s^3] (optional, all three or none)
    x, y, z               measured position [m] (motion capture / state estimate)

Rate: any rate >= 50 Hz, with ``RATE_SLACK = 2 %`` for clock jitter and drift (the median
sample period must be <= 20.4 ms: a nominal 50 Hz logger whose median step comes out at 20.01 ms
is a 50 Hz log; the labels' chord error grows with the square of the period, by 4 % at the
limit). Sampling need not be regular. A step in ``t`` of more than ``GAP_PERIODS = 2`` median
periods is a gap: the log is cut there into contiguous *pieces*, and no segment spans a gap.

Without jerk columns the jerk is differentiated from the acceleration within each piece
(``np.gradient``: second-order central differences, one-sided second order at piece ends). For a
min-jerk spline the error is ``h^2/6 |d^5 p/dt^5|`` (central) with ``h`` the sample period: at
50 Hz, ``6.7e-5 s^2`` times the crackle: for the trajectories of :mod:`train.sampling` (jerk up
to ~6 m/s^3) at most 4e-4 m/s^3 inside a piece and 8e-4 m/s^3 at its ends (measured on the
flights of ``tests/test_logs.py``, which asserts < 2e-3), 4x less at 100 Hz. Logged jerk columns
are used as they are.

Segments
--------
Each piece is cut into segments of ``segment`` seconds (default: the planner's horizon,
``PlannerConfig.paper().horizon = 5 s``) starting every ``stride`` seconds (default: ``segment``,
no overlap) from the piece's first sample; the remainder of a piece shorter than a segment is
dropped. Per segment:

* **features**: the commanded position, velocity, acceleration and jerk resampled (linear
  interpolation) at ``K`` times ``linspace(0, segment, K)`` from the segment start (default: the
  planner's cost sample times, ``K = 51`` over 5 s, i.e. its 0.1 s spacing) -- exactly the
  ``TrajectoryBatch`` the planner hands to a risk model;
* **labels**, at the CSV's own rate (not resampled), both polylines closed at the segment ends
  by interpolated points: ``d_window_directed``, the directed distance from the measured to the
  commanded positions (:func:`risk_models.hausdorff.directed_polyline_distance`, what ``risk-mppi
  train`` fits by default), and ``d_hausdorff``, the paper's symmetric polyline Hausdorff distance
  (:func:`~risk_models.hausdorff.polyline_hausdorff`, ``--label paper``). On a log written from
  simulated flights at the collector's 50 Hz these are the collector's labels.

Dataset (``np.load(path, allow_pickle=False)``), M segments, K samples; the names and units of
:mod:`train.collect` where they mean the same:

    t (K,) f8 [s]                         horizon () f8 [s] (= segment)
    commanded_pos, commanded_vel, commanded_acc, commanded_jerk (M, K, 3) f4
    flown_pos (M, K, 3) f4 (measured, resampled on the grid: for plots only, not the label)
    v_max (M,) f8 [m/s] (max commanded speed over the segment, at the CSV rate)
    d_hausdorff (M,) f8 [m]               group (M,) i8 (the contiguous piece: split by it, so
    d_window_directed (M,) f8 [m]         neighbouring segments stay together)
    flown_t (M, L) f4 [s]                 each label point's time from the segment start (the log's own
                                          samples plus the interpolated ends), NaN-padded
    d_window_t (M, L) f4 [m]              the per-time label: each measured point's distance to the
                                          commanded path (its maximum is d_window_directed), NaN-padded
    index (M,) i8 (segment number)        t_start (M,) f8 [s] (log time of the segment start)
    row_start (M,) i8 (CSV row of its first sample; the header is row 1)
    metadata () unicode: JSON (schema version, source file and sha256, vehicle name, rate, pieces, ...)
    checksum () unicode: train.collect.content_hash of the other arrays (as collected datasets)

There are no ``coefficients``: :func:`planner_features` builds the models' inputs from the
stored samples, and :func:`require_arrays` names what a model needs (today the MLP reads
pos/vel/acc/jerk and the v_max line only the velocity; a model whose features need spline
coefficients says so by ``needs = ("coefficients", ...)`` and gets a clear error on a log).

Bad input (missing column, non-numeric or non-finite value, time not strictly increasing, rate
below 50 Hz, no segment fits): ``ValueError`` with one line ``FILE: row R, column C: what``; the
CLI prints it and exits 2.
"""

from __future__ import annotations

import csv
import json
import math
import re
import sys
import unicodedata
from array import array
from pathlib import Path

import numpy as np

from torch_mppi import validate
from torch_mppi.estimator import RiskEstimator
from train import log_labels
from train.log_timing import GAP_PERIODS, MIN_RATE, RATE_SLACK, pieces, piecewise_derivative

__all__ = [
    "read_csv",
    "from_arrays",
    "import_log",
    "planner_features",
    "over_samples",
    "require_arrays",
    "check_sample_dataset",
    "check_real_finite",
    "NEEDS",
    "SAMPLE_ARRAYS",
    "REQUIRED_COLUMNS",
    "JERK_COLUMNS",
    "MIN_RATE",
    "GAP_PERIODS",
    "SCHEMA_VERSION",
]

SCHEMA_VERSION = 3  # 2: d_window_directed; 3: the per-time label d_window_t (issue 28)
POS_COLUMNS = ("cmd_x", "cmd_y", "cmd_z")
VEL_COLUMNS = ("cmd_vx", "cmd_vy", "cmd_vz")
ACC_COLUMNS = ("cmd_ax", "cmd_ay", "cmd_az")
JERK_COLUMNS = ("cmd_jx", "cmd_jy", "cmd_jz")
MEASURED_COLUMNS = ("x", "y", "z")
REQUIRED_COLUMNS = ("t",) + POS_COLUMNS + VEL_COLUMNS + ACC_COLUMNS + MEASURED_COLUMNS
#: the arrays of the samples path (what :func:`planner_features` reads)
SAMPLE_ARRAYS = ("t", "commanded_pos", "commanded_vel", "commanded_acc", "commanded_jerk")
#: dataset arrays each shipped model's inputs are computed from (``kind`` -> arrays), for models
#: that do not declare ``needs`` themselves
NEEDS = {"mlp": SAMPLE_ARRAYS, "vmax_linear": ("t", "commanded_vel")}


# ---------------------------------------------------------------------------- reading
class _Where:
    """How errors name a sample: ``FILE: row R`` (CSV, header = row 1) or ``SOURCE: sample i``."""

    def __init__(self, source: str, first_row: int | None):
        self.source, self.first_row = source, first_row

    def row(self, i: int) -> str:
        return f"row {self.first_row + i}" if self.first_row is not None else f"sample {i}"

    def fail(self, i: int | None, column: str | None, what: str):
        loc = ", ".join(([self.row(i)] if i is not None else []) + ([f"column {column}"] if column is not None else []))
        raise ValueError(f"{self.source}: {loc}: {what}" if loc else f"{self.source}: {what}")


def read_csv(path) -> dict[str, np.ndarray]:
    """The columns of a flight-log CSV (module doc) as float64 arrays ``{name: (n,)}``: the
    required ones and the jerk columns when present (all three). Values are checked to be finite
    numbers (the row and column of the first bad one are named); time order is checked by
    :func:`from_arrays`."""
    path = Path(path)
    where = _Where(str(path), 2)  # data row i (0-based) is CSV row i + 2
    try:
        fh = open(path, newline="", encoding="utf-8-sig")
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror or e})") from None
    with fh:
        reader = csv.reader(fh)
        try:
            header = next(reader)
        except StopIteration:
            raise ValueError(f"{path}: row 1: empty file (expected a header row)") from None
        except (csv.Error, UnicodeDecodeError) as e:
            raise ValueError(f"{path}: row 1: not a CSV header ({e})") from None
        names = [h.strip() for h in header]
        index = {}
        for j, name in enumerate(names):
            if name and name in index:  # which of the two would be read is a guess: refused
                where.fail(-1, name, f"appears twice in the header (fields {index[name] + 1} and {j + 1})")
            index.setdefault(name, j)
        missing = [c for c in REQUIRED_COLUMNS if c not in index]
        if missing:
            where.fail(
                -1,
                missing[0],
                f"missing from the header (missing: {', '.join(missing)}; required: "
                f"{', '.join(REQUIRED_COLUMNS)}; optional: {', '.join(JERK_COLUMNS)})",
            )
        jerk = [c for c in JERK_COLUMNS if c in index]
        if jerk and len(jerk) != 3:
            absent = [c for c in JERK_COLUMNS if c not in index]
            where.fail(-1, absent[0], f"missing from the header (jerk columns {', '.join(JERK_COLUMNS)}: all or none)")
        wanted = list(REQUIRED_COLUMNS) + (list(JERK_COLUMNS) if jerk else [])
        cols = [index[c] for c in wanted]
        need = max(cols) + 1
        store = [array("d") for _ in wanted]  # 8 bytes a value: an hour at 500 Hz is ~100 MB
        i, blank = -1, None  # blank: the first empty row (allowed only at the end of the file)
        try:
            for i, row in enumerate(reader):
                if not row or (len(row) == 1 and not row[0].strip()):
                    blank = i if blank is None else blank
                    continue
                if blank is not None:
                    where.fail(blank, None, "empty row")
                if len(row) < need:
                    where.fail(
                        i,
                        names[min(len(row), need - 1)] if len(row) < len(names) else None,
                        f"{len(row)} fields, the header has {len(names)}",
                    )
                for col, j, name in zip(store, cols, wanted):
                    try:
                        col.append(float(row[j]))
                    except ValueError:
                        where.fail(i, name, f"not a number ({row[j]!r})")
        except (csv.Error, UnicodeDecodeError) as e:
            raise ValueError(f"{path}: row {i + 3}: unreadable ({e})") from None
    if i < 0 or blank == 0:
        where.fail(None, None, "no data rows after the header")
    out = {name: np.frombuffer(col, dtype=np.float64).copy() for name, col in zip(wanted, store)}
    bad = [(int(np.argmax(~np.isfinite(c))), k) for k, c in enumerate(out.values()) if not np.isfinite(c).all()]
    if bad:
        r, k = min(bad)
        where.fail(r, wanted[k], f"not a finite number ({str(out[wanted[k]][r])!r})")
    return out


# ---------------------------------------------------------------------------- segmenting
def _planner_grid(segment: float | None, K: int | None) -> tuple[float, int]:
    from torch_mppi.planner import PlannerConfig

    cfg = PlannerConfig.paper()
    segment = cfg.horizon if segment is None else validate.number(segment, "segment", positive=True)
    if K is None:
        K = max(2, int(round(segment / (cfg.horizon / (cfg.K - 1)))) + 1)
    return segment, validate.integer(K, "K", min=2)


def _columns(name: str, x, n: int | None, where: _Where, names: tuple) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64) if not hasattr(x, "detach") else x.detach().cpu().double().numpy()
    shape = (n,) if len(names) == 1 else (n, 3)
    if a.ndim != len(shape) or (n is not None and a.shape[0] != n) or (len(shape) == 2 and a.shape[1] != 3):
        validate.fail(name, f"of shape {tuple('n' if s is None else s for s in shape)}", a.shape)
    bad = np.argwhere(~np.isfinite(a))
    if bad.size:
        i = int(bad[0][0])
        col = names[int(bad[0][1])] if a.ndim == 2 else names[0]
        where.fail(i, col, f"not a finite number ({float(a[tuple(bad[0])])!r})")
    return a


def from_arrays(
    t,
    cmd_pos,
    cmd_vel,
    cmd_acc,
    measured_pos,
    cmd_jerk=None,
    segment: float | None = None,
    stride: float | None = None,
    K: int | None = None,
    source: str = "from_arrays",
    _first_row: int | None = None,
    progress: bool = False,
) -> dict:
    """Cut a log into segments and label them; returns the dataset arrays (module doc), with
    ``metadata`` as a JSON string (as stored).

    Args:
        t: ``(n,)`` sample times [s], strictly increasing, median rate >= 50 Hz.
        cmd_pos, cmd_vel, cmd_acc, measured_pos: ``(n, 3)`` [m, m/s, m/s^2, m].
        cmd_jerk: ``(n, 3)`` [m/s^3] or ``None`` (differentiated from ``cmd_acc`` per piece).
        segment: segment length [s] (default: the planner's horizon, 5 s). stride: [s] between
            segment starts (default ``segment``). K: feature samples per segment (default: the
            planner's 0.1 s spacing, 51 for 5 s).
        source: how errors name the input (the CSV path for :func:`import_log`).
        progress: a progress bar on stderr while the segments are labelled, when that takes
            more than 2 s (:func:`train.log_labels.window_labels`).

    Raises:
        ValueError: one line naming the source, the sample (row) and column.
    """
    where = _Where(str(source), _first_row)
    segment, K = _planner_grid(segment, K)
    stride = segment if stride is None else validate.number(stride, "stride", positive=True)
    t, pos, vel, acc, meas, jerk = _checked_log(t, cmd_pos, cmd_vel, cmd_acc, measured_pos, cmd_jerk, where)
    period = _sample_period(t, where)
    if stride < period * (1 - 1e-6):  # finer than the samples: the same segments over and over (and no end)
        raise ValueError(f"{where.source}: --stride must be >= the sample period {period:.4g} s, got {stride:g}")
    starts, ends = pieces(t, period)
    if jerk is None:
        jerk = piecewise_derivative(acc, t, starts, ends)
    t0, piece = _segment_starts(t, starts, ends, segment, stride, period, where)
    t_last = t[ends[piece] - 1]  # the last sample of each segment's piece
    grid = np.linspace(0.0, segment, K)
    tq = np.minimum((t0[:, None] + grid[None]).ravel(), t_last.repeat(K))  # float round-off at a piece's end
    d_h, d_w, v_max, w_t, w_d = log_labels.window_labels(
        t, t0, np.minimum(t0 + segment, t_last), period, pos, meas, vel, progress=progress
    )
    row0 = np.searchsorted(t, t0 - 1e-3 * period, side="left")
    meta = _metadata(source, t, period, starts, where, segment, stride, K, len(t0), cmd_jerk is not None)
    meta["longest_piece_s"] = float(np.max(t[ends - 1] - t[starts]))
    f4 = np.float32
    return {
        "t": grid,
        "horizon": np.array(segment),
        "commanded_pos": _resample(pos, t, tq, K).astype(f4),
        "commanded_vel": _resample(vel, t, tq, K).astype(f4),
        "commanded_acc": _resample(acc, t, tq, K).astype(f4),
        "commanded_jerk": _resample(jerk, t, tq, K).astype(f4),
        "flown_pos": _resample(meas, t, tq, K).astype(f4),
        "v_max": v_max,
        "d_hausdorff": d_h,
        "d_window_directed": d_w,
        "flown_t": w_t,
        "d_window_t": w_d,
        "group": piece,
        "index": np.arange(len(t0), dtype=np.int64),
        "t_start": t0,
        "row_start": row0.astype(np.int64) + (0 if _first_row is None else _first_row),
        "metadata": np.array(json.dumps(meta, sort_keys=True)),
    }


def _checked_log(t, cmd_pos, cmd_vel, cmd_acc, measured_pos, cmd_jerk, where: _Where) -> tuple:
    """The log's arrays as float64, shapes and finiteness checked: ``t (n,)``, ``pos, vel, acc,
    meas (n, 3)``, ``jerk (n, 3)`` or None; at least 2 samples."""
    t = _columns("t", t, None, where, ("t",))
    n = t.shape[0]
    pos = _columns("cmd_pos", cmd_pos, n, where, POS_COLUMNS)
    vel = _columns("cmd_vel", cmd_vel, n, where, VEL_COLUMNS)
    acc = _columns("cmd_acc", cmd_acc, n, where, ACC_COLUMNS)
    meas = _columns("measured_pos", measured_pos, n, where, MEASURED_COLUMNS)
    jerk = None if cmd_jerk is None else _columns("cmd_jerk", cmd_jerk, n, where, JERK_COLUMNS)
    if n < 2:
        where.fail(0, "t", f"{n} sample(s); a log needs at least 2")
    return t, pos, vel, acc, meas, jerk


def _sample_period(t: np.ndarray, where: _Where) -> float:
    """The median sample period [s] of strictly increasing ``t`` at a rate >= :data:`MIN_RATE`."""
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        where.fail(
            i,
            "t",
            f"time {float(t[i])!r} s is not after the previous sample's {float(t[i - 1])!r} s "
            f"(t must increase strictly)",
        )
    period = float(np.median(dt))
    longest = 1.0 / MIN_RATE * (1 + RATE_SLACK)
    if period > longest:
        i = int(np.flatnonzero(dt > longest)[0]) + 1
        where.fail(
            i,
            "t",
            f"sample rate {1.0 / period:.4g} Hz (median period {period * 1e3:.4g} ms) is below "
            f"the minimum {MIN_RATE:g} Hz (median period <= {longest * 1e3:.4g} ms)",
        )
    return period


def _segment_starts(t, starts, ends, segment: float, stride: float, period: float, where: _Where):
    """Segment start times ``t0 (M,)`` and their pieces ``(M,)`` int64: every ``stride`` from each
    piece's first sample while the segment fits; ValueError when none fits."""
    tol = 1e-6 * period
    seg_t0, seg_piece = [], []
    for p, (a, b) in enumerate(zip(starts, ends)):
        span = t[b - 1] - t[a]
        m = int(math.floor((span - segment + tol) / stride)) + 1 if span + tol >= segment else 0
        seg_t0 += list(t[a] + stride * np.arange(m))
        seg_piece += [p] * m
    if not seg_t0:
        longest = int(np.argmax(t[ends - 1] - t[starts]))
        a, b = starts[longest], ends[longest]
        where.fail(
            int(a),
            "t",
            f"no segment of {segment:g} s fits: the longest contiguous piece is "
            f"{t[b - 1] - t[a]:.4g} s ({where.row(int(a))} to {where.row(int(b - 1))}; "
            f"a step > {GAP_PERIODS:g} sample periods is a gap)",
        )
    return np.asarray(seg_t0), np.asarray(seg_piece, dtype=np.int64)


def _resample(x: np.ndarray, t: np.ndarray, tq: np.ndarray, K: int) -> np.ndarray:
    """``x (n, 3)`` at the times ``tq (M * K,)``, linear in time: ``(M, K, 3)``."""
    return np.stack([np.interp(tq, t, x[:, c]) for c in range(3)], -1).reshape(-1, K, 3)


def _metadata(source, t, period, starts, where: _Where, segment, stride, K, M, logged_jerk: bool) -> dict:
    """The dataset's ``metadata`` document (before :func:`import_log` adds the file's hash)."""
    return {
        "schema_version": SCHEMA_VERSION,
        "source": "flight log",
        "file": str(source),
        "n_samples": int(len(t)),
        "rate_hz": 1.0 / period,
        "median_period_s": period,
        "n_pieces": int(len(starts)),
        "gaps_at": [where.row(int(i)) for i in starts[1:51]],
        "segment_s": segment,
        "stride_s": stride,
        "K": K,
        "n_segments": int(M),
        "jerk": "from the log"
        if logged_jerk
        else "central differences of acceleration within each piece (np.gradient, edge_order=2)",
        "hausdorff": "d_window_directed: directed polyline distance measured -> commanded (label window_directed); "
        "d_hausdorff: symmetric polyline Hausdorff between commanded and measured positions (label "
        "paper_symmetric); over each segment at the log's own rate, ends interpolated (risk_models.hausdorff)",
        "features": "commanded pos/vel/acc/jerk linearly resampled at t_start + t (the planner's sample times)",
        "units": {
            "t": "s",
            "positions": "m",
            "velocities": "m/s",
            "accelerations": "m/s^2",
            "jerk": "m/s^3",
            "v_max": "m/s",
            "d_hausdorff": "m",
        },
    }


def import_log(
    path,
    out,
    segment: float | None = None,
    stride: float | None = None,
    K: int | None = None,
    vehicle: str | None = None,
    force: bool = False,
    format: str | None = None,
    commanded_topic: str | None = None,
    actual_topic: str | None = None,
    time: str = "header",
    instance: int = 0,
    progress: bool = False,
) -> Path:
    """Read the log at ``path`` (a CSV: module doc; a PX4 ULog or a ROS 2 / ROS 1 bag:
    :mod:`train.log_formats`), cut and label it (:func:`from_arrays`), write ``out`` (.npz,
    atomically). ``format``: one of ``csv, ulog, rosbag2, rosbag1``, or None to detect it from the
    content (:func:`train.log_formats.detect_format`). ``commanded_topic``, ``actual_topic``,
    ``time`` (``header`` or ``receive``) and ``instance``: the topics of a ULog / bag (module doc
    of :mod:`train.log_formats`). ``vehicle``: the name stored in the metadata, which ``risk-mppi
    train`` uses as the checkpoints' prefix (default: :func:`vehicle_from_stem` of the file or
    folder name). ``path`` must be a regular file or a bag folder (a device, a FIFO or ``-`` is
    refused at once: :func:`train.log_formats.check_input`). ``out`` is held while the log is
    read and written (:func:`risk_models.files.lock_output_file`: a second import into the same
    ``out`` is refused at once); an existing ``out`` is refused unless ``force`` (``--force``),
    before the log is read. ``progress``: a bar on stderr while labelling takes more than 2 s.
    Returns the output path; bad input raises ValueError (one line)."""
    from risk_models.files import lock_output_file
    from train import log_formats, shards

    out_path = shards.check_npz_out(out)
    force = validate.boolean(force, "force")
    if format is not None and format not in log_formats.FORMATS:  # the CLI's choices are the same
        raise ValueError(f"--format must be one of {', '.join(log_formats.FORMATS)}, got {format!r}")
    path = log_formats.check_input(path)
    if out_path.exists() and not force:
        raise ValueError(f"{out_path} exists; pass --force to replace it, or choose another --out")
    with lock_output_file(out_path, "--out"):
        if out_path.exists() and not force:  # written by another import since the check above
            raise ValueError(f"{out_path} exists; pass --force to replace it, or choose another --out")
        return _import_locked(
            path, out_path, segment, stride, K, vehicle, format, commanded_topic, actual_topic, time, instance, progress
        )


def _import_locked(
    path, out_path, segment, stride, K, vehicle, format, commanded_topic, actual_topic, time, instance, progress
):
    """:func:`import_log` once its ``out`` is held."""
    from risk_models.files import atomic_write
    from train import log_formats, shards

    if vehicle is None:
        vehicle = vehicle_from_stem(path)
    vehicle = validate.name_rule(vehicle, "--vehicle")
    fmt = log_formats.detect_format(path) if format is None else format
    if path.is_dir() and fmt != "rosbag2":
        raise ValueError(f"--in {str(path)!r} is a folder; --format {fmt} reads a file (only a ROS 2 bag is a folder)")
    if fmt == "csv":
        for flag, value, default in (
            ("--commanded-topic", commanded_topic, None),
            ("--actual-topic", actual_topic, None),
            ("--time", time, "header"),
            ("--instance", instance, 0),
        ):
            if value != default:
                raise ValueError(f"{path}: {flag} applies to ULog and ROS bags, not to a CSV log")
        cols = read_csv(path)
        stack = lambda names: np.stack([cols[c] for c in names], -1)  # noqa: E731
        arrays = [cols["t"], *(stack(c) for c in (POS_COLUMNS, VEL_COLUMNS, ACC_COLUMNS, MEASURED_COLUMNS))]
        jerk = stack(JERK_COLUMNS) if JERK_COLUMNS[0] in cols else None
        extra, first_row = {"columns": sorted(cols)}, 2
    else:
        flight = log_formats.load_flight(
            path,
            format=fmt,
            commanded_topic=commanded_topic,
            actual_topic=actual_topic,
            time=time,
            instance=instance,
            segment=_planner_grid(segment, K)[0],
        )
        arrays = [flight[k] for k in ("t", "cmd_pos", "cmd_vel", "cmd_acc", "measured_pos")]
        jerk, extra, first_row = None, flight["meta"], None
    data = from_arrays(
        *arrays, jerk, segment=segment, stride=stride, K=K, source=str(path), _first_row=first_row, progress=progress
    )
    meta = json.loads(str(data["metadata"]))
    meta["format"] = fmt
    meta["file_sha256"] = log_formats.file_sha256(path)
    meta.update(extra)
    meta["vehicle"] = vehicle
    data["metadata"] = np.array(json.dumps(meta, sort_keys=True))
    data["checksum"] = np.array(shards.content_hash(data))  # the integrity checksum of collected datasets
    try:
        atomic_write(out_path, lambda tmp: shards.write_npz(tmp, data))
    except OSError as e:
        raise ValueError(f"cannot write {str(out_path)!r}: {e.strerror or e}") from None
    return out_path


def vehicle_from_stem(csv_path) -> str:
    """The default vehicle name of a log: its file stem, with every character that a name cannot
    hold replaced by ``_`` (accents dropped: ``vol été`` is ``vol_ete``); ValueError asking for ``--vehicle``
    when nothing of the stem is left."""
    stem = Path(csv_path).name if Path(csv_path).is_dir() else Path(csv_path).stem  # a ROS 2 bag folder: its name
    ascii_stem = unicodedata.normalize("NFKD", stem).encode("ascii", "ignore").decode()  # accents dropped
    name = re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9_.\-]", "_", ascii_stem)).replace("..", "_")
    name = name if validate.NAME_RE.match(name) else "_" + name.lstrip(".-")
    if not name.strip("_.-"):
        raise ValueError(f"{csv_path}: no vehicle name can be made of the file name {stem!r}; pass --vehicle NAME")
    return name


# ---------------------------------------------------------------------------- training on samples
def require_arrays(data: dict, models, data_path="dataset") -> None:
    """Raise ValueError naming the first array a model needs and ``data`` lacks.

    ``models``: estimators or kinds (``"mlp"``, ``"vmax_linear"``); an estimator's ``needs``
    attribute (a tuple of array names, e.g. ``("coefficients", "T")`` for a model whose features
    need spline coefficients) wins over :data:`NEEDS`. A dataset with ``coefficients`` and ``T``
    provides every sample array (sampled from the splines)."""
    spline = "coefficients" in data and "T" in data
    for m in models:
        est = m if isinstance(m, RiskEstimator) else None
        kind = m if isinstance(m, str) else (est.kind if est is not None else type(m).__name__)
        needs = None if est is None else est.needs
        needs = tuple(needs) if needs is not None else NEEDS.get(kind, SAMPLE_ARRAYS)
        for name in needs:
            if name in data or (spline and name in SAMPLE_ARRAYS):
                continue
            what = "spline coefficients" if name in ("coefficients", "T") else "trajectory samples"
            raise ValueError(
                f"{data_path}: the {kind} risk model's features need {what} (array {name!r}), which "
                f"this dataset lacks"
                + (" (an imported flight log holds samples only)" if name in ("coefficients", "T") else "")
            )


def over_samples(fn, pos, vel, acc, jerk, t, chunk: int = 4096, dtype=None, empty: tuple = ()):
    """``fn(batch)`` over stored samples ``(M, K, 3)`` at ``t (K,)`` as ``TrajectoryBatch`` es of
    ``chunk`` rows (the samples counterpart of :func:`risk_models.features.over_stored`)."""
    import torch

    from torch_mppi.trajectory import TrajectoryBatch

    dtype = torch.float32 if dtype is None else dtype
    arrs = [torch.as_tensor(np.asarray(x)).to(dtype) for x in (pos, vel, acc, jerk)]
    tt = torch.as_tensor(np.asarray(t)).to(dtype)
    chunk = validate.integer(chunk, "chunk", min=1)
    with torch.no_grad():
        out = [fn(TrajectoryBatch(*(a[i : i + chunk] for a in arrs), t=tt)) for i in range(0, arrs[0].shape[0], chunk)]
    return torch.cat(out, 0) if out else torch.zeros(0, *empty, dtype=dtype)


def planner_features(data: dict, data_path, spec, cfg, models=("mlp", "vmax_linear")):
    """Features ``(M, F)`` and ``v_max (M,)`` from a samples dataset (what ``train.risk`` does
    with coefficients): the stored samples must lie at the planner's cost times
    ``linspace(0, cfg.horizon, cfg.K)``."""
    from risk_models.features import FeatureExtractor, max_speed

    require_arrays(data, models, data_path)
    t = np.asarray(data["t"], dtype=np.float64)
    want = np.linspace(0.0, cfg.horizon, cfg.K)
    if t.shape != want.shape or not np.allclose(t, want, rtol=0, atol=1e-9):
        raise ValueError(
            f"{data_path}: segments are sampled at K = {t.shape[0]} times over {t[-1]:g} s, the planner "
            f"at K = {cfg.K} over {cfg.horizon:g} s; import the log with --segment {cfg.horizon:g}"
        )
    arrs = [data[k] for k in SAMPLE_ARRAYS[1:]]
    M = arrs[0].shape[0]
    for k, a in zip(SAMPLE_ARRAYS[1:], arrs):
        if a.shape != (M, t.shape[0], 3):
            raise ValueError(f"{data_path}: {k} has shape {a.shape}, expected ({M}, {t.shape[0]}, 3)")
    X = over_samples(FeatureExtractor(spec), *arrs, t, empty=(spec.n_features,))
    v = over_samples(max_speed, *arrs, t).double().numpy()
    return X, v


def check_real_finite(path, name: str, a: np.ndarray) -> None:
    """Raise ValueError naming ``path`` and array ``name`` unless ``a`` holds real numbers (a float,
    int or uint dtype) that are all finite (shared by the dataset checks of :mod:`train.risk`)."""
    if a.dtype.kind not in "fiu":
        raise ValueError(f"{path}: {name} must hold real numbers, got dtype {a.dtype}")
    if not np.isfinite(a).all():
        raise ValueError(f"{path}: {name} must be finite, got {int(a.size - np.isfinite(a).sum())} non-finite entries")


def check_sample_dataset(data: dict, path="dataset", min_segments: int = 50) -> dict:
    """Check the arrays ``train.risk`` reads from a samples dataset (module doc) and return
    ``data``: ``t (K,)`` increasing, the four ``commanded_*`` ``(M, K, 3)``, ``d_hausdorff (M,)``
    >= 0 and not all zero, ``group (M,)`` integers, all finite, ``M >= min_segments``.
    ValueError naming the file and the array otherwise."""
    version = data.get("metadata", {}).get("schema_version") if isinstance(data.get("metadata"), dict) else None
    if version is not None and version < SCHEMA_VERSION:
        raise ValueError(
            f"{path}: an imported flight log of schema {version}, this code reads schema {SCHEMA_VERSION} (the "
            f"per-time label d_window_t); import it again: risk-mppi import-log --in LOG --out {path}"
        )
    for k in SAMPLE_ARRAYS + ("d_hausdorff", "group"):
        if k not in data:
            raise ValueError(
                f"{path}: missing array {k!r} (an imported flight log holds {', '.join(SAMPLE_ARRAYS)}, "
                f"d_hausdorff, group)"
            )
        check_real_finite(path, k, data[k])
    t, d, g = data["t"], data["d_hausdorff"], data["group"]
    if t.ndim != 1 or t.shape[0] < 2 or not np.all(np.diff(t) > 0):
        raise ValueError(f"{path}: t must be (K,) increasing times, K >= 2, got shape {t.shape}")
    if d.ndim != 1:
        raise ValueError(f"{path}: d_hausdorff must have shape (M,), got {d.shape}")
    M = d.shape[0]
    for k in SAMPLE_ARRAYS[1:]:
        if data[k].shape != (M, t.shape[0], 3):
            raise ValueError(f"{path}: {k} must have shape ({M}, {t.shape[0]}, 3), got {data[k].shape}")
    if g.shape != (M,) or g.dtype.kind not in "iu":
        raise ValueError(f"{path}: group must be ({M},) integers, got {g.dtype} {g.shape}")
    if M < min_segments:
        raise ValueError(
            f"{path}: too small dataset (M = {M} < {min_segments} segments; a longer log, or a "
            f"shorter --stride for overlapping segments)"
        )
    if (d < 0).any():
        raise ValueError(f"{path}: d_hausdorff must be >= 0 [m], got min {float(d.min())!r}")
    if not (d > 0).any():
        raise ValueError(f"{path}: d_hausdorff is 0 for every segment: nothing to learn (measured = commanded?)")
    return data


if __name__ == "__main__":  # the command line lives in risk_mppi_cli
    from risk_mppi_cli.import_log import main

    sys.exit(main())
