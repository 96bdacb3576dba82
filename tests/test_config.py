"""PlannerConfig composed of sections: each section validates its own fields, flat access and
dataclasses.replace keep working, presets and run keys are unchanged, each part reads its section."""

from __future__ import annotations

import pickle
from dataclasses import fields, replace

import pytest

from torch_mppi.config import (
    SECTIONS,
    CostConfig,
    PlannerConfig,
    RecoveryConfig,
    SafetyConfig,
    SamplingConfig,
    WarmStartConfig,
)
from torch_mppi.recovery import ladder

#: the flat fields and defaults of v0.4's PlannerConfig (42 fields then; 47 with #27's and #28's)
V04_DEFAULTS = dict(
    P=2, T=2.5, N=50, n_iter=200, sigma=(0.15, 0.15, 0.0), temperature=0.02, K=51, w_goal=1.0, w_progress=0.3,
    w_obstacle=1000.0, w_risk=20.0, w_constraint=100.0, v_max=3.0, thrust_max=17.5, tilt_max=0.75,
    body_rate_max=6.0, vehicle_radius=0.06, obstacle_margin=0.0, check_dt=0.01, goal_metric="geodesic",
    warm_start_candidates=True, route_lookaheads=(0.5, 1.0, 1.5, 2.5), recovery=True, recovery_iters=60,
    recovery_sigma_scale=3.0, recovery_samples_scale=4, recovery_lookaheads=(0.25, 0.5), stop_clearance=None,
    bound_clearance=None, stop_window=0.5, tol=None, converge_window=5, ess_ratio=2.0, sigma_adapt=0.0,
    sigma_floor=0.2, sigma_ceiling=2.0, elites=0, sigma_start=1.0, fallback_samples=0, clearance="interval",
    clearance_dt=0.01, clearance_refine=0.04, w_bound=1000.0, recovery_budget_ms=None,
)  # fmt: skip


def test_every_flat_field_reads_as_before_and_lives_in_one_section():
    c = PlannerConfig()
    flat = c.flat()
    assert {k: flat[k] for k in V04_DEFAULTS} == V04_DEFAULTS
    owners = [s for s, cls in SECTIONS.items() for f in fields(cls)]
    assert len(owners) == len(flat) == len(set(flat))
    for name, value in flat.items():
        assert getattr(c, name) == value
    assert c.sampling.N == c.N and c.cost.w_risk == c.w_risk and c.recovery_ladder.recovery == c.recovery


def test_flat_fields_sections_and_replace_give_the_same_config():
    a = PlannerConfig(N=250, w_risk=3.0, recovery=False)
    b = PlannerConfig(
        sampling=SamplingConfig(N=250), cost=CostConfig(w_risk=3.0), recovery_ladder=RecoveryConfig(recovery=False)
    )
    c = replace(replace(replace(PlannerConfig(), N=250), w_risk=3.0), recovery=False)
    assert a == b == c and hash(a) == hash(b) == hash(c)
    # a flat field overrides its section's value
    d = PlannerConfig(sampling=SamplingConfig(N=100, n_iter=7), N=64)
    assert (d.N, d.n_iter, d.sampling.N) == (64, 7, 64)
    assert pickle.loads(pickle.dumps(a)) == a and pickle.loads(pickle.dumps(a)).N == 250
    assert replace(a, N=10).sampling.N == 10 and a.N == 250  # frozen: replace gives a new one
    with pytest.raises(AttributeError):
        a.N = 3


def test_presets_compose_sections():
    fast, paper = PlannerConfig.fast(), PlannerConfig.paper()
    assert (fast.N, fast.n_iter, fast.temperature) == (250, 16, 0.01)
    assert fast.cost == CostConfig() and fast.safety == SafetyConfig()  # only sampling differs
    assert paper.goal_metric == "euclidean" and paper.safety.clearance == "samples" and not paper.recovery
    assert PlannerConfig.fast_anytime().sampling.sigma_adapt == 0.3 and PlannerConfig.anytime().cost == paper.cost


class _Vehicle:
    collision_radius, max_acceleration = 0.08, 20.0


def test_for_vehicle_sets_the_safety_and_limit_sections():
    c = PlannerConfig.fast().for_vehicle(_Vehicle())
    assert c.safety.vehicle_radius == 0.08 and c.limits.thrust_max == pytest.approx(16.0)
    assert c.sampling == PlannerConfig.fast().sampling
    with pytest.raises(ValueError, match="vehicle must be an object with collision_radius"):
        PlannerConfig().for_vehicle(object())


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(N=1), "PlannerConfig.N must be"),
        (dict(w_risk=-1.0), "PlannerConfig.w_risk must be"),
        (dict(clearance="blind"), "PlannerConfig.clearance must be one of"),
        (dict(route_lookaheads="abc"), "PlannerConfig.route_lookaheads must be a sequence"),
        (dict(elites=60, N=50), "PlannerConfig.elites must be"),
        (dict(check_dt=1.0), "PlannerConfig.check_dt must be"),
        (dict(recovery_budget_ms=0.0), "PlannerConfig.recovery_budget_ms must be"),
    ],
)
def test_each_section_validates_its_fields(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PlannerConfig(**kwargs)


def test_bad_keys_and_sections_are_type_errors():
    with pytest.raises(TypeError, match="unexpected keyword argument 'n_samples'"):
        PlannerConfig(n_samples=10)
    with pytest.raises(TypeError, match="PlannerConfig.sampling must be a SamplingConfig"):
        PlannerConfig(sampling=CostConfig())


def test_each_part_reads_its_section():
    import torch

    stages = ladder(RecoveryConfig(recovery_samples_scale=2, recovery_iters=9), 50, torch.ones(3))
    assert [(s.name, s.N, s.n_iter) for s in stages] == [("sigma", 50, 9), ("samples", 100, 9), ("lookahead", 100, 9)]
    assert ladder(RecoveryConfig(recovery=False), 50, torch.ones(3)) == ()
    assert WarmStartConfig().route_lookaheads == (0.5, 1.0, 1.5, 2.5)


def test_the_closed_loop_config_is_composed_of_four_sections():
    from sim.loop.closed_loop import CalibrationConfig, ClosedLoopConfig, LapsConfig, TimingConfig

    c = ClosedLoopConfig(laps=3, replan_period=0.5, calibration="adaptive")
    assert (c.laps, c.replan_period, c.calibration) == (3, 0.5, "adaptive")
    assert c.lap_settings == LapsConfig(laps=3) and c.timing == TimingConfig(replan_period=0.5)
    assert c.calibration_settings == CalibrationConfig(calibration="adaptive")
    assert replace(c, laps=2).lap_settings.laps == 2 and pickle.loads(pickle.dumps(c)) == c
    assert list(c.flat())[:3] == ["laps", "replan_period", "lap_timeout"]
    with pytest.raises(ValueError, match="latency_s must be None unless realtime"):
        ClosedLoopConfig(latency_s=0.1)
    with pytest.raises(TypeError, match="ClosedLoopConfig got an unexpected keyword argument 'lap'"):
        ClosedLoopConfig(lap=1)


def test_one_home_for_the_timing_rules():
    from sim.loop.closed_loop import check_timing

    check_timing(1.0, 0.1, 0.002, 5.0)  # fits
    with pytest.raises(ValueError, match="replan_period must be <= the planner horizon 5 s"):
        check_timing(6.0, None, 0.002, 5.0)
    with pytest.raises(ValueError, match="latency_s must be <= the planner horizon 5 s"):
        check_timing(1.0, 5.5, 0.002, 5.0)
    with pytest.raises(ValueError, match="--replan-period must be a multiple of the control period 0.002 s"):
        check_timing(0.1003, None, 0.002, 5.0, {"replan_period": "--replan-period"})
    check_timing(0.002, None, 0.002, 5.0)  # one control period: the shortest
    # (second hostile pass) 1e-308 passed as "a multiple" (0 periods) and the loop never flew on
    for tiny in (1e-308, 0.0, 0.001, float("nan")):
        with pytest.raises(ValueError, match="replan_period must be at least one control period 0.002 s"):
            check_timing(tiny, None, 0.002, 5.0)
