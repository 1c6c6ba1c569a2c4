"""``CADP-NovelObstacle-v0``: the cluttered task with shapes and sizes the training never saw.

The training distribution (:class:`~cadp_gym.envs.cluttered.ClutteredConfig`) has boxes,
spheres and cylinders of 3-7 cm (stretched at most 2x), rotated about the vertical only. Here:
capsules, long rods and plates (stretched 2.5-5x), large blocks of 8-12 cm, all with arbitrary 3D
orientations.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cadp_gym.envs.cluttered import ClutteredConfig, ClutteredEnv, sample_cluttered
from cadp_gym.envs.layout import Layout
from cadp_gym.envs.sampling import ShapeDistribution

__all__ = ["NovelObstacleConfig", "NovelObstacleEnv"]


def _thin() -> ShapeDistribution:
    return ShapeDistribution(
        types=("capsule", "box", "cylinder"), size_range=(0.015, 0.04), aspect_range=(2.5, 5.0), rotation="any"
    )


def _large() -> ShapeDistribution:
    return ShapeDistribution(
        types=("box", "capsule", "sphere"), size_range=(0.08, 0.12), aspect_range=(1.0, 1.3), rotation="any"
    )


@dataclass(frozen=True)
class NovelObstacleConfig(ClutteredConfig):
    """Two out-of-distribution families; each layout is of the large one with probability ``p_large``."""

    n_obstacles: tuple[int, int] = (4, 8)
    n_between: tuple[int, int] = (1, 2)
    shapes: ShapeDistribution = field(default_factory=_thin)
    large_shapes: ShapeDistribution = field(default_factory=_large)
    p_large: float = 0.35

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.0 <= self.p_large <= 1.0:
            raise ValueError(f"NovelObstacleConfig.p_large must be in [0, 1], got {self.p_large}")


class NovelObstacleEnv(ClutteredEnv):
    """Generalisation test: obstacles outside the cluttered training distribution."""

    config_class = NovelObstacleConfig
    config: NovelObstacleConfig

    def sample_layout(self, rng: np.random.Generator) -> Layout:
        c = self.config
        shapes = c.large_shapes if rng.random() < c.p_large else c.shapes
        return sample_cluttered(self, rng, c, shapes)[0]
