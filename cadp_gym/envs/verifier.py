"""A verifier of the safety core built from an FR3 env: the boundary between the two.

The safety core takes arrays and scenes, never an env; this is where an env's scene, its Table-I
limits with the layout's speed zones, its sphere margin and its time become a
:class:`~cadp_gym.safety.verify.Verifier`.
"""

from __future__ import annotations

from typing import Any

from cadp_gym.envs.fr3_env import FR3Env
from cadp_gym.safety.model import RobotModel
from cadp_gym.safety.verify import BatchVerifier, Verifier

__all__ = ["verifier_from_env"]


def verifier_from_env(env: Any, verifier: type[Verifier] = BatchVerifier, **kwargs: Any) -> Verifier:
    """A verifier with the scene, Table-I limits, speed zones, sphere margin and current time of a
    cadp_gym env (wrapped or not).

    Args:
        env: a reset cadp_gym FR3 env, or a wrapper around one.
        verifier: the verifier class (``BatchVerifier`` or ``SequentialVerifier``).
        kwargs: passed on to ``verifier``; ``limits``, ``model`` and ``t0`` default to the env's.

    Raises:
        TypeError: ``env`` is not (a wrapper around) a cadp_gym FR3 env.
        RuntimeError: the env has not been reset (its scene and limits come with the layout).
    """
    u = getattr(env, "unwrapped", env)
    if not isinstance(u, FR3Env):
        raise TypeError(f"verifier_from_env needs a cadp_gym FR3 env; got {type(env).__name__}")
    if u.layout is None:
        raise RuntimeError(
            "verifier_from_env needs an env that has been reset (its scene and limits come with its layout)"
        )
    kwargs.setdefault("limits", u.safety_limits)
    kwargs.setdefault("model", RobotModel.fr3(sphere_eps=float(u.config.sphere_eps)))
    kwargs.setdefault("t0", float(u.time))
    return verifier(u.scene, **kwargs)
