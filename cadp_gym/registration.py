"""Registration of the four scenario ids with gymnasium (by string entry point)."""

from __future__ import annotations

__all__ = ["ENV_IDS", "register_envs"]

# id -> (entry point, time limit in decisions: the config's max_episode_steps, checked by a test)
_SPECS = {
    "CADP-Cluttered-v0": ("cadp_gym.envs.cluttered:ClutteredEnv", 100),
    "CADP-NarrowPassage-v0": ("cadp_gym.envs.narrow_passage:NarrowPassageEnv", 150),
    "CADP-DynamicObstacle-v0": ("cadp_gym.envs.dynamic_obstacle:DynamicObstacleEnv", 120),
    "CADP-NovelObstacle-v0": ("cadp_gym.envs.novel_obstacle:NovelObstacleEnv", 100),
}
ENV_IDS: tuple[str, ...] = tuple(_SPECS)


def register_envs() -> None:
    """Register every id once (idempotent). The time limits equal each config's ``max_episode_steps``."""
    import gymnasium as gym

    for env_id, (entry_point, steps) in _SPECS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point, max_episode_steps=steps)
