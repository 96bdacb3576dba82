"""Why a closed-loop plan was not flown as planned: every refusal on record.

A plan *stalls* when it cannot be sent (the vehicle flies its previous plan on, whose second
segment stops): it is infeasible (:attr:`torch_mppi.planner.PlanResult.feasible` is False) or
unplannable (the start state was rejected: no result, :func:`sim.loop.closed_loop.plan_or_none`).
A stalled plan's *failed* list (:func:`failed`) says why:

* the parts of the exact check it failed, in the order of :data:`torch_mppi.planner.CHECKS`
  (``"collision"``, ``"bound"``, ``"progress"``, ``"stop"``);
* ``["unplannable"]`` for no result;
* ``["other"]`` for an infeasible result that failed none of the checks (a planner that sets
  ``feasible`` itself; :class:`~torch_mppi.planner.MPPIPlanner` never makes one).

Its *primary reason* is the first entry. ``stalls_by_reason`` (:func:`by_reason`) counts the
stalls per primary reason, and ``"late"`` the late plans (real time, measured latency: plans
that took longer than the latency they were predicted for, so the vehicle flew its previous plan
beyond the replan instant; ``late_plans``). A late plan is *not* a stall unless it was also
refused: then it is counted under its primary reason as well as under ``"late"``. So the counts
of the keys other than ``"late"`` add up to ``stalls`` exactly, and ``"late"`` equals
``late_plans``.

The dicts hold **only the reasons that occurred** (``{}``: no stall and no late plan), keys in
the order of :data:`REASONS`. A result without the field (an older ``results.json``) gives
``None`` when added up (:func:`add`), never a guess.
"""

from __future__ import annotations

from collections.abc import Iterable

from torch_mppi.planner import CHECKS

__all__ = ["CHECKS", "UNPLANNABLE", "OTHER", "LATE", "STALL_REASONS", "REASONS", "failed", "by_reason", "add"]

UNPLANNABLE = "unplannable"
OTHER = "other"
LATE = "late"
#: a stall's possible primary reasons, in this order
STALL_REASONS = (*CHECKS, UNPLANNABLE, OTHER)
#: the keys of ``stalls_by_reason``, in this order
REASONS = (*STALL_REASONS, LATE)


def failed(result) -> list[str]:
    """Why a plan stalled: the checks ``result`` (a PlanResult) failed, in :data:`CHECKS` order;
    ``["unplannable"]`` for ``None``; ``["other"]`` for an infeasible result that failed none;
    ``[]`` for a feasible result (it does not stall)."""
    if result is None:
        return [UNPLANNABLE]
    if result.feasible:
        return []
    return list(result.failed_checks) or [OTHER]


def _ordered(counts: dict) -> dict:
    unknown = [k for k in counts if k not in REASONS]
    if unknown:
        raise ValueError(f"stalls_by_reason keys must be among {REASONS}, got {unknown}")
    return {k: int(counts[k]) for k in REASONS if counts.get(k)}


def by_reason(refusals: Iterable[dict], late: int) -> dict:
    """``stalls_by_reason`` of one lap: ``refusals`` its entries ``{"plan", "failed", "late"}``
    (a stalled plan has a non-empty ``failed``, counted under its first entry; a late plan that
    was sent has ``failed == []`` and is not a stall) and ``late`` its late plans."""
    counts: dict = {}
    for r in refusals:
        if r["failed"]:
            counts[r["failed"][0]] = counts.get(r["failed"][0], 0) + 1
    counts[LATE] = int(late)
    return _ordered(counts)


def add(counts: Iterable[dict | None]) -> dict | None:
    """The sum of several ``stalls_by_reason`` dicts (laps, runs), keys in :data:`REASONS` order;
    ``None`` if any of them is ``None`` (a record that lacks the field)."""
    out: dict = {}
    for c in counts:
        if c is None:
            return None
        for k, v in c.items():
            out[k] = out.get(k, 0) + int(v)
    return _ordered(out)
