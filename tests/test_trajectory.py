"""Min-jerk splines: boundary conditions, continuity, optimality (KKT), batching."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torch_mppi.trajectory import (
    evaluate,
    min_jerk_coefficients,
    trapezoid_weights,
)

F64 = torch.float64


def kkt_min_jerk(p0, v0, a0, wps, T, v_end, a_end):
    """Independent solve, one axis: min sum_k int_0^T jerk_k(s)^2 ds over monomial coefficients
    x_k(s) = sum_j b_kj s^j subject to the boundary and continuity constraints (KKT system).
    Returns coefficients in the paper's convention c_j = j! b_j, shape (P, 6)."""
    P = len(wps)
    n = 6 * P
    H = np.zeros((n, n))
    # jerk = sum_j b_j j(j-1)(j-2) s^(j-3); int s^(a+b) ds = T^(a+b+1)/(a+b+1)
    for k in range(P):
        for i in range(3, 6):
            for j in range(3, 6):
                ci = i * (i - 1) * (i - 2)
                cj = j * (j - 1) * (j - 2)
                e = (i - 3) + (j - 3)
                H[6 * k + i, 6 * k + j] = ci * cj * T ** (e + 1) / (e + 1)

    def drow(k, d, s):
        r = np.zeros(n)
        for j in range(d, 6):
            r[6 * k + j] = math.factorial(j) / math.factorial(j - d) * s ** (j - d)
        return r

    A, b = [], []
    A += [drow(0, 0, 0), drow(0, 1, 0), drow(0, 2, 0)]
    b += [p0, v0, a0]
    for k in range(P):
        A.append(drow(k, 0, T))
        b.append(wps[k])
        if k + 1 < P:
            A.append(drow(k + 1, 0, 0))
            b.append(wps[k])
            for d in (1, 2):
                A.append(drow(k, d, T) - drow(k + 1, d, 0))
                b.append(0.0)
    A += [drow(P - 1, 1, T), drow(P - 1, 2, T)]
    b += [v_end, a_end]
    A, b = np.array(A), np.array(b)
    m = len(A)
    KKT = np.block([[2 * H, A.T], [A, np.zeros((m, m))]])
    sol = np.linalg.solve(KKT, np.concatenate([np.zeros(n), b]))
    mono = sol[:n].reshape(P, 6)
    return mono * np.array([math.factorial(j) for j in range(6)])


def random_problem(rng, P, batch=()):
    p0, v0, a0 = (torch.tensor(rng.normal(size=batch + (3,)), dtype=F64) for _ in range(3))
    wps = torch.tensor(rng.normal(size=batch + (P, 3)) * 2, dtype=F64)
    return p0, v0, a0, wps


@pytest.mark.parametrize("P", [1, 2, 3, 5])
def test_boundary_conditions_and_continuity(P):
    rng = np.random.default_rng(P)
    T = 1.7
    p0, v0, a0, wps = random_problem(rng, P)
    v_end = torch.tensor(rng.normal(size=3), dtype=F64)
    a_end = torch.tensor(rng.normal(size=3), dtype=F64)
    c = min_jerk_coefficients(p0, v0, a0, wps, T, v_end, a_end)
    assert c.shape == (P, 6, 3)
    # paper convention: c0, c1, c2 of segment 0 are p0, v0, a0
    torch.testing.assert_close(c[0, 0], p0, atol=1e-12, rtol=0)
    torch.testing.assert_close(c[0, 1], v0, atol=1e-12, rtol=0)
    torch.testing.assert_close(c[0, 2], a0, atol=1e-12, rtol=0)
    fact = torch.tensor([math.factorial(j) for j in range(6)], dtype=F64)

    def at_end(k, d):  # d-th derivative of segment k at s = T
        j = torch.arange(d, 6)
        w = T ** (j - d).to(F64) / fact[j - d]
        return (c[k, d:] * w[:, None]).sum(0)

    for k in range(P):
        torch.testing.assert_close(at_end(k, 0), wps[k], atol=1e-9, rtol=0)
        if k + 1 < P:
            for d in range(5):  # p, v, a continuous; jerk and snap (costates, Eq. 6) too
                torch.testing.assert_close(at_end(k, d), c[k + 1, d], atol=1e-9, rtol=0)
    torch.testing.assert_close(at_end(P - 1, 1), v_end, atol=1e-9, rtol=0)
    torch.testing.assert_close(at_end(P - 1, 2), a_end, atol=1e-9, rtol=0)


def test_default_end_is_a_stop():
    c = min_jerk_coefficients(
        torch.zeros(3, dtype=F64),
        torch.ones(3, dtype=F64),
        torch.zeros(3, dtype=F64),
        torch.tensor([[1.0, 2, 0], [2, 3, 1]], dtype=F64),
        2.5,
    )
    p, v, a = evaluate(c, 2.5, torch.tensor([5.0], dtype=F64), derivatives=2)
    torch.testing.assert_close(p[0], torch.tensor([2.0, 3, 1], dtype=F64), atol=1e-9, rtol=0)
    assert float(v.abs().max()) < 1e-9 and float(a.abs().max()) < 1e-9


@pytest.mark.parametrize("P", [1, 2, 4])
def test_equals_independent_kkt_minimum_jerk_solve(P):
    rng = np.random.default_rng(10 + P)
    T = 2.5
    for _ in range(3):
        p0, v0, a0, wps = random_problem(rng, P)
        v_end = torch.tensor(rng.normal(size=3), dtype=F64)
        a_end = torch.tensor(rng.normal(size=3), dtype=F64)
        c = min_jerk_coefficients(p0, v0, a0, wps, T, v_end, a_end).numpy()
        for axis in range(3):
            ref = kkt_min_jerk(
                float(p0[axis]),
                float(v0[axis]),
                float(a0[axis]),
                wps[:, axis].numpy(),
                T,
                float(v_end[axis]),
                float(a_end[axis]),
            )
            np.testing.assert_allclose(c[:, :, axis], ref, rtol=1e-7, atol=1e-7)


def test_batched_equals_per_sample_and_broadcasting():
    rng = np.random.default_rng(3)
    p0, v0, a0, wps = random_problem(rng, 2, batch=(4, 5))
    c = min_jerk_coefficients(p0, v0, a0, wps, 2.5)
    assert c.shape == (4, 5, 2, 6, 3)
    for i in range(4):
        for j in range(5):
            torch.testing.assert_close(c[i, j], min_jerk_coefficients(p0[i, j], v0[i, j], a0[i, j], wps[i, j], 2.5))
    # one start state shared by many waypoint sets
    c2 = min_jerk_coefficients(p0[0, 0], v0[0, 0], a0[0, 0], wps[0], 2.5)
    for j in range(5):
        torch.testing.assert_close(c2[j], min_jerk_coefficients(p0[0, 0], v0[0, 0], a0[0, 0], wps[0, j], 2.5))
    t = torch.linspace(0, 5, 11, dtype=F64)
    pos, vel, acc, jerk = evaluate(c, 2.5, t)
    assert pos.shape == (4, 5, 11, 3)
    torch.testing.assert_close(pos[2, 3], evaluate(c[2, 3], 2.5, t)[0])


def test_derivatives_are_consistent_with_finite_differences():
    rng = np.random.default_rng(4)
    c = min_jerk_coefficients(*random_problem(rng, 3), 1.3)
    t = torch.linspace(0.01, 3.89, 300, dtype=F64)
    h = 1e-5
    outs = evaluate(c, 1.3, t, derivatives=4)
    plus = evaluate(c, 1.3, t + h, derivatives=4)
    minus = evaluate(c, 1.3, t - h, derivatives=4)
    for d in range(4):
        fd = (plus[d] - minus[d]) / (2 * h)
        torch.testing.assert_close(fd, outs[d + 1], atol=1e-4, rtol=1e-6)


def test_float32_matches_float64():
    rng = np.random.default_rng(5)
    args = random_problem(rng, 2, batch=(16,))
    c64 = min_jerk_coefficients(*args, 2.5)
    c32 = min_jerk_coefficients(*(a.float() for a in args), 2.5)
    assert c32.dtype == torch.float32
    t = torch.linspace(0, 5, 51)
    p64 = evaluate(c64, 2.5, t.double())[0]
    p32 = evaluate(c32, 2.5, t)[0]
    assert float((p64 - p32.double()).abs().max()) < 1e-4


def test_trapezoid_weights_integrate_exactly_linear_functions():
    t = torch.tensor([0.0, 0.3, 1.0, 1.1, 2.0], dtype=F64)
    w = trapezoid_weights(t)
    assert float(w.sum()) == pytest.approx(2.0)
    assert float((3 * t + 1) @ w) == pytest.approx(3 * 2.0**2 / 2 + 2.0)


@pytest.mark.parametrize(
    "bad, match",
    [
        (dict(T=0.0), "T must be"),
        (dict(T=float("nan")), "T must be"),
        (dict(p0=[0.0, 0.0]), "p0"),
        (dict(v0=[0.0, float("inf"), 0.0]), "v0"),
        (dict(waypoints=[0.0, 1.0, 2.0]), "waypoints"),
    ],
)
def test_bad_input_names_the_argument(bad, match):
    args = dict(p0=[0.0, 0, 0], v0=[0.0, 0, 0], a0=[0.0, 0, 0], waypoints=[[1.0, 0, 0], [2.0, 0, 0]], T=2.5)
    args.update(bad)
    with pytest.raises((ValueError, TypeError), match=match):
        min_jerk_coefficients(**args)


def test_evaluate_rejects_times_outside_horizon():
    c = min_jerk_coefficients([0.0, 0, 0], [0.0, 0, 0], [0.0, 0, 0], [[1.0, 0, 0], [2.0, 0, 0]], 2.5)
    with pytest.raises(ValueError, match=r"\[0, 5\]"):
        evaluate(c, 2.5, torch.tensor([0.0, 5.5]))
    with pytest.raises(ValueError, match="coeffs"):
        evaluate(c[0], 2.5, torch.tensor([0.0]))


@settings(max_examples=40, deadline=None)
@given(P=st.integers(1, 4), T=st.floats(0.2, 5.0), seed=st.integers(0, 2**31 - 1))
def test_property_passes_through_waypoints_and_is_c2(P, T, seed):
    rng = np.random.default_rng(seed)
    p0, v0, a0, wps = random_problem(rng, P)
    c = min_jerk_coefficients(p0, v0, a0, wps, T)
    eps = 1e-7 * T
    knots = torch.tensor([k * T for k in range(1, P + 1)], dtype=F64)
    p_at = evaluate(c, T, knots, derivatives=0)[0]
    scale = 1.0 + float(c.abs().max())
    assert float((p_at - wps).abs().max()) < 1e-9 * scale
    for k in range(1, P):
        before = evaluate(c, T, torch.tensor([k * T - eps], dtype=F64), derivatives=2)
        after = evaluate(c, T, torch.tensor([k * T + eps], dtype=F64), derivatives=2)
        for d in range(3):
            assert float((before[d] - after[d]).abs().max()) < 1e-5 * scale
