"""``risk-mppi train`` (also ``python -m train.risk``): fit and calibrate the risk models on a
dataset and write their checkpoints (:func:`train.risk.train`)."""

from __future__ import annotations

import argparse
import sys

__all__ = ["add_arguments", "run", "main"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    from train.limits import ALPHA, RESPLITS
    from train.risk import LABEL_CHOICES

    p.add_argument(
        "--data",
        required=True,
        nargs="+",
        help="dataset(s) from `risk-mppi collect` (.npz); several of one kind are trained on together "
        "(e.g. two rounds of `collect --closed-loop`), each file's flights kept apart",
    )
    p.add_argument("--out", default="checkpoints", help="folder for the checkpoints and metrics")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--alpha", type=float, default=ALPHA, help="conformal miscoverage level")
    p.add_argument("--resplits", type=int, default=RESPLITS, help="calibration/test resplits for the coverage spread")
    p.add_argument("--max-epochs", type=int, default=300)
    p.add_argument("--vehicle", default=None, help="name prefix of the checkpoints (default: from the dataset)")
    p.add_argument("--force", action="store_true", help="overwrite existing checkpoints, metrics and figure in --out")
    p.add_argument(
        "--label",
        choices=tuple(LABEL_CHOICES),
        default="window",
        help="what the bound covers: window (default: the directed distance from the flown trajectory to the "
        "commanded path, what keeps the vehicle out of obstacles) or paper (the paper's symmetric Hausdorff "
        "distance, for its Fig. 3b)",
    )


def run(args) -> int:
    """Run a parsed ``train`` command, its ``--out`` folder locked (one process at a time, as evaluate's)."""
    from sim.experiments.outdir import lock_output_dir

    with lock_output_dir(args.out):
        return _train(args)


def _train(args) -> int:
    """:func:`_checked_train`; a Ctrl-C (or SIGTERM) says what was kept (``--out`` as it was,
    unless it came as the run's files were put in place: :class:`train.outputs.TrainInterrupted`)."""
    from train.outputs import TrainInterrupted, interrupted_message

    try:
        return _checked_train(args)
    except TrainInterrupted:
        raise
    except KeyboardInterrupt:
        raise TrainInterrupted(interrupted_message(args.out)) from None


def _checked_train(args) -> int:
    from torch_mppi import validate
    from train.risk import LABEL_CHOICES, train

    if not 0 < validate.number(args.alpha, "--alpha") < 1:
        validate.fail("--alpha", "in (0, 1)", args.alpha)
    validate.integer(args.resplits, "--resplits", min=0, max=1000)
    validate.integer(args.max_epochs, "--max-epochs", min=1, max=100_000)
    validate.integer(args.seed, "--seed", min=0, max=2**32 - 1)
    train(
        args.data,
        args.out,
        seed=args.seed,
        alpha=args.alpha,
        resplits=args.resplits,
        vehicle=args.vehicle,
        max_epochs=args.max_epochs,
        force=bool(getattr(args, "force", False)),
        label=LABEL_CHOICES[getattr(args, "label", "window")],
    )
    return 0


def main(argv=None) -> int:
    """``python -m train.risk`` entry point (the options of ``risk-mppi train``); returns the exit code."""
    import train.risk

    ap = argparse.ArgumentParser(
        prog="python -m train.risk",
        description=train.risk.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(ap)
    args = ap.parse_args(argv)
    try:
        return _train(args)
    except (ValueError, FileNotFoundError) as e:  # bad input: one line, exit 2 (as risk-mppi train)
        print(f"{ap.prog}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:  # Ctrl-C: what was kept (as risk-mppi train)
        print(f"{ap.prog}: {e}", file=sys.stderr)
        return 130
