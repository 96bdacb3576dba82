"""Random commanded trajectories for data collection (the paper's Sec. IV-B, V).

Random 2-waypoint min-jerk trajectories (``P = 2`` segments of ``T = 2.5 s``, stopping at the last
waypoint: ``v_end = a_end = 0``), sampled so that the commanded peak speed is spread evenly up to
the vehicle's limit and the initial state looks like what a receding-horizon planner hands over.
:mod:`train.collect` flies them; this module only samples (numpy + ``torch_mppi.trajectory``).

Sampling scheme of one batch (B trajectories; everything from one seeded generator):

1. **Peak speed.** A target ``v_max`` is drawn stratified in ``V_MAX_RANGE = [0.1, 3.0]`` m/s
   (one value in each of B equal bins, bins shuffled), so speeds are spread evenly up to the
   crazyflie2's limit.
2. **Hand-over state** (what a receding-horizon planner hands over, the closed loop replans every
   1 s): the state ``(v0, a0)`` at ``t_h ~ U[0.5, 1.5]`` s of a *previous* random 2-waypoint
   min-jerk trajectory from rest whose peak speed is ``rho * v_max``, ``rho ~ U[0, 1]``.
3. **Waypoints.** Steps ``g_p ~ N(0, diag(1, 1, 0.3^2))`` (mostly level flight, some 3-D spread)
   plus a continuation bias ``beta * v0/|v0|``, ``beta ~ U[0, 1.5]``; waypoints
   ``r_p = p0 + s * cumsum(g)_p``.
4. **Exact speed.** The spline is affine in ``s``: ``v(t) = v_h(t) + s v_u(t)`` (``v_h`` flies the
   hand-over state back to ``p0``). If ``max |v_h| > 0.9 v_max`` the hand-over state is scaled
   down (equivalently, a slower previous trajectory). ``s`` is then the smallest positive root of
   ``|v_h(t) + s v_u(t)| = v_max`` over a 401-point grid (closed form, per grid point), so the
   commanded peak speed equals the target; the stored ``v_max`` is re-evaluated on that grid.
5. **Initial state.** The vehicle starts *in* the hand-over state: true position ``p0``, velocity
   ``v0``, attitude with thrust axis along ``a0 + g e3`` and heading (ZYX yaw) 0 -- the only such
   attitude; it is what the controller's yaw-0 reference asks for up to a rotation about the
   thrust axis of at most a few degrees -- and zero body rates (motors start at hover thrust, a
   limitation of ``sim.fly``).

Each batch ``(seed, group)`` has its own generator (``SeedSequence(seed, spawn_key=(group,))``),
so a batch's content does not depend on which worker samples it or in which order.
"""

from __future__ import annotations

import numpy as np

__all__ = ["sample_batch", "chain_waypoints", "hover_quaternion", "sampling_config", "P", "T", "V_MAX_RANGE"]

P = 2
T = 2.5
V_MAX_RANGE = (0.1, 3.0)
VERTICAL_SCALE = 0.3
HANDOVER_TIME = (0.5, 1.5)
HANDOVER_SPEED_FRACTION = (0.0, 1.0)
CONTINUATION_BIAS = (0.0, 1.5)
HANDOVER_SPEED_CAP = 0.9
START = (0.0, 0.0, 1.0)
SPEED_GRID = 401


def sampling_config() -> dict:
    """The sampling parameters as stored in a dataset's metadata (``"sampling"``)."""
    return {
        "v_max_range": list(V_MAX_RANGE),
        "v_max": "stratified uniform, one per B bins",
        "vertical_scale": VERTICAL_SCALE,
        "handover_time_s": list(HANDOVER_TIME),
        "handover_speed_fraction": list(HANDOVER_SPEED_FRACTION),
        "continuation_bias": list(CONTINUATION_BIAS),
        "handover_speed_cap": HANDOVER_SPEED_CAP,
        "start": list(START),
        "speed_grid": SPEED_GRID,
        "initial_state": "true v0, thrust axis along a0 + g e3, ZYX yaw 0, zero body rates",
    }


def hover_quaternion(acc: np.ndarray, gravity: float = 9.81) -> np.ndarray:
    """(B, 4) quaternions (w, x, y, z) whose body z axis is along ``acc (B, 3) + g e3`` and whose
    heading (ZYX yaw, ``atan2(R10, R00)``) is 0: ``b1 = e2 x b3 / |.|``, ``b2 = b3 x b1``."""
    from scipy.spatial.transform import Rotation

    b3 = np.asarray(acc, dtype=np.float64) + np.array([0.0, 0.0, gravity])
    b3 /= np.linalg.norm(b3, axis=1, keepdims=True)
    b1 = np.stack([b3[:, 2], np.zeros(len(b3)), -b3[:, 0]], axis=1)
    b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
    b2 = np.cross(b3, b1)
    R = np.stack([b1, b2, b3], axis=2)  # columns
    xyzw = Rotation.from_matrix(R).as_quat()
    q = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    return q * np.where(q[:, :1] < 0, -1.0, 1.0)


def _rng_pair(seed: int, group: int) -> tuple[np.random.Generator, int]:
    ss_sample, ss_noise = np.random.SeedSequence(int(seed), spawn_key=(int(group),)).spawn(2)
    return np.random.default_rng(ss_sample), int(ss_noise.generate_state(1, np.uint32)[0])


def _speed_scale(V_h: np.ndarray, V_u: np.ndarray, v_target: np.ndarray) -> np.ndarray:
    """The smallest ``s > 0`` with ``max_t |V_h + s V_u| = v_target`` (each ``|.|^2`` is a convex
    quadratic in ``s``, below ``v_target^2`` at ``s = 0``); ``(B,)`` from ``(B, G, 3)``."""
    qa = (V_u * V_u).sum(-1)
    qb = (V_h * V_u).sum(-1)
    qc = (V_h * V_h).sum(-1) - v_target[:, None] ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        root = (-qb + np.sqrt(qb * qb - qa * qc)) / qa
    root = np.where(qa > 1e-18, root, np.inf)
    return root.min(-1)


def _waypoint_steps(rng: np.random.Generator, v0: np.ndarray) -> np.ndarray:
    """Scheme step 3: ``(B, P, 3)`` cumulative waypoint offsets with a continuation bias along ``v0``."""
    B = len(v0)
    steps = rng.standard_normal((B, P, 3))
    steps[..., 2] *= VERTICAL_SCALE
    speed0 = np.linalg.norm(v0, axis=1, keepdims=True)
    heading = np.divide(v0, speed0, out=np.zeros_like(v0), where=speed0 > 1e-9)
    steps += rng.uniform(*CONTINUATION_BIAS, B)[:, None, None] * heading[:, None, :]
    return np.cumsum(steps, axis=1)


def chain_waypoints(rng: np.random.Generator, p0: np.ndarray, v0: np.ndarray, a0: np.ndarray) -> np.ndarray:
    """Waypoints ``(B, P, 3)`` of the next random plan of a chain (:mod:`train.closed_loop`) from
    the commanded state ``p0, v0, a0 (B, 3)`` at takeover: steps 1, 3 and 4 of the scheme (a
    target peak speed uniform in ``V_MAX_RANGE``, the continuation bias along ``v0``, the exact
    speed), but the start state is the loop's and is not scaled: when flying it back to ``p0``
    alone is faster than ``HANDOVER_SPEED_CAP`` times the target, the target is raised to match."""
    import torch

    from torch_mppi.trajectory import evaluate, min_jerk_coefficients

    B = len(p0)
    f64 = torch.float64
    tt = torch.from_numpy(np.linspace(0.0, P * T, SPEED_GRID))
    zero = torch.zeros(B, 3, dtype=f64)
    v_target = rng.uniform(*V_MAX_RANGE, B)
    offsets = torch.from_numpy(_waypoint_steps(rng, np.asarray(v0, float)))
    p0_t, v0_t, a0_t = (torch.as_tensor(np.asarray(x, float)) for x in (p0, v0, a0))
    V_u = evaluate(min_jerk_coefficients(zero, zero, zero, offsets, T), T, tt, 1)[1].numpy()
    V_h = evaluate(min_jerk_coefficients(p0_t, v0_t, a0_t, p0_t[:, None].expand(B, P, 3), T), T, tt, 1)[1].numpy()
    v_target = np.maximum(v_target, np.linalg.norm(V_h, axis=-1).max(-1) / HANDOVER_SPEED_CAP)
    s = _speed_scale(V_h, V_u, v_target)
    s = np.where(np.isfinite(s), s, 0.0)
    return (p0_t[:, None] + offsets * torch.from_numpy(s)[:, None, None]).numpy()


def sample_batch(seed: int, group: int, B: int) -> dict:
    """Sample batch ``group`` of seed ``seed`` (see the module doc): a dict of float64 arrays
    ``coefficients (B, P, 6, 3)``, ``v_max (B,)``, ``p0, v0, a0 (B, 3)``, ``quat (B, 4)`` and the
    int ``noise_seed`` for the simulator."""
    import torch

    from torch_mppi.trajectory import evaluate, min_jerk_coefficients

    rng, noise_seed = _rng_pair(seed, group)
    f64 = torch.float64
    tt = torch.from_numpy(np.linspace(0.0, P * T, SPEED_GRID))
    zero = torch.zeros(B, 3, dtype=f64)

    lo, hi = V_MAX_RANGE
    v_target = lo + (hi - lo) * (rng.permutation(B) + rng.random(B)) / B

    # hand-over state from a previous random trajectory from rest
    prev = rng.standard_normal((B, P, 3))
    prev[..., 2] *= VERTICAL_SCALE
    c_prev = min_jerk_coefficients(zero, zero, zero, torch.from_numpy(np.cumsum(prev, axis=1)), T)
    prev_peak = evaluate(c_prev, T, tt, 1)[1].norm(dim=-1).amax(-1).numpy()
    rho = rng.uniform(*HANDOVER_SPEED_FRACTION, B)
    t_h = rng.uniform(*HANDOVER_TIME, B)
    _, vh, ah = evaluate(c_prev, T, torch.from_numpy(t_h), 2)  # (B, B, 3): take the diagonal
    k = np.arange(B)
    scale_prev = (rho * v_target / prev_peak)[:, None]
    v0, a0 = vh.numpy()[k, k] * scale_prev, ah.numpy()[k, k] * scale_prev

    offsets = torch.from_numpy(_waypoint_steps(rng, v0))  # with a continuation bias along v0

    p0 = np.broadcast_to(np.asarray(START, dtype=np.float64), (B, 3)).copy()
    p0_t = torch.from_numpy(p0)
    c_u = min_jerk_coefficients(zero, zero, zero, offsets, T)
    V_u = evaluate(c_u, T, tt, 1)[1].numpy()  # (B, G, 3)

    def homogeneous(v0_, a0_):
        return min_jerk_coefficients(
            p0_t, torch.from_numpy(v0_), torch.from_numpy(a0_), p0_t[:, None].expand(B, P, 3), T
        )

    V_h = evaluate(homogeneous(v0, a0), T, tt, 1)[1].numpy()
    f0 = np.linalg.norm(V_h, axis=-1).max(-1)
    factor = np.minimum(1.0, HANDOVER_SPEED_CAP * v_target / np.maximum(f0, 1e-12))
    v0, a0 = v0 * factor[:, None], a0 * factor[:, None]
    V_h = V_h * factor[:, None, None]

    s = _speed_scale(V_h, V_u, v_target)
    wp = p0_t[:, None] + offsets * torch.from_numpy(s)[:, None, None]
    coeffs = min_jerk_coefficients(p0_t, torch.from_numpy(v0), torch.from_numpy(a0), wp, T)
    v_max = evaluate(coeffs, T, tt, 1)[1].norm(dim=-1).amax(-1).numpy()
    return {
        "coefficients": coeffs.numpy(),
        "v_max": v_max,
        "p0": p0,
        "v0": v0,
        "a0": a0,
        "quat": hover_quaternion(a0),
        "noise_seed": noise_seed,
    }
