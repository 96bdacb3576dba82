"""Cost terms: each against a direct computation on trajectories with known answers."""

import math

import numpy as np
import pytest
import torch

from torch_mppi.costs import (
    ConstantRisk,
    FlatnessConstraints,
    FlightVolume,
    GoalCost,
    ObstacleCost,
    PenetrationCost,
    ProgressCost,
    RiskCost,
)
from torch_mppi.fields import FieldOptions
from torch_mppi.trajectory import TrajectoryBatch
from torch_mppi.world import Box, World

F64 = torch.float64


def line_batch(v=(1.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0), jerk=(0.0, 0.0, 0.0), K=101, horizon=5.0, start=(0.0, 0.0, 0.5)):
    """Constant-velocity straight line (acc/jerk set independently: the terms read them as given)."""
    t = torch.linspace(0, horizon, K, dtype=F64)
    v = torch.tensor(v, dtype=F64)
    pos = torch.tensor(start, dtype=F64) + t[:, None] * v
    full = lambda x: torch.tensor(x, dtype=F64).expand(K, 3)[None]
    return TrajectoryBatch(pos=pos[None], vel=full(v.tolist()), acc=full(acc), jerk=full(jerk), t=t)


def test_goal_and_progress_match_closed_form():
    b = line_batch()
    goal = torch.tensor([5.0, 0.0, 0.5], dtype=F64)
    assert float(GoalCost(2.0)(b, goal)) == pytest.approx(0.0, abs=1e-12)
    # |x(t) - g| = 5 - t  ->  integral over [0, 5] = 12.5 (trapezoid is exact for linear)
    assert float(ProgressCost(0.5)(b, goal)) == pytest.approx(0.5 * 12.5)
    assert float(GoalCost(2.0)(b, torch.tensor([5.0, 3.0, 4.5], dtype=F64))) == pytest.approx(10.0)
    assert GoalCost(1.0).key == ProgressCost(1.0).key  # one shared integrand in the planner


def limits(weight=1.0, v_max=10.0, thrust_max=100.0, tilt_max=1.5, body_rate_max=100.0):
    return FlatnessConstraints(weight, v_max, thrust_max, tilt_max, body_rate_max)


def parts(term, batch):
    """Integrated excess of each constraint, by name."""
    v = term.violations(batch) @ batch.weights  # (1, 4)
    return dict(zip(term.parts, v[0].tolist()))


def test_flatness_limits_are_zero_inside_and_linear_outside():
    g = torch.zeros(3, dtype=F64)
    slow, fast = line_batch(v=(1.0, 0, 0)), line_batch(v=(3.0, 0, 0))
    assert float(limits(10.0, v_max=2.0)(slow, g)) == 0.0
    assert float(limits(10.0, v_max=2.0)(fast, g)) == pytest.approx(10.0 * 1.0 * 5.0)
    hover = line_batch(v=(0, 0, 0))
    assert float(limits(thrust_max=12.0, tilt_max=0.5)(hover, g)) == 0.0
    # lateral acceleration g tan(60 deg): tilt 60 deg
    a = 9.81 * math.tan(math.radians(60))
    tilted = line_batch(v=(0, 0, 0), acc=(a, 0, 0))
    f = math.hypot(a, 9.81)
    p = parts(limits(thrust_max=12.0, tilt_max=math.radians(45)), tilted)
    assert p["tilt"] == pytest.approx((math.cos(math.radians(45)) * f - 9.81) * 5.0)
    assert p["thrust"] == pytest.approx((f - 12.0) * 5.0)
    assert p["speed"] == 0.0 and p["body_rate"] == 0.0
    assert parts(limits(tilt_max=math.radians(70)), tilted)["tilt"] == 0.0
    # upside down (f_z < 0) is outside any tilt cone below 90 deg
    inverted = line_batch(v=(0, 0, 0), acc=(0, 0, -15.0))
    assert parts(limits(tilt_max=1.2), inverted)["tilt"] > 0
    # body rate ~ |j| / |a + g|: 30 m/s^3 over 9.81 m/s^2 = 3.06 rad/s
    jerky = line_batch(v=(0, 0, 0), jerk=(30.0, 0, 0))
    assert parts(limits(body_rate_max=4.0), jerky)["body_rate"] == 0.0
    assert parts(limits(body_rate_max=2.0), jerky)["body_rate"] == pytest.approx((30.0 - 2.0 * 9.81) * 5.0)
    total = limits(2.0, thrust_max=12.0, tilt_max=math.radians(45))(tilted, g)
    assert float(total) == pytest.approx(
        2.0 * sum(parts(limits(thrust_max=12.0, tilt_max=math.radians(45)), tilted).values())
    )


def test_flight_volume_penalises_metres_outside():
    b = line_batch(v=(1.0, 0, 0), start=(0.0, 0.0, 0.5))  # x from 0 to 5
    term = FlightVolume(1.0, ((-1, -1, 0), (3.0, 1, 1)), radius=0.0)
    # outside for x > 3, i.e. t in [3, 5]: integral of (t - 3) = 2
    assert float(term(b, None)) == pytest.approx(2.0, rel=1e-9)
    inflated = FlightVolume(1.0, ((-1, -1, 0), (3.0, 1, 1)), radius=0.3)
    assert float(inflated(b, None)) > 2.0


def test_obstacle_indicator_counts_time_inside_inflated_obstacle():
    world = World(
        [Box(center=(2.5, 0.0, 0.5), size=(1.0, 1.0, 1.0))], bounds=((-1, -2, 0), (6, 2, 2)), esdf_resolution=0.02
    )
    b = line_batch(v=(1.0, 0, 0), K=501, start=(0.0, 0.0, 0.5))
    b = b.with_distance(world.signed_distance(b.pos))
    # inside [2, 3] -> 1 s; inflated by 0.1 m -> 1.2 s
    assert float(ObstacleCost(1.0, radius=0.0)(b, None)) == pytest.approx(1.0, abs=0.02)
    assert float(ObstacleCost(1.0, radius=0.06, margin=0.04)(b, None)) == pytest.approx(1.2, abs=0.02)
    with pytest.raises(ValueError, match="batch.distance"):
        ObstacleCost(1.0, 0.06)(line_batch(), None)


def test_risk_is_zero_far_away_and_grows_near_obstacles():
    b = line_batch(v=(0.0, 0, 0), K=11)
    d = torch.full((1, 11), 0.5, dtype=F64)
    term = RiskCost(1.0, ConstantRisk(0.05), radius=0.06)
    assert float(term(b.with_distance(d), None)) == 0.0
    near = term.rho(b.with_distance(torch.full((1, 11), 0.08, dtype=F64)))
    np.testing.assert_allclose(near.numpy(), 0.05 / 0.02 - 1.0)
    # guard: clearance <= 0 gives a large finite risk, never inf/NaN or a negative ratio
    touching = term.rho(b.with_distance(torch.full((1, 11), 0.03, dtype=F64)))
    assert bool(torch.isfinite(touching).all()) and float(touching.min()) == pytest.approx(0.05 / 1e-3 - 1)


def test_constant_risk_shape_and_validation():
    b = TrajectoryBatch(*(torch.zeros(4, 5, 7, 3),) * 4, t=torch.linspace(0, 1, 7))
    assert ConstantRisk(0.02)(b).shape == (4, 5)
    with pytest.raises(ValueError, match="ConstantRisk.d"):
        ConstantRisk(-1.0)
    with pytest.raises(ValueError, match="weight"):
        GoalCost(float("nan"))
    with pytest.raises(ValueError, match="v_max"):
        limits(v_max=0.0)
    with pytest.raises(ValueError, match="tilt_max"):
        limits(tilt_max=4.0)


# ---------------------------------------------------------------------------- geodesic and graded terms
def wall_world():
    """A wall at x = 2 across y in [-2, 1.2]; the volume spans y in [-2, 2]: the way round is north."""
    return World(
        [Box(center=(2.0, -0.4, 0.75), size=(0.2, 3.2, 1.5))], bounds=((0, -2, 0), (4, 2, 1.5)), esdf_resolution=0.05
    )


def test_geodesic_goal_distance_decreases_along_a_detour_where_euclidean_does_not():
    world = wall_world()
    goal = torch.tensor([3.0, 0.0, 0.75], dtype=F64)
    # the detour: from (1.5, 0) north to (1.8, 1.35) (5 cm outside the route's corner), round the
    # wall's end, down to the goal
    nodes = np.array([[1.5, 0.0], [1.8, 1.35], [2.2, 1.35], [3.0, 0.3]])
    s = np.linspace(0, 1, 60)
    seg = np.concatenate([a + (b - a) * s[:, None] for a, b in zip(nodes[:-1], nodes[1:])])
    pos = torch.tensor(np.c_[seg, np.full(len(seg), 0.75)], dtype=F64)[None]  # (1, M, 3)
    K = pos.shape[1]
    b = TrajectoryBatch(
        pos=pos,
        vel=torch.zeros_like(pos),
        acc=torch.zeros_like(pos),
        jerk=torch.zeros_like(pos),
        t=torch.linspace(0, 5, K, dtype=F64),
    )
    euc = ProgressCost(1.0).integrand
    term = ProgressCost(1.0, metric="geodesic", world=world)
    dg, de = term.integrand(b, goal)[0], euc(b, goal)[0]
    assert bool((dg[1:] - dg[:-1] < 1e-2).all())  # geodesic: monotone down the detour (up to the grid)
    assert float(dg[0] - dg[-1]) > 3.0
    assert float(de.max()) > float(de[0]) + 0.2  # Euclidean grows while going round: a local minimum
    assert float(dg[0]) > float(de[0]) + 1.0  # the wall makes the way > 1 m longer
    assert float(dg[-1]) == pytest.approx(float(de[-1]), abs=0.05)  # no obstacle in between at the end
    # a goal term called on its own looks its field up (the world's cache);
    # geodesic and Euclidean goal terms differ in key
    g = GoalCost(2.0, metric="geodesic", world=world)
    assert float(g(b, goal)) == pytest.approx(2.0 * float(dg[-1]), rel=1e-6)
    assert g.key != GoalCost(1.0).key and g.key == ProgressCost(1.0, metric="geodesic", world=world).key
    with pytest.raises(ValueError, match="metric"):
        GoalCost(1.0, metric="manhattan")
    with pytest.raises(ValueError, match="world"):
        GoalCost(1.0, metric="geodesic")


def test_penetration_is_zero_outside_positive_inside_and_its_gradient_points_out():
    world = World(
        [Box(center=(2.5, 0.0, 0.5), size=(1.0, 1.0, 1.0))], bounds=((-1, -2, 0), (6, 2, 2)), esdf_resolution=0.02
    )
    term = PenetrationCost(1.0, radius=0.06, margin=0.04)
    K = 5
    # points at x = 1.0 (far), 1.95 (inside the 0.1 m inflation), 2.2 (inside the box)
    xs = torch.tensor([1.0, 1.95, 2.2], dtype=F64, requires_grad=True)
    pos = torch.stack([xs, torch.zeros(3, dtype=F64), torch.full((3,), 0.5, dtype=F64)], dim=-1)
    pos = pos[:, None, :].expand(3, K, 3)
    z = torch.zeros(3, K, 3, dtype=F64)
    b = TrajectoryBatch(pos=pos, vel=z, acc=z, jerk=z, t=torch.linspace(0, 1, K, dtype=F64))
    b = b.with_distance(world.signed_distance(pos))
    c_grad = term.integrand(b, None)[:, 0]
    c = c_grad.detach()
    assert float(c[0]) == 0.0
    assert float(c[1]) == pytest.approx(0.1 - 0.05, abs=1e-9)
    assert float(c[2]) == pytest.approx(0.1 + 0.2, abs=1e-9)
    c_grad.sum().backward()
    # moving in -x (out of the box, toward the far point) lowers the cost: -grad points out
    assert float(xs.grad[0]) == 0.0 and float(xs.grad[1]) > 0 and float(xs.grad[2]) > 0
    # graded: deeper costs more; the indicator cannot tell the two inside points apart
    ind = ObstacleCost(1.0, radius=0.06, margin=0.04).integrand(b, None)[:, 0].detach()
    assert float(ind[1]) == float(ind[2]) == 1.0 and float(c[2]) > float(c[1])
    with pytest.raises(ValueError, match="PenetrationCost.margin"):
        PenetrationCost(1.0, radius=0.06, margin=-1.0)


def test_goal_terms_take_field_options_or_the_legacy_keywords_not_both():
    world = World([Box(center=(2.5, 0.0, 0.5), size=(0.4, 0.4, 1.0))], bounds=((-1, -2, 0), (6, 2, 1.5)))
    t = GoalCost(1.0, metric="geodesic", world=world, resolution=0.1)
    assert t.options == FieldOptions(resolution=0.1) and t.key == GoalCost(1.0, "geodesic", world, t.options).key
    with pytest.raises(ValueError, match="GoalCost.options or resolution, not both"):
        GoalCost(1.0, metric="geodesic", world=world, options=FieldOptions(), resolution=0.1)
    with pytest.raises(ValueError, match="GoalCost.options must be a FieldOptions or None"):
        GoalCost(1.0, metric="geodesic", world=world, options={"resolution": 0.1})
