"""Where a suite's wall time goes (issue 31, item 1; JSON output, never a timed test).

Flies a small suite-like workload -- ``--courses`` courses of the ``dev`` split, every planner of
``--planners``, ``--laps`` laps, each course through
:func:`sim.experiments.evaluate.evaluate_spec` with an output folder (so the files are written
as a suite writes them) -- with timers wrapped around the public functions of each phase, and
splits the wall time by *exclusive* time (a timer's children are subtracted from it):

* ``sim.mujoco``: ``mujoco.mj_step1`` / ``mj_step2`` (physics);
* ``sim.odometry`` (:meth:`sim.sensors.Odometry.update_cm`), ``sim.controller``
  (:class:`sim.controller.LeeKernel`: ``commands``, ``prepare``, ``feedforward``),
  ``sim.reference`` (:class:`sim.reference.SplineReference`), ``sim.clearance`` (the world's
  signed distance of the vehicle sphere, the contact monitor and the record minima) and
  ``sim.other`` (the rest of :meth:`sim.fly.QuadrotorBatch.advance`: the step loop itself);
* ``plan.mppi`` (the MPPI iterations), ``plan.exact_check``
  (:meth:`torch_mppi.safety.SafetyCheck.first_feasible`), ``plan.recovery`` (the ladder, less
  its checks), ``plan.goal_field`` (the geodesic cost-to-go, cached per goal),
  ``plan.warm_starts`` (building and pricing the warm-start candidates), ``plan.context`` (the
  plan context and its cost), ``plan.fixed`` (the rest of
  :meth:`~torch_mppi.planner.MPPIPlanner.plan`: inputs, the result) and ``loop.bound`` (the bound and tube the
  loop asks for after each plan);
* ``loop.recording``: the rest of :func:`sim.loop.closed_loop.run_closed_loop` (goals, laps,
  segments, their labels, the series);
* ``setup``: course generation and planner construction; ``io``: the rest of ``evaluate_spec``
  (``results.json``, series, replays).

The timers cost about a microsecond per call (some 10^5 calls per simulated minute), so the
total is a little above an uninstrumented run; ``--bare`` also times the same workload without
them. Usage::

    PYTHONPATH=. python benchmarks/profile_suite.py [--courses 2] [--laps 1]
        [--planners risk,no-risk,vmax-linear,inflate] [--bare] [--out docs/results/issue31/profile.json]
"""

from __future__ import annotations

import argparse
import functools
import platform
import sys
import tempfile
import time
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


class Timers:
    """Exclusive wall time per phase: a stack of running timers, each charged its own time less
    its children's."""

    def __init__(self):
        self.total: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self.stack: list[list] = []  # [name, start, children]

    def wrap(self, name: str, fn):
        @functools.wraps(fn)
        def timed(*args, **kwargs):
            entry = [name, time.perf_counter(), 0.0]
            self.stack.append(entry)
            try:
                return fn(*args, **kwargs)
            finally:
                spent = time.perf_counter() - entry[1]
                self.stack.pop()
                self.total[name] = self.total.get(name, 0.0) + spent - entry[2]
                self.calls[name] = self.calls.get(name, 0) + 1
                if self.stack:
                    self.stack[-1][2] += spent

        return timed

    def patch(self, owner, attr: str, name: str) -> None:
        setattr(owner, attr, self.wrap(name, getattr(owner, attr)))

    def inside(self, *names: str) -> bool:
        return any(e[0] in names for e in self.stack)


def instrument(timers: Timers) -> None:
    """Wrap the phases' public functions (module doc)."""
    import mujoco

    import sim.fly as fly
    import sim.loop.closed_loop as loop
    import torch_mppi.planner as planner
    from sim.controller import LeeKernel
    from sim.fly import ClearanceWindow, ContactMonitor, QuadrotorBatch
    from sim.reference import SplineReference
    from sim.sensors import Odometry
    from torch_mppi.safety import SafetyCheck
    from torch_mppi.warm_start import WarmStarts
    from torch_mppi.world import World

    shim = types.SimpleNamespace(**{k: getattr(mujoco, k) for k in dir(mujoco) if not k.startswith("__")})
    shim.mj_step1 = timers.wrap("sim.mujoco", mujoco.mj_step1)
    shim.mj_step2 = timers.wrap("sim.mujoco", mujoco.mj_step2)
    fly.mujoco = shim
    timers.patch(QuadrotorBatch, "advance", "sim.other")
    timers.patch(Odometry, "update_cm", "sim.odometry")
    for attr in ("commands", "prepare", "feedforward"):
        timers.patch(LeeKernel, attr, "sim.controller")
    for attr in ("basis", "derivatives_cm"):
        timers.patch(SplineReference, attr, "sim.reference")
    timers.patch(ContactMonitor, "update", "sim.clearance")
    timers.patch(ClearanceWindow, "take", "sim.clearance")
    signed = World.signed_distance

    @functools.wraps(signed)
    def signed_distance(self, *args, **kwargs):  # the simulator's calls only (the planner's are its own)
        if timers.inside("sim.other"):
            return timers.wrap("sim.clearance", signed)(self, *args, **kwargs)
        return signed(self, *args, **kwargs)

    World.signed_distance = signed_distance
    timers.patch(planner.MPPIPlanner, "plan", "plan.fixed")
    timers.patch(planner, "mppi", "plan.mppi")
    timers.patch(planner, "anytime_mppi", "plan.mppi")
    timers.patch(planner, "recover", "plan.recovery")
    timers.patch(planner.MPPIPlanner, "cost_to_go", "plan.goal_field")
    timers.patch(WarmStarts, "candidates", "plan.warm_starts")
    timers.patch(planner, "pick", "plan.warm_starts")
    timers.patch(planner.MPPIPlanner, "plan_cost", "plan.context")
    timers.patch(planner.MPPIPlanner, "context", "plan.context")
    timers.patch(SafetyCheck, "first_feasible", "plan.exact_check")
    timers.patch(planner.MPPIPlanner, "bound", "loop.bound")
    timers.patch(planner.MPPIPlanner, "tube", "loop.bound")
    import sim.experiments.evaluate as ev

    timers.patch(loop, "run_closed_loop", "loop.recording")
    ev.run_closed_loop = loop.run_closed_loop  # evaluate holds its own reference


def workload(courses: list, planners: list, laps: int, out: Path, timers: Timers | None) -> float:
    """Fly every planner on every course (evaluate_spec into ``out``); returns the wall time [s]."""
    import sim.experiments.evaluate as ev
    from sim.courses.generate import generate_course
    from sim.experiments.spec import RunSpec
    from sim.experiments.suite import course_noise_seed
    from sim.loop.closed_loop import ClosedLoopConfig
    from torch_mppi.planner import PlannerConfig

    run = ev.evaluate_spec if timers is None else timers.wrap("io", ev.evaluate_spec)
    make = generate_course if timers is None else timers.wrap("setup", generate_course)
    if timers is not None and not hasattr(ev.make_planner, "__wrapped__"):
        ev.make_planner = timers.wrap("setup", ev.make_planner)
    t0 = time.perf_counter()
    for family, cseed, difficulty in courses:
        course = make(family, cseed, difficulty)
        seed = course_noise_seed(0, family, cseed)
        spec = RunSpec(course, ClosedLoopConfig(laps=laps), PlannerConfig.fast(), {}, seed)
        run(spec, planners, out=out / f"{family}-{cseed}", figures=False)
    return time.perf_counter() - t0


def table(timers: Timers, wall: float) -> list[dict]:
    rows = [{"phase": k, "s": v, "share": v / wall, "calls": timers.calls[k]} for k, v in timers.total.items()]
    rows.sort(key=lambda r: -r["s"])
    return rows


def markdown(doc: dict) -> str:
    lines = [
        "# Where a suite's wall time goes (issue 31, item 1)",
        "",
        f"Command: `{doc['command']}`",
        "",
        f"Workload: {doc['workload']}. Machine: {doc['machine']}; {doc['note']}",
        "",
        f"Instrumented wall time {doc['wall_s']:.1f} s"
        + (f" (uninstrumented: {doc['bare_wall_s']:.1f} s)." if doc.get("bare_wall_s") else "."),
        "",
        "| phase | s | share | calls |",
        "|---|---:|---:|---:|",
    ]
    lines += [f"| {r['phase']} | {r['s']:.2f} | {100 * r['share']:.1f} % | {r['calls']} |" for r in doc["phases"]]
    g = doc["groups"]
    lines += ["", "By group: " + ", ".join(f"{k} {100 * v / doc['wall_s']:.1f} %" for k, v in g.items()), ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--courses", type=int, default=2, help="courses of the dev split (one family after another)")
    ap.add_argument("--laps", type=int, default=1)
    ap.add_argument("--planners", default="risk,no-risk,vmax-linear,inflate")
    ap.add_argument("--families", default="gates,forest,city,corridor")
    ap.add_argument("--bare", action="store_true", help="also time the workload uninstrumented")
    ap.add_argument("--out", default=str(ROOT / "docs" / "results" / "issue31" / "profile.json"))
    args = ap.parse_args(argv)

    import torch

    from risk_models.files import write_json_atomic, write_text_atomic
    from sim.courses.generate import suite_courses

    torch.set_num_threads(1)
    families = [f for f in args.families.split(",") if f]
    courses = suite_courses("dev", 1 + (args.courses - 1) // len(families), None, families)
    courses = sorted(courses, key=lambda c: c[1])[: args.courses]  # one per family first
    planners = [p for p in args.planners.split(",") if p]
    doc: dict = {
        "command": "PYTHONPATH=. python benchmarks/profile_suite.py " + " ".join(argv or sys.argv[1:]),
        "workload": f"{len(courses)} dev courses {[f'{f}-{s}' for f, s, _ in courses]} x {args.laps} lap(s) x "
        f"planners {planners}, PlannerConfig.fast, default loop (paused, 1 s period), evaluate_spec into a folder",
        "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch thread",
        "note": "measured on 2 shared cores under load (another process busy)",
    }
    with tempfile.TemporaryDirectory() as d:
        if args.bare:
            doc["bare_wall_s"] = workload(courses, planners, args.laps, Path(d) / "bare", None)
        timers = Timers()
        instrument(timers)
        wall = workload(courses, planners, args.laps, Path(d) / "timed", timers)
    doc["wall_s"] = wall
    doc["untimed_s"] = wall - sum(timers.total.values())
    doc["phases"] = table(timers, wall)
    groups: dict[str, float] = {}
    for r in doc["phases"]:
        groups[r["phase"].split(".")[0]] = groups.get(r["phase"].split(".")[0], 0.0) + r["s"]
    doc["groups"] = groups
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out, doc)
    write_text_atomic(out.with_suffix(".md"), markdown(doc))
    print(markdown(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
