"""Read flight logs in the formats real flights are logged in: PX4 ULog, ROS 2 bags (and ROS 1 bags).

    risk-mppi import-log --in FLIGHT.ulg --out DATA.npz                 # PX4 ULog
    risk-mppi import-log --in BAG_DIR --out DATA.npz --commanded-topic /cmd --actual-topic /odom
    train.log_formats.load_flight(path, format=None, ...) -> dict (Python)

:func:`load_flight` turns a log into the arrays of :func:`train.logs.from_arrays` (commanded
position, velocity, acceleration and measured position on one clock, in the project's ENU world
frame); :func:`train.logs.import_log` then cuts, labels and writes them exactly as a CSV log. The
CSV format is documented in :mod:`train.logs`.

Format detection (``--format`` omitted): from the content, not the name. A file starting with the
ULog magic ``ULog\\x01\\x12\\x35`` is ULog; ``#ROSBAG V2.0`` a ROS 1 bag; the SQLite header
``SQLite format 3`` (a ``.db3``) or the MCAP magic ``\\x89MCAP0\\r\\n`` a ROS 2 storage file; a
folder holding ``metadata.yaml``, a ``.db3`` or a ``.mcap`` a ROS 2 bag; other text a CSV. Anything
else (a binary file, a folder without a bag) is refused with one line.

Both kinds of log need the ``logs`` extra (``pip install 'risk-mppi[logs]'``: ``pyulog``,
``rosbags``), imported only when such a log is read.

PX4 ULog (``--format ulog``)
----------------------------
* **commanded**: topic ``trajectory_setpoint`` (``--commanded-topic`` to choose another of the same
  layout), fields ``position[3]``, ``velocity[3]``, ``acceleration[3]`` (PX4 >= 1.14; the older
  ``x, y, z, vx, vy, vz, acceleration[3]`` layout of ``vehicle_local_position_setpoint`` is read
  too). Instance 0.
* **actual**: topic ``vehicle_local_position`` (``--actual-topic``: e.g.
  ``vehicle_local_position_groundtruth`` of a SITL log), fields ``x, y, z``; instance ``--instance``
  (default 0; a missing instance is refused naming the ones present). Samples whose ``xy_valid``
  or ``z_valid`` flag is false are dropped, like lost messages.
* **time**: each message's ``timestamp`` [us since boot] -> seconds.
* **NaN = not set** (PX4's convention): a setpoint whose position has a NaN component is dropped
  (the vehicle was not position-controlled then); the log is refused when every one is. A NaN
  velocity (or acceleration) sample is replaced by the derivative of the commanded position (or
  velocity) within its contiguous piece (``np.gradient``, second order; a step above
  ``GAP_PERIODS`` median periods of the topic ends a piece); how many were is in the metadata.
* **frames**: PX4's local frame is NED (x north, y east, z down); the project's world frame is
  ENU (x east, y north, z up). Every position, velocity and acceleration is mapped
  ``x_enu = y_ned, y_enu = x_ned, z_enu = -z_ned`` (a proper rotation: a swap of x and y and a
  flip of z, determinant +1). The labels are distances, so they do not change; the features do.
* **dropped messages**: ULog dropout records are counted in the metadata; the lost messages show
  as steps in ``timestamp``, which split the log into pieces as a CSV's gaps do.
* **rate**: both topics need >= 50 Hz (``train.log_timing.MIN_RATE``, less ``RATE_SLACK`` = 2 % for
  jitter). PX4's default logger profile logs ``trajectory_setpoint`` every 200 ms and
  ``vehicle_local_position`` every 100 ms: log them at full rate (an SD card
  ``etc/logging/logger_topics.txt`` with the lines ``trajectory_setpoint 0`` and ``vehicle_local_position 0``).

ROS 2 bags (``--format rosbag2``; ROS 1 ``.bag``: ``--format rosbag1``)
-----------------------------------------------------------------------
Read with ``rosbags``: a bag folder (``metadata.yaml``; a folder without one that holds a single
storage file is read as that file) or one storage file (``.db3`` sqlite3, ``.mcap``); ROS 1 bags
through the same reader. ``--commanded-topic`` and ``--actual-topic`` are
required (without them the error lists the bag's topics and types).

* **commanded** types: ``nav_msgs/msg/Odometry`` (``pose.pose.position``; velocity from
  ``twist.twist.linear``, which REP-105 gives in the ``child_frame_id`` (body) frame: it is rotated
  into the world frame by ``pose.pose.orientation``; when ``child_frame_id`` is empty or equals
  ``header.frame_id`` it is taken as already in the world frame), ``geometry_msgs/msg/PoseStamped``
  (``pose.position``), ``geometry_msgs/msg/PointStamped`` (``point``),
  ``trajectory_msgs/msg/MultiDOFJointTrajectory`` (its first point, first joint:
  ``transforms[0].translation``, ``velocities[0].linear``, ``accelerations[0].linear``, at
  ``header.stamp + time_from_start``; a message without points is skipped).
* **commanded velocity / acceleration** where the type has none (PoseStamped, PointStamped, the
  acceleration of Odometry, an empty ``velocities`` list): differentiated from the position (then
  the velocity) within each contiguous piece, as for ULog's NaN fields.
* **actual** types: ``nav_msgs/msg/Odometry``, ``geometry_msgs/msg/PoseStamped``,
  ``geometry_msgs/msg/PointStamped`` (the position only).
* **time**: ``header.stamp`` by default; ``--time receive`` uses the time the bag recorded each
  message (``--time receive`` is needed where publishers leave the stamp zero). Times are taken
  relative to the first message of the two topics (its absolute time [ns] is in the metadata).
* **frames**: ROS is ENU already (REP-103: x forward/east, y left/north, z up), so positions are
  used as they are; the two topics' ``header.frame_id`` must agree (a leading ``/`` ignored).

One clock (all formats but CSV)
-------------------------------
Each topic's times must increase strictly in the order its messages were logged (ULog: file
order; a bag: as recorded); a step back or a repeated time is refused naming the topic, the
message and both times (:func:`train.log_timing.order_problem`, as a CSV is): never re-sorted. A
topic left with no usable sample (0 messages, all NaN, all flagged invalid) is refused naming it
("no valid samples" and why). A ULog cut off mid-message (the logger stopped while writing) is
read up to the cut and says so (metadata ``cut_off``, a note from the CLI); a corrupt one that
pyulog resynchronised over is refused; a cut-off bag is refused by its reader. The dataset's
clock is the **actual** topic's timestamps: the commanded position, velocity and acceleration are
interpolated linearly at them. An actual sample is kept only where commanded samples bracket it
no more than ``GAP_PERIODS`` median commanded periods apart (so no commanded gap is bridged by
interpolation, and the overlap of the two streams is all that is kept); the samples dropped leave
a gap on the merged clock, which splits it into pieces (:mod:`train.logs`).

Errors: a topic that is missing, of the wrong type (a ULog topic without the fields above), or
too short (fewer than 3 messages, or spanning less than one segment) is one line naming it and
the flag, and listing the topics that are there with their types (ULog: message counts and
instances); ``ValueError``, exit 2 in the CLI.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from train import log_timing

__all__ = [
    "FORMATS",
    "ULOG_MAGIC",
    "ROSBAG1_MAGIC",
    "INSTALL_LOGS",
    "COMMANDED_TYPES",
    "ACTUAL_TYPES",
    "ULOG_COMMANDED",
    "ULOG_ACTUAL",
    "check_input",
    "detect_format",
    "ned_to_enu",
    "Stream",
    "read_ulog",
    "read_rosbag",
    "merge_streams",
    "load_flight",
    "file_sha256",
]

FORMATS = ("csv", "ulog", "rosbag2", "rosbag1")
ULOG_MAGIC = b"ULog\x01\x12\x35"
ROSBAG1_MAGIC = b"#ROSBAG V2.0"
_SQLITE_MAGIC = b"SQLite format 3\x00"
_MCAP_MAGIC = b"\x89MCAP0\r\n"
INSTALL_LOGS = "pip install 'risk-mppi[logs]'"
ULOG_COMMANDED = "trajectory_setpoint"
ULOG_ACTUAL = "vehicle_local_position"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE = "geometry_msgs/msg/PoseStamped"
POINT = "geometry_msgs/msg/PointStamped"
MULTIDOF = "trajectory_msgs/msg/MultiDOFJointTrajectory"
COMMANDED_TYPES = (ODOMETRY, POSE, POINT, MULTIDOF)
ACTUAL_TYPES = (ODOMETRY, POSE, POINT)
TIME_SOURCES = ("header", "receive")
_MAX_LISTED = 60  # topics named in an error line (a PX4 log has ~150)


# ---------------------------------------------------------------------------- detection
_NOT_REGULAR = (
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISFIFO, "a FIFO (named pipe)"),
    (stat.S_ISSOCK, "a socket"),
)


def _not_a_file(p: Path, mode: int, what: str) -> None:
    kind = next((k for test, k in _NOT_REGULAR if test(mode)), "not a regular file")
    raise ValueError(
        f"--in {str(p)!r}: {what}{kind}, not a regular file; a log is read from a file (a CSV, .ulg, .db3, "
        f".mcap or .bag) or a ROS 2 bag folder"
    )


def check_input(path) -> Path:
    """``--in`` as a :class:`~pathlib.Path`, refused at once (ValueError, one line) unless it is a
    regular file or a folder (a ROS 2 bag; :func:`detect_format` says if it is not one): ``-``
    (standard input is not supported), a missing path, a device, a FIFO or a socket (reading one
    would block or never end), or a bag folder whose storage files are not regular files. Nothing
    is opened."""
    if str(path) == "-":
        raise ValueError(
            "--in -: reading a log from standard input is not supported; save it to a file and pass its path"
        )
    p = Path(os.fspath(path))
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise ValueError(f"--in {str(p)!r}: no such file or folder") from None
    except OSError as e:
        raise ValueError(f"--in {str(p)!r}: cannot read ({e.strerror or e})") from None
    if stat.S_ISDIR(st.st_mode):
        for f in sorted(p.glob("*.db3")) + sorted(p.glob("*.mcap")) + [p / "metadata.yaml"]:
            with contextlib.suppress(OSError):
                mode = os.stat(f).st_mode
                if not stat.S_ISREG(mode):
                    _not_a_file(f, mode, "in the bag folder, ")
        return p
    if not stat.S_ISREG(st.st_mode):
        _not_a_file(p, st.st_mode, "")
    return p


def detect_format(path) -> str:
    """The format of the log at ``path`` from its content (module doc): one of :data:`FORMATS`.
    ValueError (one line) for a path that is missing, not a regular file or a folder
    (:func:`check_input`), or in no known format."""
    p = check_input(path)
    if p.is_dir():
        if (p / "metadata.yaml").is_file() or any(p.glob("*.db3")) or any(p.glob("*.mcap")):
            return "rosbag2"
        raise ValueError(
            f"{p}: a folder without a ROS 2 bag (no metadata.yaml, .db3 or .mcap in it); "
            f"--in takes a CSV, a .ulg, a ROS 2 bag folder or storage file, or a ROS 1 .bag"
        )
    try:
        with open(p, "rb") as fh:
            head = fh.read(4096)
    except OSError as e:
        raise ValueError(f"{p}: cannot read ({e.strerror or e})") from None
    if head.startswith(ULOG_MAGIC):
        return "ulog"
    if head.startswith(ROSBAG1_MAGIC):
        return "rosbag1"
    if head.startswith(_SQLITE_MAGIC) or head.startswith(_MCAP_MAGIC):
        return "rosbag2"
    if b"\x00" in head:  # text that is not UTF-8 is read as a CSV, whose reader names the row
        raise ValueError(
            f"{p}: unknown log format (binary, and by its first bytes {head[:8]!r} not PX4 ULog, a ROS 2 "
            f".db3/.mcap or a ROS 1 bag); pass --format {'|'.join(FORMATS)}"
        )
    return "csv"


def ned_to_enu(a: np.ndarray) -> np.ndarray:
    """``(n, 3)`` vectors in PX4's NED (north, east, down) -> ENU (east, north, up):
    ``x_enu = y_ned, y_enu = x_ned, z_enu = -z_ned``."""
    a = np.asarray(a, dtype=np.float64)
    return np.stack([a[:, 1], a[:, 0], -a[:, 2]], -1)


def _logs_extra(module: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise ValueError(f"reading this log format needs {module.split('.')[0]}: {INSTALL_LOGS}") from None


# ---------------------------------------------------------------------------- streams
@dataclass
class Stream:
    """One topic's samples, time-sorted: ``t (n,)`` [s], ``pos (n, 3)`` [m], ``vel``/``acc``
    ``(n, 3)`` [m/s, m/s^2] or None (NaN rows: not in the message, to be differentiated),
    in the ENU world frame. ``name``: how errors and the metadata name it (topic and flag)."""

    name: str
    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray | None = None
    acc: np.ndarray | None = None
    info: dict = field(default_factory=dict)


def _check_order(t, source: str, name: str, scale: float = 1.0, since: str = "") -> None:
    """Refuse a topic whose times ``t`` (every message, in the order logged; integers, ``scale``:
    to seconds) do not increase strictly (:func:`train.log_timing.order_problem`): one line naming
    the topic, the message (0-based, in file order) and both times. ``since``: what the times
    are counted from, for the message (integers are offset by the first one first: nanosecond
    stamps keep their resolution)."""
    t = np.asarray(t)
    if since and len(t):
        t = t - t[0]
    found = log_timing.order_problem(t.astype(np.float64) * scale)
    if found is not None:
        i, what = found
        raise ValueError(f"{source}: {name}: message {i}{since}: {what}")


def _no_samples_why(s: Stream) -> str:
    """Why a stream was left with no sample (from its reader's counts), for an error line."""
    n = s.info.get("messages", 0)
    if not n:
        return "the topic holds 0 messages"
    reasons = [
        f"{s.info[k]} {what}"
        for k, what in (
            ("non_finite_dropped", "with a NaN or infinite position"),
            ("invalid_dropped", "flagged invalid (xy_valid or z_valid false)"),
            ("position_not_set_dropped", "with no position set (NaN)"),
            ("empty_messages_skipped", "without a trajectory point"),
        )
        if s.info.get(k)
    ]
    return f"all {n} message(s) were dropped: " + ", ".join(reasons or ["unusable"])


def _median_period(t: np.ndarray) -> float:
    return float(np.median(np.diff(t)))


def _fill_derivative(x: np.ndarray | None, of: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, int]:
    """``x`` with its rows that hold a NaN (all of them where ``x`` is None) replaced by the time
    derivative of ``of`` within the contiguous pieces of ``t`` (module doc); and how many were."""
    bad = np.ones(len(t), bool) if x is None else ~np.isfinite(x).all(-1)
    if not bad.any():
        return x, 0
    starts, ends = log_timing.pieces(t, _median_period(t))
    d = log_timing.piecewise_derivative(of, t, starts, ends)
    out = d if x is None else np.where(bad[:, None], d, x)
    return out, int(bad.sum())


def _check_stream(s: Stream, source: str, segment: float, listing) -> None:
    """Refuse a stream that is too short or too slow (one line naming it and listing topics)."""
    n = len(s.t)
    span = float(s.t[-1] - s.t[0]) if n else 0.0
    if n < 3 or span < segment:
        raise ValueError(
            f"{source}: {s.name}: too short: {n} usable message(s) over {span:.4g} s, a segment needs "
            f"{segment:g} s; topics: {listing()}"
        )
    period = _median_period(s.t)
    if period > 1.0 / log_timing.MIN_RATE * (1 + log_timing.RATE_SLACK):
        raise ValueError(
            f"{source}: {s.name}: rate {1.0 / period:.4g} Hz (median period {period * 1e3:.4g} ms) is "
            f"below the minimum {log_timing.MIN_RATE:g} Hz"
            + (
                " (PX4's default logger profile throttles it: log it at full rate, e.g. a line "
                f"'{s.info.get('topic')} 0' in etc/logging/logger_topics.txt on the SD card)"
                if s.info.get("format") == "ulog"
                else ""
            )
        )


def merge_streams(cmd: Stream, act: Stream) -> dict:
    """The two streams on one clock (module doc): ``t (m,)``, ``cmd_pos``, ``cmd_vel``,
    ``cmd_acc``, ``measured_pos`` ``(m, 3)`` at the actual stream's times bracketed by commanded
    samples no more than ``GAP_PERIODS`` commanded periods apart; ``clock`` (a dict for the
    metadata). The commanded velocity and acceleration must be filled (no NaN)."""
    tc, ta = cmd.t, act.t
    gap = log_timing.GAP_PERIODS * _median_period(tc)
    i = np.searchsorted(tc, ta, side="right")  # tc[i - 1] <= ta < tc[i]
    at = (i >= 1) & (ta == tc[np.maximum(i - 1, 0)])
    inside = (i >= 1) & (i < len(tc))
    inside &= tc[np.minimum(i, len(tc) - 1)] - tc[np.maximum(i - 1, 0)] <= gap
    keep = at | inside
    t = ta[keep]
    interp = lambda x: np.stack([np.interp(t, tc, x[:, c]) for c in range(3)], -1)
    return {
        "t": t,
        "cmd_pos": interp(cmd.pos),
        "cmd_vel": interp(cmd.vel),
        "cmd_acc": interp(cmd.acc),
        "measured_pos": act.pos[keep],
        "clock": {
            "rule": "the actual topic's timestamps where commanded samples bracket them no more than "
            f"{log_timing.GAP_PERIODS:g} commanded periods apart; commanded interpolated linearly",
            "actual_samples": int(len(ta)),
            "kept": int(keep.sum()),
        },
    }


def _finish(cmd: Stream, act: Stream, source: str, segment: float, listing) -> dict:
    """Check, fill derivatives, merge: :func:`load_flight`'s result (without format keys). The
    streams' order was checked by their readers (:func:`_check_order`), on every message."""
    for s in (cmd, act):
        if not len(s.t):
            raise ValueError(f"{source}: {s.name}: no valid samples ({_no_samples_why(s)}); topics: {listing()}")
    for s in (cmd, act):
        _check_stream(s, source, segment, listing)
    cmd.vel, n_vel = _fill_derivative(cmd.vel, cmd.pos, cmd.t)
    cmd.acc, n_acc = _fill_derivative(cmd.acc, cmd.vel, cmd.t)
    cmd.info["velocity_differentiated"] = n_vel
    cmd.info["acceleration_differentiated"] = n_acc
    if n_vel or n_acc:
        cmd.info["derivatives"] = "np.gradient (second order) of position / velocity within each contiguous piece"
    out = merge_streams(cmd, act)
    for s in (cmd, act):
        s.info.update(samples=int(len(s.t)), rate_hz=1.0 / _median_period(s.t))
    out["topics"] = {"commanded": cmd.info, "actual": act.info}
    return out


# ---------------------------------------------------------------------------- ULog
def _ulog_fields(data: dict, names: list[tuple[str, ...]]) -> tuple[str, ...] | None:
    """The first field-name triple of ``names`` that ``data`` has."""
    for triple in names:
        if all(n in data for n in triple):
            return triple
    return None


def _ulog_parse(pyulog, source: str, names):
    """``pyulog.ULog`` of ``source`` with the topics ``names`` (``None``: all), its warnings
    silenced; ValueError naming the file if it cannot be read."""
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # pyulog prints its warnings
            return pyulog.ULog(source, names)
    except Exception as e:  # noqa: BLE001 - pyulog raises many kinds on a broken file
        raise ValueError(f"{source}: not a readable ULog file ({type(e).__name__}: {e})") from None


def _ulog_cut(source: str) -> tuple[int, int] | None:
    """Where the ULog file ``source`` ends inside a message (a log cut off: the logger stopped
    while writing, e.g. on power loss): ``(offset of that last, incomplete message, file size)``;
    None where the file ends at a message boundary. Walks the message headers (2-byte size, type)
    from the end of the 16-byte file header."""
    import mmap

    with open(source, "rb") as fh:
        n = os.fstat(fh.fileno()).st_size
        if n <= 16:
            return None
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as data:
            pos = 16
            while pos + 3 <= n:
                nxt = pos + 3 + (data[pos] | data[pos + 1] << 8)
                if nxt > n:
                    return pos, n
                pos = nxt
    return (pos, n) if pos != n else None


def _ulog_check_whole(ulog, source: str) -> dict | None:
    """Refuse a ULog that pyulog resynchronised over a corrupt stretch (messages lost in the
    middle, silently); for a file cut off mid-message (the logger stopped while writing, e.g. on
    power loss: what was written before is whole and is read), the ``cut_off`` metadata entry
    that says so (the CLI prints it); None for a whole file."""
    if ulog.file_corruption:
        raise ValueError(
            f"{source}: corrupt ULog file (pyulog found bytes that are no ULog message and skipped them: "
            f"messages are lost); it is not imported"
        )
    cut = _ulog_cut(source)
    if cut is None:
        return None
    at, size = cut
    return {
        "at_byte": at,
        "file_bytes": size,
        "note": f"the file is cut off mid-message: its last {size - at} byte(s), from byte {at} of {size}, are "
        f"an incomplete message (the logger stopped while writing) and are not read; every whole message before "
        f"them is",
    }


def _ulog_listing(ulog) -> str:
    """The topics of a fully read ULog with each instance's message count (for an error line)."""
    counts: dict[str, dict[int, int]] = {}
    for d in ulog.data_list:
        counts.setdefault(d.name, {})[d.multi_id] = len(d.data["timestamp"])
    items = [
        f"{n} ({', '.join(f'instance {i}: {c} msgs' for i, c in sorted(inst.items()))})"
        for n, inst in sorted(counts.items())
    ]
    more = f", and {len(items) - _MAX_LISTED} more" if len(items) > _MAX_LISTED else ""
    return (", ".join(items[:_MAX_LISTED]) + more) if items else "none"


def _ulog_dataset(ulog, name: str, flag: str, inst: int, source: str, listing) -> tuple[dict, list[int]]:
    """Topic ``name``'s instance ``inst`` (``flag``: the option that named it) as ``(data, the
    topic's instances)``; ValueError if the log has no such topic or instance."""
    have = sorted(d.multi_id for d in ulog.data_list if d.name == name)
    if not have:
        raise ValueError(
            f"{source}: topic {name!r} ({flag}) is not in the log (or logged no message: no valid samples); "
            f"topics: {listing()}"
        )
    if inst not in have:
        raise ValueError(
            f"{source}: topic {name!r} ({flag}) has no instance {inst} (instances: "
            f"{', '.join(map(str, have))}; --instance chooses the actual topic's)"
        )
    return ulog.get_dataset(name, inst).data, have


def _ulog_columns(data: dict, names: tuple[str, ...]) -> np.ndarray:
    """The fields ``names`` of ``data`` side by side, ``(n, len(names))`` float64."""
    return np.stack([np.asarray(data[k], dtype=np.float64) for k in names], -1)


def _ulog_commanded(cd: dict, name: str, instances: list[int], fields: tuple, source: str) -> Stream:
    """The commanded stream of topic ``name`` (data ``cd``; ``fields``: the position, velocity
    and acceleration field names, the last two or ``None``) in ENU, the messages without a
    position (PX4: not set) dropped; ValueError if none has one."""
    pos_f, vel_f, acc_f = fields
    stream = f"topic {name!r} (--commanded-topic)"
    _check_order(cd["timestamp"], source, stream, 1e-6)
    tc = np.asarray(cd["timestamp"], dtype=np.float64) * 1e-6
    pos = _ulog_columns(cd, pos_f)
    vel = _ulog_columns(cd, vel_f) if vel_f else None
    acc = _ulog_columns(cd, acc_f) if acc_f else None
    unset = ~np.isfinite(pos).all(-1)
    if unset.all():
        raise ValueError(
            f"{source}: topic {name!r} (--commanded-topic): the position is NaN (PX4: not set) in all "
            f"{len(tc)} messages: the vehicle was never position-controlled (velocity or acceleration "
            f"setpoints only), so there is no commanded path to label"
        )
    ok = ~unset
    return Stream(
        stream,
        tc[ok],
        ned_to_enu(pos[ok]),
        None if vel is None else ned_to_enu(vel[ok]),
        None if acc is None else ned_to_enu(acc[ok]),
        {
            "topic": name,
            "instance": 0,
            "instances": instances,
            "format": "ulog",
            "fields": list(pos_f) + list(vel_f or ()) + list(acc_f or ()),
            "messages": int(len(tc)),
            "position_not_set_dropped": int(unset.sum()),
        },
    )


def _ulog_actual(ad: dict, name: str, instance: int, instances: list[int], meas_f: tuple, source: str) -> Stream:
    """The actual stream of topic ``name``'s ``instance`` (data ``ad``, position fields
    ``meas_f``) in ENU, the messages with a non-finite or flagged-invalid position dropped."""
    stream = f"topic {name!r} (--actual-topic, instance {instance})"
    _check_order(ad["timestamp"], source, stream, 1e-6)
    ta = np.asarray(ad["timestamp"], dtype=np.float64) * 1e-6
    meas = _ulog_columns(ad, meas_f)
    finite = np.isfinite(meas).all(-1)
    flagged = np.zeros(len(ta), bool)
    for flag in ("xy_valid", "z_valid"):
        if flag in ad:
            flagged |= np.asarray(ad[flag]) == 0
    valid = finite & ~flagged
    return Stream(
        stream,
        ta[valid],
        ned_to_enu(meas[valid]),
        info={
            "topic": name,
            "instance": int(instance),
            "instances": instances,
            "format": "ulog",
            "messages": int(len(ta)),
            "invalid_dropped": int((finite & flagged).sum()),
            "non_finite_dropped": int((~finite).sum()),
        },
    )


def read_ulog(
    path,
    commanded_topic: str | None = None,
    actual_topic: str | None = None,
    instance: int = 0,
    segment: float = 5.0,
) -> dict:
    """A PX4 ULog (module doc) as :func:`merge_streams`' dict plus ``topics`` and ``dropouts``."""
    pyulog = _logs_extra("pyulog")
    source = str(path)
    cmd_name = commanded_topic or ULOG_COMMANDED
    act_name = actual_topic or ULOG_ACTUAL
    ulog = _ulog_parse(pyulog, source, [cmd_name, act_name])
    cut_off = _ulog_check_whole(ulog, source)
    everything = []

    def listing() -> str:  # the whole log is read only for an error line
        if not everything:
            everything.append(_ulog_parse(pyulog, source, None))
        return _ulog_listing(everything[0])

    cd, cmd_instances = _ulog_dataset(ulog, cmd_name, "--commanded-topic", 0, source, listing)
    ad, act_instances = _ulog_dataset(ulog, act_name, "--actual-topic", instance, source, listing)
    pos_f = _ulog_fields(cd, [tuple(f"position[{i}]" for i in range(3)), ("x", "y", "z")])
    if pos_f is None:
        raise ValueError(
            f"{source}: topic {cmd_name!r} (--commanded-topic) has no position fields (position[0..2] of "
            f"trajectory_setpoint, or x, y, z); its fields: {', '.join(sorted(cd))}; topics: {listing()}"
        )
    meas_f = _ulog_fields(ad, [("x", "y", "z")])
    if meas_f is None:
        raise ValueError(
            f"{source}: topic {act_name!r} (--actual-topic) has no fields x, y, z (a vehicle_local_position "
            f"layout); its fields: {', '.join(sorted(ad))}; topics: {listing()}"
        )
    vel_f = _ulog_fields(cd, [tuple(f"velocity[{i}]" for i in range(3)), ("vx", "vy", "vz")])
    acc_f = _ulog_fields(cd, [tuple(f"acceleration[{i}]" for i in range(3))])
    cmd = _ulog_commanded(cd, cmd_name, cmd_instances, (pos_f, vel_f, acc_f), source)
    act = _ulog_actual(ad, act_name, instance, act_instances, meas_f, source)
    out = _finish(cmd, act, source, segment, listing)
    drops = ulog.dropouts
    out["dropouts"] = {"count": len(drops), "total_ms": int(sum(d.duration for d in drops))}
    if cut_off is not None:
        out["cut_off"] = cut_off
    out["frame"] = "PX4 local NED -> ENU: x_enu = y_ned, y_enu = x_ned, z_enu = -z_ned"
    out["time"] = "ULog timestamp [us since boot] / 1e6"
    return out


# ---------------------------------------------------------------------------- ROS bags
def _stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``v (n, 3)`` rotated by unit quaternions ``q (n, 4)`` in ROS order (x, y, z, w); rows with a
    zero quaternion are NaN."""
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = np.where(norm > 1e-9, q / norm, np.nan)
    u, w = q[:, :3], q[:, 3:]
    c = np.cross(u, v)
    return v + 2.0 * w * c + 2.0 * np.cross(u, c)


def _xyz(v) -> tuple[float, float, float]:
    return (float(v.x), float(v.y), float(v.z))


def _extract(msg, msgtype: str, commanded: bool):
    """``(stamp_ns or None, frame_id, pos, vel or NaN, quat, child_frame_id)`` of one message;
    None for a message without a sample (a trajectory with no points)."""
    nan3 = (np.nan,) * 3
    if msgtype == ODOMETRY:
        q = msg.pose.pose.orientation
        return (
            _stamp_ns(msg.header.stamp),
            msg.header.frame_id,
            _xyz(msg.pose.pose.position),
            _xyz(msg.twist.twist.linear) if commanded else nan3,
            (float(q.x), float(q.y), float(q.z), float(q.w)),
            msg.child_frame_id,
            nan3,
        )
    if msgtype == POSE:
        return (_stamp_ns(msg.header.stamp), msg.header.frame_id, _xyz(msg.pose.position), nan3, None, None, nan3)
    if msgtype == POINT:
        return (_stamp_ns(msg.header.stamp), msg.header.frame_id, _xyz(msg.point), nan3, None, None, nan3)
    # MultiDOFJointTrajectory: the first point, the first joint
    if not len(msg.points) or not len(msg.points[0].transforms):
        return None
    p = msg.points[0]
    vel = _xyz(p.velocities[0].linear) if len(p.velocities) else nan3
    acc = _xyz(p.accelerations[0].linear) if len(p.accelerations) else nan3
    stamp = _stamp_ns(msg.header.stamp) + _stamp_ns(p.time_from_start)
    return (stamp, msg.header.frame_id, _xyz(p.transforms[0].translation), vel, None, None, acc)


_STORAGE_SUFFIX = {_SQLITE_MAGIC: ".db3", _MCAP_MAGIC: ".mcap", ROSBAG1_MAGIC: ".bag"}


@contextlib.contextmanager
def _storage_path(p: Path):
    """``p``, or where its suffix does not say what its content is (rosbags picks its reader by
    the suffix: ``.db3``, ``.mcap``, ``.bag``), a symbolic link to it with the right one in a
    temporary folder: the format comes from the content, not the name. A folder without
    ``metadata.yaml`` that holds one storage file (a bag copied without it) is read as that file."""
    if p.is_dir():
        files = sorted(p.glob("*.db3")) + sorted(p.glob("*.mcap"))
        if (p / "metadata.yaml").is_file() or len(files) != 1:
            yield p  # a bag folder (rosbags reads its metadata.yaml; without one, it says so)
            return
        p = files[0]  # a folder holding one storage file and no metadata.yaml: that file
    with open(p, "rb") as fh:
        head = fh.read(16)
    suffix = next((s for magic, s in _STORAGE_SUFFIX.items() if head.startswith(magic)), None)
    if suffix is None or p.suffix == suffix:
        yield p
        return
    import tempfile

    with tempfile.TemporaryDirectory(prefix="risk-mppi-bag-") as d:
        link = Path(d) / ("bag" + suffix)
        link.symlink_to(p.resolve())
        yield link


def read_rosbag(
    path,
    commanded_topic: str | None,
    actual_topic: str | None,
    time: str = "header",
    segment: float = 5.0,
) -> dict:
    """A ROS 2 (or ROS 1) bag (module doc) as :func:`merge_streams`' dict plus ``topics``."""
    _logs_extra("rosbags")
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    source = str(path)
    if time not in TIME_SOURCES:
        raise ValueError(f"--time must be one of {', '.join(TIME_SOURCES)}, got {time!r}")
    keep = contextlib.ExitStack()  # a storage file under a name rosbags reads (_storage_path)
    try:
        bag = keep.enter_context(_storage_path(Path(path)))
        reader = AnyReader([bag], default_typestore=get_typestore(Stores.LATEST))
        reader.open()
    except Exception as e:  # noqa: BLE001 - rosbags raises several kinds on a broken bag
        keep.close()
        raise ValueError(f"{source}: not a readable ROS bag ({type(e).__name__}: {' '.join(str(e).split())})") from None
    try:
        topics = reader.topics
        listing = lambda: (
            ", ".join(f"{n} ({i.msgtype}, {i.msgcount} msgs)" for n, i in sorted(topics.items())) or "none"
        )
        streams = []
        for role, topic, flag, types in (
            ("commanded", commanded_topic, "--commanded-topic", COMMANDED_TYPES),
            ("actual", actual_topic, "--actual-topic", ACTUAL_TYPES),
        ):
            if not topic:
                raise ValueError(f"{source}: {flag} is required for a ROS bag (the {role} topic); topics: {listing()}")
            if topic not in topics:
                raise ValueError(f"{source}: topic {topic!r} ({flag}) is not in the bag; topics: {listing()}")
            msgtype = topics[topic].msgtype
            if msgtype not in types:
                raise ValueError(
                    f"{source}: topic {topic!r} ({flag}) has type {msgtype}; the {role} topic must be "
                    f"{' or '.join(types)}; topics: {listing()}"
                )
            streams.append(_read_topic(reader, topics[topic], topic, flag, msgtype, role == "commanded", time, source))
    finally:
        reader.close()
        keep.close()
    cmd, act = streams
    fc, fa = (s.info.pop("_frame") for s in (cmd, act))
    if fc and fa and fc != fa:
        raise ValueError(
            f"{source}: {cmd.name} is in frame {fc!r}, {act.name} in {fa!r}: both must be given in the same world "
            f"frame (ENU, REP-103)"
        )
    t0 = min(int(s.t.min()) for s in (cmd, act) if len(s.t)) if len(cmd.t) or len(act.t) else 0
    for s in (cmd, act):
        s.t = (s.t - t0) * 1e-9  # [ns] -> [s] after the offset: float64 keeps ns
    out = _finish(cmd, act, source, segment, listing)
    out["t0_ns"] = t0
    out["frame"] = f"ENU as logged (REP-103), frame_id {fc or fa or '(empty)'!r}"
    out["time"] = (
        "header.stamp" if time == "header" else "the bag's receive time"
    ) + " [ns], relative to t0_ns (the first message of the two topics)"
    return out


def _read_topic(reader, info, topic, flag, msgtype, commanded, time, source) -> Stream:
    rows, receive, skipped, total = [], [], 0, 0
    try:
        for conn, t_ns, raw in reader.messages(connections=info.connections):
            total += 1
            row = _extract(reader.deserialize(raw, conn.msgtype), msgtype, commanded)
            if row is None:
                skipped += 1
                continue
            rows.append(row)
            receive.append(int(t_ns))
    except Exception as e:  # noqa: BLE001 - a corrupt message or an undeserializable type
        raise ValueError(f"{source}: topic {topic!r} ({flag}): unreadable message ({type(e).__name__}: {e})") from None
    name = f"topic {topic!r} ({flag}, {msgtype})"
    stamps = np.array([r[0] for r in rows], dtype=np.int64).reshape(-1)
    t_ns = np.array(receive, dtype=np.int64).reshape(-1) if time == "receive" else stamps
    counts = {"messages": total, "empty_messages_skipped": skipped}
    if time == "header" and len(rows) >= 3 and not (np.diff(np.sort(stamps)) > 0).any():
        raise ValueError(
            f"{source}: {name}: every header stamp is {stamps[0]} ns (the publisher leaves it unset); "
            f"use --time receive for the bag's receive time"
        )
    _check_order(t_ns, source, name, 1e-9, " (times from the topic's first message)")  # of those with a sample
    pos = np.array([r[2] for r in rows], dtype=np.float64).reshape(-1, 3)
    vel = np.array([r[3] for r in rows], dtype=np.float64).reshape(-1, 3)
    acc = np.array([r[6] for r in rows], dtype=np.float64).reshape(-1, 3)
    frames = {r[1].lstrip("/") for r in rows}
    frame = frames.pop() if len(frames) == 1 else ""
    s_info = {"topic": topic, "type": msgtype, "format": "rosbag", **counts}
    if msgtype == ODOMETRY and commanded:
        quat = np.array([r[4] for r in rows], dtype=np.float64).reshape(-1, 4)
        body = np.array([bool(r[5].lstrip("/")) and r[5].lstrip("/") != r[1].lstrip("/") for r in rows], dtype=bool)
        vel = np.where(body[:, None], _rotate(quat, vel), vel)
        s_info["twist"] = (
            "twist.linear rotated from child_frame_id into header.frame_id by pose.orientation"
            if body.any()
            else "twist.linear used as is (child_frame_id empty or the header frame)"
        )
    ok = np.isfinite(pos).all(-1)
    s_info["non_finite_dropped"] = int((~ok).sum())
    s_info["_frame"] = frame
    has_vel = commanded and (msgtype in (ODOMETRY, MULTIDOF))
    return Stream(
        name,
        t_ns[ok],  # [ns] until read_rosbag subtracts the common start
        pos[ok],
        vel[ok] if has_vel else None,
        acc[ok] if msgtype == MULTIDOF else None,
        s_info,
    )


# ---------------------------------------------------------------------------- entry point
def load_flight(
    path,
    format: str | None = None,
    commanded_topic: str | None = None,
    actual_topic: str | None = None,
    time: str = "header",
    instance: int = 0,
    segment: float = 5.0,
) -> dict:
    """Read a ULog or ROS bag (module doc): ``{"format", "t", "cmd_pos", "cmd_vel", "cmd_acc",
    "measured_pos", "meta"}`` with ``t (n,)`` [s] on one clock and ``(n, 3)`` ENU arrays; ``meta``
    the format-specific metadata. ``segment`` [s]: a topic spanning less is too short. ``format``
    None: :func:`detect_format`. A CSV is read by :func:`train.logs.read_csv`, not here."""
    from torch_mppi import validate

    fmt = detect_format(path) if format is None else format
    if fmt not in FORMATS[1:]:
        raise ValueError(f"--format must be one of {', '.join(FORMATS)} here, got {fmt!r}")
    if commanded_topic is not None and commanded_topic == actual_topic:
        raise ValueError(
            f"--commanded-topic and --actual-topic are both {commanded_topic!r}: the commanded and the flown "
            "path must come from different topics (every label would be 0)"
        )
    if fmt == "ulog":
        if time != "header":
            raise ValueError("--time applies to ROS bags; a ULog's clock is its timestamp field")
        instance = validate.integer(instance, "--instance", min=0)
        out = read_ulog(path, commanded_topic, actual_topic, instance=instance, segment=segment)
    else:
        if instance:
            raise ValueError("--instance applies to ULog topics; a ROS bag names its topics")
        try:
            found = detect_format(path) if format is not None else fmt
        except ValueError:  # not recognisable by its content: the bag reader names what is wrong
            found = None
        if found in ("rosbag1", "rosbag2") and found != fmt:
            raise ValueError(f"{path}: --format {fmt}, but by its content this is a {found} bag; --format {found}")
        out = read_rosbag(path, commanded_topic, actual_topic, time=time, segment=segment)
    meta = {k: out.pop(k) for k in list(out) if k not in ("t", "cmd_pos", "cmd_vel", "cmd_acc", "measured_pos")}
    return {"format": fmt, **out, "meta": meta}


def file_sha256(path) -> str:
    """SHA-256 of a file, or of a folder's files (their relative names and bytes, sorted)."""
    p = Path(path)
    h = hashlib.sha256()
    files = sorted(x for x in p.rglob("*") if x.is_file()) if p.is_dir() else [p]
    for f in files:
        if p.is_dir():
            h.update(str(f.relative_to(p)).encode() + b"\x00")
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()
