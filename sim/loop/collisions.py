"""Collision events of a closed-loop run on the run's one clock, across resets.

The simulator keeps deepening an ongoing contact's event, so events are referred to as
``(epoch, index into the simulator's event list of that epoch, clock offset)`` and read when
needed; a reset starts a new epoch (the ending epoch's final list is kept). Each event carries
its penetration ``depth`` (final: taken from the simulator's event list when read).
"""

from __future__ import annotations

from dataclasses import asdict, replace

from ..fly import CollisionEvent

__all__ = ["CollisionLog"]


class CollisionLog:
    """The run's collision events; ``sim`` is the :class:`~sim.fly.QuadrotorBatch` flown."""

    def __init__(self, sim):
        self.sim = sim
        self.epochs: list[list[CollisionEvent]] = []  # the final lists of ended epochs
        self.pending: list[tuple[int, int, float]] = []  # recorded, not yet given to a lap

    def state_dict(self) -> dict:
        """The ended epochs' events (as dicts) and the pending references (copies)."""
        return {"epochs": [[asdict(e) for e in ep] for ep in self.epochs], "pending": list(self.pending)}

    def load_state_dict(self, state: dict) -> None:
        self.epochs = [[CollisionEvent(**e) for e in ep] for ep in state["epochs"]]
        self.pending = [tuple(r) for r in state["pending"]]

    def advance(self, duration: float, offset: float):
        """Fly ``duration`` [s] (clock offset ``offset``); its events wait for their lap.
        Returns the simulator's recording."""
        epoch, n0 = len(self.epochs), len(self.sim.events)
        rec = self.sim.advance(duration)
        self.pending.extend((epoch, i, offset) for i in range(n0, len(self.sim.events)))
        return rec

    def new_epoch(self) -> None:
        """The simulator is about to be reset: keep the final depths of the ending epoch."""
        self.epochs.append(list(self.sim.events))

    def event(self, ref: tuple[int, int, float]) -> CollisionEvent:
        """The event ``ref`` as it stands now, on the run's clock."""
        epoch, i, offset = ref
        events = self.epochs[epoch] if epoch < len(self.epochs) else self.sim.events
        e = events[i]
        return replace(e, time=e.time + offset)

    def take_until(self, t_end: float) -> list[tuple[int, int, float]]:
        """The pending events up to ``t_end`` (laps partition one clock), removed from pending."""
        n = sum(1 for r in self.pending if self.event(r).time <= t_end + 1e-9)
        refs, self.pending = self.pending[:n], self.pending[n:]
        return refs
