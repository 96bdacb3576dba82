"""``risk-mppi collect`` (also ``python -m train.collect``): tracking-error data from the simulator,
open loop (:func:`train.collect.collect`) or closed loop (:func:`train.closed_loop.collect_closed_loop`)."""

from __future__ import annotations

import argparse
import glob
import os
import sys

from .options import add_ray_argument, os_error_text, seed

__all__ = ["add_arguments", "run", "main"]

PROG = "risk-mppi collect"


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``collect`` options to ``parser`` (for registering it as a subcommand)."""
    from train.collect import DEFAULT_SHARD_SIZE

    parser.add_argument("--out", required=True, help="output .npz (shards go to OUT.shards/)")
    parser.add_argument(
        "--trajectories", type=int, default=None, help="number of trajectories to fly (required without --closed-loop)"
    )
    parser.add_argument("--seed", required=True, type=seed, help="random seed, an integer >= 0")
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="local worker processes (default min(2, CPU count)); the data does not depend on it",
    )
    parser.add_argument(
        "--shard-size",
        type=int,
        default=DEFAULT_SHARD_SIZE,
        help=f"trajectories per shard file (default {DEFAULT_SHARD_SIZE})",
    )
    parser.add_argument(
        "--batch-size",
        type=int,
        default=None,
        help="vehicles simulated together, one 'group' (default min(512, shard size))",
    )
    parser.add_argument("--vehicle", default="crazyflie2", help="vehicle name (sim/params)")
    parser.add_argument(
        "--noise", default="default", help="odometry noise table of sim/params/noise.toml, or 'none' (default: default)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--force",
        action="store_true",
        help="replace an existing OUT that has no shard folder (a dataset from elsewhere)",
    )
    g = parser.add_argument_group(
        "closed-loop collection (--closed-loop; python -m train.closed_loop's doc has the schema)"
    )
    g.add_argument(
        "--closed-loop",
        action="store_true",
        help="fly chained receding-horizon segments as the closed loop does (random chains and the risk "
        "planner on dev courses; replan periods U[0.05, 1] s, latencies U[0, 0.1] s), label per executed window",
    )
    g.add_argument("--chain-flights", type=int, default=512, help="random chain flights (default 512)")
    g.add_argument("--chain-batch", type=int, default=32, help="chain flights simulated together (default 32)")
    g.add_argument("--chain-plans", type=int, default=24, help="plans per chain flight (default 24)")
    g.add_argument("--planner-flights", type=int, default=80, help="flights of the risk planner (default 80)")
    g.add_argument("--laps", type=int, default=1, help="laps per planner flight (default 1)")
    g.add_argument("--planner-config", choices=("fast", "default", "paper"), default="fast", help="planner preset")
    g.add_argument("--checkpoint-mlp", default=None, help="the collecting planner's MLP (default: shipped)")
    add_ray_argument(parser)  # one task per shard; the data is the same
    return parser


def run(args: argparse.Namespace) -> int:
    """Run a parsed ``collect`` command; errors print one line to stderr and return 2."""
    from train.collect import collect, load_dataset

    try:
        from sim.loop.backends import open_ray
        from sim.sensors import OdometryNoise

        noise = OdometryNoise.none() if args.noise == "none" else OdometryNoise.from_toml(args.noise)
        if getattr(args, "closed_loop", False):
            return _run_closed_loop(args, noise)
        if args.trajectories is None:
            raise ValueError("--trajectories is required (or pass --closed-loop)")
        with open_ray(getattr(args, "ray", None)) as backend:  # None: the local pool of --workers
            path = collect(
                args.out,
                args.trajectories,
                args.seed,
                workers=args.workers,
                shard_size=args.shard_size,
                progress=not args.no_progress,
                vehicle=args.vehicle,
                noise=noise,
                batch_size=args.batch_size,
                force=bool(getattr(args, "force", False)),
                backend=backend,
            )
    except (ValueError, TypeError) as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a full disk, say: the file that failed, and what was kept
        print(f"{PROG}: error: {os_error_text(e)}{_kept(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; finished shards are kept, rerun the same command to resume", file=sys.stderr)
        return 130
    meta = load_dataset(path)["metadata"]
    print(f"wrote {path}: {meta['n_trajectories']} trajectories ({meta['n_diverged']} diverged and dropped)")
    return 0


def _run_closed_loop(args, noise) -> int:
    """``collect --closed-loop``: :func:`train.closed_loop.collect_closed_loop` (errors as in :func:`run`)."""
    from sim.loop.backends import open_ray
    from train.closed_loop import collect_closed_loop
    from train.collect import load_dataset

    with open_ray(getattr(args, "ray", None)) as backend:
        path = collect_closed_loop(
            args.out,
            args.seed,
            chain_flights=args.chain_flights,
            chain_batch=args.chain_batch,
            chain_plans=args.chain_plans,
            planner_flights=args.planner_flights,
            laps=args.laps,
            preset=args.planner_config,
            checkpoint=args.checkpoint_mlp,
            workers=args.workers,
            progress=not args.no_progress,
            vehicle=args.vehicle,
            noise=noise,
            force=bool(getattr(args, "force", False)),
            backend=backend,
        )
    meta = load_dataset(path)["metadata"]
    print(
        f"wrote {path}: {meta['n_segments']} executed segments from {meta['n_flights']} flights "
        f"({meta['n_chain_segments']} chain, {meta['n_planner_segments']} planner)"
    )
    return 0


def _kept(e: OSError) -> str:
    """What a collection that failed writing a shard (``OUT.shards/shard_XXXXX.npz``) kept: its
    finished shards, which the same command resumes from; nothing to say for another file."""
    name = e.filename
    if name is None or not os.path.dirname(os.fsdecode(name)).endswith(".shards"):
        return ""
    folder = os.path.dirname(os.fsdecode(name))
    done = len(glob.glob(os.path.join(glob.escape(folder), "shard_*.npz")))  # (temp files end otherwise)
    if done == 0:
        return " (no shard was finished: free some space and rerun the same command)"
    return f" ({done} finished shard(s) are kept: free some space and rerun the same command to resume)"


class _OneLineParser(argparse.ArgumentParser):
    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def main(argv=None) -> int:
    """``python -m train.collect`` entry point (the options of ``risk-mppi collect``); returns the exit code."""
    import train.collect

    parser = add_arguments(_OneLineParser(prog=PROG, description=train.collect.__doc__.split("\n\n")[0]))
    return run(parser.parse_args(argv))
