"""``python -m risk_models.checkpoint upgrade PATH [PATH ...]``: rewrite version-1 risk-model
checkpoints as version 2, loss-free (:func:`risk_models.checkpoint.upgrade`). Not a ``risk-mppi``
subcommand."""

from __future__ import annotations

import argparse
import sys

__all__ = ["main"]


def main(argv=None) -> int:
    """``python -m risk_models.checkpoint upgrade PATH [PATH ...]``."""
    from risk_models.checkpoint import FORMAT_VERSION, upgrade

    ap = argparse.ArgumentParser(prog="python -m risk_models.checkpoint", description="risk-model checkpoint tools")
    sub = ap.add_subparsers(dest="command", required=True)
    up = sub.add_parser("upgrade", help="rewrite version-1 checkpoints as version 2 (loss-free)")
    up.add_argument("paths", nargs="+", help="checkpoint PATH (or PATH.json / PATH.safetensors)")
    args = ap.parse_args(argv)
    try:
        for p in args.paths:
            print(f"{p}: {'upgraded to' if upgrade(p) else 'already'} format_version {FORMAT_VERSION}")
    except ValueError as e:
        print(f"{ap.prog}: error: {e}", file=sys.stderr)
        return 2
    return 0
