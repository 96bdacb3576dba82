"""Online recalibration of the bound in flight (``ClosedLoopConfig.calibration="adaptive"``).

The planner's risk estimator is wrapped in a fresh :class:`risk_models.AdaptiveConformal` for the
run, handed to a planner built for it (:meth:`torch_mppi.planner.MPPIPlanner.with_risk`: the
caller's planner is not changed). Every executed segment, when it ends, updates the offset from
whether its ``d_flown`` exceeded its ``d_hat`` (the bound its plan was made with, offset
included), and every plan made after that uses the new offset (its cost and its stop-clearance
bound, which the planner derives from the estimator). A segment ends when the next plan takes
over. In the paused loop (and real time with ``latency_s = 0``) nothing is flown while planning,
so the segment's outcome is known when the plan that ends it starts: the update is made then, and
that plan already uses it (it is undone if the plan is not sent, a stall: the segment then goes on
and is counted when it really ends). In real time with a latency the segment ends after its
successor was planned: that plan uses the offset before the update (one segment of lag). The
offset after each update is recorded per lap (``LapMetrics.adaptive_offset_m``), the final state
in ``ClosedLoopResult.calibration``.
"""

from __future__ import annotations

from risk_models.adaptive import AdaptiveConformal

__all__ = ["Recalibrator"]


class Recalibrator:
    """The adaptive calibration of one run; with ``adaptive=None`` every step is a no-op.

    Args:
        adaptive: the run's :class:`~risk_models.AdaptiveConformal` (the planner's estimator).
        early: updates may be made when the next plan starts (nothing is flown while planning:
            not with the measured latency).
    """

    def __init__(self, adaptive: AdaptiveConformal | None, early: bool):
        self.adaptive, self._early = adaptive, early
        self.counted = None  # the open segment whose update was made early

    @classmethod
    def for_run(cls, planner, config):
        """``(planner, recalibrator)`` for a run of ``config`` (a ``ClosedLoopConfig``): with
        adaptive calibration and a risk estimator, a planner with the estimator wrapped."""
        early = not (config.realtime and config.latency_s is None)
        if config.calibration != "adaptive" or planner.risk is None:
            return planner, cls(None, early)
        adaptive = AdaptiveConformal(
            planner.risk,
            alpha=config.calibration_alpha,
            gamma=config.calibration_gamma,
            variant=config.calibration_variant,
        )
        return planner.with_risk(adaptive), cls(adaptive, early)

    def lap_offsets(self) -> list | None:
        """A new lap's list of offsets (``None`` without adaptive calibration)."""
        return [] if self.adaptive is not None else None

    def segment_closed(self, segment, record: dict | None, offsets: list | None) -> None:
        """``segment`` ended (``record``: its record, None if it lasted no time): one update from
        its ``d_flown`` and ``d_hat`` unless it was made early; the offset goes to ``offsets``."""
        counted, self.counted = segment is self.counted, None
        a = self.adaptive
        if a is None or record is None or record["d_hat"] is None:
            return
        if not counted:
            self._update(record)
        offsets.append(float(a.offset))

    def _update(self, record: dict) -> None:
        """One update on the window score the bound is calibrated on (the window inside the tube
        it was planned with: ``tube_excess <= 0``), not v0.3's symmetric ``d_flown``."""
        a = self.adaptive
        if a.gamma is not None or a.variant == "ratio" or record["d_hat"] > 0:  # a zero first bound sets no gamma
            excess = record.get("tube_excess")
            if excess is None:  # no path recorded: the window label is unknown
                excess = record["d_flown"] - record["d_hat"]
            a.update_window(excess, record["d_hat"])

    def early(self, segment, lead: int, now: float, ends) -> dict | None:
        """Update from the open ``segment`` as it ends if the plan about to be made takes over
        now (``lead == 0``, module doc); ``ends()``: its exact commanded / flown end points.
        Returns what undoes it (:meth:`undo`), or None."""
        if (
            self.adaptive is None
            or lead
            or not self._early
            or segment is None
            or segment.info["d_hat"] is None
            or now - segment.t0 <= 1e-9
        ):
            return None
        undo = self.adaptive.snapshot()
        self._update(segment.record(now, ends()))
        self.counted = segment
        return undo

    def undo(self, snapshot: dict | None) -> None:
        """The plan was not sent: the segment goes on, its early update is undone."""
        if snapshot is not None:
            self.adaptive.restore(snapshot)
            self.counted = None

    def state_dict(self, segment) -> dict:
        """The calibration's state (:meth:`risk_models.AdaptiveConformal.snapshot`) and whether the
        open ``segment`` was counted early (for the closed loop's checkpoints)."""
        snapshot = None if self.adaptive is None else self.adaptive.snapshot()
        return {"adaptive": snapshot, "counted": segment is not None and self.counted is segment}

    def load_state_dict(self, state: dict, segment) -> None:
        """Back to a :meth:`state_dict`; ``segment``: the restored open segment."""
        if (state["adaptive"] is None) != (self.adaptive is None):
            raise ValueError("a flight state with adaptive calibration does not fit a run without it, or back")
        if self.adaptive is not None:
            self.adaptive.restore(state["adaptive"])
        self.counted = segment if state["counted"] else None

    def state(self) -> dict | None:
        return None if self.adaptive is None else self.adaptive.state()
