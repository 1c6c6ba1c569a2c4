"""A Policy adapter for a saved stable-baselines3 model, and the checkpoint kept in the repository."""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["SB3Agent", "load_pretrained", "CHECKPOINTS"]

CHECKPOINTS = Path(__file__).parent / "checkpoints"


class SB3Agent:
    r"""Acts with ``model.predict(obs, deterministic=True)`` of a PPO or SAC model.

    ``obs_norm`` (the ``observation_normalization`` block that :mod:`policies.rl.train` writes)
    standardises the observation first, as VecNormalize did in training:
    :math:`\mathrm{clip}((o - \mu) / \sqrt{\sigma^2 + \epsilon}, \pm c)` per normalised key.
    """

    def __init__(self, model: Any, obs_norm: dict[str, Any] | None = None) -> None:
        self.model = model
        self._norm: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]] = {}
        self._clip = float("inf")
        if obs_norm is not None:
            eps = float(obs_norm["epsilon"])
            self._clip = float(obs_norm["clip_obs"])
            for k, st in obs_norm["keys"].items():
                self._norm[k] = (np.asarray(st["mean"], dtype=np.float64), np.sqrt(np.asarray(st["var"]) + eps))

    def normalize(self, obs: dict[str, NDArray[Any]]) -> dict[str, NDArray[Any]]:
        """The observation the network saw in training (unchanged keys pass through)."""
        out = dict(obs)
        for k, (mu, sd) in self._norm.items():
            out[k] = np.clip((np.asarray(obs[k], dtype=np.float64) - mu) / sd, -self._clip, self._clip)
        return out

    @classmethod
    def load(cls, path: str | Path, algo: str = "ppo") -> SB3Agent:
        """Load ``path`` (a stable-baselines3 ``.zip``; its ``.json`` next to it, if present, gives
        the observation normalisation); ``algo`` is ``"ppo"`` or ``"sac"``."""
        from stable_baselines3 import PPO, SAC

        algos: dict[str, Any] = {"ppo": PPO, "sac": SAC}
        if algo not in algos:
            raise ValueError(f"algo must be one of {sorted(algos)}, got {algo!r}")
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"no stable-baselines3 checkpoint at {p}")
        meta_file = p.with_suffix(".json")
        if not meta_file.is_file():
            warnings.warn(
                f"SB3Agent: no {meta_file.name} next to the model; observations are not normalised",
                RuntimeWarning,
                stacklevel=2,
            )
        norm = json.loads(meta_file.read_text()).get("observation_normalization") if meta_file.is_file() else None
        return cls(algos[algo].load(p, device="cpu"), norm)

    def reset(self, obs: dict[str, NDArray[Any]], info: dict[str, Any]) -> None:
        return None

    def act(self, obs: dict[str, NDArray[Any]]) -> NDArray[np.float32]:
        action, _ = self.model.predict(self.normalize(obs), deterministic=True)
        return np.asarray(action, dtype=np.float32)


def load_pretrained(name: str = "ppo_cluttered") -> SB3Agent:
    """The checkpoint ``policies/rl/checkpoints/<name>.zip`` (see its ``.json`` for the command)."""
    return SB3Agent.load(CHECKPOINTS / f"{name}.zip", algo=name.split("_")[0])
