"""The benchmarks' shared scenes: the seeded random world of ``benchmarks/planner.py`` (6 x 4 x
1.5 m, boxes with yaw and cylinders), also read by ``planner_quality.py`` and ``compile.py``."""

from __future__ import annotations

import numpy as np

from torch_mppi.world import Box, Cylinder, World

BOUNDS = ((0.0, 0.0, 0.0), (6.0, 4.0, 1.5))


def random_world(seed: int, n: int = 20, partial: int = 0) -> World:
    """``n`` obstacles (boxes with yaw and cylinders) away from the start (0.5, 0.5) and the
    goal (5.5, 3.5); the first ``partial`` of them stop below the ceiling."""
    rng = np.random.default_rng(seed)
    obstacles = []
    while len(obstacles) < n:
        c = rng.uniform((0.8, 0.4), (5.2, 3.6))
        if min(np.linalg.norm(c - (0.5, 0.5)), np.linalg.norm(c - (5.5, 3.5))) < 0.6:
            continue
        h = 0.9 if len(obstacles) < partial else 1.5
        if rng.random() < 0.6:
            obstacles.append(
                Box(center=(c[0], c[1], h / 2), size=(*rng.uniform(0.1, 0.5, 2), h), yaw=rng.uniform(0, np.pi))
            )
        else:
            obstacles.append(Cylinder(center=(c[0], c[1], h / 2), radius=rng.uniform(0.05, 0.2), height=h))
    return World(obstacles, BOUNDS)
