"""The MuJoCo environments: the base FR3 env and one module per CADP scenario."""

from cadp_gym.envs.cluttered import ClutteredConfig, ClutteredEnv
from cadp_gym.envs.config import FR3EnvConfig
from cadp_gym.envs.dynamic_obstacle import DynamicObstacleConfig, DynamicObstacleEnv
from cadp_gym.envs.fr3_env import FR3Env
from cadp_gym.envs.layout import Layout, SpeedZone
from cadp_gym.envs.narrow_passage import NarrowPassageConfig, NarrowPassageEnv
from cadp_gym.envs.novel_obstacle import NovelObstacleConfig, NovelObstacleEnv
from cadp_gym.envs.verifier import verifier_from_env

__all__ = [
    "FR3Env",
    "FR3EnvConfig",
    "Layout",
    "SpeedZone",
    "ClutteredEnv",
    "ClutteredConfig",
    "NarrowPassageEnv",
    "NarrowPassageConfig",
    "DynamicObstacleEnv",
    "DynamicObstacleConfig",
    "NovelObstacleEnv",
    "NovelObstacleConfig",
    "verifier_from_env",
]
