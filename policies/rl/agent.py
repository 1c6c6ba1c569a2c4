"""A Policy adapter for a saved stable-baselines3 model, and the checkpoint kept in the repository."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["SB3Agent", "load_pretrained", "CHECKPOINTS"]

CHECKPOINTS = Path(__file__).parent / "checkpoints"


class SB3Agent:
    """Acts with ``model.predict(obs, deterministic=True)`` of a PPO or SAC model."""

    def __init__(self, model: Any) -> None:
        self.model = model

    @classmethod
    def load(cls, path: str | Path, algo: str = "ppo") -> SB3Agent:
        """Load ``path`` (a stable-baselines3 ``.zip``); ``algo`` is ``"ppo"`` or ``"sac"``."""
        from stable_baselines3 import PPO, SAC

        algos = {"ppo": PPO, "sac": SAC}
        if algo not in algos:
            raise ValueError(f"algo must be one of {sorted(algos)}, got {algo!r}")
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"no stable-baselines3 checkpoint at {p}")
        return cls(algos[algo].load(p, device="cpu"))

    def reset(self, obs: dict[str, NDArray[Any]], info: dict[str, Any]) -> None:
        return None

    def act(self, obs: dict[str, NDArray[Any]]) -> NDArray[np.float32]:
        action, _ = self.model.predict(obs, deterministic=True)
        return np.asarray(action, dtype=np.float32)


def load_pretrained(name: str = "ppo_cluttered") -> SB3Agent:
    """The checkpoint ``policies/rl/checkpoints/<name>.zip`` (see its ``.json`` for the command)."""
    return SB3Agent.load(CHECKPOINTS / f"{name}.zip", algo=name.split("_")[0])
