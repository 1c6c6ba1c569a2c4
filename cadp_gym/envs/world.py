"""The MuJoCo world: the FR3, the table, a goal marker and a fixed number of obstacle slots.

The model is compiled once per environment. A new layout never recompiles it: each obstacle of a
:class:`~cadp_gym.scene.Scene` is written into a slot (a mocap body with one geom) by setting the
geom's type, size, bounding radius and box, and unused slots are parked far below the table with
their contacts switched off. That keeps ``reset`` with a new layout cheap and keeps
``env.unwrapped.model`` the same object for the whole life of the env (renderers stay valid).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from cadp_gym.robot import mjcf
from cadp_gym.scene import Obstacle, Scene

__all__ = ["GOAL_MARKER_RADIUS", "World", "world_mjcf", "PARK_POSITION"]

PARK_POSITION = np.array([0.0, 0.0, -10.0])
_GEOM_TYPES = {
    "box": mujoco.mjtGeom.mjGEOM_BOX,
    "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
    "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
    "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
}
_COLORS = np.array(
    [
        [0.85, 0.33, 0.10, 1.0],
        [0.10, 0.45, 0.80, 1.0],
        [0.93, 0.69, 0.13, 1.0],
        [0.49, 0.18, 0.56, 1.0],
        [0.47, 0.67, 0.19, 1.0],
        [0.30, 0.75, 0.93, 1.0],
    ]
)


GOAL_MARKER_RADIUS = 0.03  # m: the goal's sphere in the pictures (drawn only)
_GOAL_RGBA = "1 0 0.8 1"  # magenta, lit from within (emission): no obstacle colour is near it


def world_mjcf(max_obstacles: int, timestep: float, width: int = 640, height: int = 480) -> str:
    """The full model: the robot first (it is the first top-level body), then the rest."""
    slots = "".join(
        f'<body name="obstacle{k}" mocap="true" pos="{" ".join(map(str, PARK_POSITION))}">'
        f'<geom name="obstacle{k}" class="obstacle" type="sphere" size="0.05"/></body>'
        for k in range(max_obstacles)
    )
    return (
        '<mujoco model="cadp_fr3">'
        '<compiler angle="radian" autolimits="true"/>'
        f'<option timestep="{timestep:.12g}" integrator="implicitfast"/>'
        f'<visual><global offwidth="{width}" offheight="{height}"/>'
        '<quality shadowsize="4096"/><headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5"/></visual>'
        "<asset>"
        '<texture name="grid" type="2d" builtin="checker" rgb1="0.82 0.82 0.80" rgb2="0.72 0.72 0.70" '
        'width="512" height="512"/>'
        '<material name="grid" texture="grid" texrepeat="8 8" reflectance="0.05"/>'
        f'<material name="goal" rgba="{_GOAL_RGBA}" emission="0.6" specular="0.2"/>'
        "</asset>"
        "<default>"
        f"{mjcf.robot_default_xml()}"
        f'<default class="obstacle"><geom contype="{mjcf.WORLD_CONTYPE}" '
        f'conaffinity="{mjcf.WORLD_CONAFFINITY}" rgba="0.85 0.33 0.10 1"/></default>'
        "</default>"
        "<worldbody>"
        f"{mjcf.robot_body_xml()}"
        '<light name="key" pos="0.6 -0.6 2.0" dir="-0.2 0.2 -1" castshadow="true"/>'
        f'<geom name="table" type="plane" size="2 2 0.05" material="grid" '
        f'contype="{mjcf.WORLD_CONTYPE}" conaffinity="{mjcf.WORLD_CONAFFINITY}"/>'
        # the goal: drawn only (a site: no contacts, no obstacle row), in a colour no obstacle has, on
        # a mocap body (a site of the world body is not moved by a new site_pos)
        f'<body name="goal" mocap="true"><site name="goal" type="sphere" size="{GOAL_MARKER_RADIUS}" '
        f'material="goal" rgba="{_GOAL_RGBA}"/></body>'
        f"{slots}"
        "</worldbody>"
        f"<contact>{mjcf.robot_contact_xml()}</contact>"
        f"<actuator>{mjcf.robot_actuator_xml()}</actuator>"
        "</mujoco>"
    )


def _aabb_half(ob: Obstacle) -> tuple[float, float, float]:
    r, h, z = ob.size
    if ob.type == "box":
        return (r, h, z)
    if ob.type == "sphere":
        return (r, r, r)
    if ob.type == "cylinder":
        return (r, r, h)
    return (r, r, h + r)  # capsule


class World:
    """A compiled model with ``max_obstacles`` slots, and the bookkeeping to fill them."""

    def __init__(self, max_obstacles: int, timestep: float, width: int = 640, height: int = 480):
        self.max_obstacles = max_obstacles
        self.model = mujoco.MjModel.from_xml_string(world_mjcf(max_obstacles, timestep, width, height))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.site_ee = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "ee")
        self.site_goal = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "goal")
        self.goal_mocap = int(m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "goal")])
        self.geom_table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table")
        # The moving bodies of the robot (links 1-7 and the tool), e.g. for a mass mismatch.
        self.robot_bodies = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"link{i}") for i in range(1, 8)]
            + [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "tool")]
        )
        self.robot_geom = np.isin(m.geom_bodyid, self.robot_bodies)  # (ngeom,): a geom of a moving link
        self.slot_geom = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"obstacle{k}") for k in range(max_obstacles)]
        )
        self.slot_mocap = np.array(
            [
                m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"obstacle{k}")]
                for k in range(max_obstacles)
            ]
        )
        # Per-slot state of the current scene: position at t = 0, velocity, appearance time.
        self.n_active = 0
        self._pos0 = np.zeros((max_obstacles, 3))
        self._quat = np.tile([1.0, 0.0, 0.0, 0.0], (max_obstacles, 1))
        self._vel = np.zeros((max_obstacles, 3))
        self._appear = np.zeros(max_obstacles)
        self._moving = False

    def set_scene(self, scene: Scene) -> None:
        """Write ``scene`` into the slots (raises ``ValueError`` when it has too many obstacles)."""
        if len(scene.obstacles) > self.max_obstacles:
            raise ValueError(f"scene has {len(scene.obstacles)} obstacles, this env has {self.max_obstacles} slots")
        m = self.model
        for k in range(self.max_obstacles):
            g = self.slot_geom[k]
            if k < len(scene.obstacles):
                ob = scene.obstacles[k]
                m.geom_type[g] = _GEOM_TYPES[ob.type]
                m.geom_size[g] = ob.size
                half = _aabb_half(ob)
                m.geom_aabb[g] = (0.0, 0.0, 0.0, *half)
                m.geom_rbound[g] = math.sqrt(sum(x * x for x in half))
                m.geom_rgba[g] = _COLORS[k % len(_COLORS)]
                m.geom_contype[g] = mjcf.WORLD_CONTYPE
                m.geom_conaffinity[g] = mjcf.WORLD_CONAFFINITY
                self._quat[k] = ob.quat
                self._pos0[k] = ob.pos
                self._vel[k] = ob.velocity
                self._appear[k] = ob.appear_time
            else:
                m.geom_contype[g] = 0
                m.geom_conaffinity[g] = 0
                m.geom_rgba[g, 3] = 0.0
                self._quat[k] = (1.0, 0.0, 0.0, 0.0)
                self._pos0[k] = PARK_POSITION
                self._vel[k] = 0.0
                self._appear[k] = 0.0
        self.n_active = len(scene.obstacles)
        self._moving = bool(np.any(self._vel[: self.n_active]) or np.any(self._appear[: self.n_active] > 0))
        if scene.table_height is None:
            m.geom_contype[self.geom_table] = 0
            m.geom_conaffinity[self.geom_table] = 0
            m.geom_rgba[self.geom_table, 3] = 0.0
        else:
            m.geom_pos[self.geom_table, 2] = scene.table_height
            m.geom_contype[self.geom_table] = mjcf.WORLD_CONTYPE
            m.geom_conaffinity[self.geom_table] = mjcf.WORLD_CONAFFINITY
            m.geom_rgba[self.geom_table, 3] = 1.0
        self.place_obstacles(0.0, force=True)

    @property
    def moving(self) -> bool:
        """Whether any obstacle of the scene moves or appears later."""
        return self._moving

    def obstacle_positions(self, t: float) -> NDArray[np.float64]:
        """``(max_obstacles, 3)`` positions at time ``t``; absent obstacles at the park position."""
        pos = self._pos0 + self._vel * t
        absent = self._appear > t
        if absent.any():
            pos[absent] = PARK_POSITION
        return pos

    def movers(self) -> NDArray[np.intp]:
        """The slots whose obstacle moves (a non-zero velocity)."""
        return np.flatnonzero(np.any(self._vel[: self.n_active] != 0.0, axis=1))

    def velocities(self) -> NDArray[np.float64]:
        """``(max_obstacles, 3)`` the obstacles' velocities (a copy)."""
        return self._vel.copy()

    def set_motion(self, slot: int, pos0: ArrayLike, velocity: ArrayLike) -> None:
        """The obstacle of ``slot`` at ``pos0 + velocity t`` from now on (``(3,)`` each; a mover
        that changes its velocity, :mod:`cadp_gym.envs.movers`)."""
        self._pos0[slot] = pos0
        self._vel[slot] = velocity

    def pending(self, t0: float, t1: float) -> NDArray[np.intp]:
        """Slots whose obstacle appears in ``(t0, t1]``."""
        a = self._appear[: self.n_active]
        return np.flatnonzero((a > t0) & (a <= t1))

    def postpone(self, slot: int, t: float) -> None:
        """Make the obstacle of ``slot`` appear at ``t`` instead (not before)."""
        self._appear[slot] = max(float(self._appear[slot]), t)

    def present(self, t: float) -> NDArray[np.bool_]:
        """``(max_obstacles,)`` which slots hold an obstacle that exists at time ``t``."""
        mask = np.zeros(self.max_obstacles, dtype=bool)
        mask[: self.n_active] = self._appear[: self.n_active] <= t
        return mask

    def place_obstacles(self, t: float, force: bool = False) -> None:
        """Move the mocap bodies to where the obstacles are at time ``t``."""
        if force:  # orientations are constant: set them with every full placement
            self.data.mocap_quat[self.slot_mocap] = self._quat
        if self._moving or force:
            self.data.mocap_pos[self.slot_mocap] = self.obstacle_positions(t)

    def set_goal(self, goal: NDArray[np.float64]) -> None:
        """Move the goal marker to ``goal`` ``(3,)`` (after ``mj_resetData``, which resets it)."""
        self.data.mocap_pos[self.goal_mocap] = goal
