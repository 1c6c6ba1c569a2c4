"""Obstacle scenes: validated primitives and fast, batched analytic signed distance functions.

This package is pure numpy; it never imports mujoco or gymnasium.
"""

from __future__ import annotations

from cadp_gym.scene.primitives import OBSTACLE_TYPES, Obstacle, ObstacleType, Scene
from cadp_gym.scene.sdf import (
    PackedScene,
    ShapeGroup,
    sdf_box,
    sdf_capsule,
    sdf_cylinder,
    sdf_halfspace_z,
    sdf_sphere,
)

__all__ = [
    "OBSTACLE_TYPES",
    "Obstacle",
    "ObstacleType",
    "PackedScene",
    "Scene",
    "ShapeGroup",
    "sdf_box",
    "sdf_capsule",
    "sdf_cylinder",
    "sdf_halfspace_z",
    "sdf_sphere",
]
