"""What the path diffusion tests share: the kept CADP policy, a tiny fresh policy fitted to a few
bundled demonstrations, and Cluttered problems with the agent's goal configuration."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

import cadp_gym  # noqa: F401  (registers the ids)
from cadp_gym.planning import goal_configuration
from cadp_gym.safety.barriers import Barriers
from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel
from cadp_gym.scene import Scene
from cadp_gym.scene.observation import scene_from_observation
from policies.path_diffusion import PathDiffusionConfig, PathDiffusionPolicy, load_pretrained
from policies.path_diffusion.data import build_samples, select_keys
from policies.path_diffusion.policy import Normalizer

TINY = {"width": 32, "depth": 1, "embed_dim": 16, "n_key_configurations": 8}


def tiny_policy(demos, **changes) -> PathDiffusionPolicy:  # type: ignore[no-untyped-def]
    """A fresh :data:`TINY` policy (``changes`` on top) whose key configurations and normalisers
    come from the first 5 of ``demos``; its weights seeded."""
    cfg = PathDiffusionConfig(**{**TINY, **changes})
    keys = (
        select_keys(list(demos)[:5], cfg.n_key_configurations, demos.identity) if cfg.use_key_configurations else None
    )
    s = build_samples(list(demos)[:5], cfg.support_points, keys, demos.identity, progress=False)
    norms = {"residual": Normalizer.fit(s.residual), "condition": Normalizer.fit(s.condition)}
    if keys is not None:
        norms["key_sdf"] = Normalizer.fit(np.clip(s.key_sdf, *cfg.key_sdf_clip))
    torch.manual_seed(0)
    return PathDiffusionPolicy(cfg, norms, keys, demos.identity)


@pytest.fixture(scope="module")
def cadp() -> PathDiffusionPolicy:
    torch.set_num_threads(1)
    return load_pretrained("cadp")


@dataclass
class GoalProblem:
    """One reset of Cluttered as the agent sees it: the observation, its scene and limits, the
    robot model, the start ``q`` and goal configuration ``qg`` ``(7,)``, the scene's barriers."""

    obs: dict[str, Any]
    scene: Scene
    limits: SafetyLimits
    model: RobotModel
    q: np.ndarray
    qg: np.ndarray
    barriers: Barriers


def cluttered_goal_problems(seeds: Iterable[int]) -> Iterator[GoalProblem]:
    """Cluttered reset with each seed, the goal configuration by the agent's IK (``rng=0``)."""
    env = gym.make("CADP-Cluttered-v0", action_mode="chunk")
    u: Any = env.unwrapped
    model = RobotModel.fr3(sphere_eps=float(u.config.sphere_eps))
    try:
        for seed in seeds:
            obs, _ = env.reset(seed=seed)
            scene, lim = scene_from_observation(obs, u.table_height), u.safety_limits
            q = np.asarray(obs["qpos"], dtype=np.float64)
            qg = goal_configuration(scene, lim, q, obs["goal"], rng=0, model=model)
            assert qg is not None
            yield GoalProblem(obs, scene, lim, model, q, qg, Barriers(model, ObstacleField(scene), lim))
    finally:
        env.close()
