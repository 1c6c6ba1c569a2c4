"""The shield's resolution and what it does in a deadlock (:class:`ShieldConfig`), apart from the
shield itself so that its ways out (:mod:`cadp_gym.safety.fallback`, :mod:`cadp_gym.safety.dodge`)
read it without importing the shield."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, get_args

from cadp_gym.safety.detour import DetourConfig
from cadp_gym.safety.obstacle_model import ObstacleModel

__all__ = ["DeadlockMode", "ShieldConfig"]

DeadlockMode = Literal["hold", "detour"]


@dataclass(frozen=True)
class ShieldConfig:
    """The shield's resolution.

    Attributes:
        dt: the decision period (s), the env's.
        substeps: dense samples of each segment the verifier checks.
        horizon: s; with moving obstacles a plan is verified with its final rest held at least
            this long (obstacles coming at the stopped robot are seen early enough to dodge).
        project: whether unsafe targets are projected (Algorithm 1's stages 3-4) before the
            committed plan is kept instead.
        deadlock: what the shield does when an agent keeps pushing and the arm makes no progress:
            ``"hold"`` keeps it where the barriers stop it, ``"detour"`` takes a verified detour
            around what blocks it (:mod:`cadp_gym.safety.detour`).
        detour: the detour's stall test and search.
        obstacles: what the shield assumes the obstacles do between observations, and what an
            observation is worth (:mod:`cadp_gym.safety.obstacle_model`).
    """

    dt: float
    substeps: int = 5
    horizon: float = 1.5
    project: bool = True
    deadlock: DeadlockMode = "hold"
    detour: DetourConfig = field(default_factory=DetourConfig)
    obstacles: ObstacleModel = field(default_factory=ObstacleModel)

    def __post_init__(self) -> None:
        if not isinstance(self.obstacles, ObstacleModel):
            raise TypeError(f"ShieldConfig.obstacles must be an ObstacleModel, got {type(self.obstacles).__name__}")
        if self.deadlock not in get_args(DeadlockMode):
            raise ValueError(f"ShieldConfig.deadlock must be one of {get_args(DeadlockMode)}, got {self.deadlock!r}")
        if not isinstance(self.detour, DetourConfig):
            raise TypeError(f"ShieldConfig.detour must be a DetourConfig, got {type(self.detour).__name__}")
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"ShieldConfig.dt must be a finite period > 0 (s), got {self.dt!r}")
        if isinstance(self.substeps, bool) or not isinstance(self.substeps, int) or self.substeps < 1:
            raise ValueError(f"ShieldConfig.substeps must be an int >= 1, got {self.substeps!r}")
        if not self.horizon >= 0:
            raise ValueError(f"ShieldConfig.horizon must be >= 0 (s), got {self.horizon!r}")
