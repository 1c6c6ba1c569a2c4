"""Random scenes and trajectories for the safety-core tests (seeded numpy generators)."""

from __future__ import annotations

import numpy as np

from cadp_gym.robot import fr3
from cadp_gym.scene import Obstacle, Scene

KINDS = ("box", "sphere", "cylinder", "capsule")


def random_obstacle(rng: np.random.Generator, kind: str | None = None, moving: bool = False) -> Obstacle:
    """An obstacle of a random type, pose and size inside the arm's reach."""
    kind = str(rng.choice(KINDS)) if kind is None else kind
    pos = rng.uniform([-0.7, -0.7, 0.05], [0.7, 0.7, 1.0])
    quat = rng.normal(size=4)
    size = rng.uniform(0.03, 0.15, 3)
    if kind == "sphere":
        size[1:] = 0.0
    elif kind in ("cylinder", "capsule"):
        size[2] = 0.0
    velocity = rng.uniform(-0.2, 0.2, 3) if moving else np.zeros(3)
    return Obstacle(kind, pos, size, quat, velocity)


def random_scene(rng: np.random.Generator, n: int | None = None, moving: bool = False) -> Scene:
    """A scene of ``n`` (default 1-6) random obstacles above the table."""
    n = int(rng.integers(1, 7)) if n is None else n
    return Scene([random_obstacle(rng, moving=moving and i == 0) for i in range(n)], table_height=0.0)


def random_trajectories(rng: np.random.Generator, b: int, t: int, step: float = 0.05) -> np.ndarray:
    """``(b, t, 7)`` random walks from random configurations inside the joint limits."""
    q0 = rng.uniform(fr3.Q_MIN + 0.2, fr3.Q_MAX - 0.2, (b, 1, 7))
    steps = rng.normal(scale=step, size=(b, t, 7))
    steps[:, 0] = 0.0
    return q0 + np.cumsum(steps, axis=1)


def smoothstep_plan(q0: np.ndarray, q1: np.ndarray, t: int) -> np.ndarray:
    """``(t, 7)``: a rest-to-rest cubic from ``q0`` to ``q1``."""
    s = np.linspace(0.0, 1.0, t)[:, None]
    return q0 + (q1 - q0) * (3 * s**2 - 2 * s**3)
