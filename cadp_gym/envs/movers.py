r"""Obstacles that do not keep to their velocity: movers that turn, accelerate or chase the arm.

The scenarios' movers travel at constant velocity, which is what the shield's default obstacle
model predicts (:mod:`cadp_gym.safety.obstacle_model`). These behaviours break that contract, as
people and tools do, for the fault rows of ``benchmarks.wrapper_safety``. Once a decision (every
``dt`` s) each moving obstacle gets a new velocity, held until the next decision; the observation
shows the new velocity at the next decision, so a shield sees every change one decision late.

* ``"chase"``: :math:`v = \bar v\,(p_{tcp} - c) / \lVert p_{tcp} - c \rVert`, re-aimed at the tool
  centre point at the speed ``speed``;
* ``"turn"``: the velocity turns about the vertical at ``turn_rate`` rad/s, each mover one way
  (drawn at reset), at ``speed`` (its own speed where ``speed`` is 0);
* ``"accelerate"``: along its own direction, its speed grows at ``acceleration`` m/s² up to ``speed``.

Arrays in, arrays out: the env (:class:`~cadp_gym.envs.fr3_env.FR3Env`) applies it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
from numpy.typing import NDArray

__all__ = ["MOVER_BEHAVIORS", "MoverBehavior", "MoverMotion"]

FloatArray = NDArray[np.float64]
MoverBehavior = Literal["constant", "chase", "turn", "accelerate"]
MOVER_BEHAVIORS: tuple[str, ...] = get_args(MoverBehavior)


@dataclass(frozen=True)
class MoverMotion:
    """How the moving obstacles move (module docstring): ``behavior``; ``speed`` (m/s);
    ``turn_rate`` (rad/s) of ``"turn"``; ``acceleration`` (m/s²) of ``"accelerate"``."""

    behavior: MoverBehavior = "constant"
    speed: float = 0.0
    turn_rate: float = 1.5
    acceleration: float = 0.5

    def __post_init__(self) -> None:
        if self.behavior not in MOVER_BEHAVIORS:
            raise ValueError(f"MoverMotion.behavior must be one of {MOVER_BEHAVIORS}, got {self.behavior!r}")
        for name in ("speed", "turn_rate", "acceleration"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and v >= 0):
                raise ValueError(f"MoverMotion.{name} must be a finite number >= 0, got {v!r}")
        if self.behavior in ("chase", "accelerate") and self.speed <= 0:
            raise ValueError(f"MoverMotion: {self.behavior!r} needs speed > 0 (m/s)")

    @property
    def active(self) -> bool:
        """Whether the movers leave their constant velocity."""
        return self.behavior != "constant"

    def top_speed(self, speeds: FloatArray) -> FloatArray:
        """The fastest ``(k,)`` (m/s) each mover can go under this behaviour, from its own speeds
        ``(k,)``: ``speed`` for ``"chase"``, the larger of the two for ``"accelerate"``, ``speed``
        (its own where ``speed`` is 0) for ``"turn"``, its own for ``"constant"``."""
        own = np.asarray(speeds, dtype=np.float64)
        if self.behavior == "chase" or (self.behavior == "turn" and self.speed > 0):
            return np.where(own > 0, self.speed, 0.0)
        if self.behavior == "accelerate":
            return np.where(own > 0, np.maximum(own, self.speed), 0.0)
        return own

    def steer(
        self, centers: FloatArray, velocities: FloatArray, tcp: FloatArray, dt: float, signs: FloatArray
    ) -> FloatArray:
        """The movers' velocities ``(k, 3)`` for the next ``dt`` s, from their centres and
        velocities now ``(k, 3)``, the tool centre point ``(3,)`` and each mover's turning sense
        ``signs`` ``(k,)`` (+-1)."""
        c = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
        v = np.array(velocities, dtype=np.float64).reshape(-1, 3)
        speed = np.linalg.norm(v, axis=1)
        if self.behavior == "chase":
            to = np.asarray(tcp, dtype=np.float64)[None] - c
            n = np.linalg.norm(to, axis=1, keepdims=True)
            return np.where(n > 1e-9, self.speed * to / np.maximum(n, 1e-12), 0.0)
        if self.behavior == "turn":
            a = np.asarray(signs, dtype=np.float64) * self.turn_rate * float(dt)
            ca, sa = np.cos(a), np.sin(a)
            out = np.stack([ca * v[:, 0] - sa * v[:, 1], sa * v[:, 0] + ca * v[:, 1], v[:, 2]], axis=1)
            if self.speed > 0:
                n = np.linalg.norm(out, axis=1, keepdims=True)
                out = np.where(n > 1e-12, self.speed * out / np.maximum(n, 1e-12), out)
            return out
        if self.behavior == "accelerate":
            target = np.maximum(np.minimum(speed + self.acceleration * float(dt), self.speed), speed)
            scale = np.where(speed > 1e-12, target / np.maximum(speed, 1e-12), 0.0)
            return v * scale[:, None]
        return v
