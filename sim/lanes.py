"""B independent vehicles in one simulator, each flown exactly as a simulator of one would fly it.

:class:`LaneBatch` is a :class:`sim.fly.QuadrotorBatch` whose vehicles ("lanes") are bit for bit
what ``QuadrotorBatch(1, seed=seeds[b])`` flies with the same references: the lockstep runner
(:mod:`sim.loop.lockstep`) flies many closed-loop flights in it.

Why a batch of B is not B batches of one (found by comparing them, ``tests/test_lockstep.py``):
the step loop is elementwise over vehicles and its reductions (``sum(0)`` over components) add in
the same order for any B, but three things are not:

* **matrix products**: the reference (the spline basis times the coefficients,
  :meth:`sim.reference.SplineReference.derivatives_cm`), the controller's mixing
  (:meth:`sim.controller.LeeKernel.mix`) and the motors' wrench
  (:meth:`sim.vehicle.MotorModel.wrench_cm`) are BLAS products whose kernel, and so whose
  rounding (1e-16), depends on B; here each lane's product is the one-vehicle product;
* **one noise generator per batch**: odometry noise is drawn in ``(block, 6, B)`` blocks from one
  generator, so a vehicle's stream depends on B; here each lane draws its own ``(256, 6, 1)``
  blocks (the one-vehicle block) from its own generator (:class:`LaneOdometry`);
* **one reference clock**: a batch's references all start at one control step; here each lane's
  reference starts when it is set (:meth:`LaneBatch.set_lane_reference`).

Not covered (ValueError): real contacts (``physical=True``: MuJoCo solves every vehicle's contacts
in one constraint problem) and turbulence (its streams are seeded per batch).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from torch_mppi import validate

from .controller import LeeKernel
from .fly import QuadrotorBatch, Recording
from .reference import SplineReference
from .sensors import Odometry
from .vehicle import MotorModel

__all__ = ["LaneBatch", "LaneOdometry", "LaneReference", "LANE_BLOCK", "CHUNK", "joined"]

#: noise measurements per block of one lane: what ``Odometry`` draws for one vehicle
LANE_BLOCK = 256
#: control steps per chunk of a one-vehicle simulator's ``advance`` (``sim.fly``'s rule for B = 1)
CHUNK = 500


def _columns(M: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``M @ X`` computed column by column, each as the one-column product."""
    out = np.empty((M.shape[0], X.shape[1]))
    for b in range(X.shape[1]):
        out[:, b : b + 1] = M @ np.ascontiguousarray(X[:, b : b + 1])
    return out


def joined(pieces: list[Recording], events) -> Recording:
    """The recording of consecutive advances, as one advance over them all records it
    (``events``: those since the first began, as they stand now)."""
    cat = lambda name, axis: np.concatenate([getattr(r, name) for r in pieces], axis=axis)  # noqa: E731
    return Recording(
        cat("t", 0),
        cat("pos", 1),
        cat("vel", 1),
        cat("quat", 1),
        cat("commanded_pos", 1),
        cat("commanded_vel", 1),
        cat("distance", 1),
        tuple(events),
        pieces[-1].diverged,
    )


class LaneKernel(LeeKernel):
    """:class:`~sim.controller.LeeKernel` whose mixing is each vehicle's one-vehicle product."""

    def mix(self, w: np.ndarray) -> np.ndarray:
        return _columns(self.allocation_inv, w)


class LaneMotors(MotorModel):
    """:class:`~sim.vehicle.MotorModel` whose wrench is each vehicle's one-vehicle product."""

    def wrench_cm(self) -> np.ndarray:
        return _columns(self.allocation, self.thrust_cm)


class LaneOdometry(Odometry):
    """:class:`~sim.sensors.Odometry` with one generator per vehicle (``rngs``), each drawing the
    blocks a one-vehicle odometry draws."""

    def __init__(self, noise, B: int, control_rate: float, rngs: Sequence[np.random.Generator]):
        super().__init__(noise, B, control_rate, rngs[0], block=LANE_BLOCK)
        self.rngs = list(rngs)

    def noise_block(self, n: int) -> np.ndarray:
        return np.concatenate([r.standard_normal((n, 6, 1)) for r in self.rngs], axis=2)

    def lane_noise_state(self, b: int) -> dict:
        """Lane ``b``'s :meth:`~sim.sensors.Odometry.noise_state` as one vehicle's."""
        s = self.noise_state()
        lane = lambda a: None if a is None else np.ascontiguousarray(a[..., b : b + 1])  # noqa: E731
        rbuf = None if s["rbuf"] is None else tuple(lane(a) for a in s["rbuf"])
        return {
            "rng": self.rngs[b].bit_generator.state,
            "tbuf": lane(s["tbuf"]),
            "ti": s["ti"],
            "rbuf": rbuf,
            "ri": s["ri"],
        }


class _Steps:
    """The control steps of a chunk (what :meth:`LaneReference.basis` hands the step loop),
    sliced along the steps as a basis would be."""

    def __init__(self, steps: np.ndarray):
        self.steps = steps

    def __getitem__(self, index) -> _Steps:
        return _Steps(self.steps[index[1]])


class LaneReference:
    """The references of B lanes, one :class:`~sim.reference.SplineReference` of one vehicle each
    (its own coefficients, segment duration and start step); the interface of one of B.

    A one-vehicle simulator evaluates its reference in chunks of :data:`CHUNK` steps from the
    start of each ``advance`` call, one matrix product per chunk, and a product's rounding
    depends on its number of rows. So each lane is told its *window* (:meth:`set_window`: the
    start step and length of the one-vehicle ``advance`` call being flown) and every value is
    taken from the chunk product the one-vehicle simulator computes (cached per lane)."""

    def __init__(self, B: int, dt: float):
        self.B, self.dt = B, dt
        self.lanes = [SplineReference(1, dt) for _ in range(B)]
        self.windows: list[tuple[int, int] | None] = [None] * B
        self._cache: list[dict] = [{} for _ in range(B)]

    def set(self, c: np.ndarray, T: float, start: int) -> None:
        for b in range(self.B):
            self.set_lane(b, c[b : b + 1], T, start)

    def set_lane(self, b: int, c: np.ndarray, T: float, start: int) -> None:
        """Lane ``b``'s trajectory ``c (1, P, 6, 3)``, from control step ``start``."""
        self.lanes[b].set(c, T, start)
        self._cache[b] = {}

    def set_window(self, b: int, start: int, n: int) -> None:
        """Lane ``b`` flies the one-vehicle ``advance`` of ``n`` steps from step ``start``."""
        if self.windows[b] != (start, n):
            self.windows[b], self._cache[b] = (start, n), {}

    def state_dict(self) -> dict:
        return {"lanes": [lane.state_dict() for lane in self.lanes]}

    def load_state_dict(self, state: dict) -> None:
        for b, s in enumerate(state["lanes"]):
            self.lanes[b].load_state_dict(s)
            self._cache[b] = {}

    def basis(self, steps: np.ndarray) -> _Steps:
        return _Steps(np.asarray(steps))

    def _chunk(self, b: int, j: int) -> np.ndarray:
        """Lane ``b``'s reference ``(5, 3, m + 1, 1)`` over chunk ``j`` of its window."""
        got = self._cache[b].get(j)
        if got is None:
            start, n = self.windows[b]
            c0 = start + j * CHUNK
            m = min(CHUNK, start + n - c0)
            lane = self.lanes[b]
            got = self._cache[b][j] = lane.derivatives_cm(lane.basis(np.arange(c0, c0 + m + 1)))
        return got

    def derivatives_cm(self, steps: _Steps) -> np.ndarray:
        """``(5, 3, m + 1, B)`` at the steps ``c0 .. c0 + m`` of a chunk: the values at
        ``c0 .. c0 + m - 1`` (the controller's) and at ``c0 + m`` (the record sample after the
        last step) from the lane's one-vehicle chunk that flies that step."""
        t = steps.steps
        out = np.empty((5, 3, len(t), self.B))
        owner = t.copy()
        owner[-1] = max(t[0], t[-1] - 1)  # the last value belongs to the step before it
        for b in range(self.B):
            start, _ = self.windows[b]
            j = (owner - start) // CHUNK
            for jj in np.unique(j):
                rows = np.flatnonzero(j == jj)
                out[:, :, rows, b] = self._chunk(b, int(jj))[:, :, t[rows] - (start + int(jj) * CHUNK), 0]
        return out

    def at(self, step: int) -> np.ndarray:
        out = np.empty((5, 3, self.B))
        for b, lane in enumerate(self.lanes):
            out[..., b : b + 1] = lane.at(step)
        return out


class LaneBatch(QuadrotorBatch):
    """``len(seeds)`` vehicles, vehicle ``b`` flown as ``QuadrotorBatch(1, seed=seeds[b], ...)``
    flies it (module doc); the other arguments are :class:`~sim.fly.QuadrotorBatch`'s. After
    construction every vehicle is where a new one-vehicle simulator is (hovering at the origin,
    one noise draw made)."""

    def __init__(self, seeds: Sequence[int], **kwargs):
        seeds = [validate.integer(s, "seed") for s in seeds]
        if not seeds:
            validate.fail("seeds", "at least one seed", seeds)
        if kwargs.get("physical"):
            validate.fail("physical", "False in lanes (real contacts are solved for all vehicles at once)", True)
        if kwargs.pop("seed", None) is not None or kwargs.pop("B", None) is not None:
            raise TypeError("LaneBatch takes seeds (one per vehicle), not B or seed")
        super().__init__(len(seeds), seed=seeds[0], **kwargs)
        if self.wind is not None and self.disturbance.turbulence != "none":
            validate.fail(
                "disturbance", "one without turbulence in lanes (its streams are per batch)", self.disturbance.name
            )
        B, p = self.B, self.params
        dist = self.disturbance
        motor_scale = dist.motor_scale if dist is not None and dist.has_motor_fault else None
        self._ref = LaneReference(B, self.dt)
        self.kernel = LaneKernel(p, self.gains, B)
        self.motors = LaneMotors(p, B, motor_scale)
        rngs = [np.random.default_rng(s) for s in seeds]
        self.odometry = LaneOdometry(self.odometry.noise, B, p.control_rate, rngs)
        self.reset(np.zeros((B, 3)))

    def set_lane_reference(self, b: int, coefficients, T: float) -> None:
        """Command lane ``b`` a new trajectory ``coefficients (1, P, 6, 3)`` from now (as
        :meth:`~sim.fly.QuadrotorBatch.set_reference` does for all)."""
        c = validate.array(coefficients, "coefficients", (1, None, 6, 3))
        self._ref.set_lane(b, c, validate.number(T, "T", positive=True), self.step_count)

    def lane_noise_state(self, b: int) -> dict:
        """Lane ``b``'s odometry noise as one vehicle's (:meth:`LaneOdometry.lane_noise_state`)."""
        return self.odometry.lane_noise_state(b)

    def set_window(self, b: int, start: int, n: int) -> None:
        """Lane ``b`` flies a one-vehicle ``advance`` of ``n`` control steps from step ``start``
        (:class:`LaneReference`); batch advances may cut it anywhere."""
        self._ref.set_window(b, int(start), int(n))

    def advance(self, duration: float) -> Recording:
        """:meth:`~sim.fly.QuadrotorBatch.advance`, flown in pieces that end at every lane's chunk
        boundaries (a record sample at a boundary and the control step there read different
        chunk products); a lane whose window does not cover these steps flies them as one
        window of its own."""
        n = int(round(validate.number(duration, "duration", nonneg=True) / self.dt))
        s0, e0 = self.step_count, len(self.events)
        cuts = {s0 + n}
        for b, w in enumerate(self._ref.windows):
            if w is None or not w[0] <= s0 or s0 + n > w[0] + w[1]:
                self._ref.set_window(b, s0, n)
                w = (s0, n)
            cuts.update(range(w[0] + CHUNK * ((s0 - w[0]) // CHUNK + 1), s0 + n, CHUNK))
        pieces, at = [], s0
        for cut in sorted(cuts):
            pieces.append(super().advance((cut - at) * self.dt))
            at = cut
        return pieces[0] if len(pieces) == 1 else joined(pieces, self.events[e0:])
