"""sim.evaluate: planners built from the vehicle's facts, series files, the file helpers' one home."""

import re
from pathlib import Path

import numpy as np
import pytest

import sim.evaluate as ev
from sim.closed_loop import ClosedLoopConfig, run_closed_loop
from sim.courses import load
from sim.vehicle import PARAMS_DIR, load_vehicle
from torch_mppi.planner import PlannerConfig
from torch_mppi.trajectory import GRAVITY

SMALL_COURSE = Path(__file__).parent / "data" / "small_loop.toml"


@pytest.fixture(scope="module")
def small_course():
    return load(SMALL_COURSE)


def test_planner_limits_come_from_the_vehicle_toml(small_course, tmp_path):
    cf = load_vehicle("crazyflie2")
    p = ev.make_planner("no-risk", small_course)
    assert p.config.vehicle_radius == cf.collision_radius == 0.06
    assert p.config.thrust_max == pytest.approx(ev.THRUST_AUTHORITY * cf.thrust_to_weight * GRAVITY)
    assert p.config.thrust_max == pytest.approx(17.658)  # 0.8 * 2.25 * 9.81 (was 17.5 by hand)
    # another vehicle file: both facts follow it, the weights still come from the config
    text = (PARAMS_DIR / "crazyflie2.toml").read_text()
    text = re.sub(r"(?m)^collision_radius = .*$", "collision_radius = 0.08", text)
    text = re.sub(r"(?m)^thrust_to_weight = .*$", "thrust_to_weight = 3.0", text)
    (tmp_path / "heavy.toml").write_text(text.replace("[crazyflie2]", "[heavy]"))
    q = ev.make_planner("no-risk", small_course, PlannerConfig.paper(n_iter=7), vehicle=str(tmp_path / "heavy.toml"))
    assert q.config.vehicle_radius == 0.08 and q.config.n_iter == 7 and q.config.w_risk == 0.0
    assert q.config.thrust_max == pytest.approx(0.8 * 3.0 * GRAVITY)


def test_make_planner_rejects_bad_input(small_course):
    with pytest.raises(ValueError, match="planner must be one of"):
        ev.make_planner("warp", small_course)
    with pytest.raises(ValueError, match="config must be a PlannerConfig or None"):
        ev.make_planner("no-risk", small_course, config={"n_iter": 3})


def test_file_helpers_have_one_home():
    assert not hasattr(ev, "write_json_atomic") and not hasattr(ev, "_plain")


def test_save_series_round_trip(small_course, tmp_path):
    planner = ev.make_planner("no-risk", small_course, PlannerConfig.paper(n_iter=5))
    r = run_closed_loop(small_course, planner, ClosedLoopConfig(laps=1, lap_timeout=2.0), seed=1)
    ev.save_series(tmp_path / "sub" / "series.npz", r)
    with np.load(tmp_path / "sub" / "series.npz", allow_pickle=False) as z:
        assert set(z.files) == {"events", *r.series}
        for k, v in r.series.items():
            np.testing.assert_array_equal(z[k], v)
        assert z["events"].shape == (len(r.events), 4)
    assert [p.name for p in (tmp_path / "sub").iterdir()] == ["series.npz"]  # no temp file left
