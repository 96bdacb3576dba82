"""``risk-mppi import-log`` (also ``python -m train.logs``): a flight log (CSV, PX4 ULog or ROS
bag) as a training dataset (:func:`train.logs.import_log`; the formats: :mod:`train.logs`,
:mod:`train.log_formats`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["add_arguments", "run", "main"]


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``import-log`` options to ``parser`` (for registering it as a subcommand)."""
    from train import log_formats  # light: its readers import pyulog / rosbags only when used

    parser.add_argument(
        "--in",
        dest="input",
        required=True,
        metavar="LOG",
        help="flight log: a CSV (columns: see python -m train.logs --help), a PX4 .ulg, a ROS 2 bag "
        "(folder, .db3 or .mcap) or a ROS 1 .bag",
    )
    parser.add_argument(
        "--format",
        choices=log_formats.FORMATS,
        default=None,
        help="the log's format (default: detected from its content)",
    )
    parser.add_argument(
        "--commanded-topic",
        default=None,
        help="topic of the commanded path (ULog default: trajectory_setpoint; a ROS bag: required, "
        "nav_msgs/msg/Odometry, geometry_msgs/msg/PoseStamped or PointStamped, "
        "trajectory_msgs/msg/MultiDOFJointTrajectory)",
    )
    parser.add_argument(
        "--actual-topic",
        default=None,
        help="topic of the measured position (ULog default: vehicle_local_position; a ROS bag: "
        "required, Odometry, PoseStamped or PointStamped)",
    )
    parser.add_argument(
        "--time",
        choices=("header", "receive"),
        default="header",
        help="ROS bags: message time from header.stamp (default) or the bag's receive time",
    )
    parser.add_argument(
        "--instance",
        type=int,
        default=0,
        help="ULog: the instance (multi_id) of the actual topic (default 0); the commanded one is instance 0",
    )
    parser.add_argument("--out", required=True, help="output dataset (.npz), the schema of `risk-mppi collect`")
    parser.add_argument(
        "--segment", type=float, default=None, help="segment length [s] (default: the planner's horizon, 5 s)"
    )
    parser.add_argument(
        "--stride",
        type=float,
        default=None,
        help="time [s] between segment starts (default: the segment length, no overlap)",
    )
    parser.add_argument(
        "--vehicle",
        default=None,
        help="vehicle name stored in the dataset, the checkpoints' prefix in `risk-mppi train` "
        "(default: the log file's stem or the bag folder's name, other characters than letters, digits, "
        "'_', '.', '-' replaced by '_')",
    )
    parser.add_argument("--force", action="store_true", help="replace an existing --out dataset")
    return parser


def run(args: argparse.Namespace) -> int:
    """Run a parsed ``import-log`` command. Bad input raises ValueError with one line (the CLI
    prints it and exits 2)."""
    import numpy as np

    from train.logs import import_log

    path = import_log(
        args.input,
        args.out,
        segment=args.segment,
        stride=args.stride,
        vehicle=getattr(args, "vehicle", None),
        force=bool(getattr(args, "force", False)),
        format=getattr(args, "format", None),
        commanded_topic=getattr(args, "commanded_topic", None),
        actual_topic=getattr(args, "actual_topic", None),
        time=getattr(args, "time", "header"),
        instance=getattr(args, "instance", 0),
        progress=True,
    )
    from train import limits

    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["metadata"]))
        # a shorter stride adds segments only where a piece is longer than one segment (by a sample)
        helps = meta.get("longest_piece_s", np.inf) >= meta["segment_s"] + 1.0 / meta["rate_hz"] - 1e-9
        found = limits.problems(
            z["group"], z["v_max"], limits.ALPHA, 0, limits.RESPLITS, imported=True, stride_helps=bool(helps)
        )
    stem = Path(args.input).name if Path(args.input).is_dir() else Path(args.input).stem
    if getattr(args, "vehicle", None) is None and meta["vehicle"] != stem:
        print(f"note: vehicle name {meta['vehicle']!r} (from the file name; --vehicle to choose)", file=sys.stderr)
    if "cut_off" in meta:
        print(f"note: {args.input}: {meta['cut_off']['note']}", file=sys.stderr)
    actual = meta.get("topics", {}).get("actual", {})
    if len(actual.get("instances", ())) > 1:
        print(
            f"note: {actual['topic']} has instances {actual['instances']}; read instance {actual['instance']} "
            f"(--instance to choose)",
            file=sys.stderr,
        )
    if found:  # what train would say: at import time, while more flights can still be recorded
        print(
            f"note: `risk-mppi train` (--alpha {limits.ALPHA:g}, --resplits {limits.RESPLITS}) would refuse this "
            f"dataset on its own: {'; '.join(found)}",
            file=sys.stderr,
        )
    print(
        f"wrote {path}: {meta['n_segments']} segments of {meta['segment_s']:g} s from {meta['n_pieces']} "
        f"contiguous piece(s) at {meta['rate_hz']:.4g} Hz ({meta['format']})"
    )
    return 0


def main(argv=None) -> int:
    """``python -m train.logs`` entry point (its ``--help`` shows :mod:`train.logs`' documentation,
    the CSV columns); returns the exit code (2 on bad input)."""
    import train.logs

    parser = add_arguments(
        argparse.ArgumentParser(
            prog="python -m train.logs",
            description=train.logs.__doc__,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
    )
    args = parser.parse_args(argv)
    try:
        return run(args)
    except ValueError as e:
        print(f"{parser.prog}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
