"""A stable-baselines3 features extractor that reads only some observation keys.

SB3's ``CombinedExtractor`` flattens every key of a ``Dict`` observation. For a policy fitted to a
teacher that looks at the arm and the goal only (:class:`policies.agents.GreedyAgent`), the 204
obstacle features are inputs it has to learn to ignore, and they cost the fit its precision near
the goal, where the env asks for the arm at rest within 3 cm. ``KeysExtractor(keys=...)`` keeps the
named keys, in that order, flattened and concatenated: ``(N, sum of their sizes)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

__all__ = ["KeysExtractor"]


class KeysExtractor(BaseFeaturesExtractor):
    """Flatten and concatenate ``keys`` of a ``Dict`` observation (the others are dropped)."""

    def __init__(self, observation_space: gym.spaces.Dict, keys: Sequence[str] = ("qpos", "qvel", "ee_pos", "goal")):
        if not isinstance(observation_space, gym.spaces.Dict):
            raise TypeError(f"KeysExtractor needs a Dict observation space, got {type(observation_space).__name__}")
        missing = [k for k in keys if k not in observation_space.spaces]
        if missing or not keys:
            raise ValueError(f"KeysExtractor: keys {missing or list(keys)} not in {list(observation_space.spaces)}")
        size = sum(int(np.prod(observation_space.spaces[k].shape)) for k in keys)
        super().__init__(observation_space, features_dim=size)
        self.keys = tuple(keys)

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        return torch.cat([observations[k].flatten(start_dim=1).float() for k in self.keys], dim=1)
