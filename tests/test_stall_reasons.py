"""Every refusal on record: why each stalled plan stalled, per lap, per run and per suite; and the
user outcomes the summaries lead with (lap time over all laps, laps with a stall, paired ratios
against every other planner, latency percentiles), also from an older results.json."""

import json
from pathlib import Path
from types import SimpleNamespace

import pytest
import recompute_suite

from risk_models.files import write_json_atomic
from sim.courses import load
from sim.experiments.report import format_markdown
from sim.experiments.suite import reaggregate
from sim.loop import reasons
from sim.loop.closed_loop import ClosedLoopConfig, run_closed_loop
from sim.loop.laps import LapRecord
from sim.loop.stats import aggregate, lap_outcomes, latency_stats, with_paired_ratios
from sim.sensors import OdometryNoise
from torch_mppi.planner import CHECKS, MPPIPlanner, PlannerConfig, StartStateError

SMALL_COURSE = Path(__file__).parent / "data" / "small_loop.toml"


def _result(feasible, failed=()):
    """A stand-in for a PlanResult: what the lap record reads of one."""
    return SimpleNamespace(
        feasible=feasible, failed_checks=tuple(failed), warm_start="given", recovery_tried=(), recovery=None
    )


# ---------------------------------------------------------------- one lap
def test_reason_keys_follow_the_planner_checks():
    assert reasons.STALL_REASONS[: len(CHECKS)] == CHECKS == ("collision", "bound", "progress", "stop")
    assert reasons.REASONS == (*CHECKS, "unplannable", "other", "late")
    assert reasons.failed(None) == ["unplannable"]
    assert reasons.failed(_result(True)) == []
    assert reasons.failed(_result(False, ("bound", "stop"))) == ["bound", "stop"]
    assert reasons.failed(_result(False)) == ["other"]  # infeasible, yet no check failed


def test_each_stall_is_counted_under_its_first_failed_check_and_late_plans_apart():
    lap = LapRecord(0, 0.0)
    plans = [
        _result(True),  # 0: sent
        _result(False, ("collision", "bound")),  # 1: collision first
        _result(False, ("bound",)),  # 2
        None,  # 3: unplannable
        _result(False, ("progress", "stop")),  # 4
        _result(True),  # 5: late but sent: not a stall
        _result(False, ("bound", "stop")),  # 6: late and refused: a bound stall and a late plan
        _result(False, ("stop",)),  # 7
    ]
    late = {5, 6}
    sent = []
    for i, r in enumerate(plans):
        lap.latencies_ms.append(10.0 + i + 0.004)
        if i in late:
            lap.late += 1  # as the closed loop counts it
        sent.append(lap.record_plan(i, r, late=i in late))
    assert sent == [True, False, False, False, False, True, False, False]
    m = lap.metrics(5.0, completed=True)
    assert m.stalls == m.infeasible_plans == 6 and m.late_plans == 2 and not m.clean
    assert m.stalls_by_reason == {"collision": 1, "bound": 2, "progress": 1, "stop": 1, "unplannable": 1, "late": 2}
    assert list(m.stalls_by_reason) == [k for k in reasons.REASONS if k in m.stalls_by_reason]  # fixed order
    assert sum(v for k, v in m.stalls_by_reason.items() if k != "late") == m.stalls
    assert m.refusals == [
        {"plan": 1, "failed": ["collision", "bound"], "late": False},
        {"plan": 2, "failed": ["bound"], "late": False},
        {"plan": 3, "failed": ["unplannable"], "late": False},
        {"plan": 4, "failed": ["progress", "stop"], "late": False},
        {"plan": 5, "failed": [], "late": True},
        {"plan": 6, "failed": ["bound", "stop"], "late": True},
        {"plan": 7, "failed": ["stop"], "late": False},
    ]
    assert m.plan_latency_ms == [round(10.004 + i, 2) for i in range(8)] and m.plan_latency_ms[0] == 10.0
    quiet = LapRecord(1, 5.0)
    quiet.record_plan(0, _result(True), late=False)
    assert quiet.metrics(9.0, completed=True).stalls_by_reason == {}  # only the reasons that occurred


def test_adding_reason_counts_keeps_the_order_and_refuses_unknown_keys():
    total = reasons.add([{"late": 1, "bound": 2}, {"bound": 1, "collision": 3}])
    assert total == {"collision": 3, "bound": 3, "late": 1}
    assert list(reasons.add([{"late": 1, "bound": 2}])) == ["bound", "late"]
    assert reasons.add([{"bound": 1}, None]) is None  # a record without the field: no guess
    assert reasons.add([]) == {}
    with pytest.raises(ValueError, match="stalls_by_reason keys must be among"):
        reasons.add([{"timeout": 1}])


def test_latency_percentiles():
    s = latency_stats([10.0] * 18 + [100.0, 1000.0])
    assert s == {"median": 10.0, "p95": 100.0, "max": 1000.0, "p95_over_median": 10.0}
    assert latency_stats([]) == {"median": None, "p95": None, "max": None, "p95_over_median": None}


# ---------------------------------------------------------------- a real closed loop
class RefusingPlanner(MPPIPlanner):
    """Plan 0 is sent; plan 1's start state is rejected (unplannable); every later plan is
    refused by the bound-clearance rule alone."""

    calls = 0

    def plan(self, *args, **kwargs):
        self.calls += 1
        if self.calls == 2:
            raise StartStateError("p0 inside an obstacle (forced)")
        result = super().plan(*args, **kwargs)
        if self.calls > 2:
            result.bound_ok, result.collision_free, result.progress_ok, result.stop_ok = False, True, True, True
            result.feasible = False
        return result


def test_a_forced_refusal_is_recorded_under_its_reason_in_the_lap_and_the_run():
    course = load(SMALL_COURSE)
    planner = RefusingPlanner(course.world, PlannerConfig.paper(n_iter=5, w_risk=0.0))
    cfg = ClosedLoopConfig(laps=1, lap_timeout=5.0, noise=OdometryNoise.none())
    r = run_closed_loop(course, planner, cfg, seed=0)
    lap = r.laps[0]
    assert lap.plans == planner.calls >= 4 and lap.stalls == lap.plans - 1
    assert lap.stalls_by_reason == {"bound": lap.plans - 2, "unplannable": 1}
    assert lap.refusals[0] == {"plan": 1, "failed": ["unplannable"], "late": False}
    assert all(e == {"plan": i + 2, "failed": ["bound"], "late": False} for i, e in enumerate(lap.refusals[1:]))
    assert len(lap.plan_latency_ms) == lap.plans and lap.plan_latency_ms == [round(x, 2) for x in r.latencies_ms]
    s = r.summary()
    assert s["stalls_by_reason"] == lap.stalls_by_reason and s["stalls"] == lap.stalls
    assert s["laps_with_stall"]["successes"] == 1 and s["laps_with_stall"]["trials"] == 1
    assert s["lap_time_all_laps_s"]["n"] == 0  # the lap timed out: no lap time
    lat = s["planner_latency_ms"]
    assert lat["p95_over_median"] == pytest.approx(lat["p95"] / lat["median"])
    assert s["laps"][0]["stalls_by_reason"] == lap.stalls_by_reason  # as results.json stores it
    json.dumps(s)  # plain JSON


# ---------------------------------------------------------------- runs and suites (synthetic laps)
def _lap(t, completed=True, stalls=0, collisions=0, by=None, latency=None, new=True):
    """A lap as results.json stores it; ``new=False``: one of an older version (no stall
    counts, reasons or per-plan latencies)."""
    lap = {"completed": completed, "lap_time_s": t, "collisions": collisions, "events": []}
    if new:
        by = {"bound": stalls} if by is None and stalls else (by or {})
        lap.update(
            stalls=stalls,
            clean=completed and stalls == 0 and collisions == 0,
            stalls_by_reason=by,
            plan_latency_ms=latency or [10.0],
        )
    return lap


def _course(family, seed, planners, new=True):
    runs = {}
    for n, laps in planners.items():
        laps = [_lap(*l, new=new) if isinstance(l, tuple) else l for l in laps]
        done = [l["lap_time_s"] for l in laps if l["completed"]]
        clean = [l["lap_time_s"] for l in laps if l.get("clean")]
        runs[n] = {"laps": laps, "mean_lap_time_s": sum(done) / len(done) if done else None}
        if new:
            runs[n]["clean_mean_lap_time_s"] = sum(clean) / len(clean) if clean else None
    return {"family": family, "seed": seed, "dir": f"{family}-{seed}", "results": {"planners": runs}}


def _suite(new=True):
    """Three planners on three courses. ``risk`` stalls on its slow laps: on clean laps it is as
    fast as ``no-risk`` (ratio 1), over all laps it is slower (11/10 = 1.1 on every course)."""
    risk_laps = [(10.0, True, 0), (12.0, True, 2)]
    return [
        _course(
            f,
            s,
            {
                "risk": risk_laps,
                "no-risk": [(10.0, True, 0), (10.0, True, 0)],
                "inflate": [(11.0, True, 0), (11.0, True, 0), (50.0, False, 1)],
            },
            new=new,
        )
        for f, s in (("forest", 0), ("forest", 1), ("gates", 0))
    ]


def test_suite_ratios_use_all_laps_against_every_other_planner():
    agg = aggregate(_suite(), ["risk", "no-risk", "inflate"])
    a = agg["planners"]
    r = a["risk"]["lap_time_ratio_all_laps"]
    assert set(r) == {"no-risk", "inflate"} and set(a["inflate"]["lap_time_ratio_all_laps"]) == {"risk", "no-risk"}
    assert r["no-risk"]["estimate"] == pytest.approx(1.1)  # (10 + 12) / 2 over 10: the stalled lap counts
    assert r["no-risk"]["per_course"] == pytest.approx([1.1] * 3) and r["no-risk"]["units"] == 3
    assert r["no-risk"]["course_ids"] == ["forest-0", "forest-1", "gates-0"] and r["no-risk"]["courses_slower"] == 3
    assert r["inflate"]["estimate"] == pytest.approx(1.0)  # inflate's failed lap has no lap time
    assert a["no-risk"]["lap_time_ratio_all_laps"]["risk"]["estimate"] == pytest.approx(1 / 1.1)
    assert r["no-risk"]["ratio_of_pooled_means"] == pytest.approx(1.1)
    clean = a["risk"]["lap_time_ratio_vs_no-risk"]  # the secondary ratio, conditioned on clean laps
    assert clean["estimate"] == pytest.approx(1.0) and "clean laps only" in clean["conditions_on"]
    assert "0 of 3 courses" in clean["conditions_on"]
    assert agg["families"]["forest"]["planners"]["risk"]["lap_time_ratio_all_laps"]["no-risk"]["units"] == 2


def test_suite_outcomes_stalls_by_reason_and_pooled_latencies():
    cs = _suite()
    cs[0]["results"]["planners"]["risk"]["laps"][1].update(
        stalls_by_reason={"collision": 1, "unplannable": 1, "late": 3}, plan_latency_ms=[10.0, 20.0, 400.0]
    )
    agg = aggregate(cs, ["risk", "no-risk", "inflate"])
    r = agg["planners"]["risk"]
    assert r["lap_time_all_laps_s"]["mean"] == pytest.approx(11.0) and r["lap_time_all_laps_s"]["median"] == 11.0
    assert r["laps_with_stall"]["successes"] == 3 and r["laps_with_stall"]["trials"] == 6
    assert r["stalls_by_reason"] == {"collision": 1, "bound": 4, "unplannable": 1, "late": 3}
    assert list(r["stalls_by_reason"]) == ["collision", "bound", "unplannable", "late"]
    assert r["stalls"] == 6 and r["stalls_per_lap"]["estimate"] == 1.0
    fam = agg["families"]["forest"]["planners"]["risk"]
    assert fam["stalls_by_reason"] == {"collision": 1, "bound": 2, "unplannable": 1, "late": 3}
    assert agg["families"]["gates"]["planners"]["risk"]["stalls_by_reason"] == {"bound": 2}
    lat = r["planner_latency_ms"]  # every plan of every lap: 5 laps of [10] and one of [10, 20, 400]
    assert lat["plans"] == 8 and lat["median"] == 10.0 and lat["max"] == 400.0 and lat["p95"] == 400.0
    assert lat["p95_over_median"] == 40.0
    i = agg["planners"]["inflate"]  # a failed lap counts in the laps with a stall, not in the lap time
    assert i["laps_with_stall"]["trials"] == 9 and i["laps_with_stall"]["successes"] == 3
    assert i["lap_time_all_laps_s"]["n"] == 6 and i["lap_time_all_laps_s"]["max"] == 11.0
    md = format_markdown(_doc(agg))
    head = next(line for line in md.splitlines() if line.startswith("| planner | courses"))
    cols = [c.strip() for c in head.strip("|").split("|")]
    assert cols[3:8] == [
        "mean lap s (all laps)",
        "median lap s (all laps)",
        "coll./lap [95 %]",
        "stalls/lap [95 %]",
        "laps w/ stall % [95 %]",
    ]
    assert cols[8:11] == [f"ratio vs {n} (all laps) [95 %]" for n in ("risk", "no-risk", "inflate")]
    assert cols[11] == "clean-lap ratio vs no-risk [95 %] (conditioned on clean laps)"
    assert "| risk | 3 | 6 (6) | 11.00 | 11.00 |" in md and "| - | 1.100 [1.100, 1.100] | 1.000 [" in md
    assert "collision 1, bound 4, unplannable 1, late 3" in md and "| 10 / 400 / 400 | 40.0 |" in md


def _doc(agg, courses=None):
    doc = {
        "suite": "test",
        "planners": ["risk", "no-risk", "inflate"],
        "laps": 2,
        "seed": 0,
        "replan_period": 1.0,
        "vehicle_radius_m": 0.06,
        "noise_scale": 1.0,
        "loop": {},
        "complete": True,
        "aggregate": agg,
    }
    return doc if courses is None else {**doc, "courses": courses}


def test_an_older_suite_aggregates_with_none_for_what_it_did_not_record(tmp_path):
    old = _suite(new=False)
    for c in old:  # an older run summary: latency summary only
        for p in c["results"]["planners"].values():
            p["planner_latency_ms"] = {"median": 10.0, "p95": 30.0, "max": 40.0}
    r = aggregate(old, ["risk", "no-risk", "inflate"])["planners"]["risk"]
    assert r["stalls_by_reason"] is None and r["laps_with_stall"] is None and r["planner_latency_ms"] is None
    assert r["stalls"] is None and r["lap_time_all_laps_s"]["mean"] == pytest.approx(11.0)
    assert r["lap_time_ratio_all_laps"]["no-risk"]["estimate"] == pytest.approx(1.1)
    assert r["lap_time_ratio_vs_no-risk"]["basis"].startswith("mean lap time on completed laps")
    doc = reaggregate(_doc(None, old))
    run = doc["courses"][0]["results"]["planners"]["risk"]
    assert run["stalls_by_reason"] is None and run["laps_with_stall"] is None
    assert run["lap_time_ratio_all_laps"]["inflate"]["estimate"] == pytest.approx(1.0)
    assert run["planner_latency_ms"]["p95_over_median"] == 3.0
    assert doc["aggregate"]["planners"]["risk"]["lap_time_ratio_all_laps"]["no-risk"]["estimate"] == pytest.approx(1.1)
    assert "| - | - |" in format_markdown(doc)  # reasons and latencies not recorded: shown as missing
    # the script: atomic JSON + Markdown, never over its input
    src = write_json_atomic(tmp_path / "suite.json", _doc(None, old))
    assert recompute_suite.main([str(src), "--out", str(tmp_path / "re.json"), "--aggregate-only"]) == 0
    got = json.loads((tmp_path / "re.json").read_text())
    assert "courses" not in got and got["recomputed_from"] == str(src)
    assert got["aggregate"]["planners"]["risk"]["lap_time_ratio_all_laps"]["no-risk"]["estimate"] == pytest.approx(1.1)
    assert "ratio vs no-risk (all laps)" in (tmp_path / "re.md").read_text()
    assert recompute_suite.main([str(src), "--out", str(tmp_path)]) == 2
    assert recompute_suite.main([str(tmp_path / "missing.json")]) == 2


def test_a_run_report_holds_ratios_against_each_other_planner():
    course = _course("forest", 0, {"risk": [(12.0, True, 1)], "no-risk": [(10.0, True, 0)]})
    runs = course["results"]["planners"]
    got = with_paired_ratios(runs, "forest-0")
    assert got["risk"]["lap_time_ratio_all_laps"]["no-risk"]["estimate"] == pytest.approx(1.2)
    assert got["risk"]["lap_time_ratio_all_laps"]["no-risk"]["low"] is None  # one course: no interval
    assert got["no-risk"]["lap_time_ratio_all_laps"]["risk"]["per_course"] == pytest.approx([10 / 12])
    assert "lap_time_ratio_all_laps" not in runs["risk"]  # a copy
    assert lap_outcomes([])["laps_with_stall"] is None and lap_outcomes([])["lap_time_all_laps_s"]["n"] == 0
