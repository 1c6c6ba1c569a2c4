"""Obstacle sampling shared by the scenarios: random primitives, placed off the robot."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cadp_gym.robot.collision import SphereCover
from cadp_gym.scene import Obstacle, ObstacleType, Scene

__all__ = ["ShapeDistribution", "random_quat", "yaw_quat", "sample_obstacle", "place_obstacles"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ShapeDistribution:
    """What obstacles look like: types, a size range (m) and how they may be rotated.

    ``size_range`` bounds every dimension that the type uses (radius, half extents, half
    lengths); ``aspect_range`` stretches one dimension of boxes, cylinders and capsules by a factor
    drawn from it; ``rotation`` is ``"yaw"`` (about the vertical only) or ``"any"``.
    """

    types: tuple[ObstacleType, ...] = ("box", "sphere", "cylinder")
    size_range: tuple[float, float] = (0.03, 0.07)
    aspect_range: tuple[float, float] = (1.0, 2.0)
    rotation: str = "yaw"

    def __post_init__(self) -> None:
        lo, hi = self.size_range
        if not 0 < lo <= hi:
            raise ValueError(f"size_range must satisfy 0 < lo <= hi, got {self.size_range}")
        if not 0 < self.aspect_range[0] <= self.aspect_range[1]:
            raise ValueError(f"aspect_range must satisfy 0 < lo <= hi, got {self.aspect_range}")
        if self.rotation not in ("yaw", "any"):
            raise ValueError(f"rotation must be 'yaw' or 'any', got {self.rotation!r}")
        if not self.types:
            raise ValueError("types must not be empty")


def random_quat(rng: np.random.Generator) -> tuple[float, float, float, float]:
    """A uniformly random unit quaternion (w, x, y, z)."""
    v = rng.normal(size=4)
    v /= np.linalg.norm(v)
    return (float(v[0]), float(v[1]), float(v[2]), float(v[3]))


def yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    """The quaternion of a rotation by ``yaw`` about the z axis."""
    return (float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2)))


def sample_obstacle(rng: np.random.Generator, dist: ShapeDistribution, center: ArrayLike, name: str = "") -> Obstacle:
    """One obstacle of ``dist`` centred at ``center``."""
    kind: ObstacleType = dist.types[int(rng.integers(len(dist.types)))]
    lo, hi = dist.size_range
    s = rng.uniform(lo, hi, size=3)
    stretch = rng.uniform(*dist.aspect_range)
    if kind == "box":
        s[int(rng.integers(3))] *= stretch
        size = (float(s[0]), float(s[1]), float(s[2]))
    elif kind == "sphere":
        size = (float(s[0]), 0.0, 0.0)
    else:  # cylinder / capsule: radius, half length
        size = (float(s[0]), float(s[1] * stretch), 0.0)
    quat = yaw_quat(rng.uniform(-np.pi, np.pi)) if dist.rotation == "yaw" else random_quat(rng)
    x, y, z = (float(v) for v in np.asarray(center, dtype=np.float64).reshape(3))
    return Obstacle(type=kind, pos=(x, y, z), size=size, quat=quat, name=name)


def _lowest_point(ob: Obstacle) -> float:
    """A lower bound of the obstacle's lowest z (its bounding sphere)."""
    return float(ob.pos[2] - ob.bounding_radius())


def place_obstacles(
    rng: np.random.Generator,
    proposals: Sequence[FloatArray],
    dist: ShapeDistribution,
    keep_free: FloatArray,
    cover: SphereCover,
    min_clearance: float,
    base: Scene,
    jitter: float = 0.05,
    attempts: int = 30,
) -> list[Obstacle]:
    """Place one obstacle near each proposed centre, keeping the configurations ``keep_free``
    ``(K, 7)`` at least ``min_clearance`` from it and keeping it above the table.

    A proposal that finds no valid placement within ``attempts`` jittered tries is dropped.
    """
    centers = cover.world_centers(keep_free).reshape(-1, 3)  # (K*S, 3)
    radii = np.tile(cover.radii, len(keep_free))
    table = base.table_height
    out: list[Obstacle] = []
    for i, c in enumerate(proposals):
        for _ in range(attempts):
            ob = sample_obstacle(
                rng, dist, np.asarray(c) + rng.normal(scale=jitter, size=3), name=f"obstacle{len(base.obstacles) + i}"
            )
            if table is not None and _lowest_point(ob) < table + 0.01:
                continue
            if float(np.min(ob.signed_distance(centers) - radii)) >= min_clearance:
                out.append(ob)
                break
    return out
