"""``CADP-Cluttered-v0``: 5-10 random obstacles, some of them on the way from start to goal."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cadp_gym.envs.config import FR3EnvConfig
from cadp_gym.envs.fr3_env import WORKSPACE_HI, WORKSPACE_LO, FR3Env
from cadp_gym.envs.layout import Layout, sample_free_configurations
from cadp_gym.envs.sampling import ShapeDistribution, place_obstacles
from cadp_gym.exceptions import ScenarioSamplingError
from cadp_gym.robot.kinematics import tcp_position
from cadp_gym.scene import Obstacle, Scene

__all__ = ["ClutteredConfig", "ClutteredEnv", "sample_cluttered"]


@dataclass(frozen=True)
class ClutteredConfig(FR3EnvConfig):
    """The cluttered scenario: the training distribution of the learned policies."""

    n_obstacles: tuple[int, int] = (5, 10)  # inclusive range
    n_between: tuple[int, int] = (2, 3)  # of them, centred near the start-goal segment
    shapes: ShapeDistribution = field(default_factory=ShapeDistribution)
    min_start_goal_distance: float = 0.3  # m between the start TCP and the goal
    obstacle_clearance: float = 0.07  # m from the robot at its start and goal configurations
    attempts: int = 20

    def __post_init__(self) -> None:
        super().__post_init__()
        lo, hi = self.n_obstacles
        if not 0 <= lo <= hi:
            raise ValueError(f"ClutteredConfig.n_obstacles must be 0 <= lo <= hi, got {self.n_obstacles}")
        if hi > self.max_obstacles:
            raise ValueError(
                f"ClutteredConfig.n_obstacles {self.n_obstacles} exceeds max_obstacles={self.max_obstacles}"
            )
        if not 0 <= self.n_between[0] <= self.n_between[1] <= lo:
            raise ValueError(f"ClutteredConfig.n_between must lie in [0, n_obstacles[0]], got {self.n_between}")


def sample_start_goal(
    env: FR3Env, rng: np.random.Generator, scene: Scene, min_distance: float, attempts: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A start configuration, a goal configuration and its TCP, at least ``min_distance`` apart."""
    c = env.config
    for _ in range(attempts):
        qs = sample_free_configurations(rng, scene, env.cover, 16, c.delta_safe + 0.02, WORKSPACE_LO, WORKSPACE_HI)
        if len(qs) < 2:
            continue
        p = tcp_position(qs)
        far = np.linalg.norm(p[1:] - p[0], axis=1) >= min_distance
        if far.any():
            j = 1 + int(np.flatnonzero(far)[0])
            return qs[0], qs[j], p[j]
    raise ScenarioSamplingError("no start/goal pair found; loosen min_start_goal_distance")


def sample_cluttered(
    env: FR3Env, rng: np.random.Generator, cfg: ClutteredConfig, shapes: ShapeDistribution
) -> tuple[Layout, np.ndarray]:
    """Draw a cluttered layout from ``rng``; also returns the goal configuration ``(7,)``.

    A start/goal pair around which too few obstacles fit is dropped and a new one drawn.
    """
    for _ in range(cfg.attempts):
        out = _try_cluttered(env, rng, cfg, shapes)
        if out is not None:
            return out
    raise ScenarioSamplingError(f"no layout with >= {cfg.n_obstacles[0]} obstacles in {cfg.attempts} draws")


def _try_cluttered(
    env: FR3Env, rng: np.random.Generator, cfg: ClutteredConfig, shapes: ShapeDistribution
) -> tuple[Layout, np.ndarray] | None:
    empty = Scene(obstacles=())
    q_start, q_goal, goal = sample_start_goal(env, rng, empty, cfg.min_start_goal_distance, cfg.attempts)
    p_start = tcp_position(q_start)
    n = int(rng.integers(cfg.n_obstacles[0], cfg.n_obstacles[1] + 1))
    n_between = int(rng.integers(cfg.n_between[0], cfg.n_between[1] + 1))
    keep = np.stack([q_start, q_goal])
    obstacles: list[Obstacle] = []
    for k in range(n):
        for _ in range(cfg.attempts):
            if k < n_between:  # on the way: near a point of the start-goal segment
                center = p_start + rng.uniform(0.3, 0.7) * (goal - p_start)
            else:
                center = rng.uniform(WORKSPACE_LO, WORKSPACE_HI)
            placed = place_obstacles(
                rng, [center], shapes, keep, env.cover, cfg.obstacle_clearance, Scene(tuple(obstacles)), attempts=3
            )
            if placed:
                obstacles += placed
                break
    if len(obstacles) < cfg.n_obstacles[0]:
        return None
    return Layout(Scene(tuple(obstacles)), q_start, goal), q_goal


class ClutteredEnv(FR3Env):
    """Reach through clutter; the layout is drawn from the reset seed."""

    config_class = ClutteredConfig
    config: ClutteredConfig

    def sample_layout(self, rng: np.random.Generator) -> Layout:
        return sample_cluttered(self, rng, self.config, self.config.shapes)[0]
