"""``CADP-DynamicObstacle-v0``: obstacles that cross the robot's way, and obstacles that appear.

Each moving obstacle (a mocap body) travels at constant velocity on a straight line through a
point of the start-goal segment, which it crosses at a drawn time; each appearing obstacle is
absent (not observed, not simulated) until its drawn appearance time, then stays beside the way.
Positions and velocities of the obstacles present are in the observation. Every obstacle keeps
clear of the start configuration at t = 0 and of the goal configuration once it has passed.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from cadp_gym.envs.cluttered import ClutteredConfig, ClutteredEnv, sample_cluttered
from cadp_gym.envs.layout import Layout
from cadp_gym.envs.sampling import ShapeDistribution, sample_obstacle
from cadp_gym.exceptions import ScenarioSamplingError
from cadp_gym.robot.kinematics import tcp_position
from cadp_gym.scene import Obstacle, Scene

__all__ = ["DynamicObstacleConfig", "DynamicObstacleEnv"]


def _movers() -> ShapeDistribution:
    return ShapeDistribution(types=("sphere", "box"), size_range=(0.03, 0.05), aspect_range=(1.0, 1.2))


@dataclass(frozen=True)
class DynamicObstacleConfig(ClutteredConfig):
    """Static clutter plus ``n_moving`` crossing obstacles and ``n_appearing`` late ones."""

    max_episode_steps: int = 120
    n_obstacles: tuple[int, int] = (2, 4)  # static ones
    n_between: tuple[int, int] = (0, 1)
    n_moving: tuple[int, int] = (1, 2)
    n_appearing: tuple[int, int] = (1, 1)
    mover_shapes: ShapeDistribution = field(default_factory=_movers)
    speed_range: tuple[float, float] = (0.05, 0.2)  # m/s
    crossing_time: tuple[float, float] = (1.5, 5.0)  # s
    appear_time: tuple[float, float] = (1.0, 4.0)  # s
    appear_offset: float = 0.15  # m, least distance of an appearing obstacle from the segment

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("n_moving", "n_appearing", "speed_range", "crossing_time", "appear_time"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"DynamicObstacleConfig.{name} must satisfy 0 <= lo <= hi, got {(lo, hi)}")
        total = self.n_obstacles[1] + self.n_moving[1] + self.n_appearing[1]
        if total > self.max_obstacles:
            raise ValueError(
                f"DynamicObstacleConfig: up to {total} obstacles exceed max_obstacles={self.max_obstacles}"
            )


def _perpendicular(rng: np.random.Generator, axis: NDArray[np.float64], flat: float) -> NDArray[np.float64]:
    """A random unit vector orthogonal to ``axis`` (its z component scaled by ``flat`` first)."""
    v = rng.normal(size=3)
    v[2] *= flat
    v -= (v @ axis) / (axis @ axis) * axis
    return v / np.linalg.norm(v)


class DynamicObstacleEnv(ClutteredEnv):
    """Reach while obstacles move across the way and new ones appear."""

    config_class = DynamicObstacleConfig
    config: DynamicObstacleConfig

    def sample_layout(self, rng: np.random.Generator) -> Layout:
        """Draw layouts until one holds the drawn numbers of moving and appearing obstacles."""
        for _ in range(self.config.attempts):
            layout = self._try_layout(rng)
            if layout is not None:
                return layout
        raise ScenarioSamplingError("no layout with its moving and appearing obstacles placed")

    def _try_layout(self, rng: np.random.Generator) -> Layout | None:
        c = self.config
        base, q_goal = sample_cluttered(self, rng, c, c.shapes)
        p0, axis = tcp_position(base.q_start), base.goal - tcp_position(base.q_start)
        start_pts = self.cover.world_centers(base.q_start[None]).reshape(-1, 3)
        goal_pts = self.cover.world_centers(q_goal[None]).reshape(-1, 3)
        horizon = c.max_episode_steps * c.dt
        obstacles: list[Obstacle] = list(base.scene.obstacles)

        movers: list[Obstacle] = []
        n_moving = int(rng.integers(c.n_moving[0], c.n_moving[1] + 1))
        for _ in range(20 * n_moving):
            if len(movers) >= n_moving:
                break
            crossing = p0 + rng.uniform(0.25, 0.75) * axis
            t_cross = rng.uniform(*c.crossing_time)
            v = _perpendicular(rng, axis, 0.3) * rng.uniform(*c.speed_range)
            ob = sample_obstacle(rng, c.mover_shapes, crossing - v * t_cross, name=f"mover{len(movers)}")
            ob = replace(ob, velocity=(float(v[0]), float(v[1]), float(v[2])))
            later = np.linspace(t_cross + 2.0, max(horizon, t_cross + 2.0), 5)
            # A robot that waits at its start is never run over: the way is crossed, not the arm.
            always = np.arange(0.0, horizon + 1e-9, 0.1)
            if self._clear(ob, start_pts, always) and self._clear(ob, goal_pts, later):
                movers.append(ob)

        late: list[Obstacle] = []
        n_appear = int(rng.integers(c.n_appearing[0], c.n_appearing[1] + 1))
        for _ in range(20 * n_appear):
            if len(late) >= n_appear:
                break
            side = _perpendicular(rng, axis, 1.0)
            center = p0 + rng.uniform(0.3, 0.7) * axis + side * (c.appear_offset + rng.uniform(0.0, 0.05))
            ob = sample_obstacle(rng, c.mover_shapes, center, name=f"late{len(late)}")
            ob = replace(ob, appear_time=float(rng.uniform(*c.appear_time)))
            above = ob.pos[2] - ob.bounding_radius() > 0.01
            if above and self._clear(ob, goal_pts, [horizon]):
                late.append(ob)
        if len(movers) < n_moving or len(late) < n_appear:
            return None
        return Layout(Scene(tuple(obstacles + movers + late)), base.q_start, base.goal)

    def _clear(self, ob: Obstacle, points: NDArray[np.float64], times: object) -> bool:
        """Whether ``ob`` keeps the scenario's clearance from the spheres at ``points`` at all ``times``
        (one query: a point ``p`` at time ``t`` is ``p - v t`` at time 0 for an obstacle of velocity ``v``)."""
        radii = np.resize(self.cover.radii, len(points))
        t = np.asarray(times, dtype=np.float64).reshape(-1, 1, 1)  # (n, 1, 1)
        shifted = points[None] - t * np.asarray(ob.velocity)  # (n, S, 3)
        if ob.appear_time > 0.0:  # appearing obstacles do not move: check them where they stand
            return bool(np.min(ob.signed_distance(points, ob.appear_time) - radii) >= self.config.obstacle_clearance)
        d = ob.signed_distance(shifted.reshape(-1, 3), 0.0).reshape(t.shape[0], -1) - radii
        return bool(np.min(d) >= self.config.obstacle_clearance)
