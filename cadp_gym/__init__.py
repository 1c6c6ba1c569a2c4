"""cadp_gym: safe learning-based manipulation with a Franka Research 3 in MuJoCo.

``import cadp_gym`` registers the environments ``CADP-Cluttered-v0``, ``CADP-NarrowPassage-v0``,
``CADP-DynamicObstacle-v0`` and ``CADP-NovelObstacle-v0``; ``gymnasium.make("cadp_gym:ID")``
imports the package itself. Without gymnasium installed nothing is registered, and the
arrays-only safety core (:mod:`cadp_gym.safety`: shield, verifier, barriers, controllers) still
imports and decides: it needs neither gymnasium nor MuJoCo.
"""

from cadp_gym.registration import ENV_IDS, register_envs

try:
    register_envs()
except ModuleNotFoundError as e:  # the safety core on its own: nothing to register with
    if e.name != "gymnasium":
        raise

__version__ = "0.1.0"
__all__ = ["ENV_IDS", "register_envs", "__version__"]
