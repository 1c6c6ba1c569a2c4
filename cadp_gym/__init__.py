"""cadp_gym: safe learning-based manipulation with a Franka Research 3 in MuJoCo.

``import cadp_gym`` registers the environments ``CADP-Cluttered-v0``, ``CADP-NarrowPassage-v0``,
``CADP-DynamicObstacle-v0`` and ``CADP-NovelObstacle-v0``; ``gymnasium.make("cadp_gym:ID")``
imports the package itself.
"""

from cadp_gym.registration import ENV_IDS, register_envs

register_envs()

__version__ = "0.1.0"
__all__ = ["ENV_IDS", "register_envs", "__version__"]
