"""sim.experiments: planners built from the vehicle's facts once (RunSpec), series files, the file
helpers' one home (the former module paths, deprecated aliases: tests/test_aliases.py)."""

import re
from pathlib import Path

import numpy as np
import pytest

import sim.experiments.evaluate as ev
from sim.courses import load
from sim.experiments.outdir import save_series
from sim.experiments.spec import RunSpec, loop_config
from sim.loop.closed_loop import ClosedLoopConfig, run_closed_loop
from sim.loop.planners import THRUST_AUTHORITY, make_planner, planner_names
from sim.vehicle import PARAMS_DIR, load_vehicle
from torch_mppi.planner import PlannerConfig
from torch_mppi.trajectory import GRAVITY

SMALL_COURSE = Path(__file__).parent / "data" / "small_loop.toml"


@pytest.fixture(scope="module")
def small_course():
    return load(SMALL_COURSE)


def test_planner_limits_come_from_the_vehicle_toml(small_course, tmp_path):
    cf = load_vehicle("crazyflie2")
    p = make_planner("no-risk", small_course)
    assert p.config.vehicle_radius == cf.collision_radius == 0.06
    assert p.config.thrust_max == pytest.approx(THRUST_AUTHORITY * cf.thrust_to_weight * GRAVITY)
    assert p.config.thrust_max == pytest.approx(17.658)  # 0.8 * 2.25 * 9.81 (was 17.5 by hand)
    # another vehicle file: the run spec puts both facts into the preset, the weights stay
    text = (PARAMS_DIR / "crazyflie2.toml").read_text()
    text = re.sub(r"(?m)^collision_radius = .*$", "collision_radius = 0.08", text)
    text = re.sub(r"(?m)^thrust_to_weight = .*$", "thrust_to_weight = 3.0", text)
    (tmp_path / "heavy.toml").write_text(text.replace("[crazyflie2]", "[heavy]"))
    spec = RunSpec(small_course, ClosedLoopConfig(vehicle=str(tmp_path / "heavy.toml")), PlannerConfig.paper(n_iter=7))
    assert spec.vehicle.name == "heavy" and spec.preset == PlannerConfig.paper(n_iter=7)
    q = make_planner("no-risk", small_course, spec.planner_config)
    assert q.config.vehicle_radius == 0.08 and q.config.n_iter == 7 and q.config.w_risk == 0.0
    assert q.config.thrust_max == pytest.approx(0.8 * 3.0 * GRAVITY)


def test_make_planner_takes_the_config_as_given(small_course):
    config = PlannerConfig.paper(n_iter=3, vehicle_radius=0.1, thrust_max=12.0)
    p = make_planner("vmax-linear", small_course, config)
    assert p.config == config
    # the vehicle's facts go in only when asked for, explicitly (the one make_planner)
    q = make_planner("vmax-linear", small_course, config, vehicle="crazyflie2")
    assert q.config.vehicle_radius == 0.06 and q.config.thrust_max == pytest.approx(17.658)


def test_make_planner_rejects_bad_input(small_course):
    with pytest.raises(ValueError, match="planner must be one of"):
        make_planner("warp", small_course)
    with pytest.raises(ValueError, match="config must be a PlannerConfig or None"):
        make_planner("no-risk", small_course, config={"n_iter": 3})
    with pytest.raises(ValueError, match="unknown planner 'warp'; choose from risk,no-risk"):
        planner_names(["risk", "warp"])
    with pytest.raises(ValueError, match="planners must name at least one planner"):
        planner_names([])
    assert planner_names("risk, no-risk,risk") == ["risk", "no-risk"]


def test_laps_and_replan_period_have_one_home(small_course):
    loop = ClosedLoopConfig(laps=3, replan_period=0.5, lap_timeout=9.0)
    assert loop_config(loop) is loop  # nothing given: the loop's own
    assert loop_config(loop, laps=2) == ClosedLoopConfig(laps=2, replan_period=0.5, lap_timeout=9.0)
    spec = RunSpec.build(small_course, 4, 0.8, loop=loop, seed=5)
    assert (spec.loop.laps, spec.loop.replan_period, spec.loop.lap_timeout, spec.seed) == (4, 0.8, 9.0, 5)
    report = ev.evaluate(small_course, 1, ["no-risk"], loop=loop, config=PlannerConfig.paper(n_iter=3))
    assert report["replan_period"] == 0.5 == report["loop"]["replan_period"] and report["laps"] == 1


def test_file_helpers_have_one_home():
    assert not hasattr(ev, "write_json_atomic") and not hasattr(ev, "_plain")


def test_save_series_round_trip(small_course, tmp_path):
    planner = make_planner("no-risk", small_course, PlannerConfig.paper(n_iter=5))
    r = run_closed_loop(small_course, planner, ClosedLoopConfig(laps=1, lap_timeout=2.0), seed=1)
    save_series(tmp_path / "sub" / "series.npz", r)
    with np.load(tmp_path / "sub" / "series.npz", allow_pickle=False) as z:
        assert set(z.files) == {"events", *r.series}
        for k, v in r.series.items():
            np.testing.assert_array_equal(z[k], v)
        assert z["events"].shape == (len(r.events), 4)
    assert [p.name for p in (tmp_path / "sub").iterdir()] == ["series.npz"]  # no temp file left
