"""Many closed-loop flights of one course in one simulator batch: flights in lockstep (issue 31).

:func:`run_flights` flies F independent flights -- each its own planner and noise seed, e.g. the
planners of a run times its seeds -- with one :class:`sim.lanes.LaneBatch` of F vehicles. Each
flight is :func:`~sim.loop.closed_loop.run_closed_loop` itself (its laps, resets, collisions,
stalls, recalibration and records are its own), flown against a vehicle of the batch instead of
a simulator of its own (``run_closed_loop(simulator=...)``), so every result is **bit for bit**
the serial one for the same planner and seed (``tests/test_lockstep.py``):

* the batch flies each lane as a one-vehicle simulator would (:mod:`sim.lanes`: per-lane noise
  generators, one-column products, per-lane reference chunks);
* each flight runs in a thread of its own, and only one runs at a time (a baton): a flight runs
  until it asks its vehicle to fly ``n`` control steps, then waits; when every flight in the batch
  waits, the batch flies the fewest steps any of them asked for, and the flights whose request is
  complete get their recordings (the pieces joined) and go on. So at each replanning instant the
  flights that replan do so (one after the other, each with its own planner), and in real time
  with latency each flight takes over its plan at its own time;
* a flight that finishes stays in the batch, frozen in effect (its vehicle flies on, nobody reads
  it); a flight whose lap fails (timeout, divergence) is put back at the start by a reset: it then
  leaves the batch and flies on alone in a one-vehicle simulator
  (:func:`~sim.loop.closed_loop.one_vehicle`) that continues its noise stream exactly, the others
  undisturbed.

Per-lap flight state (``on_checkpoint``): a flight's state is captured as in the serial loop
(:func:`sim.loop.flight_state.capture`), its simulator part being the lane's state as the one-vehicle
simulator's (:meth:`sim.lanes.LaneBatch.lane_state_dict`), so a state saved in lockstep resumes in
either mode, and one saved serially resumes here. A flight resumed from a state (``resume``) flies
alone (a one-vehicle simulator continuing it: the batch shares one clock, a resumed flight has its
own), the flights that start afresh share the batch.

Not in lockstep (flown one after the other by :func:`run_flights`, same results): real contacts
(``physical``, :class:`sim.lanes.LaneBatch`). Wind and turbulence fly in the batch, each lane its
one-vehicle stream.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np

from torch_mppi import validate
from torch_mppi.planner import MPPIPlanner

from ..courses import Course
from ..fly import Recording, VehicleState
from ..lanes import LaneBatch, joined
from .closed_loop import (
    MAX_RUN_SEED,
    ClosedLoopConfig,
    ClosedLoopResult,
    LapMetrics,
    one_vehicle,
    run_closed_loop,
    simulator_options,
)

__all__ = ["run_flights", "lockstep_refusal"]

_COORDINATOR = -1
_ABORT = -2  # the run was interrupted: every waiting flight ends


class _Aborted(Exception):
    """A flight thread ends because the run was interrupted (never seen by the caller)."""


def lockstep_refusal(config: ClosedLoopConfig) -> str | None:
    """Why flights of ``config`` cannot share a batch (None: they can)."""
    if config.physical:
        return "real contacts (physical) are solved for all vehicles of a batch at once"
    return None


def _lane(rec: Recording, b: int) -> Recording:
    """Vehicle ``b``'s part of a batch recording (its events are the caller's)."""
    one = lambda a: a[b : b + 1]  # noqa: E731
    return Recording(
        rec.t,
        one(rec.pos),
        one(rec.vel),
        one(rec.quat),
        one(rec.commanded_pos),
        one(rec.commanded_vel),
        one(rec.distance),
        (),
        one(rec.diverged),
    )


class _Vehicle:
    """A flight's vehicle: lane ``b`` of the fleet's batch, with the interface of a one-vehicle
    :class:`~sim.fly.QuadrotorBatch` (what the loop uses of it); after a reset a simulator of
    its own (:meth:`reset`)."""

    def __init__(self, fleet: _Fleet, b: int, course: Course, config: ClosedLoopConfig, seed: int):
        self.fleet, self.b, self.course, self.config, self.seed = fleet, b, course, config, seed
        self.alone = None  # the flight's own simulator once it left the batch
        self.dt = fleet.sim.dt
        self.placed = False

    def _cut(self, s: VehicleState) -> VehicleState:
        b = self.b
        return VehicleState(s.pos[b : b + 1], s.vel[b : b + 1], s.quat[b : b + 1], s.omega[b : b + 1])

    @property
    def time(self) -> float:
        return (self.alone or self.fleet.sim).time

    @property
    def reference(self):
        if self.alone is not None:
            return self.alone.reference
        return self.fleet.sim.lane_reference(self.b)

    @property
    def state(self) -> VehicleState:
        return self.alone.state if self.alone is not None else self._cut(self.fleet.sim.state)

    @property
    def measurement(self) -> VehicleState:
        return self.alone.measurement if self.alone is not None else self._cut(self.fleet.sim.measurement)

    @property
    def diverged(self) -> np.ndarray:
        return self.alone.diverged if self.alone is not None else self.fleet.sim.diverged[self.b : self.b + 1]

    @property
    def events(self) -> list:
        if self.alone is not None:
            return self.alone.events
        return self.fleet.sim.lane_events(self.b)

    def reset(self, position, yaw=None) -> None:
        """The loop's first reset (to the course start) is the batch's own; a later one (a failed
        lap) moves the flight to a simulator of its own, its noise and turbulence streams carried over."""
        if not self.placed:
            self.placed = True
            start = np.asarray(self.course.start.position, float)[None]
            if self.fleet.sim.time == 0.0 and np.array_equal(np.asarray(position, float), start):
                return
        if self.alone is None:
            self.alone = one_vehicle(self.course, self.config, self.seed)
            self.alone.odometry.load_noise_state(self.fleet.sim.lane_noise_state(self.b))
            if self.alone.wind is not None:  # its turbulence stream goes on too
                self.alone.wind.load_state_dict(self.fleet.sim.lane_wind_state(self.b))
            self.fleet.leave(self.b)
        self.alone.reset(position, yaw)

    def set_reference(self, coefficients, T: float) -> None:
        if self.alone is not None:
            self.alone.set_reference(coefficients, T)
        else:
            self.fleet.sim.set_lane_reference(self.b, coefficients, T)

    def advance(self, duration: float) -> Recording:
        if self.alone is not None:
            # a flight alone never waits for the batch, so it holds the baton to its end: on an
            # interrupt it ends here, at the point where a flight in the batch would wait
            if self.fleet.aborted:
                raise _Aborted
            return self.alone.advance(duration)
        return self.fleet.fly(self.b, int(round(duration / self.dt)), len(self.events))

    def state_dict(self) -> dict:
        """The one-vehicle simulator's state of this flight (:meth:`sim.lanes.LaneBatch.lane_state_dict`)."""
        return self.alone.state_dict() if self.alone is not None else self.fleet.sim.lane_state_dict(self.b)

    def load_state_dict(self, state: dict) -> None:
        """Continue a saved flight: in a simulator of its own (the batch's clock is shared)."""
        alone = one_vehicle(self.course, self.config, self.seed)
        alone.load_state_dict(state)
        self.alone, self.placed = alone, True
        self.fleet.leave(self.b)


class _Fleet:
    """The batch and the baton (module doc)."""

    def __init__(self, course: Course, config: ClosedLoopConfig, seeds: Sequence[int]):
        F = len(seeds)
        self.sim = LaneBatch(seeds, **simulator_options(course, config))  # physical: refused before
        self.sim.reset(np.tile(np.asarray(course.start.position, float), (F, 1)), np.full(F, float(course.start.yaw)))
        self.cond = threading.Condition()
        self.turn = _COORDINATOR
        self.status = ["ready"] * F  # ready, waiting (for steps), alone, done
        self.want = [0] * F
        self.got: list[list[Recording]] = [[] for _ in range(F)]
        self.aborted = False

    def leave(self, b: int) -> None:
        self.status[b] = "alone"

    def fly(self, b: int, n: int, e0: int) -> Recording:
        """Flight ``b`` asks for ``n`` control steps (its vehicle had ``e0`` events): it waits
        until the batch has flown them, then gets its recording."""
        self.sim.set_window(b, self.sim.step_count, n)
        with self.cond:
            if self.aborted:  # the run is ending: this request is the flight's last point
                raise _Aborted
            self.want[b], self.status[b] = n, "waiting"
            self.turn = _COORDINATOR
            self.cond.notify_all()
            self.cond.wait_for(lambda: self.turn in (b, _ABORT))
            if self.turn == _ABORT:
                raise _Aborted
        pieces, self.got[b] = self.got[b], []
        rec = pieces[0] if len(pieces) == 1 else joined(pieces, pieces[-1].events)
        events = self.sim.lane_events(b)[e0:]
        return replace(rec, events=tuple(events))

    def give_turn(self, b: int) -> None:
        """Let flight ``b`` run until it waits for steps or ends."""
        with self.cond:
            self.turn = b
            self.cond.notify_all()
            self.cond.wait_for(lambda: self.turn in (_COORDINATOR, _ABORT))

    def step(self) -> bool:
        """Fly the batch the fewest steps a waiting flight asked for; False when none waits."""
        waiting = [b for b, s in enumerate(self.status) if s == "waiting"]
        if not waiting:
            return False
        m = min(self.want[b] for b in waiting)
        rec = self.sim.advance(m * self.sim.dt)
        for b in waiting:
            self.got[b].append(_lane(rec, b))
            self.want[b] -= m
            if self.want[b] == 0:
                self.status[b] = "ready"
        return True

    def run(self, flights: list[Callable[[], ClosedLoopResult]]) -> list[ClosedLoopResult]:
        results: list = [None] * len(flights)
        errors: list = [None] * len(flights)

        def body(b: int):
            with self.cond:
                self.cond.wait_for(lambda: self.turn in (b, _ABORT))
            try:
                if self.aborted:
                    raise _Aborted
                results[b] = flights[b]()
            except BaseException as e:  # handed to the caller below; a real error ends the others
                errors[b] = e
            with self.cond:
                self.status[b] = "done"
                if errors[b] is not None and not isinstance(errors[b], _Aborted):
                    self.aborted = True
                if self.aborted:
                    self.turn = _ABORT
                else:
                    self.turn = _COORDINATOR
                self.cond.notify_all()

        threads = [threading.Thread(target=body, args=(b,), daemon=True) for b in range(len(flights))]
        for t in threads:
            t.start()
        try:
            while not self.aborted:
                for b, s in enumerate(self.status):
                    if s in ("ready", "alone") and not self.aborted:
                        self.give_turn(b)
                if self.aborted or (not self.step() and all(s == "done" for s in self.status)):
                    break
        except BaseException:  # Ctrl-C here: the flight holding the baton finishes its turn, the rest end
            self.abort()
            raise
        for t in threads:
            t.join()
        for e in errors:
            if e is not None and not isinstance(e, _Aborted):
                raise e
        if self.aborted:  # pragma: no cover - an abort always has its error
            raise RuntimeError("lockstep flights ended without a result")
        return results

    def abort(self) -> None:
        """End every flight: the one running goes on to its next request (so a checkpoint it is
        writing is written whole), then each raises :class:`_Aborted` where it waits."""
        with self.cond:
            self.aborted = True
            try:
                self.cond.wait_for(lambda: self.turn in (_COORDINATOR, _ABORT), timeout=60.0)
            finally:  # a second Ctrl-C during the wait: every flight is still told to end
                self.turn = _ABORT
                self.cond.notify_all()


def _items(x, name: str, what: str, shown) -> list:
    """``x`` (a sequence, not a string or a mapping) as a list; ``ValueError`` naming ``name``
    (and ``shown``: the value or its type) otherwise."""
    if isinstance(x, (str, bytes, dict)):
        validate.fail(name, what, shown)
    try:
        return list(x)
    except TypeError:
        validate.fail(name, what, shown)


def _flights(planners, seeds, resume) -> tuple[list, list, list]:
    """:func:`run_flights`' ``planners``, ``seeds`` and ``resume`` checked, as lists of one entry
    per flight (``ValueError`` naming the argument)."""
    planners = _items(planners, "planners", "a sequence of MPPIPlanner", type(planners).__name__)
    if not planners:
        validate.fail("planners", "at least one planner", planners)
    for i, p in enumerate(planners):
        if not isinstance(p, MPPIPlanner):
            validate.fail(f"planners[{i}]", "an MPPIPlanner", type(p).__name__)
    F = len(planners)
    one_seed = isinstance(seeds, (int, np.integer)) and not isinstance(seeds, (bool, np.bool_))
    seeds = [seeds] * F if one_seed else _items(seeds, "seeds", f"an integer >= 0 or {F} of them", seeds)
    if len(seeds) != F:
        validate.fail("seeds", f"one seed or {F} (one per planner)", len(seeds))
    seeds = [validate.integer(s, "seed", min=0, max=MAX_RUN_SEED) for s in seeds]
    what = f"None or {F} flight states or None (one per planner)"
    resume = [None] * F if resume is None else _items(resume, "resume", what, type(resume).__name__)
    if len(resume) != F:
        validate.fail("resume", what, len(resume))
    return planners, seeds, resume


def run_flights(
    course: Course,
    planners: Sequence[MPPIPlanner],
    config: ClosedLoopConfig | None = None,
    seeds: Sequence[int] | int = 0,
    on_lap: Callable[[int, LapMetrics], None] | None = None,
    lockstep: bool = True,
    on_checkpoint: Callable[[int, dict], None] | None = None,
    resume: Sequence[dict | None] | None = None,
    batch: int | None = None,
    on_result: Callable[[int, ClosedLoopResult], None] | None = None,
    closed_loop: Callable[..., ClosedLoopResult] | None = None,
) -> list[ClosedLoopResult]:
    """Fly flight ``i`` = ``run_closed_loop(course, planners[i], config, seed=seeds[i])`` for
    every ``i``, in batches of at most ``batch`` flights (default: all in one; module doc);
    returns their results in order, each identical to the serial call's. ``seeds``: one per
    planner, or one for all (paired flights). ``on_lap(i, metrics)``, ``on_checkpoint(i, state)``:
    as ``run_closed_loop``'s, with the flight's index; ``resume``: one flight state or ``None``
    per flight (a resumed flight flies alone); ``on_result(i, result)``: as each flight ends.
    ``lockstep=False`` (or one flight, or a config :func:`lockstep_refusal` refuses) flies them
    one after the other (the callbacks called as there). ``closed_loop``: what each flight calls
    (default :func:`~sim.loop.closed_loop.run_closed_loop`; a wrapper of it, with its
    arguments, e.g. to instrument the flights)."""
    if not isinstance(course, Course):  # before a batch is built in its world
        validate.fail("course", "a sim.courses.Course", type(course).__name__)
    config = ClosedLoopConfig() if config is None else config
    if not isinstance(config, ClosedLoopConfig):
        validate.fail("config", "a ClosedLoopConfig or None", type(config).__name__)
    planners, seeds, resume = _flights(planners, seeds, resume)
    F = len(planners)
    batch = F if batch is None else validate.integer(batch, "batch", min=1)
    callbacks = (("on_lap", on_lap), ("on_checkpoint", on_checkpoint), ("on_result", on_result))
    for name, fn in (*callbacks, ("closed_loop", closed_loop)):
        if fn is not None and not callable(fn):
            validate.fail(name, "callable or None", fn)
    lockstep = validate.boolean(lockstep, "lockstep")
    bind = lambda fn, i: None if fn is None else (lambda x: fn(i, x))  # noqa: E731

    fly = run_closed_loop if closed_loop is None else closed_loop

    def flight(i: int, simulator=None) -> ClosedLoopResult:
        r = fly(
            course,
            planners[i],
            config,
            seed=seeds[i],
            on_lap=bind(on_lap, i),
            on_checkpoint=bind(on_checkpoint, i),
            resume=resume[i],
            simulator=simulator,
        )
        if on_result is not None:
            on_result(i, r)
        return r

    results: list = [None] * F
    fresh = [i for i in range(F) if resume[i] is None]
    together = lockstep and lockstep_refusal(config) is None
    groups = [fresh[k : k + batch] for k in range(0, len(fresh), batch)] if together else []
    groups = [g for g in groups if len(g) > 1]  # one flight flies alone (no lane overhead)
    for i in sorted(set(range(F)) - {i for g in groups for i in g}):
        results[i] = flight(i)
    for group in groups:
        fleet = _Fleet(course, config, [seeds[i] for i in group])
        vehicles = [_Vehicle(fleet, b, course, config, seeds[i]) for b, i in enumerate(group)]
        runs = [(lambda i=i, v=v: flight(i, simulator=lambda *_: v)) for i, v in zip(group, vehicles)]
        for i, r in zip(group, fleet.run(runs)):
            results[i] = r
    return results
