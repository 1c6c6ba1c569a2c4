"""The obstacle types, written once: their names and their order.

The order is that of the observation's one-hot type columns (:mod:`cadp_gym.scene.observation`),
of :class:`~cadp_gym.scene.sdf.PackedScene`'s groups and of the safety core's type codes
(:class:`~cadp_gym.safety.field.ObstacleField`). A module of its own so that
:mod:`cadp_gym.scene.sdf`, which :mod:`cadp_gym.scene.primitives` imports, can read it too.
"""

from __future__ import annotations

from typing import Final, Literal, get_args

__all__ = ["OBSTACLE_TYPES", "ObstacleType"]

ObstacleType = Literal["box", "sphere", "cylinder", "capsule"]
OBSTACLE_TYPES: Final[tuple[ObstacleType, ...]] = get_args(ObstacleType)
