"""``CADP-NarrowPassage-v0``: reach through a slot in a wall.

The wall faces the robot (its normal is the base x axis) and has a rectangular slot 15 cm wide
(y) and 20 cm high (z), the paper's cross-section, and 12 cm deep (x; the paper: 30 cm). It is
built from four boxes around the slot. The goal lies on the slot's axis just behind the wall;
the start puts the TCP in front of the entrance, on a line at a drawn approach angle (yaw,
+-15 deg) to the slot's axis. Inside the slot region (a speed zone) the joint speed limit is
0.3 rad/s, and success needs the whole traversal without contact.

Differences from the paper, and why (see docs/paper-notes.md): the FR3's wrist (link 6 sits
0.088 m off the tool axis, with a 0.05 m radius) cannot enter a 15 x 20 cm opening, so the TCP
gets at most about 0.16 m past the entrance: behind a 30 cm deep slot no goal is reachable. The
default depth, 12 cm, leaves a goal 2 cm behind the wall with a few millimetres of clearance (a
test shows such a goal configuration exists). The paper's start, 50 cm in front of the entrance,
is a parameter with a default of 20 cm, and the collision margin is 0 (``delta_safe`` = 5 cm
cannot hold in a slot that leaves 3.5 cm on either side of an 8 cm tool).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cadp_gym.envs.config import FR3EnvConfig
from cadp_gym.envs.fr3_env import FR3Env
from cadp_gym.envs.layout import Layout, SpeedZone, reach_configurations
from cadp_gym.exceptions import ScenarioSamplingError
from cadp_gym.scene import Obstacle, Scene

__all__ = ["NarrowPassageConfig", "NarrowPassageEnv", "wall_with_slot"]


@dataclass(frozen=True)
class NarrowPassageConfig(FR3EnvConfig):
    """Geometry of the wall and the slot (m), and the start and goal placement."""

    max_episode_steps: int = 150
    success_requires_no_collision: bool = True
    delta_safe: float = 0.0  # m: contact is the limit in the slot (see the module doc)
    start_clearance: float = 0.05  # m from the wall at the start configuration
    slot_width: float = 0.15  # y
    slot_height: float = 0.20  # z
    slot_depth: float = 0.12  # x, the wall's thickness (the paper: 0.30, unreachable)
    wall_width: float = 0.9  # y extent of the wall
    wall_height: float = 0.75  # z extent of the wall (from the table)
    wall_x: tuple[float, float] = (0.30, 0.34)  # front face
    slot_y: tuple[float, float] = (-0.05, 0.05)  # slot centre
    slot_z: tuple[float, float] = (0.40, 0.48)
    goal_behind: float = 0.02  # m behind the back face
    start_distance: float = 0.20  # m in front of the entrance (the paper: 0.5, see the module doc)
    approach_angle: float = float(np.deg2rad(15.0))  # +- rad
    slot_speed_limit: float = 0.3  # rad/s inside the slot region
    attempts: int = 10

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("slot_width", "slot_height", "slot_depth", "wall_width", "wall_height", "start_distance"):
            if not getattr(self, name) > 0:
                raise ValueError(f"NarrowPassageConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.slot_width >= self.wall_width or self.slot_height >= self.wall_height:
            raise ValueError("NarrowPassageConfig: the slot must be smaller than the wall")


def wall_with_slot(
    front_x: float,
    depth: float,
    width: float,
    height: float,
    slot_y: float,
    slot_z: float,
    slot_w: float,
    slot_h: float,
) -> tuple[Obstacle, ...]:
    """Four boxes: left and right of the slot (full height), below and above it (slot width)."""
    cx, hx = front_x + depth / 2, depth / 2
    y0, y1 = -width / 2, width / 2
    sy0, sy1 = slot_y - slot_w / 2, slot_y + slot_w / 2
    sz0, sz1 = slot_z - slot_h / 2, slot_z + slot_h / 2

    def box(name: str, ylo: float, yhi: float, zlo: float, zhi: float) -> Obstacle:
        return Obstacle(
            type="box",
            pos=(cx, (ylo + yhi) / 2, (zlo + zhi) / 2),
            size=(hx, (yhi - ylo) / 2, (zhi - zlo) / 2),
            name=name,
        )

    return (
        box("wall_left", y0, sy0, 0.0, height),
        box("wall_right", sy1, y1, 0.0, height),
        box("wall_below", sy0, sy1, 0.0, sz0),
        box("wall_above", sy0, sy1, sz1, height),
    )


class NarrowPassageEnv(FR3Env):
    """Thread the end effector through the slot to the goal behind the wall."""

    config_class = NarrowPassageConfig
    config: NarrowPassageConfig
    # nearly along the slot's axis, so that the goal behind the wall shows through the slot
    camera = ((0.35, 0.0, 0.3), 1.9, 20.0, -15.0)

    def sample_layout(self, rng: np.random.Generator) -> Layout:
        c = self.config
        for _ in range(c.attempts):
            fx = rng.uniform(*c.wall_x)
            sy, sz = rng.uniform(*c.slot_y), rng.uniform(*c.slot_z)
            scene = Scene(
                wall_with_slot(fx, c.slot_depth, c.wall_width, c.wall_height, sy, sz, c.slot_width, c.slot_height)
            )
            goal = np.array([fx + c.slot_depth + c.goal_behind, sy, sz])
            yaw = rng.uniform(-c.approach_angle, c.approach_angle)
            start = np.array([fx, sy, sz]) - c.start_distance * np.array([np.cos(yaw), np.sin(yaw), 0.0])
            q = reach_configurations(rng, start, scene, self.cover, c.start_clearance, seeds=24, iterations=40)
            if len(q):
                zone = SpeedZone(
                    center=(fx + c.slot_depth / 2, sy, sz),
                    half_extents=(c.slot_depth / 2 + 0.02, c.slot_width / 2 + 0.02, c.slot_height / 2 + 0.02),
                    v_max=c.slot_speed_limit,
                )
                return Layout(scene, q[0], goal, (zone,))
        raise ScenarioSamplingError("no collision-free start configuration in front of the slot")
