"""`risk-mppi collect --closed-loop` (issue 19 §2, §6): segments flown as the loop flies them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from risk_models.conformal import conformal_offset
from risk_models.fit import split_by_group
from sim.courses.generate import generate_course, suite_courses
from sim.loop.closed_loop import ClosedLoopConfig, run_closed_loop
from sim.loop.planners import make_planner
from sim.sensors import OdometryNoise
from sim.vehicle import load_vehicle
from torch_mppi.planner import PlannerConfig
from train.closed_loop import (
    PERIOD_RANGE,
    PLANNER_SOURCE,
    chain_shard,
    collect_closed_loop,
    flight_draws,
    planner_shard,
    refly_windows,
)


@pytest.mark.slow
def test_planner_flights_reproduce_the_loops_takeover_state_bit_for_bit():
    """A planner flight's records are the closed loop's own: run independently with the flight's
    draws, the loop's segments hold the same true takeover states, estimates and labels."""
    course = suite_courses("dev", 1, families=("forest",))[0]
    j, seed = 3, 0
    rows = planner_shard(seed, j, course, 1, "fast", None, "crazyflie2", OdometryNoise(), 7)
    params = load_vehicle("crazyflie2")
    _, noise_seed, period, latency = flight_draws(seed, PLANNER_SOURCE, j, 1.0 / params.control_rate)
    assert PERIOD_RANGE[0] <= period <= PERIOD_RANGE[1]
    c = generate_course(*course)
    planner = make_planner("risk", c, PlannerConfig.fast(), vehicle=params)
    loop = ClosedLoopConfig(
        laps=1, replan_period=period, vehicle=params, realtime=latency > 0, latency_s=latency or None
    )
    segs = run_closed_loop(c, planner, loop, seed=noise_seed % (2**31)).segments
    first = {}
    for s in segs:
        first.setdefault(s["plan"], s)
    assert len(rows) == len(first) > 5
    for r in rows:
        s = first[r["plan"]]
        for key in ("true_pos", "true_vel", "estimate_pos", "estimate_vel", "start", "waypoints", "d_hat"):
            assert r[key] == s[key], key
        assert r["group"] == 7 and r["executed_s"] >= s["t_end"] - s["t_start"]


def test_chain_segments_take_over_where_the_last_one_ended():
    """In a chain, plan k+1 starts from the commanded state the loop hands over (the end of the
    executed window of plan k) while the vehicle goes on from its true state: each segment's
    flown window ends exactly where the next one's begins, and the start is the reference, not
    the vehicle (so the tracking error carries over, as in the loop)."""
    rows = chain_shard(0, 0, 4, 5, "crazyflie2", OdometryNoise(), 100)
    assert len(rows) == 4 * 5
    by_flight = {}
    for r in rows:
        by_flight.setdefault(r["group"], []).append(r)
    errors = []
    for flight in by_flight.values():
        flight.sort(key=lambda r: r["plan"])
        for a, b in zip(flight, flight[1:]):
            assert np.array_equal(a["flown"][-1], np.asarray(b["true_pos"]))  # the exact takeover point
            assert a["t_end"] == pytest.approx(b["t_start"])
            assert b["window_s"] == pytest.approx(b["replan_period"] + b["latency_s"])
            errors.append(np.linalg.norm(np.asarray(b["true_pos"]) - np.asarray(b["start"][0])))
        assert all(r["d_window_directed"] >= 0 for r in flight)
    assert max(errors) > 1e-4  # the vehicle is not where the plan starts


@pytest.fixture(scope="module")
def chain_collection(tmp_path_factory):
    """One closed-loop chain collection (80 flights x 6 plans, in batches of 40: two draws of period
    and latency, in one window-length bin) for the tests that read one: flown once per module."""
    out = tmp_path_factory.mktemp("cl") / "cl.npz"
    return collect_closed_loop(
        out, 3, chain_flights=80, chain_batch=40, chain_plans=6, planner_flights=0, progress=False
    )


@pytest.mark.slow
def test_coverage_on_flights_held_out_lies_in_the_conformal_band(chain_collection):
    """Calibrated on whole flights, a bound covers held-out flights' windows at about 1 - alpha:
    the offset of a constant bound from the calibration flights covers the test flights within
    the binomial band (a split by segment would mix flights across the two sets)."""
    z = np.load(chain_collection)
    d, group = z["d_window_directed"], z["group"]
    assert len(np.unique(group)) == 80 and set(z["source"]) == {0}
    cal, te = split_by_group(group, (0.5, 0.5), seed=1)
    alpha = 0.1
    bound = conformal_offset(d[cal], np.zeros(len(cal)), alpha)
    cov = float(np.mean(d[te] <= bound))
    n = len(te)
    sd = np.sqrt(alpha * (1 - alpha) / n)
    assert 1 - alpha - 4 * sd <= cov <= 1 - alpha + 4 * sd + 1 / (len(cal) + 1), (cov, n)
    # what the estimator is told: estimate - commanded at plan time, and the window
    x = z["plan_inputs"]
    assert np.allclose(x[:, :3], z["estimate_pos"] - z["commanded_pos_at_plan"])
    assert np.allclose(x[:, 6], z["replan_period"] + z["latency_s"])


@pytest.mark.slow
def test_train_on_closed_loop_data_reads_the_plan_inputs(chain_collection, tmp_path):
    """`risk-mppi train` on a closed-loop collection: the MLP's spec has the plan inputs, the label
    is the window's, the split is by flight; the paper's label is refused (a window is no
    full-horizon flight); the shipped models load and use the inputs in the planner."""
    import risk_models
    from risk_models.features import PlanInputs
    from risk_models.hausdorff import checkpoint_label
    from train.risk import train

    path = chain_collection
    with pytest.raises(ValueError, match="only the window label"):
        train(path, tmp_path / "p", progress=False, label="paper_symmetric")
    m = train(path, tmp_path / "ck", progress=False, max_epochs=5, resplits=0)
    assert m["label"] == "window_directed" and m["feature_spec"]["plan_inputs"] is True
    # schema 4: the learned tube is crazyflie2_mlp, the scalar MLP crazyflie2_mlp_scalar, and the
    # speed tube crazyflie2_speed_tube, all measured on the same test windows
    est = risk_models.load(tmp_path / "ck" / "crazyflie2_mlp")
    assert est.estimator.kind == "mlp_tube" and est.tube and est.estimator.spec.plan_inputs
    assert risk_models.load(tmp_path / "ck" / "crazyflie2_mlp_scalar").estimator.kind == "mlp"
    assert risk_models.load(tmp_path / "ck" / "crazyflie2_speed_tube").estimator.kind == "speed_tube"
    tubes = m["tubes"]["models"]
    assert set(tubes) == {"mlp_tube", "speed_tube", "mlp", "vmax_linear"}
    # a constant bound's window coverage is its own calibration's coverage on the same windows
    # (one offset: the collection's windows lie in one window-length bin of the tubes' calibration)
    from risk_models.conformal import WINDOW_EDGES

    assert len(np.unique(np.digitize(np.load(path)["window_s"], WINDOW_EDGES))) == 1
    assert tubes["mlp"]["coverage"] == pytest.approx(m["models"]["mlp"]["coverage"])
    assert all(0.0 < t["coverage"] <= 1.0 and t["mean_width"] > 0 for t in tubes.values())
    assert checkpoint_label(risk_models.read_metadata(tmp_path / "ck" / "crazyflie2_mlp")) == "window_directed"
    shipped = risk_models.load("checkpoints/crazyflie2_mlp")
    assert shipped.estimator.spec.plan_inputs and shipped.takes_plan_inputs
    z = np.load(path)
    # the per-time label: its maximum is the window label, times from the takeover, NaN-padded
    assert np.allclose(np.nanmax(z["d_window_t"], 1), z["d_window_directed"], atol=1e-6)
    # (non-decreasing: the exact end state shares its instant with the last record sample when they meet)
    assert np.all(z["flown_t"][:, 0] == 0) and np.all(np.nan_to_num(np.diff(z["flown_t"], axis=1), nan=1) >= 0)
    assert np.allclose(np.nanmax(z["flown_t"], 1), z["executed_s"], atol=1e-6)
    # an older collection is refused with one line naming the way out
    old = dict(z)
    meta = json.loads(str(old["metadata"]))
    old["metadata"] = np.array(json.dumps({**meta, "schema_version": 3}))
    del old["d_window_t"], old["flown_t"]
    from train.collect import content_hash, save_npz

    old.pop("checksum")
    old["checksum"] = np.array(content_hash(old))
    save_npz(tmp_path / "old.npz", old)
    with pytest.raises(ValueError, match=r"schema 3.*collect it again: risk-mppi collect --closed-loop") as e:
        train(tmp_path / "old.npz", tmp_path / "o", progress=False)
    assert "\n" not in str(e.value)
    import torch

    from risk_models.fit import predict

    t = torch.linspace(0, 5, 51)
    a = predict(shipped, z["coefficients"][:20], 2.5, t, inputs=z["plan_inputs"][:20])
    big = z["plan_inputs"][:20].copy()
    big[:, :3] += 0.05  # 5 cm more tracking error at takeover
    b = predict(shipped, z["coefficients"][:20], 2.5, t, inputs=big)
    assert not np.allclose(a, b)
    assert isinstance(PlanInputs(), PlanInputs)


def test_refly_with_perfect_odometry_repeats_the_original_window():
    """The closed-loop oracle re-flies kept windows from their takeover state. With perfect
    odometry nothing random is left, so every piece of state the flight carries (pose, rates,
    the motors' lagged thrusts) must come across: the re-flown window is the original one."""
    from risk_models.hausdorff import directed_polyline_distance

    rows = chain_shard(0, 1, 3, 3, "crazyflie2", None, 0, keep_states=True)
    later = [r for r in rows if r["plan"] >= 1]
    assert len(later) == 6
    flown, diverged = refly_windows(later, "crazyflie2", None, seed=5)
    assert not diverged.any()
    original = np.stack([r["flown"] for r in later])
    assert flown.shape == original.shape
    np.testing.assert_allclose(flown, original, atol=1e-9)
    labels = directed_polyline_distance(flown, np.stack([r["path"] for r in later]))
    np.testing.assert_allclose(labels, [r["d_window_directed"] for r in later], atol=1e-9)
    # and with noise the draws differ from each other
    noisy, _ = refly_windows(later[:1] * 2, "crazyflie2", OdometryNoise(), seed=5)
    assert np.abs(noisy[0] - noisy[1]).max() > 1e-5


def test_refly_rejects_records_without_kept_state():
    rows = chain_shard(0, 0, 1, 2, "crazyflie2", None, 0)
    with pytest.raises(ValueError, match="keep_states=True"):
        refly_windows(rows, "crazyflie2", None, seed=0)
    with pytest.raises(ValueError, match="at least one"):
        refly_windows([], "crazyflie2", None, seed=0)


def test_a_chain_batch_that_does_not_divide_names_the_flags_and_a_value_that_works(tmp_path):
    """Second hostile pass: the error named the library's settings only; it names the flags and a
    batch that divides (the greatest common divisor), before anything is flown."""
    with pytest.raises(
        ValueError,
        match=r"^chain_batch 32 must divide chain_flights 12 \(--chain-batch, "
        r"--chain-flights: e\.g\. --chain-batch 4\)$",
    ):
        collect_closed_loop(tmp_path / "c.npz", 0, chain_flights=12, chain_batch=32, planner_flights=0)
    assert not any(tmp_path.iterdir())
