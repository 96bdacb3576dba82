"""``python -m train.rescale``: the ``risk-rescaled`` baseline's checkpoint, a v0.3 MLP times one
constant factor (:func:`train.rescale.rescale`). Not a ``risk-mppi`` subcommand."""

from __future__ import annotations

import argparse
import sys

from .options import os_error_text

__all__ = ["main"]


def main(argv=None) -> int:
    import train.rescale
    from torch_mppi import validate

    ap = argparse.ArgumentParser(prog="python -m train.rescale", description=train.rescale.__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, nargs="+", help="closed-loop collections (as risk-mppi train)")
    ap.add_argument("--base", default="checkpoints/crazyflie2_mlp_paper")
    ap.add_argument("--out", default="checkpoints/crazyflie2_mlp_rescaled")
    ap.add_argument("--alpha", type=float, default=0.05)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    try:  # the flags first, named as on the command line, before any data is read
        train.rescale.checked_alpha(args.alpha, "--alpha")
        validate.integer(args.seed, "--seed", min=0, max=2**32 - 1)
        rec = train.rescale.rescale(args.data, args.base, args.out, args.alpha, args.seed)
    except ValueError as e:
        print(f"{ap.prog}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a missing file, a full disk: FILE: reason
        print(f"{ap.prog}: error: {os_error_text(e)}", file=sys.stderr)
        return 2
    print(
        f"factor {rec['factor']:.3f}: test coverage {rec['test_coverage']:.3f} on {rec['n_test']} planner "
        f"windows, mean bound {rec['test_mean_bound_m'] * 100:.2f} cm; wrote {args.out}"
    )
    return 0
