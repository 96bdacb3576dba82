"""Disturbances in the closed loop and online recalibration of the bound (issue #14)."""

from pathlib import Path

import numpy as np
import pytest

import sim.loop.closed_loop as closed_loop
from risk_mppi_cli import UsageError, build_parser, loop_config
from sim.courses import load
from sim.disturbances import Disturbance
from sim.loop.closed_loop import ClosedLoopConfig, run_closed_loop
from sim.sensors import OdometryNoise
from torch_mppi.costs import ConstantRisk, RiskCost
from torch_mppi.planner import MPPIPlanner, PlannerConfig

SMALL_COURSE = Path(__file__).parent / "data" / "small_loop.toml"
BOUND = 0.001  # [m]: far below any flown error, so every segment is a miss
GAMMA, ALPHA = 0.01, 0.05


@pytest.fixture(scope="module")
def course():
    return load(SMALL_COURSE)


class SpyPlanner(MPPIPlanner):
    """Records in ``log`` (shared by every instance: the loop flies a planner built for the run),
    at every plan: which planner planned, whether its risk term's estimator is its ``risk``, the
    estimator's offset and the stop bound."""

    log: list = []

    def plan(self, p0, v0, a0, goal, **kw):
        term = next(t for t in self.terms if isinstance(t, RiskCost))
        offset = float(getattr(self.risk, "offset", 0.0))
        self.log.append((id(self), term.estimator is self.risk, offset, self.stop_bound))
        return super().plan(p0, v0, a0, goal, **kw)


def _fly(course, planner=None, seed=0, timeout=5.0, **loop):
    planner = planner or MPPIPlanner(course.world, PlannerConfig.paper(n_iter=20), risk=ConstantRisk(BOUND))
    config = ClosedLoopConfig(laps=1, lap_timeout=timeout, noise=OdometryNoise.none(), **loop)
    return run_closed_loop(course, planner, config, seed=seed)


def test_disturbance_reaches_the_simulator(course, monkeypatch):
    made = []
    real = closed_loop.QuadrotorBatch

    def spy(*args, **kw):
        made.append(kw.get("disturbance"))
        return real(*args, **kw)

    monkeypatch.setattr(closed_loop, "QuadrotorBatch", spy)
    calm, default = _fly(course, disturbance=None, timeout=2.0), _fly(course, timeout=2.0)
    windy = _fly(course, disturbance="wind-moderate", timeout=2.0)
    assert made[0] is None and made[1] is None
    assert isinstance(made[2], Disturbance) and made[2].name == "wind-moderate"
    # calm (None) is the loop as before: same flight as the default config, and no new keys
    for k in ("pos", "cmd_pos"):
        np.testing.assert_array_equal(calm.series[k], default.series[k])
    assert "disturbance" not in calm.summary()["loop"] and calm.summary()["calibration"] is None
    # the wind moves the vehicle: same seed, same odometry, different flight
    n = min(len(calm.series["t"]), len(windy.series["t"]))
    assert np.abs(calm.series["pos"][:n] - windy.series["pos"][:n]).max() > 1e-3
    assert windy.summary()["loop"]["disturbance"] == "wind-moderate"


def test_config_validates_disturbance_and_calibration():
    assert ClosedLoopConfig(disturbance="payload").disturbance.name == "payload"
    d = Disturbance(name="mine", wind_mean=(1.0, 0.0, 0.0))
    assert ClosedLoopConfig(disturbance=d).disturbance is d
    for bad in (
        dict(disturbance="hurricane"),
        dict(disturbance=3),
        dict(calibration="dynamic"),
        dict(calibration_alpha=1.0),
        dict(calibration_alpha=0.0),
        dict(calibration_gamma=0.0),
        dict(calibration_gamma=-1.0),
        dict(calibration_variant="p"),
    ):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ClosedLoopConfig(**bad)


def test_adaptive_raises_the_bound_after_a_miss_and_the_next_plans_use_it(course):
    SpyPlanner.log = []
    planner = SpyPlanner(course.world, PlannerConfig.paper(n_iter=20), risk=ConstantRisk(BOUND))
    own_risk, own_stop = planner.risk, planner.stop_bound
    r = _fly(course, planner, calibration="adaptive", calibration_gamma=GAMMA, calibration_alpha=ALPHA)
    seg, offsets = r.segments, r.laps[0].adaptive_offset_m
    assert len(seg) >= 4 and len(offsets) == len(seg)
    # the offset follows the ACI recursion, one update per executed segment, on the window score
    # the bound is calibrated on (the window outside its bound: tube_excess > 0, which for this
    # constant bound is d_window_directed > d_hat), not v0.3's symmetric d_flown
    expect, off = [], 0.0
    for s in seg:
        assert s["tube_excess"] == pytest.approx(s["d_window_directed"] - s["d_hat"])
        off += GAMMA * (float(s["tube_excess"] > 0) - ALPHA)
        expect.append(off)
    np.testing.assert_allclose(offsets, expect, rtol=0, atol=1e-12)
    assert sum(s["tube_excess"] > 0 for s in seg) >= 2  # a 1 mm bound: windows leave it
    # paused loop: segment k - 1 ends when plan k starts, so plan k >= 1 is made with the offset
    # after segment k - 1, and its recorded d_hat is that bound
    assert seg[0]["d_hat"] == pytest.approx(BOUND)
    for k in range(1, len(seg)):
        assert seg[k]["d_hat"] == pytest.approx(BOUND + offsets[k - 1], abs=1e-6)
    assert seg[-1]["d_hat"] > BOUND + GAMMA  # the segments missed: the bound grew
    # one planner, built for the run with the wrapped estimator (not the caller's), flew every
    # plan; its risk cost term used that estimator, with that offset, at every plan
    flown = {i for i, *_ in SpyPlanner.log}
    assert len(flown) == 1 and id(planner) not in flown
    assert all(same for _, same, _, _ in SpyPlanner.log)
    assert [o for _, _, o, _ in SpyPlanner.log][1 : len(seg)] == pytest.approx(offsets[: len(seg) - 1])
    assert r.calibration["n_updates"] == len(seg) and r.calibration["offset_m"] == pytest.approx(offsets[-1])
    assert r.summary()["loop"]["calibration"]["mode"] == "adaptive"
    # the caller's planner is untouched: its own estimator, its own stop bound
    term = next(t for t in planner.terms if isinstance(t, RiskCost))
    assert planner.risk is own_risk and term.estimator is own_risk and planner.stop_bound == own_stop


def test_static_leaves_the_bound_unchanged(course):
    r = _fly(course, calibration="static", timeout=4.0)
    assert len(r.segments) >= 4 and all(s["d_hat"] == pytest.approx(BOUND) for s in r.segments)
    assert r.laps[0].adaptive_offset_m is None and r.calibration is None


def test_adaptive_follows_the_stop_bound_and_ignores_planners_without_risk(course):
    SpyPlanner.log = []
    planner = SpyPlanner(course.world, PlannerConfig.paper(n_iter=20, stop_clearance=True), risk=ConstantRisk(0.02))
    stop0 = planner.stop_bound
    r = _fly(course, planner, timeout=4.0, calibration="adaptive", calibration_gamma=GAMMA)
    offsets = r.laps[0].adaptive_offset_m
    seen = [stop for *_, stop in SpyPlanner.log]
    assert stop0 == pytest.approx(0.02) and planner.stop_bound == stop0
    assert seen[0] == pytest.approx(0.02) and seen[1] == pytest.approx(max(0.0, 0.02 + offsets[0]), abs=1e-6)
    plain = MPPIPlanner(course.world, PlannerConfig.paper(n_iter=20, w_risk=0.0))
    r = _fly(course, plain, timeout=2.0, calibration="adaptive")
    assert r.calibration is None and r.laps[0].adaptive_offset_m is None and r.coverage_in_flight is None


class StallingPlanner(MPPIPlanner):
    """Feasible first plan, then every plan flagged infeasible (a stall)."""

    def plan(self, *args, **kwargs):
        result = super().plan(*args, **kwargs)
        self.calls = getattr(self, "calls", 0) + 1
        result.feasible = result.feasible and self.calls == 1
        return result


def test_a_stall_undoes_the_early_update_and_the_segment_counts_once(course):
    planner = StallingPlanner(course.world, PlannerConfig.paper(n_iter=20), risk=ConstantRisk(BOUND))
    r = _fly(course, planner, timeout=4.0, calibration="adaptive", calibration_gamma=GAMMA)
    assert r.laps[0].stalls >= 3 and len(r.segments) == 1  # the first plan flew the whole lap
    assert r.calibration["n_updates"] == 1 and r.laps[0].adaptive_offset_m == pytest.approx([GAMMA * (1 - ALPHA)])


def test_realtime_with_latency_updates_when_the_segment_ends(course):
    r = _fly(course, calibration="adaptive", calibration_gamma=GAMMA, realtime=True, latency_s=0.1)
    seg, offsets = r.segments, r.laps[0].adaptive_offset_m
    assert len(seg) >= 3 and len(offsets) == len(seg) == r.calibration["n_updates"]
    # plan k was made before segment k - 1 ended: it uses the offset after segment k - 2
    assert seg[1]["d_hat"] == pytest.approx(BOUND)
    for k in range(2, len(seg)):
        assert seg[k]["d_hat"] == pytest.approx(BOUND + offsets[k - 2], abs=1e-6)


@pytest.mark.parametrize("command", [["evaluate"], ["benchmark", "--suite", "dev", "--out", "x"]])
def test_cli_flags_reach_the_config(command):
    ap = build_parser()
    args = ap.parse_args(command + ["--disturbance", "wind-light", "--calibration", "adaptive"])
    loop = loop_config(args)
    assert loop.disturbance.name == "wind-light" and loop.calibration == "adaptive"
    loop = loop_config(ap.parse_args(command))
    assert loop.disturbance is None and loop.calibration == "static"
    with pytest.raises(UsageError, match="--calibration"):
        ap.parse_args(command + ["--calibration", "dynamic"])
    with pytest.raises(ValueError, match="disturbance"):
        loop_config(ap.parse_args(command + ["--disturbance", "hurricane"]))
