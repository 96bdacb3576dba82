"""What the subcommands' flags share: argparse ``type`` checks with one-line messages, the upper
bounds of the numeric flags, name lists checked against the library's choices, ``--ray``; and
how an ``OSError`` reads in their one-line errors (:func:`os_error_text`)."""

from __future__ import annotations

import argparse

__all__ = [
    "arg_type",
    "positive_int",
    "positive_float",
    "nonneg_float",
    "integer",
    "int_in",
    "float_in",
    "name_list",
    "families",
    "planners",
    "family_list",
    "planner_list",
    "laps",
    "seed",
    "workers",
    "add_ray_argument",
    "add_lockstep_arguments",
    "on_off",
    "MAX_BATCH",
    "os_error_text",
    "RAY_HELP",
    "MAX_LAPS",
    "MAX_SEED",
    "MAX_LAP_TIMEOUT_S",
    "MAX_LATENCY_MS",
    "MAX_WORKERS",
    "MAX_NOISE_SCALE",
    "MAX_VEHICLE_RADIUS_M",
]


def os_error_text(e: OSError) -> str:
    """An ``OSError`` as the one-line errors of every subcommand write it: ``FILE: reason``
    (``No space left on device``, not Python's ``[Errno 28] ...: 'FILE'``), the reason alone when
    it names no file."""
    reason = e.strerror or " ".join(str(e).split())
    return reason if e.filename is None else f"{e.filename}: {reason}"


def arg_type(convert, ok, expected: str):
    """An argparse ``type``: ``convert(s)``, refused with ``expected a ..., got 's'`` unless ``ok``."""

    def parse(s: str):
        try:
            v = convert(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {s!r}") from None
        if not ok(v):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {s!r}")
        return v

    return parse


positive_int = arg_type(int, lambda v: v >= 1, "a positive integer")
positive_float = arg_type(float, lambda v: 0 < v < float("inf"), "a positive number")
nonneg_float = arg_type(float, lambda v: 0 <= v < float("inf"), "a number >= 0")
integer = arg_type(int, lambda v: True, "an integer")


def int_in(lo: int, hi: int):
    return arg_type(int, lambda v: lo <= v <= hi, f"an integer in [{lo}, {hi}]")


def float_in(lo: float, hi: float, open_lo: bool = False):
    ok = (lambda v: lo < v <= hi) if open_lo else (lambda v: lo <= v <= hi)
    return arg_type(float, ok, f"a number in {'(' if open_lo else '['}{lo:g}, {hi:g}]")


#: upper bounds of the numeric flags: a value past them is a typo (or hostile), and would hang,
#: exhaust memory or overflow before anything useful happens
MAX_LAPS = 10_000
MAX_SEED = 2**32 - 1  # numpy's SeedSequence and every seed derived from it stay in range
MAX_LAP_TIMEOUT_S = 3600.0  # an hour of simulated time per lap
MAX_LATENCY_MS = 60_000.0  # the library then checks it against the planner horizon (--replan-period too)
MAX_WORKERS = 256
MAX_NOISE_SCALE = 100.0
MAX_VEHICLE_RADIUS_M = 1.0
MAX_BATCH = 1024  # sim.experiments.evaluate.MAX_BATCH
laps = int_in(1, MAX_LAPS)
seed = int_in(0, MAX_SEED)
workers = int_in(1, MAX_WORKERS)


def name_list(what: str, choices):
    """An argparse ``type`` for a comma-separated list of names from the library's ``choices()``."""

    def parse(s: str) -> list[str]:
        known = choices()
        names = [x.strip() for x in s.split(",") if x.strip()]
        bad = [n for n in names if n not in known]
        if bad or not names:
            raise argparse.ArgumentTypeError(f"unknown {what} {bad[0] if bad else s!r}; choose from {','.join(known)}")
        return names

    return parse


def families():
    from sim.courses.generate import FAMILIES

    return FAMILIES


def planners():
    from sim.loop.planners import PLANNERS

    return PLANNERS


family_list = name_list("family", families)
planner_list = name_list("planner", planners)

RAY_HELP = (
    "run the tasks on a Ray cluster: 'auto' (default; RAY_ADDRESS, or a new local instance), HOST:PORT "
    "or ray://HOST:PORT (needs the ray extra); --workers then does not apply"
)


def add_ray_argument(parser) -> None:
    """``--ray [ADDRESS]`` on an argparse parser (``args.ray``: None, or the address; bare ``--ray``
    means ``auto``; :func:`sim.loop.backends.open_ray` opens it): the one spelling of the
    flag for ``collect``, ``evaluate`` and ``benchmark``."""
    parser.add_argument("--ray", nargs="?", const="auto", default=None, metavar="ADDRESS", help=RAY_HELP)


def _on_off(s: str) -> bool:
    word = s.strip().lower()
    if word not in ("on", "off"):
        raise ValueError(s)
    return word == "on"


on_off = arg_type(_on_off, lambda v: True, "on or off")


def add_lockstep_arguments(parser) -> None:
    """``--lockstep on|off`` and ``--batch N`` (``args.lockstep``: bool, ``args.batch``: int) for
    ``evaluate``, ``demo`` and ``benchmark`` (:func:`sim.loop.lockstep.run_flights`)."""
    parser.add_argument(
        "--lockstep",
        type=on_off,
        default=True,
        metavar="on|off",
        help="fly a course's planners together in one simulator batch (default on; the same results bit for "
        "bit), or one after the other (off)",
    )
    parser.add_argument(
        "--batch",
        type=int_in(1, MAX_BATCH),
        default=16,
        metavar="N",
        help=f"at most N flights per lockstep batch (default 16, <= {MAX_BATCH}): bounds the memory",
    )
