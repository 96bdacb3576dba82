"""``risk-mppi``: the command line of the project.

Subcommands::

    risk-mppi demo        the main job: closed-loop laps of paper_sim, risk-aware vs risk-agnostic,
                          on the shipped checkpoint (table + results.json + figures in results/demo)
    risk-mppi evaluate    --course COURSE --laps N [--planners risk,no-risk,vmax-linear,inflate]
                          [--seed S] [--replan-period 1.0] [--out DIR]
                          [--realtime [--latency-ms MS]] [--replan-from commanded|measured]
                          [--disturbance NAME] [--calibration static|adaptive]
                          [--workers W | --ray [ADDRESS]]
    risk-mppi benchmark   --suite dev|test [--courses-per-family K] [--planners ...] [--laps L]
                          [--seed S] [--workers W] --out DIR [--vehicle-radius R] [--noise-scale X]:
                          every planner on every course of a generated suite (sim.experiments.suite)
    risk-mppi courses     generate|list|plot: procedural courses (sim.courses.generate)
    risk-mppi plan        one plan from a course's start toward its first goal, printed
    risk-mppi plot        --results DIR: redraw the figures of an evaluation from its saved series
    risk-mppi collect     tracking-error data from the simulator (train.collect)
    risk-mppi train       fit + calibrate the risk models, write checkpoints (train.risk)
    risk-mppi import-log  --in LOG --out DATA.npz: a flight log (CSV, PX4 ULog, ROS bag) as a
                          training dataset (train.logs)
    risk-mppi render      --results DIR [--planner risk] [--lap K] [--out flight.mp4|flight.gif]
                          [--camera follow|top|free] [--fps 30]: a flown lap as a video (sim.experiments.render)
    risk-mppi view        --course C [--planner risk] [--port 8080] [--host H]: the closed loop
                          live in a browser (sim.experiments.view, the 'view' extra)

Every argparse definition of the project is in this package: one module per subcommand
(``risk_mppi_cli.collect`` for ``collect``, ``risk_mppi_cli.import_log`` for ``import-log``, ...),
each with ``add_arguments(parser)`` (its flags) and ``run(args)`` (which calls the library's plain
functions), plus :mod:`risk_mppi_cli.options` (the shared argument types and bounds). The
modules' own entry points are here too: ``python -m train.collect``, ``python -m train.risk``,
``python -m train.logs``, ``python -m sim.experiments.render`` (the ``main(argv)`` of the
subcommand's module), ``python -m train.rescale`` (:mod:`risk_mppi_cli.rescale`) and
``python -m risk_models.checkpoint upgrade`` (:mod:`risk_mppi_cli.checkpoint`).

Errors in the input (unknown course or planner, malformed course file, bad numbers, an output
folder that cannot be written) end the program with exit code 2 and a one-line message that names
the file or field. Anything else is an internal error: exit code 1 and a one-line summary. Never a
traceback, unless ``RISK_MPPI_DEBUG=1`` is set.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import importlib
import os
import signal
import sys
import threading
import warnings
from pathlib import Path

from .evaluate import DEMO_UPGRADE_FIELDS, loop_config
from .options import (
    MAX_LAP_TIMEOUT_S,
    MAX_LAPS,
    MAX_LATENCY_MS,
    MAX_NOISE_SCALE,
    MAX_SEED,
    MAX_VEHICLE_RADIUS_M,
    MAX_WORKERS,
    arg_type,
    os_error_text,
)

__all__ = [
    "main",
    "build_parser",
    "describe_error",
    "loop_config",
    "arg_type",
    "UsageError",
    "COMMANDS",
    "EXIT_USAGE",
    "EXIT_INTERNAL",
    "DEMO_UPGRADE_FIELDS",
    "MAX_LAPS",
    "MAX_SEED",
    "MAX_LAP_TIMEOUT_S",
    "MAX_LATENCY_MS",
    "MAX_WORKERS",
    "MAX_NOISE_SCALE",
    "MAX_VEHICLE_RADIUS_M",
]

EXIT_USAGE = 2  # bad input: one line naming the file or field
EXIT_INTERNAL = 1  # a bug of ours (or out of memory): one line, RISK_MPPI_DEBUG=1 for the traceback


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise UsageError(f"{self.prog}: error: {message}")


class UsageError(Exception):
    pass


def _tune_allocator() -> None:
    """The CLI plans a lot: it opts in to the planner's process-wide allocator setting
    (:func:`torch_mppi.tune_allocator`; ``TORCH_MPPI_KEEP_HEAP=0`` turns it off). Imported here,
    after parsing, so that ``--help`` stays fast."""
    from torch_mppi.allocator import tune_allocator

    tune_allocator()


_TRAIN_HELP = "fit and calibrate the risk models on a dataset and write their checkpoints"
_COLLECT_HELP = "fly random trajectories in the simulator and record the tracking-error dataset (.npz)"
_COURSES_HELP = "procedural obstacle courses: generate one, list the families, plot a course"
_IMPORT_LOG_HELP = "a flight log (CSV, PX4 ULog or ROS bag: commanded and measured states) as a training dataset (.npz)"
_RENDER_HELP = "a flown lap of an evaluation folder as a video (.mp4 or .gif), in MuJoCo's offscreen renderer"
_VIEW_HELP = "the closed loop live in a browser: a 3-D view over HTTP on 127.0.0.1 (the 'view' extra)"

#: subcommand -> (its module in this package: ``add_arguments(parser)`` and ``run(args)``, the
#: one-line help of ``risk-mppi --help``, the description of ``risk-mppi COMMAND --help`` or None),
#: in the order of ``risk-mppi --help``
COMMANDS: dict[str, tuple[str, str, str | None]] = {
    "demo": ("demo", "the main job: closed-loop demo on paper_sim (shipped checkpoint)", None),
    "evaluate": ("evaluate", "closed-loop laps of a course, several planners", None),
    "benchmark": ("benchmark", "every planner on every course of a generated suite", None),
    "plan": (
        "plan",
        "plan once from a course's start and print the plan",
        "Plan once from a course's start toward its first goal and print the waypoints, "
        "feasibility, clearance and cost terms.",
    ),
    "plot": ("plot", "redraw the figures of an evaluation folder from its saved series", None),
    "collect": ("collect", _COLLECT_HELP, _COLLECT_HELP),
    "train": ("train", _TRAIN_HELP, _TRAIN_HELP),
    "courses": ("courses", _COURSES_HELP, _COURSES_HELP),
    "import-log": ("import_log", _IMPORT_LOG_HELP, _IMPORT_LOG_HELP),
    "render": ("render", _RENDER_HELP, _RENDER_HELP),
    "view": ("view", _VIEW_HELP, _VIEW_HELP),
}

#: commands whose library may be missing from a partial checkout: listed anyway, and they say so when run
_OPTIONAL = ("collect", "train", "courses", "import-log", "render", "view")


def _module(command: str):
    """The module of this package that defines ``command`` (imported on first use)."""
    return importlib.import_module(f"{__name__}.{COMMANDS[command][0]}")


def build_parser() -> argparse.ArgumentParser:
    from torch_mppi._version import __version__

    ap = _Parser(
        prog="risk-mppi", description="Risk-aware waypoint MPPI for quadrotors: planner, simulator, risk models."
    )
    ap.add_argument("--version", action="version", version=f"risk-mppi {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, (module, help, description) in COMMANDS.items():
        p = sub.add_parser(name, help=help, **({"description": description} if description else {}))
        if name not in _OPTIONAL:
            _module(name).add_arguments(p)
            continue
        try:
            _module(name).add_arguments(p)
        except (ImportError, AttributeError) as e:  # pragma: no cover - partial checkout
            p.set_defaults(_unavailable=f"{__name__}.{module} is not available ({e})")
    return ap


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings (a bad shard that is flown again, say) as one line, not Python's two-line format."""
    print(f"risk-mppi: warning: {' '.join(str(message).split())}", file=sys.stderr if file is None else file)


def main(argv=None) -> int:
    with warnings.catch_warnings():  # restores the previous warning display when main returns
        warnings.showwarning = _show_warning
        return _main(argv)


# the values `import mujoco` accepts on Linux (mujoco/rendering/classic/gl_context.py); any other
# makes every import of mujoco raise, so it is checked before anything imports it
_MUJOCO_GL_VALUES = ("", "egl", "osmesa", "glfw", "glx", "enable", "enabled", "on", "true", "1")
_MUJOCO_GL_VALUES += ("disable", "disabled", "off", "false", "0")


#: commands whose ``--out`` is a folder (the others' is a file: its folder is the parent)
_OUT_FOLDERS = ("evaluate", "demo", "benchmark", "train")


def _out_folder(args) -> Path | None:
    """The folder the command's ``--out`` makes (``None`` without one)."""
    out = getattr(args, "out", None)
    if not isinstance(out, str) or not out:
        return None
    return Path(out) if args.command in _OUT_FOLDERS else Path(out).parent


def _run(args, signalled: list) -> int:
    """The command's ``run(args)``; a folder its ``--out`` created is removed again when the
    command fails before writing anything in it (:func:`risk_models.files.new_folders_removed_on_failure`),
    and a command ended by SIGTERM exits with 128 + 15."""
    from risk_models.files import new_folders_removed_on_failure

    with new_folders_removed_on_failure(_out_folder(args)) as remove:
        code = int(_module(args.command).run(args) or 0)
        if code:
            remove()
    return 128 + signalled[0] if signalled and code else code


@contextlib.contextmanager
def _sigterm_as_ctrl_c(command: str | None):
    """SIGTERM (``kill``, a batch system's time limit) ends a command as Ctrl-C does -- the
    ``KeyboardInterrupt`` path that writes and says what was kept -- instead of killing it
    silently; the yielded list then holds the signal number (exit 128 + 15). A second SIGTERM
    ends the process at once (the default action). ``view`` keeps its own Ctrl-C handling (it
    keeps nothing). The previous handler is restored on the way out."""
    got: list[int] = []
    if command == "view" or threading.current_thread() is not threading.main_thread():
        yield got
        return
    pid = os.getpid()

    def handler(signum, frame):
        signal.signal(signum, signal.SIG_DFL)  # a second one: the default action
        if os.getpid() != pid:  # a forked child that inherited the handler: the default action
            os.kill(os.getpid(), signum)
            return
        got.append(signum)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield got
    finally:
        signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)


def _command(argv) -> str | None:
    """The subcommand named in ``argv`` (before parsing: the SIGTERM handler is installed first)."""
    argv = sys.argv[1:] if argv is None else argv
    return next((a for a in argv if isinstance(a, str) and a in COMMANDS), None)


def _main(argv) -> int:
    with _sigterm_as_ctrl_c(_command(argv)) as signalled:
        return _guarded(argv, signalled)


def _guarded(argv, signalled: list) -> int:
    try:
        gl = os.environ.get("MUJOCO_GL", "")
        if sys.platform.startswith("linux") and gl.lower().strip() not in _MUJOCO_GL_VALUES:
            raise UsageError(
                f"risk-mppi: error: environment variable MUJOCO_GL={gl!r} is not a value MuJoCo accepts: "
                "use egl (headless), osmesa, glfw or glx, or unset it"
            )
        ap = build_parser()
        args = ap.parse_args(argv)
        _tune_allocator()
        if getattr(args, "_unavailable", None):
            raise UsageError(f"risk-mppi {args.command}: {args._unavailable}")
        return _run(args, signalled)
    except UsageError as e:
        print(str(e), file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as e:  # evaluate's EvaluationInterrupted says what it kept
        how = "risk-mppi: SIGTERM: " if signalled else "risk-mppi: "
        print(how + (str(e) or "interrupted"), file=sys.stderr)
        return 128 + signalled[0] if signalled else 130
    except BaseException as e:  # noqa: BLE001 - the one place where every error becomes one line
        if os.environ.get("RISK_MPPI_DEBUG") or isinstance(e, SystemExit):
            raise
        code, line = describe_error(e)
        print(line, file=sys.stderr)
        return code


#: the errors of writing a file that are the machine's state, not a bug: no space, over quota,
#: a read-only file system, no permission, a file too large
WRITE_ERRNOS = frozenset(
    getattr(errno, n) for n in ("ENOSPC", "EDQUOT", "EROFS", "EACCES", "EPERM", "EFBIG") if hasattr(errno, n)
)


def describe_error(e: BaseException) -> tuple[int, str]:
    """``(exit code, one line)`` for an error that ended a command.

    Bad input is a ``ValueError`` raised at the public boundary (its message names the file or
    field) or an ``OSError`` on a file the user named (it carries the path), or one of writing
    (:data:`WRITE_ERRNOS`: no space left, over quota, read-only, no permission): exit 2. A
    ``MemoryError`` is reported plainly (exit 1). Anything else -- a ``TypeError`` or
    ``RuntimeError`` from inner code, say -- is a bug of ours: exit 1, marked as an internal
    error, with ``RISK_MPPI_DEBUG=1`` for the traceback.
    """
    msg = " ".join(str(e).split())
    if isinstance(e, ValueError):
        return EXIT_USAGE, f"risk-mppi: error: {msg}"
    if isinstance(e, OSError) and (
        e.filename is not None or isinstance(e, (FileNotFoundError, PermissionError)) or e.errno in WRITE_ERRNOS
    ):
        return EXIT_USAGE, f"risk-mppi: error: {os_error_text(e)}"
    if isinstance(e, MemoryError):
        return EXIT_INTERNAL, (
            "risk-mppi: error: out of memory"
            + (f" ({msg})" if msg else "")
            + "; reduce the problem size (see docs/results/README.md, 'Robustness and limits')"
        )
    return EXIT_INTERNAL, (
        f"risk-mppi: internal error: {type(e).__name__}: {msg or '(no message)'} "
        f"(please report it; RISK_MPPI_DEBUG=1 shows the traceback)"
    )
