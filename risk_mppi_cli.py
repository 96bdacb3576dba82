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
    risk-mppi render      --results DIR [--planner risk] [--lap K] [--out flight.mp4|flight.gif]
                          [--camera follow|top|free] [--fps 30]: a flown lap as a video (sim.experiments.render)
    risk-mppi view        --course C [--planner risk] [--port 8080] [--host H]: the closed loop
                          live in a browser (sim.experiments.view, the 'view' extra)

Errors in the input (unknown course or planner, malformed course file, bad numbers, an output
folder that cannot be written) end the program with exit code 2 and a one-line message that names
the file or field. Anything else is an internal error: exit code 1 and a one-line summary. Never a
traceback, unless ``RISK_MPPI_DEBUG=1`` is set.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys
import time
import warnings
from pathlib import Path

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


def arg_type(convert, ok, expected: str):
    """An argparse ``type``: ``convert(s)``, refused with ``expected a ..., got 's'`` unless ``ok``
    (also for the subcommand modules' own flags)."""

    def parse(s: str):
        try:
            v = convert(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {s!r}") from None
        if not ok(v):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {s!r}")
        return v

    return parse


_positive_int = arg_type(int, lambda v: v >= 1, "a positive integer")
_positive_float = arg_type(float, lambda v: 0 < v < float("inf"), "a positive number")
_nonneg_float = arg_type(float, lambda v: 0 <= v < float("inf"), "a number >= 0")
_int = arg_type(int, lambda v: True, "an integer")


def _int_in(lo: int, hi: int):
    return arg_type(int, lambda v: lo <= v <= hi, f"an integer in [{lo}, {hi}]")


def _float_in(lo: float, hi: float, open_lo: bool = False):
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
_laps = _int_in(1, MAX_LAPS)
_seed = _int_in(0, MAX_SEED)
_workers = _int_in(1, MAX_WORKERS)


def _name_list(what: str, choices):
    """An argparse ``type`` for a comma-separated list of names from the library's ``choices()``."""

    def parse(s: str) -> list[str]:
        known = choices()
        names = [x.strip() for x in s.split(",") if x.strip()]
        bad = [n for n in names if n not in known]
        if bad or not names:
            raise argparse.ArgumentTypeError(f"unknown {what} {bad[0] if bad else s!r}; choose from {','.join(known)}")
        return names

    return parse


def _families():
    from sim.courses.generate import FAMILIES

    return FAMILIES


def _planners():
    from sim.experiments.planners import PLANNERS

    return PLANNERS


_family_list = _name_list("family", _families)
_planner_list = _name_list("planner", _planners)


# ---------------------------------------------------------------------------- evaluate / demo
def _add_loop_args(p: argparse.ArgumentParser) -> None:
    """Closed-loop options shared by evaluate, demo and benchmark (-> ClosedLoopConfig)."""
    from sim.experiments.backends import add_ray_argument
    from sim.experiments.closed_loop import CALIBRATIONS, REPLAN_FROM
    from sim.experiments.planners import DEFAULT_PRESET, PLANNER_PRESETS

    p.add_argument(
        "--planner-config",
        choices=tuple(PLANNER_PRESETS),
        default=DEFAULT_PRESET,
        help="planner preset: fast (the default: geodesic goal, route warm starts, recovery; 250 x 16 "
        "samples, lambda 0.01), default (PlannerConfig(): the same at the paper's 50 x 200 samples), "
        "paper (the paper's exact setting), fast-anytime (fast() through the anytime loop: 150 x 12 samples, "
        "adaptive spread; issue 22's candidate)",
    )
    p.add_argument(
        "--replan-period", type=_positive_float, default=1.0, help="seconds of simulated time (<= the planner horizon)"
    )
    p.add_argument(
        "--lap-timeout",
        type=_float_in(0.0, MAX_LAP_TIMEOUT_S, open_lo=True),
        default=60.0,
        help="a lap taking longer [s] of simulated time (whatever the latency) is not completed",
    )
    p.add_argument("--physical", action="store_true", help="real contacts instead of ghost obstacles")
    p.add_argument("--realtime", action="store_true", help="time does not pause while planning")
    p.add_argument(
        "--latency-ms",
        type=_float_in(0.0, MAX_LATENCY_MS),
        default=None,
        help="(with --realtime) simulated planner latency, <= the planner horizon; default: each plan's measured "
        "wall time",
    )
    p.add_argument(
        "--replan-from",
        choices=REPLAN_FROM,
        default=REPLAN_FROM[0],
        help="replan from the commanded reference state (default) or the measured odometry",
    )
    p.add_argument(
        "--disturbance",
        default=None,
        metavar="NAME",
        help="disturb the simulated vehicle: a table of sim/params/disturbances.toml (wind-light, "
        "wind-moderate, payload, weak-motor, noisy-odometry); default: none",
    )
    p.add_argument(
        "--calibration",
        choices=CALIBRATIONS,
        default=CALIBRATIONS[0],
        help="the risk bound as shipped (default) or recalibrated online in flight (AdaptiveConformal)",
    )
    p.add_argument("--workers", type=_workers, default=1, help=f"fly in parallel processes (<= {MAX_WORKERS})")
    add_ray_argument(p)
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--checkpoint-mlp", default=None, help="risk checkpoint for 'risk' (default: shipped)")
    p.add_argument("--checkpoint-linear", default=None, help="checkpoint for 'vmax-linear'/'inflate'")
    p.add_argument("--checkpoint-rescaled", default=None, help="checkpoint for 'risk-rescaled' (default: shipped)")
    p.add_argument("--checkpoint-speed-tube", default=None, help="checkpoint for 'speed-tube' (default: shipped)")


def _add_evaluate_args(p: argparse.ArgumentParser, demo: bool = False) -> None:
    p.add_argument("--course", default="paper_sim", help="a name from sim/courses/ or a path to a course TOML")
    p.add_argument("--laps", type=_laps, default=5, help=f"laps per planner (<= {MAX_LAPS})")
    p.add_argument(
        "--planners",
        type=_planner_list,
        default=["risk", "no-risk"],
        help="comma-separated: " + ", ".join(_planners()),
    )
    p.add_argument("--seed", type=_seed, default=0, help="noise seed, an integer >= 0")
    p.add_argument(
        "--out",
        default=None,
        help="output folder (default results/<course>, results/demo for demo); "
        "a restart with the same arguments resumes: finished planners are not flown again (and are kept when "
        "--planners lists others)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="start afresh in --out even if its results.json was made with other arguments"
        + (" (a demo made by an older version of the code is replaced without it)" if demo else ""),
    )
    _add_loop_args(p)
    if demo:
        p.set_defaults(workers=2)


#: run-key fields (sim.experiments.outdir.run_key) that only a new version of the code changes: a
#: results/demo that differs in nothing else is replaced (other arguments are refused without --force)
DEMO_UPGRADE_FIELDS = ("planner_config", "vehicle", "course.sha256")


def loop_config(args):
    """The :class:`ClosedLoopConfig` of the parsed loop options (evaluate, demo, benchmark)."""
    from sim.experiments.closed_loop import ClosedLoopConfig

    if args.latency_ms is not None and not args.realtime:
        raise ValueError(f"--latency-ms needs --realtime, got --latency-ms {args.latency_ms:g} without it")
    return ClosedLoopConfig(
        physical=args.physical,
        lap_timeout=args.lap_timeout,
        realtime=args.realtime,
        latency_s=None if args.latency_ms is None else args.latency_ms / 1e3,
        replan_from=args.replan_from,
        disturbance=args.disturbance,
        calibration=args.calibration,
    )


def _checkpoints(args) -> dict:
    given = (
        ("mlp", args.checkpoint_mlp),
        ("vmax_linear", args.checkpoint_linear),
        ("mlp_rescaled", getattr(args, "checkpoint_rescaled", None)),
        ("speed_tube", getattr(args, "checkpoint_speed_tube", None)),
    )
    return {k: v for k, v in given if v}


def _check_out(args) -> None:
    """The one check of ``--out`` (a folder that can be written), before any course is loaded or
    planner built (:func:`sim.experiments.outdir.check_output_dir`)."""
    if getattr(args, "out", None):
        from sim.experiments.outdir import check_output_dir

        check_output_dir(args.out)


def _run_evaluate(args, demo: bool = False) -> int:
    _check_out(args)
    import torch
    from tqdm import tqdm

    from sim.courses import load
    from sim.experiments.backends import open_ray
    from sim.experiments.evaluate import evaluate
    from sim.experiments.outdir import lock_output_dir
    from sim.experiments.planners import planner_preset
    from sim.experiments.report import format_table

    torch.set_num_threads(1)  # small tensors: threads only add overhead
    loop = loop_config(args)
    course = load(args.course)
    out = Path(args.out) if args.out else Path("results") / ("demo" if demo else course.name)
    total = args.laps * len(args.planners)

    def on_lap(name, lap):
        bar.set_postfix_str(f"{name} lap {lap.lap + 1}: {lap.lap_time_s:.1f} s, {lap.collisions} coll.")
        bar.update(1)

    t0 = time.time()
    with contextlib.ExitStack() as held:
        held.enter_context(lock_output_dir(out))  # a second process on --out is refused at once
        backend = held.enter_context(open_ray(args.ray))  # a bad --ray fails here, before the bar is drawn
        bar = tqdm(total=total, desc=f"{course.name}", unit="lap", disable=args.no_progress)
        try:
            remote = args.workers > 1 or backend is not None  # on_lap is not called there
            report = evaluate(
                course,
                args.laps,
                args.planners,
                seed=args.seed,
                replan_period=args.replan_period,
                out=out,
                loop=loop,
                config=planner_preset(args.planner_config),
                checkpoints=_checkpoints(args),
                figures=not args.no_figures,
                workers=args.workers,
                on_lap=on_lap,
                backend=backend,
                overwrite=args.force,
                # the demo after an upgrade: what the code sets (not the user) may differ, it flies afresh
                afresh_if_only=DEMO_UPGRADE_FIELDS if demo else (),
                on_run=(lambda name, r: bar.update(len(r.laps))) if remote else None,
            )
        finally:
            bar.close()
    print(
        f"\n{course.name}: {args.laps} laps per planner, seed {args.seed}, replan every {args.replan_period:g} s "
        f"({time.time() - t0:.0f} s wall)\n"
    )
    print(format_table(report))
    print(f"\nwrote {out / 'results.json'}" + ("" if args.no_figures else f" and figures in {out}/"))
    return 0


# ---------------------------------------------------------------------------- benchmark (suites)
def _add_benchmark_args(p: argparse.ArgumentParser) -> None:
    from sim.courses.generate import SUITES

    p.add_argument("--suite", choices=tuple(SUITES), required=True, help="dev: for tuning; test: held out")
    p.add_argument("--courses-per-family", type=_positive_int, default=1, help="the first K seeds of each family")
    p.add_argument("--families", type=_family_list, default=None, help="comma-separated (default: all)")
    p.add_argument(
        "--difficulty",
        type=float,
        default=None,
        help="in [0, 1] (default: seed i of the split gets level i %% 3 of 0.25, 0.5, 0.75)",
    )
    p.add_argument(
        "--planners",
        type=_planner_list,
        default=["risk", "no-risk"],
        help="comma-separated: " + ", ".join(_planners()),
    )
    p.add_argument("--laps", type=_laps, default=1, help=f"laps per planner and course (<= {MAX_LAPS})")
    p.add_argument("--seed", type=_seed, default=0, help="noise seed, an integer >= 0")
    p.add_argument("--out", required=True, help="output folder (a restart with the same arguments resumes)")
    p.add_argument(
        "--vehicle-radius",
        type=_float_in(0.0, MAX_VEHICLE_RADIUS_M, open_lo=True),
        default=None,
        help="collision radius [m] of the flown vehicle and the planner (default: the vehicle TOML's)",
    )
    p.add_argument(
        "--noise-scale",
        type=_float_in(0.0, MAX_NOISE_SCALE),
        default=1.0,
        help="factor on the odometry noise's standard deviations (default 1; 0: no noise)",
    )
    _add_loop_args(p)


def _run_benchmark(args) -> int:
    _check_out(args)
    import torch

    from sim.experiments.backends import open_ray
    from sim.experiments.outdir import lock_output_dir
    from sim.experiments.planners import planner_preset
    from sim.experiments.suite import run_suite

    torch.set_num_threads(1)
    loop = loop_config(args)
    t0 = time.time()

    def on_course(family, seed, report, skipped):
        what = "already in --out, skipped" if skipped else f"{time.time() - t0:.0f} s"
        if not args.no_progress:
            print(f"  {family}-{seed}: {what}", file=sys.stderr)

    with lock_output_dir(args.out), open_ray(args.ray) as backend:
        doc = run_suite(
            args.suite,
            args.courses_per_family,
            args.out,
            planners=args.planners,
            laps=args.laps,
            seed=args.seed,
            workers=args.workers,
            families=args.families,
            difficulty=args.difficulty,
            vehicle_radius=args.vehicle_radius,
            noise_scale=args.noise_scale,
            replan_period=args.replan_period,
            loop=loop,
            config=planner_preset(args.planner_config),
            checkpoints=_checkpoints(args),
            figures=not args.no_figures,
            on_course=on_course,
            backend=backend,
        )
    out = Path(args.out)
    if not doc["courses"] and doc.get("excluded"):  # nothing was flown: bad input, not an empty success
        e = doc["excluded"][0]
        raise ValueError(
            f"--vehicle-radius {doc['vehicle_radius_m']:g}: every course of the suite is excluded "
            f"({len(doc['excluded'])}, listed in {out / 'suite.json'}; {e['dir']}: {e['reason']}); try a smaller radius"
        )
    print((out / "suite.md").read_text())
    print(
        f"wrote {out / 'suite.json'}, {out / 'suite.md'}"
        + ("" if args.no_figures else " and figures")
        + f" ({len(doc['courses'])} courses, {time.time() - t0:.0f} s wall)"
    )
    return 0


# ---------------------------------------------------------------------------- plan
def _add_plan_args(p):
    p.add_argument("--course", default="paper_sim", help="a name from sim/courses/ or a path to a course TOML")
    p.add_argument("--seed", type=_seed, default=0, help="the planner's sampling seed, an integer >= 0")
    p.add_argument(
        "--risk",
        choices=["none", "mlp", "vmax-linear"],
        default="none",
        help="the risk term: none (default), the shipped MLP bound, or the v_max-linear bound",
    )


def _run_plan(args) -> int:
    import torch

    from sim.courses import load
    from sim.experiments.planners import make_planner

    torch.set_num_threads(1)
    course = load(args.course)
    name = {"none": "no-risk", "mlp": "risk", "vmax-linear": "vmax-linear"}[args.risk]
    planner = make_planner(name, course)
    p0 = torch.tensor(course.start.position, dtype=torch.float32)
    goals = torch.tensor(course.goals, dtype=torch.float32)
    r = planner.plan(p0, torch.zeros(3), torch.zeros(3), goals[0], warm_start=goals[: planner.config.P], seed=args.seed)
    print(f"course {course.name}: plan from {p0.tolist()} toward goal {goals[0].tolist()} ({name})")
    for i, w in enumerate(r.waypoints.tolist()):
        print(f"  r{i + 1} = [{w[0]:.3f}, {w[1]:.3f}, {w[2]:.3f}] m")
    print(
        f"  feasible={r.feasible} (collision-free={r.collision_free}, progress={r.progress_ok}), "
        f"min clearance {r.min_clearance:.3f} m"
    )
    print("  cost " + f"{r.cost:.3f} = " + " + ".join(f"{k} {v:.3f}" for k, v in r.cost_terms.items()))
    print(f"  {r.iterations} iterations, ESS {r.ess:.1f}, {r.wall_time_s * 1e3:.0f} ms")
    return 0


def _run_plot(args) -> int:
    from sim.experiments.plots import replot

    d = Path(args.results)
    if not (d / "results.json").is_file():
        raise ValueError(f"{d}: no results.json (an output folder of `risk-mppi evaluate`)")
    for p in replot(d, args.course):
        print(f"wrote {p}")
    return 0


def _add_view_args(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``risk-mppi view``'s options (:func:`sim.experiments.view.run` runs it)."""
    from sim.experiments.planners import DEFAULT_PRESET, PLANNER_PRESETS, PLANNERS
    from sim.experiments.view import LIGHTING, MAX_SAMPLES_SHOWN

    _port = arg_type(int, lambda v: 0 <= v <= 65535, "a port in [0, 65535]")
    _speed = arg_type(float, lambda v: 0.05 <= v <= 20.0, "a number in [0.05, 20]")
    _seed = arg_type(int, lambda v: 0 <= v <= 2**32 - 1, "an integer in [0, 2^32 - 1]")
    _shown = arg_type(int, lambda v: 1 <= v <= MAX_SAMPLES_SHOWN, f"an integer in [1, {MAX_SAMPLES_SHOWN}]")

    parser.add_argument("--course", required=True, help="a name from sim/courses/ or a path to a course TOML")
    parser.add_argument("--planner", choices=PLANNERS, default="risk", help="the first lap's planner (default risk)")
    parser.add_argument("--port", type=_port, default=8080, help="TCP port (default 8080; 0: any free port)")
    parser.add_argument(
        "--host", default="127.0.0.1", help="address to bind (default 127.0.0.1; anything else is reachable by others)"
    )
    parser.add_argument("--speed", type=_speed, default=1.0, help="playback speed, simulated s per wall s (0.05..20)")
    parser.add_argument("--seed", type=_seed, default=0, help="noise seed of the first lap (lap k: seed + k)")
    parser.add_argument(
        "--planner-config",
        choices=tuple(PLANNER_PRESETS),
        default=DEFAULT_PRESET,
        help=f"planner preset (default {DEFAULT_PRESET})",
    )
    parser.add_argument(
        "--replan-period", type=_speed, default=1.0, help="seconds of simulated time between plans (default 1)"
    )
    parser.add_argument(
        "--samples", type=_shown, default=96, help=f"sampled trajectories drawn per plan (1..{MAX_SAMPLES_SHOWN})"
    )
    parser.add_argument("--laps", type=_shown, default=None, help="stop after this many laps (default: until Ctrl-C)")
    parser.add_argument(
        "--lighting",
        choices=LIGHTING,
        default="full",
        help="full: an environment map and shadows (default); simple: much cheaper in a software-rendered browser",
    )
    return parser


# ---------------------------------------------------------------------------- delegated commands
DELEGATED = {
    "collect": "train.collect",
    "train": "train.risk",
    "courses": "sim.courses.generate",
    "import-log": "train.logs",
    "render": "sim.experiments.render",
    "view": "sim.experiments.view",
}


DELEGATED_HELP = {
    "collect": "fly random trajectories in the simulator and record the tracking-error dataset (.npz)",
    "train": "fit and calibrate the risk models on a dataset and write their checkpoints",
    "courses": "procedural obstacle courses: generate one, list the families, plot a course",
    "import-log": "a flight log (CSV, PX4 ULog or ROS bag: commanded and measured states) as a training dataset (.npz)",
    "render": "a flown lap of an evaluation folder as a video (.mp4 or .gif), in MuJoCo's offscreen renderer",
    "view": "the closed loop live in a browser: a 3-D view over HTTP on 127.0.0.1 (the 'view' extra)",
}


#: delegated commands whose flags the CLI defines itself (the module runs them: ``run(args)``)
_OWN_ARGS = {"view": _add_view_args}


def build_parser() -> argparse.ArgumentParser:
    from torch_mppi._version import __version__

    ap = _Parser(
        prog="risk-mppi", description="Risk-aware waypoint MPPI for quadrotors: planner, simulator, risk models."
    )
    ap.add_argument("--version", action="version", version=f"risk-mppi {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)
    _add_evaluate_args(
        sub.add_parser("demo", help="the main job: closed-loop demo on paper_sim (shipped checkpoint)"), demo=True
    )
    _add_evaluate_args(sub.add_parser("evaluate", help="closed-loop laps of a course, several planners"))
    _add_benchmark_args(sub.add_parser("benchmark", help="every planner on every course of a generated suite"))
    _add_plan_args(
        sub.add_parser(
            "plan",
            help="plan once from a course's start and print the plan",
            description="Plan once from a course's start toward its first goal and print the waypoints, "
            "feasibility, clearance and cost terms.",
        )
    )
    pp = sub.add_parser("plot", help="redraw the figures of an evaluation folder from its saved series")
    pp.add_argument("--results", required=True, help="output folder of `risk-mppi evaluate`")
    pp.add_argument("--course", default=None, help="course name or path (default: the one in results.json)")
    for name, module in DELEGATED.items():
        p = sub.add_parser(name, help=DELEGATED_HELP[name], description=DELEGATED_HELP[name])
        try:
            _OWN_ARGS[name](p) if name in _OWN_ARGS else importlib.import_module(module).add_arguments(p)
        except (ImportError, AttributeError) as e:  # pragma: no cover - partial checkout
            p.set_defaults(_unavailable=f"{module} is not available ({e})")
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


def _main(argv) -> int:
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
        if args.command in ("demo", "evaluate"):
            return _run_evaluate(args, demo=args.command == "demo")
        if args.command == "benchmark":
            return _run_benchmark(args)
        if args.command == "plan":
            return _run_plan(args)
        if args.command == "plot":
            return _run_plot(args)
        run = importlib.import_module(DELEGATED[args.command]).run
        if args.command == "train":  # its --out folder, like evaluate's: one process at a time
            from sim.experiments.outdir import lock_output_dir

            with lock_output_dir(args.out):
                return int(run(args) or 0)
        return int(run(args) or 0)
    except UsageError as e:
        print(str(e), file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as e:  # evaluate's EvaluationInterrupted says what it kept
        print(f"risk-mppi: {e}" if str(e) else "risk-mppi: interrupted", file=sys.stderr)
        return 130
    except BaseException as e:  # noqa: BLE001 - the one place where every error becomes one line
        if os.environ.get("RISK_MPPI_DEBUG") or isinstance(e, SystemExit):
            raise
        code, line = describe_error(e)
        print(line, file=sys.stderr)
        return code


def describe_error(e: BaseException) -> tuple[int, str]:
    """``(exit code, one line)`` for an error that ended a command.

    Bad input is a ``ValueError`` raised at the public boundary (its message names the file or
    field) or an ``OSError`` on a file the user named (it carries the path): exit 2. A
    ``MemoryError`` is reported plainly (exit 1). Anything else -- a ``TypeError`` or
    ``RuntimeError`` from inner code, say -- is a bug of ours: exit 1, marked as an internal
    error, with ``RISK_MPPI_DEBUG=1`` for the traceback.
    """
    msg = " ".join(str(e).split())
    if isinstance(e, ValueError):
        return EXIT_USAGE, f"risk-mppi: error: {msg}"
    if isinstance(e, OSError) and (e.filename is not None or isinstance(e, (FileNotFoundError, PermissionError))):
        if e.filename is None:
            return EXIT_USAGE, f"risk-mppi: error: {e.strerror or msg}"
        return EXIT_USAGE, f"risk-mppi: error: {e.filename}: {e.strerror or msg}"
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


if __name__ == "__main__":
    sys.exit(main())
