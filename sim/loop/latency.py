"""When a new plan takes over in the closed loop: the planner's latency in simulated time.

Paused (the paper's loop): simulated time stops while planning, a plan takes over at once.

Real time (``ClosedLoopConfig.realtime``): time does not pause. A replan that starts at ``t``
with latency ``L`` (``latency_s``, rounded up to whole control periods; ``None``: the plan's
measured wall time) is made from the state predicted for ``t + L`` on the *current* plan
(latency compensation); the vehicle flies the current plan until ``t + L`` and the new plan takes
over then (its reference time 0 is ``t + L``), so with a fixed latency the commanded reference is
continuous at every takeover. The next replan starts at ``t + replan_period``, or when this one
finishes if ``L >= replan_period``. ``latency_s = 0`` is exactly the paused loop. With the
measured latency the prediction uses the previous plan's measured latency (0 for the first plan
of a run); a plan that takes longer than that takes over when it is finished (a *late* plan,
counted: the reference may jump there). Such runs depend on the machine's speed and load and are
**not reproducible**; a fixed ``latency_s`` is (``ClosedLoopConfig.reproducible``).
"""

from __future__ import annotations

import math

__all__ = ["Latency", "steps"]


def steps(seconds: float, dt: float) -> int:
    """``seconds`` in whole control periods ``dt``, rounded up (a plan cannot take over before
    it exists; 1e-9 s tolerance)."""
    return max(0, int(math.ceil(seconds / dt - 1e-9)))


class Latency:
    """The latency model of one run (module doc).

    Args:
        realtime, latency_s: ``ClosedLoopConfig``'s fields; ``dt``: the control period [s].
    """

    def __init__(self, realtime: bool, latency_s: float | None, dt: float):
        self.dt = dt
        #: the plan's measured wall time is its latency (real time, ``latency_s=None``)
        self.measured = realtime and latency_s is None
        # steps of a fixed latency (0 paused), or None: measured
        self._fixed = 0 if not realtime else (None if latency_s is None else steps(latency_s, dt))
        self.estimate = 0  # steps: the latency the next measured-latency plan is predicted for

    def state_dict(self) -> dict:
        return {"estimate": self.estimate}

    def load_state_dict(self, state: dict) -> None:
        self.estimate = int(state["estimate"])

    def lead(self) -> int:
        """Control steps the current plan is flown before a new plan can take over."""
        return self._fixed if self._fixed is not None else self.estimate

    def observe(self, wall_s: float) -> int:
        """(measured latency) The steps a plan of wall time ``wall_s`` needs; the next plan is
        predicted to need as many."""
        need = steps(wall_s, self.dt)
        self.estimate = need
        return need
