"""What ``risk-mppi train`` needs of a dataset, checked at once before anything is fitted.

:func:`check_training_data` replays the splits :func:`train.risk.train` will make (the seeded
60/20/20 split by group, the MLP's validation part of the training split, the ``--resplits``
calibration/test resplits of the held-out groups) on the dataset's ``group`` column alone, and
reports every limit the data misses in one ``ValueError``, each with what would satisfy it: the
number of trajectories (segments), of groups, of calibration trajectories that split conformal
needs at ``alpha``, and a spread of ``v_max`` for the v_max-linear fit (constant-speed data makes
its slope arbitrary: ``877566 cm + -1755123 cm/(m/s) * v_max`` on one such set).
"""

from __future__ import annotations

import math

import numpy as np

from risk_models.fit import split_by_group

__all__ = [
    "MIN_TRAJECTORIES",
    "MIN_GROUPS",
    "MIN_VMAX_SPREAD",
    "FRACTIONS",
    "VAL_FRACTION",
    "calibration_need",
    "problems",
]

MIN_TRAJECTORIES = 50  # the dataset size train refuses below (collected trajectories or imported segments)
ALPHA = 0.05  # ``risk-mppi train --alpha``'s default
RESPLITS = 5  # ``risk-mppi train --resplits``' default
MIN_GROUPS = 3  # groups the 60/20/20 split by group needs at the least (one per part)
MIN_VMAX_SPREAD = 0.05  # [m/s] range of v_max over the training split below which the linear fit is degenerate
FRACTIONS = (0.6, 0.2, 0.2)  # train / calibration / test (train.risk.train)
VAL_FRACTION = 0.2  # the MLP's validation part of the training split (risk_models.fit.fit_mlp's default)


def calibration_need(alpha: float) -> int:
    """The fewest calibration scores split conformal needs at ``alpha``
    (:func:`risk_models.conformal.conformal_rank`: ``k = ceil((n + 1)(1 - alpha)) <= n``)."""
    return math.ceil((1.0 - alpha) / alpha - 1e-9)


def _parts(group, fractions, seed):
    try:
        return split_by_group(group, fractions, seed)
    except ValueError:
        return None


def problems(
    group, v_max, alpha: float, seed: int, resplits: int, imported: bool = False, stride_helps: bool = True
) -> list[str]:
    """Every limit of :mod:`train.risk` that a dataset with these ``group (M,)`` and ``v_max (M,)``
    columns misses, each as ``what is wrong (what would satisfy it)``; ``[]`` if none.
    ``stride_helps``: for an imported log, whether a shorter ``--stride`` could add segments (no
    piece of it longer than one segment: it cannot, and the advice leaves it out)."""
    g = np.asarray(group)
    M = int(g.shape[0])
    n_groups = int(np.unique(g).shape[0])
    unit = "segments" if imported else "trajectories"
    more = "a larger --trajectories"
    if imported:
        more = (
            "a longer log or a shorter --stride"
            if stride_helps
            else "a longer log: no piece of this one is longer than a segment, so no --stride adds one"
        )
    more_groups = (
        "several flights or pieces of log separated by gaps" if imported else "a larger --trajectories (more shards)"
    )
    need = calibration_need(alpha)
    out = []
    if M < MIN_TRAJECTORIES:
        out.append(f"M = {M} {unit} < {MIN_TRAJECTORIES} ({more})")
    parts = _parts(g, FRACTIONS, seed)
    if parts is None:
        if imported:
            missing = max(MIN_GROUPS - n_groups, 1)
            out.append(
                f"{n_groups} group(s) are too few for the 60/20/20 split by group (need >= {MIN_GROUPS} independent "
                f"groups, got {n_groups}: a group is one contiguous piece of log, a flight or a stretch between "
                f"gaps, and overlapping segments (--stride) stay in their piece's group; record {missing} more "
                f"flight(s), each at least one segment long, and train on the imports together: --data a.npz b.npz)"
            )
        else:
            out.append(
                f"{n_groups} group(s) are too few for the 60/20/20 split by group (at least {MIN_GROUPS}, more for "
                f"even parts: {more_groups})"
            )
    else:
        tr, cal, te = parts
        if len(cal) < need:
            total = math.ceil(need / FRACTIONS[1])
            out.append(
                f"the calibration split holds {len(cal)} {unit}, alpha = {alpha:g} needs at least n = {need} "
                f"(about {total} {unit} in all, got {M}: about {max(total - M, 1)} more, or a larger --alpha)"
            )
        if _parts(g[tr], (1.0 - VAL_FRACTION, VAL_FRACTION), seed) is None:
            out.append(
                f"the training split's {np.unique(g[tr]).shape[0]} group(s) leave none for the MLP's validation "
                f"part ({more_groups})"
            )
        held = np.concatenate([cal, te])
        groups_held = np.unique(g[held])
        worst = None
        for r in range(resplits):  # as train.risk._resplit
            rng = np.random.default_rng(seed + 1 + r)
            g_cal = set(rng.permutation(groups_held)[: len(groups_held) // 2].tolist())
            in_cal = np.isin(g[held], list(g_cal))
            n_cal, n_te = int(in_cal.sum()), int((~in_cal).sum())
            if n_cal < need or n_te < 1:
                worst = (n_cal, n_te) if worst is None else min(worst, (n_cal, n_te))
        if worst is not None:
            out.append(
                f"a calibration/test resplit holds {worst[0]} calibration and {worst[1]} test {unit}, alpha = "
                f"{alpha:g} needs at least n = {need} and 1 ({more}, or --resplits 0)"
            )
        v = np.asarray(v_max, dtype=float)[tr]
        if v.size and float(np.ptp(v)) < MIN_VMAX_SPREAD:
            out.append(
                f"v_max spans only {float(np.ptp(v)):.3g} m/s ({float(v.min()):.3f} to {float(v.max()):.3f}) in the "
                f"training split: the v_max-linear fit would be degenerate (fly varied speeds: a spread of at "
                f"least {MIN_VMAX_SPREAD:g} m/s)"
            )
    return out
