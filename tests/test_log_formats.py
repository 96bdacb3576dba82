"""train/log_formats.py: PX4 ULog and ROS 2 bags into ``risk-mppi import-log``.

Every log here is written by the test: ULog files byte by byte from the published format
(https://docs.px4.io/main/en/dev_log/ulog_file_format.html: header, flag bits 'B', format 'F',
info 'I', add-logged 'A', data 'D', dropout 'O'), ROS 2 bags with rosbags' own writer in both
storage formats (sqlite3, MCAP). Each carries flights flown in the simulator, and the imported
labels are checked against the simulator's own for the same flights (as tests/test_logs.py
does for a CSV, to 2e-6 m).
"""

import json
import struct

import numpy as np
import pytest
import torch

from torch_mppi.trajectory import evaluate
from train import log_formats, logs

pytest.importorskip("pyulog")  # the `logs` extra (the test command installs it)
pytest.importorskip("rosbags")

B = 6  # flights
GAP = 1.0  # [s] between flights in a log: a gap, so each flight is one piece
T0_US = 12_345_678  # [us] the first sample's timestamp (since boot) in a ULog
T0_NS = 1_734_000_000_123_456_789  # [ns] the first header stamp in a bag (a wall-clock time)


# ---------------------------------------------------------------------------- the flights
@pytest.fixture(scope="module")
def flights():
    """The collector's own 50 Hz flights and labels for B trajectories, and the commanded
    splines evaluated (float64) at 100 Hz on the same clock."""
    from train.collect import simulate_batch
    from train.sampling import T

    col = simulate_batch(3, 0, B)
    assert not col["diverged"].any()
    t100 = np.arange(2 * (len(col["t"]) - 1) + 1) * 0.01
    p, v, a, _ = (x.numpy() for x in evaluate(torch.from_numpy(col["coefficients"]), T, torch.from_numpy(t100), 3))
    _, _, a50, _ = (
        x.numpy() for x in evaluate(torch.from_numpy(col["coefficients"]), T, torch.from_numpy(col["t"]), 3)
    )
    assert np.abs(p[:, ::2] - col["commanded_pos"]).max() < 1e-5  # the same flights
    return {"col": col, "acc50": a50, "t100": t100, "pos100": p, "vel100": v, "acc100": a}


def check_labels(path, col, flights=range(B), atol=2e-6):
    """The dataset at ``path`` has one segment per flight in ``flights``, labelled as the
    simulator labelled them; returns the dataset."""
    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    sel = list(flights)
    assert len(data["d_window_directed"]) == len(sel), data["t_start"]
    np.testing.assert_allclose(data["d_window_directed"], col["d_window_directed"][sel], rtol=0, atol=atol)
    np.testing.assert_allclose(data["d_hausdorff"], col["d_hausdorff"][sel], rtol=0, atol=atol)
    assert np.ptp(col["d_window_directed"][sel]) > 1e-3  # the labels differ: the match is not trivial
    return data


# ---------------------------------------------------------------------------- ULog, from the spec
_CODES = {"uint64_t": "Q", "uint32_t": "I", "int32_t": "i", "uint16_t": "H", "uint8_t": "B", "float": "f", "bool": "?"}


def _msg(kind: str, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), ord(kind)) + payload


class ULogWriter:
    """A ULog file (format version 1) built from the published message layouts."""

    def __init__(self, start_us: int):
        self.buf = bytearray(b"ULog\x01\x12\x35" + b"\x01" + struct.pack("<Q", start_us))
        # 'B' flag bits, right after the header: compat[8], incompat[8], appended_offsets[3]
        self.buf += _msg("B", bytes(8) + bytes(8) + struct.pack("<3Q", 0, 0, 0))
        self.layouts, self.ids = {}, {}

    def info(self, key: str, value: str):
        v = value.encode()
        k = f"char[{len(v)}] {key}".encode()
        self.buf += _msg("I", struct.pack("<B", len(k)) + k + v)

    def format(self, name: str, fields: list[tuple[str, str]]):
        """'F': ``name:type field;...``; fields ``(type, name)``, arrays as ``float[3]``."""
        text = name + ":" + "".join(f"{t} {f};" for t, f in fields)
        self.buf += _msg("F", text.encode())
        if fields[-1][1].startswith("_padding"):  # the spec: a trailing padding field is not logged
            fields = fields[:-1]
        code = "<"
        for t, _ in fields:
            base, _, n = t.partition("[")
            code += (n.rstrip("]") if n else "") + _CODES[base]
        self.layouts[name] = code

    def subscribe(self, name: str, multi_id: int = 0) -> int:
        """'A': subscribe ``name`` (instance ``multi_id``); returns its msg_id."""
        msg_id = len(self.ids)
        self.ids[msg_id] = name
        self.buf += _msg("A", struct.pack("<BH", multi_id, msg_id) + name.encode())
        return msg_id

    def data(self, msg_id: int, values):
        self.buf += _msg("D", struct.pack("<H", msg_id) + struct.pack(self.layouts[self.ids[msg_id]], *values))

    def dropout(self, ms: int):
        self.buf += _msg("O", struct.pack("<H", ms))

    def write(self, path):
        path.write_bytes(bytes(self.buf))
        return path


TRAJECTORY_SETPOINT = [  # PX4 v1.14 msg/TrajectorySetpoint.msg
    ("uint64_t", "timestamp"),
    ("float[3]", "position"),
    ("float[3]", "velocity"),
    ("float[3]", "acceleration"),
    ("float[3]", "jerk"),
    ("float", "yaw"),
    ("float", "yawspeed"),
]
VEHICLE_LOCAL_POSITION = [  # the leading fields of msg/VehicleLocalPosition.msg, with a padding field
    ("uint64_t", "timestamp"),
    ("uint64_t", "timestamp_sample"),
    ("bool", "xy_valid"),
    ("bool", "z_valid"),
    ("uint8_t[2]", "_padding0"),
    ("float", "x"),
    ("float", "y"),
    ("float", "z"),
    ("float", "vx"),
    ("float", "vy"),
    ("float", "vz"),
]


def enu_to_ned(a):
    a = np.asarray(a, dtype=np.float64)
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], -1)


def write_ulog(
    path,
    flights,
    drop_both=None,
    drop_cmd=None,
    second_instance=0.5,
    unset_before=25,
    invalid=None,
    only=range(B),
    nan_acc=(),
    invalid_all=False,
):
    """The flights as a PX4 ULog at 50 Hz, one flight every 5 s + GAP, in NED, in the order of
    ``only`` (``[0, 2, 1]``: the clock steps back in file order). ``invalid_all``: every actual
    sample flagged invalid (xy_valid false).

    ``drop_both = (flight, first, n)``: n messages of both topics lost, with a dropout record;
    ``drop_cmd``: of the setpoint only. ``second_instance``: a vehicle_local_position instance 1
    offset by this many metres north. ``unset_before``: setpoints with a NaN position (PX4: not
    set) logged before the first flight. ``invalid = (flight, k)``: an actual sample flagged
    invalid (xy_valid false). ``nan_acc``: flights whose setpoints leave the acceleration NaN
    (not set)."""
    col, acc = flights["col"], flights["acc50"]
    w = ULogWriter(T0_US - 10_000_000)
    w.info("sys_name", "PX4")
    w.info("ver_hw", "SITL")
    w.format("trajectory_setpoint", TRAJECTORY_SETPOINT)
    w.format("vehicle_local_position", VEHICLE_LOCAL_POSITION)
    w.format("vehicle_status", [("uint64_t", "timestamp"), ("uint8_t", "nav_state"), ("uint8_t[7]", "_padding0")])
    sp = w.subscribe("trajectory_setpoint")
    lp = w.subscribe("vehicle_local_position", 0)
    lp1 = w.subscribe("vehicle_local_position", 1) if second_instance is not None else None
    st = w.subscribe("vehicle_status")
    n = len(col["t"])
    period_us = 20_000
    nan3 = [float("nan")] * 3
    for k in range(unset_before):  # before the flight: velocity control, no position setpoint
        ts = T0_US - (unset_before - k) * period_us
        w.data(sp, [ts, *nan3, 0.0, 0.0, 0.0, *nan3, *nan3, 0.0, 0.0])
    for b in only:
        pos, vel, a = (enu_to_ned(x[b]) for x in (col["commanded_pos"], col["commanded_vel"], acc))
        if b in nan_acc:
            a = np.full_like(a, np.nan)
        meas = enu_to_ned(col["flown_pos"][b])
        start = T0_US + b * int(round((5.0 + GAP) * 1e6))
        for k in range(n):
            ts = start + k * period_us
            lost_both = drop_both is not None and drop_both[0] == b and drop_both[1] <= k < drop_both[1] + drop_both[2]
            lost_cmd = drop_cmd is not None and drop_cmd[0] == b and drop_cmd[1] <= k < drop_cmd[1] + drop_cmd[2]
            if lost_both:
                if k == drop_both[1]:
                    w.dropout(int(round(drop_both[2] * period_us / 1000)))
                continue
            if not lost_cmd:
                w.data(sp, [ts, *pos[k], *vel[k], *a[k], 0.0, 0.0, 0.0, 0.0, 0.0])
            valid = not (invalid_all or (invalid is not None and invalid == (b, k)))
            w.data(lp, [ts, ts - 3000, valid, True, 0, 0, *meas[k], 0.0, 0.0, 0.0])
            if lp1 is not None:
                w.data(lp1, [ts, ts - 3000, True, True, 0, 0, *(meas[k] + [second_instance, 0, 0]), 0.0, 0.0, 0.0])
            if k % 25 == 0:
                w.data(st, [ts, 14])
    return w.write(path)


def test_ulog_imports_the_simulators_labels_in_enu(flights, tmp_path):
    col = flights["col"]
    ulg = write_ulog(tmp_path / "px4 flight.ulg", flights, nan_acc=(1,))
    out = logs.import_log(ulg, tmp_path / "ulog.npz")
    data = check_labels(out, col)
    # a NaN acceleration (not set) is the derivative of the commanded velocity (50 Hz, float32)
    np.testing.assert_allclose(data["commanded_acc"][0], flights["acc50"][0, ::5], atol=1e-5)
    err = np.abs(data["commanded_acc"][1] - flights["acc50"][1, ::5]).max()
    assert 0 < err < 5e-3 and np.abs(flights["acc50"][1]).max() > 1.0, err  # measured 7.4e-4 m/s^2
    # features back in ENU: the commanded position at the segment's grid (0.1 s = every 5th sample)
    np.testing.assert_allclose(data["commanded_pos"], col["commanded_pos"][:, ::5], atol=1e-6)
    np.testing.assert_allclose(data["commanded_vel"], col["commanded_vel"][:, ::5], atol=1e-6)
    np.testing.assert_allclose(data["flown_pos"], col["flown_pos"][:, ::5], atol=1e-6)
    assert np.ptp(col["commanded_pos"][..., 2]) > 0.1  # z moves: a sign error would show
    meta = json.loads(str(data["metadata"]))
    assert meta["format"] == "ulog" and meta["vehicle"] == "px4_flight"
    assert meta["topics"]["commanded"]["position_not_set_dropped"] == 25
    assert meta["topics"]["commanded"]["acceleration_differentiated"] == 251
    assert meta["topics"]["actual"]["instances"] == [0, 1] and meta["dropouts"]["count"] == 0
    assert meta["n_pieces"] == B and abs(meta["rate_hz"] - 50.0) < 1e-6
    assert "x_enu = y_ned" in meta["frame"]
    # the second instance (0.5 m north of the first) is read when asked for
    out1 = logs.import_log(ulg, tmp_path / "ulog1.npz", instance=1)
    with np.load(out1) as z:
        assert np.all(z["d_window_directed"] > col["d_window_directed"] + 0.3)
        np.testing.assert_allclose(z["flown_pos"][..., 1] - data["flown_pos"][..., 1], 0.5, atol=1e-5)  # north = y


def test_ulog_dropped_messages_split_segments(flights, tmp_path):
    """Lost messages (both topics, with the logger's dropout record; or the setpoint only; or an
    invalid estimate) leave steps > 2 periods that cut the flight into pieces shorter than a
    segment: those flights give no segment, the others keep their labels."""
    col = flights["col"]
    ulg = write_ulog(tmp_path / "drops.ulg", flights, drop_both=(1, 100, 10), drop_cmd=(3, 120, 3))
    out = logs.import_log(ulg, tmp_path / "drops.npz")
    data = check_labels(out, col, flights=[0, 2, 4, 5])
    meta = json.loads(str(data["metadata"]))
    assert meta["dropouts"] == {"count": 1, "total_ms": 200}
    assert meta["n_pieces"] == B + 2
    assert data["group"].tolist() == [0, 3, 6, 7]  # pieces: flight 0 | 1, 1 | 2 | 3, 3 | 4 | 5
    # one dropped sample (a 40 ms step = 2 periods) is not a gap: the flight stays one piece
    ulg = write_ulog(tmp_path / "one.ulg", flights, invalid=(2, 100), second_instance=None, only=[2])
    with np.load(logs.import_log(ulg, tmp_path / "one.npz")) as z:
        meta = json.loads(str(z["metadata"]))
        assert meta["n_pieces"] == 1 and z["d_window_directed"].shape == (1,)
        assert abs(z["d_window_directed"][0] - col["d_window_directed"][2]) < 2e-3  # one sample fewer
    assert meta["topics"]["actual"]["invalid_dropped"] == 1


def test_ulog_errors_name_the_topic_and_list_the_others(flights, tmp_path):
    ulg = write_ulog(tmp_path / "f.ulg", flights, only=[0, 1])
    cases = [
        (
            dict(commanded_topic="vehicle_attitude_setpoint"),
            r"topic 'vehicle_attitude_setpoint' \(--commanded-topic\) is not in the log",
        ),
        (dict(actual_topic="vehicle_status"), r"topic 'vehicle_status' \(--actual-topic\) has no fields x, y, z"),
        (
            dict(commanded_topic="vehicle_status"),
            r"topic 'vehicle_status' \(--commanded-topic\) has no position fields",
        ),
        (dict(instance=3), r"topic 'vehicle_local_position' \(--actual-topic\) has no instance 3 \(instances: 0, 1"),
        (dict(segment=20.0), r"topic 'trajectory_setpoint' \(--commanded-topic\): too short: .* a segment needs 20 s"),
    ]
    for kw, pattern in cases:
        with pytest.raises(ValueError, match=pattern) as e:
            logs.import_log(ulg, tmp_path / "bad.npz", **kw)
        line = str(e.value)
        assert "\n" not in line and str(ulg) in line
        if "instance" not in kw:
            assert (
                "topics: trajectory_setpoint (instance 0: " in line and "vehicle_status (instance 0: 22 msgs)" in line
            )
    assert not (tmp_path / "bad.npz").exists()
    with pytest.raises(ValueError, match=r"--time applies to ROS bags"):
        logs.import_log(ulg, tmp_path / "bad.npz", time="receive")
    broken = tmp_path / "broken.ulg"
    broken.write_bytes(ulg.read_bytes()[:16] + b"\xff" * 7)
    with pytest.raises(ValueError, match=r"broken.ulg: not a readable ULog file \("):
        logs.import_log(broken, tmp_path / "bad.npz")
    # a log that ends in the middle of a message (power lost) is read up to it, and says so
    cut = tmp_path / "cut.ulg"
    size = len(ulg.read_bytes())
    cut.write_bytes(ulg.read_bytes()[:-7])
    with np.load(logs.import_log(cut, tmp_path / "cut.npz")) as z:
        assert z["d_window_directed"].shape == (2,)
        meta = json.loads(str(z["metadata"]))
    assert meta["cut_off"]["file_bytes"] == size - 7 and meta["cut_off"]["at_byte"] < size - 7, meta["cut_off"]
    assert "cut off mid-message" in meta["cut_off"]["note"]
    whole = tmp_path / "whole.ulg"  # the advice works: the whole messages alone are a whole file
    whole.write_bytes(ulg.read_bytes()[: meta["cut_off"]["at_byte"]])
    with np.load(logs.import_log(whole, tmp_path / "whole.npz")) as z:
        assert "cut_off" not in json.loads(str(z["metadata"]))
    with np.load(logs.import_log(ulg, tmp_path / "full.npz")) as z:
        assert "cut_off" not in json.loads(str(z["metadata"]))


# ---------------------------------------------------------------------------- ROS 2 bags, rosbags' writer
ODOM, POSE, POINT = log_formats.ODOMETRY, log_formats.POSE, log_formats.POINT
MULTIDOF = log_formats.MULTIDOF


def _yaw_quat(yaw):
    return np.array([0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])  # ROS order x, y, z, w


def write_bag(
    path,
    flights,
    storage="sqlite3",
    cmd_type=MULTIDOF,
    act_type=POSE,
    body_twist=False,
    zero_stamps=False,
    act_frame="map",
    only=range(B),
    act_pos=None,
    act_stamp=None,
    empty_topic=False,
):
    """The flights as a ROS 2 bag (rosbags.rosbag2.Writer; ``storage="ros1"``: a ROS 1 bag,
    rosbags.rosbag1.Writer): commanded ``/cmd`` at 100 Hz (the
    splines), actual ``/state`` at 50 Hz (the flown positions), a ``/rosout`` string topic, one
    flight every 5 s + GAP. Receive times lag the header stamps by 2 ms (commanded) and 5 ms
    (actual). ``body_twist``: the commanded Odometry's twist in its child (body) frame, yawed.
    ``zero_stamps``: every header stamp 0 (a publisher that never sets it) and the receive times
    exact instead. ``act_pos(p)``, ``act_stamp(ns)``: the actual position / header stamp written for
    the flown one (receive times unchanged). ``empty_topic``: a ``/empty`` Odometry topic with no message."""
    from rosbags import rosbag1
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ros1 = storage == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.LATEST)
    M = ts.types
    col = flights["col"]
    Time, Duration = M["builtin_interfaces/msg/Time"], M["builtin_interfaces/msg/Duration"]
    Vec, Pt, Quat = M["geometry_msgs/msg/Vector3"], M["geometry_msgs/msg/Point"], M["geometry_msgs/msg/Quaternion"]
    Pose, Twist = M["geometry_msgs/msg/Pose"], M["geometry_msgs/msg/Twist"]
    cov = np.zeros(36)

    def header(ns, frame):
        ns = 0 if zero_stamps else ns
        stamp = Time(sec=ns // 10**9, nanosec=ns % 10**9)
        return M["std_msgs/msg/Header"](stamp=stamp, frame_id=frame, **({"seq": 0} if ros1 else {}))

    def pose(p, q=(0.0, 0.0, 0.0, 1.0)):
        return Pose(position=Pt(x=p[0], y=p[1], z=p[2]), orientation=Quat(x=q[0], y=q[1], z=q[2], w=q[3]))

    def twist(v):
        return Twist(linear=Vec(x=v[0], y=v[1], z=v[2]), angular=Vec(x=0.0, y=0.0, z=0.0))

    def message(kind, ns, frame, p, v=None, a=None, yaw=0.0):
        if kind == POSE:
            return M[POSE](header=header(ns, frame), pose=pose(p))
        if kind == POINT:
            return M[POINT](header=header(ns, frame), point=Pt(x=p[0], y=p[1], z=p[2]))
        if kind == ODOM:
            q, child, tw = (0.0, 0.0, 0.0, 1.0), "", np.zeros(3) if v is None else v
            if body_twist and v is not None:  # REP-105: twist in the child frame; world = R(yaw) body
                q, child = _yaw_quat(yaw), "base_link"
                c, s = np.cos(yaw), np.sin(yaw)
                tw = np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]])
            return M[ODOM](
                header=header(ns, frame),
                child_frame_id=child,
                pose=M["geometry_msgs/msg/PoseWithCovariance"](pose=pose(p, q), covariance=cov),
                twist=M["geometry_msgs/msg/TwistWithCovariance"](twist=twist(tw), covariance=cov),
            )
        lead = 50_000_000  # a trajectory stamped 50 ms before its first point is due
        point = M["trajectory_msgs/msg/MultiDOFJointTrajectoryPoint"](
            transforms=[
                M["geometry_msgs/msg/Transform"](
                    translation=Vec(x=p[0], y=p[1], z=p[2]), rotation=Quat(x=0.0, y=0.0, z=0.0, w=1.0)
                )
            ],
            velocities=[twist(v)],
            accelerations=[twist(a)],
            time_from_start=Duration(sec=0, nanosec=0 if zero_stamps else lead),
        )
        return M[MULTIDOF](header=header(ns - lead, frame), joint_names=["base_link"], points=[point])

    plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}.get(storage)
    queue = []  # (receive ns, connection, message, type)
    serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    with rosbag1.Writer(path) if ros1 else Writer(path, version=9, storage_plugin=plugin) as w:
        cmd = w.add_connection("/cmd", cmd_type, typestore=ts)
        act = w.add_connection("/state", act_type, typestore=ts)
        log = w.add_connection("/rosout", "std_msgs/msg/String", typestore=ts)
        if empty_topic:
            w.add_connection("/empty", ODOM, typestore=ts)
        for b in only:
            start = T0_NS + b * int(round((5.0 + GAP) * 1e9))
            for k in range(len(flights["t100"])):
                ns = start + k * 10_000_000
                p, v, a = (flights[x][b, k] for x in ("pos100", "vel100", "acc100"))
                queue.append((ns, cmd, message(cmd_type, ns, "map", p, v, a, yaw=0.3 + 0.2 * k / 100), cmd_type))
            for k in range(len(col["t"])):
                ns = start + k * 20_000_000
                p = col["flown_pos"][b, k].astype(np.float64)
                p = p if act_pos is None else act_pos(p)
                stamp = ns if act_stamp is None else act_stamp(ns)
                queue.append((ns, act, message(act_type, stamp, act_frame, p), act_type))
            queue.append((start, log, M["std_msgs/msg/String"](data=f"flight {b}"), "std_msgs/msg/String"))
        for ns, conn, msg, kind in sorted(queue, key=lambda q: q[0]):
            lag = 0 if zero_stamps else (2_000_000 if conn is cmd else 5_000_000)
            w.write(conn, ns + lag, serialize(msg, kind))
    return path


@pytest.mark.parametrize(
    "storage, cmd_type, act_type, body_twist",
    [
        ("sqlite3", MULTIDOF, POSE, False),
        ("mcap", MULTIDOF, POINT, False),
        ("sqlite3", ODOM, ODOM, True),
        ("mcap", POSE, POINT, False),
        ("ros1", ODOM, POINT, True),  # a ROS 1 bag: rosbags reads it too
    ],
)
def test_rosbag2_imports_the_simulators_labels(flights, tmp_path, storage, cmd_type, act_type, body_twist):
    """Commanded at 100 Hz, actual at 50 Hz: resampled onto the actual clock (module doc), the
    commanded samples at the actual times are the 50 Hz ones the simulator labelled."""
    import risk_mppi_cli

    col = flights["col"]
    bag = write_bag(
        tmp_path / ("flight.bag" if storage == "ros1" else "bag"), flights, storage, cmd_type, act_type, body_twist
    )
    out = tmp_path / "bag.npz"
    argv = ["import-log", "--in", str(bag), "--out", str(out), "--commanded-topic", "/cmd", "--actual-topic", "/state"]
    assert risk_mppi_cli.main(argv) == 0
    data = check_labels(out, col)
    np.testing.assert_allclose(data["commanded_pos"], col["commanded_pos"][:, ::5], atol=2e-6)
    if cmd_type == POSE:  # no velocity in the message: differentiated (second order, 100 Hz)
        np.testing.assert_allclose(data["commanded_vel"], col["commanded_vel"][:, ::5], atol=2e-3)
    else:  # logged, and an Odometry's body-frame twist rotated into the world frame
        np.testing.assert_allclose(data["commanded_vel"], col["commanded_vel"][:, ::5], atol=2e-6)
    if cmd_type == MULTIDOF:
        np.testing.assert_allclose(data["commanded_acc"], flights["acc50"][:, ::5], atol=1e-5)
    meta = json.loads(str(data["metadata"]))
    assert (
        meta["format"] == ("rosbag1" if storage == "ros1" else "rosbag2")
        and meta["t0_ns"] == T0_NS
        and meta["n_pieces"] == B
    )
    assert meta["topics"]["commanded"]["type"] == cmd_type and meta["topics"]["actual"]["type"] == act_type
    assert abs(meta["topics"]["commanded"]["rate_hz"] - 100) < 1e-6 and abs(meta["rate_hz"] - 50) < 1e-6
    # `risk-mppi train --data` reads it as it reads a CSV import: the window label, no splines
    import train.risk as tr

    loaded = tr.load_dataset(out, min_trajectories=B)
    assert "coefficients" not in loaded
    np.testing.assert_array_equal(tr.label_column(loaded, out, "window_directed"), data["d_window_directed"])
    if storage == "ros1":
        return
    # the storage file alone, and under a name that does not say what it is
    (db,) = bag.glob("*.mcap" if storage == "mcap" else "*.db3")
    check_labels(logs.import_log(db, tmp_path / "file.npz", commanded_topic="/cmd", actual_topic="/state"), col)
    renamed = tmp_path / "flight.bin"
    renamed.write_bytes(db.read_bytes())
    assert log_formats.detect_format(renamed) == "rosbag2"
    check_labels(logs.import_log(renamed, tmp_path / "bin.npz", commanded_topic="/cmd", actual_topic="/state"), col)
    (bag / "metadata.yaml").unlink()  # a bag folder copied without its metadata: its one storage file
    check_labels(logs.import_log(bag, tmp_path / "nometa.npz", commanded_topic="/cmd", actual_topic="/state"), col)


def test_rosbag2_time_header_or_receive(flights, tmp_path):
    col = flights["col"]
    bag = write_bag(tmp_path / "zero", flights, "mcap", ODOM, POSE, zero_stamps=True, only=[0, 1, 2])
    kw = dict(commanded_topic="/cmd", actual_topic="/state")
    with pytest.raises(ValueError, match=r"every header stamp is 0 ns .* use --time receive") as e:
        logs.import_log(bag, tmp_path / "x.npz", **kw)
    assert "\n" not in str(e.value)
    check_labels(logs.import_log(bag, tmp_path / "rx.npz", time="receive", **kw), col, flights=[0, 1, 2])
    # stamped, received 2 ms (commanded) and 5 ms (actual) late: header time gives the
    # simulator's labels; receive time shifts the commanded path 3 ms against the actual one (and
    # the streams overlap 3 ms less than 5 s: 4.9 s segments), so the labels move a little
    bag = write_bag(tmp_path / "late", flights, "sqlite3", MULTIDOF, POINT, only=[0, 1, 2])
    check_labels(logs.import_log(bag, tmp_path / "hdr.npz", **kw), col, flights=[0, 1, 2])
    seg = dict(segment=4.9, **kw)
    with (
        np.load(logs.import_log(bag, tmp_path / "h49.npz", **seg)) as h,
        np.load(logs.import_log(bag, tmp_path / "r49.npz", time="receive", **seg)) as r,
    ):
        diff = np.abs(h["d_window_directed"] - r["d_window_directed"])
        assert h["d_window_directed"].shape == (3,) and 1e-5 < diff.max() < 5e-3, diff
        mh, mr = (json.loads(str(z["metadata"])) for z in (h, r))
        assert mr["time"].startswith("the bag's receive time") and mh["time"].startswith("header.stamp")
        assert mh["t0_ns"] == T0_NS and mr["t0_ns"] == T0_NS + 2_000_000


def test_rosbag2_errors_name_the_topic_and_list_the_others(flights, tmp_path):
    bag = write_bag(tmp_path / "bag", flights, "sqlite3", MULTIDOF, POSE, only=[0, 1])
    listing = (
        "topics: /cmd (trajectory_msgs/msg/MultiDOFJointTrajectory, 1002 msgs), /rosout (std_msgs/msg/String, "
        "2 msgs), /state (geometry_msgs/msg/PoseStamped, 502 msgs)"
    )
    cases = [
        (dict(actual_topic="/state"), r"--commanded-topic is required for a ROS bag \(the commanded topic\)"),
        (dict(commanded_topic="/cmd", actual_topic="/odom"), r"topic '/odom' \(--actual-topic\) is not in the bag"),
        (
            dict(commanded_topic="/cmd", actual_topic="/rosout"),
            r"topic '/rosout' \(--actual-topic\) has type std_msgs/msg/String; the actual topic must be "
            r"nav_msgs/msg/Odometry or",
        ),
        (
            dict(commanded_topic="/state", actual_topic="/cmd"),
            r"topic '/cmd' \(--actual-topic\) has type trajectory_msgs/msg/MultiDOFJointTrajectory",
        ),
        (
            dict(commanded_topic="/cmd", actual_topic="/state", segment=20.0),
            r"topic '/cmd' \(--commanded-topic, .*\): too short",
        ),
    ]
    for kw, pattern in cases:
        with pytest.raises(ValueError, match=pattern) as e:
            logs.import_log(bag, tmp_path / "bad.npz", **kw)
        assert "\n" not in str(e.value) and str(e.value).endswith(listing), str(e.value)
    assert not (tmp_path / "bad.npz").exists()
    other = write_bag(tmp_path / "frames", flights, "mcap", POSE, POSE, act_frame="odom", only=[0])
    with pytest.raises(ValueError, match=r"in frame 'map', .* in 'odom': both must be given in the same world frame"):
        logs.import_log(other, tmp_path / "bad.npz", commanded_topic="/cmd", actual_topic="/state")
    with pytest.raises(ValueError, match=r"--instance applies to ULog topics"):
        logs.import_log(bag, tmp_path / "bad.npz", commanded_topic="/cmd", actual_topic="/state", instance=1)
    with pytest.raises(ValueError, match=r"--commanded-topic and --actual-topic are both '/state': .* different"):
        logs.import_log(bag, tmp_path / "bad.npz", commanded_topic="/state", actual_topic="/state")


# ---------------------------------------------------------------------------- format detection
def test_format_from_the_content(flights, tmp_path):
    ulg = write_ulog(tmp_path / "f.ulg", flights, only=[0], second_instance=None)
    disguised = tmp_path / "flight.csv"  # a ULog under a CSV's name: read as a ULog
    disguised.write_bytes(ulg.read_bytes())
    bag = write_bag(tmp_path / "bag", flights, "mcap", POSE, POSE, only=[0])
    csv = tmp_path / "f.csv"
    csv.write_text("t,cmd_x\n0,1\n")
    junk = tmp_path / "f.dat"
    junk.write_bytes(b"\x00\x01binary")
    (tmp_path / "empty").mkdir()
    assert log_formats.detect_format(ulg) == "ulog" and log_formats.detect_format(disguised) == "ulog"
    assert (
        log_formats.detect_format(bag) == "rosbag2" and log_formats.detect_format(next(bag.glob("*.mcap"))) == "rosbag2"
    )
    assert log_formats.detect_format(csv) == "csv"
    with pytest.raises(ValueError, match=r"f.dat: unknown log format \(binary, .*\); pass --format csv\|ulog\|rosbag2"):
        log_formats.detect_format(junk)
    with pytest.raises(ValueError, match=r"empty: a folder without a ROS 2 bag"):
        log_formats.detect_format(tmp_path / "empty")
    with np.load(logs.import_log(disguised, tmp_path / "d.npz")) as z:
        assert json.loads(str(z["metadata"]))["format"] == "ulog"
    with pytest.raises(ValueError, match=r"--commanded-topic applies to ULog and ROS bags, not to a CSV log"):
        logs.import_log(csv, tmp_path / "c.npz", commanded_topic="/cmd")
    with pytest.raises(ValueError, match=r"f.ulg: not a readable ROS bag"):
        logs.import_log(ulg, tmp_path / "u.npz", format="rosbag2", commanded_topic="/cmd", actual_topic="/state")
    with pytest.raises(ValueError, match=r"--format must be one of csv, ulog, rosbag2, rosbag1, got 'px4'"):
        logs.import_log(ulg, tmp_path / "u.npz", format="px4")


def test_without_the_logs_extra_the_error_says_how_to_install_it(flights, tmp_path, monkeypatch):
    import sys

    ulg = write_ulog(tmp_path / "f.ulg", flights, only=[0], second_instance=None)
    monkeypatch.setitem(sys.modules, "pyulog", None)  # import pyulog -> ImportError
    with pytest.raises(ValueError, match=r"reading this log format needs pyulog: pip install 'risk-mppi\[logs\]'"):
        logs.import_log(ulg, tmp_path / "x.npz")
    monkeypatch.setitem(sys.modules, "rosbags", None)
    with pytest.raises(ValueError, match=r"needs rosbags: pip install 'risk-mppi\[logs\]'"):
        logs.import_log(
            tmp_path / "f.ulg", tmp_path / "x.npz", format="rosbag2", commanded_topic="/a", actual_topic="/b"
        )


# ---------------------------------------------------------------------------- issue 30: bad logs, named
def _cli(argv, capsys):
    """``risk-mppi import-log ARGV``: (exit code, stderr's last line)."""
    import risk_mppi_cli

    rc = risk_mppi_cli.main(["import-log", *map(str, argv)])
    err = capsys.readouterr().err.strip().splitlines()
    return rc, err[-1] if err else ""


@pytest.mark.slow
def test_a_topic_with_no_valid_samples_is_one_line_naming_it(flights, tmp_path, capsys):
    """Issue 30: a topic left with no usable sample was an IndexError (exit 1); now exit 2 and
    one line naming the topic and why."""
    bagkw = ["--commanded-topic", "/cmd", "--actual-topic"]
    ulg = write_ulog(tmp_path / "invalid.ulg", flights, only=[0, 1], second_instance=None, invalid_all=True)
    rc, line = _cli(["--in", ulg, "--out", tmp_path / "a.npz"], capsys)
    assert rc == 2 and "topic 'vehicle_local_position' (--actual-topic, instance 0): no valid samples (all" in line
    assert "flagged invalid (xy_valid or z_valid false)" in line and "internal error" not in line, line
    nan = write_bag(tmp_path / "nan", flights, "mcap", POSE, ODOM, only=[0, 1], act_pos=lambda p: p * np.nan)
    rc, line = _cli(["--in", nan, "--out", tmp_path / "b.npz", *bagkw, "/state"], capsys)
    assert rc == 2 and "topic '/state' (--actual-topic, nav_msgs/msg/Odometry): no valid samples" in line, line
    assert "all 502 message(s) were dropped: 502 with a NaN or infinite position" in line
    empty = write_bag(tmp_path / "empty", flights, "sqlite3", POSE, POSE, only=[0], empty_topic=True)
    rc, line = _cli(["--in", empty, "--out", tmp_path / "c.npz", *bagkw, "/empty"], capsys)
    assert rc == 2 and "topic '/empty' (--actual-topic, nav_msgs/msg/Odometry): no valid samples (the topic " in line
    assert "holds 0 messages); topics: /cmd" in line, line
    # of my own: an infinite position, and a topic with one valid sample left (too short, not an IndexError)
    inf = write_bag(tmp_path / "inf", flights, "mcap", POSE, POINT, only=[0], act_pos=lambda p: p + np.inf)
    rc, line = _cli(["--in", inf, "--out", tmp_path / "d.npz", *bagkw, "/state"], capsys)
    assert rc == 2 and "no valid samples (all 251 message(s) were dropped: 251 with a NaN or infinite" in line, line
    first = {}

    def one_left(p):
        first.setdefault("seen", p)
        return p if p is first["seen"] else p * np.nan

    one = write_bag(tmp_path / "one", flights, "mcap", POSE, POINT, only=[0], act_pos=one_left)
    rc, line = _cli(["--in", one, "--out", tmp_path / "e.npz", *bagkw, "/state"], capsys)
    assert rc == 2 and "topic '/state' (--actual-topic, geometry_msgs/msg/PointStamped): too short: 1 usable" in line
    assert not any(tmp_path.glob("*.npz"))


def test_a_clock_that_steps_back_is_refused_in_every_format(flights, tmp_path, capsys):
    """Issue 30: a ULog whose clock steps back in file order was re-sorted (two stretches of
    flight interleaved); a CSV with the same times was refused. Now every format refuses it,
    naming the topic, the message and both times."""
    ulg = write_ulog(tmp_path / "back.ulg", flights, only=[0, 2, 1], second_instance=None)
    rc, line = _cli(["--in", ulg, "--out", tmp_path / "u.npz"], capsys)
    assert rc == 2, line
    assert "topic 'trajectory_setpoint' (--commanded-topic): message 527: time 18.345678 s is not after" in line
    assert "previous sample's 29.345678 s" in line and "a step back of 11 s" in line and "not re-sorted" in line
    # a bag whose header stamps step back 2 s (flight 1 stamped 3 s early) while received in order
    late = T0_NS + int(5.5e9)
    bag = write_bag(
        tmp_path / "bag", flights, "mcap", POSE, POSE, only=[0, 1], act_stamp=lambda ns: ns - 3 * 10**9 * (ns > late)
    )
    rc, line = _cli(
        ["--in", bag, "--out", tmp_path / "b.npz", "--commanded-topic", "/cmd", "--actual-topic", "/state"], capsys
    )
    assert rc == 2 and "topic '/state' (--actual-topic, geometry_msgs/msg/PoseStamped): message 251 (times from" in line
    assert "time 3.0 s is not after the previous sample's 5.0 s" in line and "a step back of 2 s" in line, line
    # the CSV refuses the same times (row = message + 2: the header is row 1)
    t = np.r_[np.arange(300) * 0.02, 3.0 + np.arange(300) * 0.02]
    xyz = np.zeros((600, 3))
    names = "t,cmd_x,cmd_y,cmd_z,cmd_vx,cmd_vy,cmd_vz,cmd_ax,cmd_ay,cmd_az,x,y,z"
    csv = tmp_path / "back.csv"
    np.savetxt(csv, np.hstack([t[:, None]] + [xyz] * 4), delimiter=",", header=names, comments="")
    rc, line = _cli(["--in", csv, "--out", tmp_path / "c.npz"], capsys)
    assert rc == 2 and "row 302, column t: time 3.0 s is not after the previous sample's 5.98 s" in line, line
    # of my own: one message logged twice (a repeated timestamp) is refused too, not dropped quietly
    w = ULogWriter(T0_US)
    w.format("trajectory_setpoint", TRAJECTORY_SETPOINT)
    w.format("vehicle_local_position", VEHICLE_LOCAL_POSITION)
    sp, lp = w.subscribe("trajectory_setpoint"), w.subscribe("vehicle_local_position")
    for k in range(400):
        ts = T0_US + k * 20_000
        for _ in range(2 if k == 7 else 1):
            w.data(sp, [ts, 0.1 * k, 0.0, 0.0, *([0.0] * 9), 0.0, 0.0])
        w.data(lp, [ts, ts, True, True, 0, 0, 0.1 * k, 0.0, 0.0, 0.0, 0.0, 0.0])
    rc, line = _cli(["--in", w.write(tmp_path / "twice.ulg"), "--out", tmp_path / "t.npz"], capsys)
    assert rc == 2 and "(--commanded-topic): message 8: time 12.485678 s is not after the previous sample's" in line
    assert not any(tmp_path.glob("*.npz"))


@pytest.mark.parametrize("storage", ["sqlite3", "mcap", "ros1"])
def test_a_bag_cut_off_is_refused_in_one_line_never_an_internal_error(flights, tmp_path, capsys, storage):
    """Issue 30: a bag cut off (the recorder killed) is refused with one line naming it (by
    rosbags' reader: a bag's index or summary is at its end), never an internal error, never
    silently short."""
    bag = write_bag(tmp_path / ("f.bag" if storage == "ros1" else "bag"), flights, storage, POSE, POSE, only=[0, 1])
    (f,) = [bag] if storage == "ros1" else [*bag.glob("*.db3"), *bag.glob("*.mcap")]
    data = f.read_bytes()
    cut = tmp_path / ("cut" + f.suffix)
    cut.write_bytes(data[: len(data) * 2 // 3])
    rc, line = _cli(
        ["--in", cut, "--out", tmp_path / "c.npz", "--commanded-topic", "/cmd", "--actual-topic", "/state"], capsys
    )
    assert rc == 2 and line.startswith("risk-mppi: error: ") and "internal error" not in line, line
    assert str(cut) in line and not (tmp_path / "c.npz").exists()
