r"""The action codec: an FR3 env's action <-> the joint target of the next decision.

Both action modes of :class:`~cadp_gym.envs.config.FR3EnvConfig` (``action_mode``), with the
reference state's position :math:`q_0` ``(7,)``, the period :math:`dt` and the joint step bound
:math:`s = \dot q_{step}\,dt` (``max_joint_speed * dt``):

* ``"joint_delta"``: :math:`a \in [-1, 1]^7`, :math:`q_1 = q_0 + s a`, :math:`v_1 = (q_1 - q_0) / dt`;
* ``"chunk"``: :math:`a \in [-1, 1]^{H \times 7}` the next ``H`` waypoints, each
  :math:`q = q_{min} + (a + 1)(q_{max} - q_{min}) / 2`; :math:`q_1` the first and
  :math:`v_1 = (q^{(2)} - q_0) / (2 dt)` (zero for ``H = 1``).

Everyone who turns an action into a target (the env, the safety wrapper) or a plan into an action
(the policies) uses these functions; the env then keeps its target near the arm and inside the
mechanical stops, which the codec does not.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from cadp_gym.robot import fr3

__all__ = ["JointTarget", "chunk_waypoints", "decode_action", "encode_chunk", "encode_joint_delta"]

FloatArray = NDArray[np.float64]


class JointTarget(NamedTuple):
    """The segment end an action asks for: position ``q`` ``(7,)`` and velocity ``qd`` ``(7,)``."""

    q: FloatArray
    qd: FloatArray


def decode_action(action: FloatArray, q0: FloatArray, config: Any) -> JointTarget:
    """The target of ``action`` (already within ``[-1, 1]``) from the reference position ``q0``.

    Args:
        action: ``(7,)`` (``"joint_delta"``) or ``(H, 7)`` (``"chunk"``).
        q0: ``(7,)`` the reference position the next segment starts at.
        config: the env's :class:`~cadp_gym.envs.config.FR3EnvConfig` (``action_mode``, ``dt``,
            ``max_joint_speed``).

    Returns:
        The :class:`JointTarget`.
    """
    dt = config.dt
    if config.action_mode == "joint_delta":
        q1 = q0 + action * (config.max_joint_speed * dt)
        return JointTarget(q1, (q1 - q0) / dt)
    wp = chunk_waypoints(action)  # (H, 7)
    v1 = (wp[1] - q0) / (2 * dt) if len(wp) > 1 else np.zeros(7)
    return JointTarget(wp[0], v1)


def chunk_waypoints(action: FloatArray) -> FloatArray:
    """The joint waypoints ``(H, 7)`` of a ``"chunk"`` action ``(H, 7)`` (already within
    ``[-1, 1]``), :math:`q = q_{min} + (a + 1)(q_{max} - q_{min}) / 2`, one decision period apart
    after the reference state: the plan the agent hands over, of which the env executes the first
    segment (:func:`decode_action`)."""
    return fr3.Q_MIN + (np.asarray(action) + 1.0) * 0.5 * (fr3.Q_MAX - fr3.Q_MIN)


def encode_chunk(q: FloatArray) -> NDArray[np.float32]:
    """Joint positions ``(..., 7)`` -> the ``"chunk"`` action
    :math:`a = 2 (q - q_{min}) / (q_{max} - q_{min}) - 1`, clipped to ``[-1, 1]`` (the inverse of
    :func:`decode_action`'s waypoints)."""
    a = 2.0 * (q - fr3.Q_MIN) / (fr3.Q_MAX - fr3.Q_MIN) - 1.0
    return np.clip(a, -1.0, 1.0).astype(np.float32)


def encode_joint_delta(q1: FloatArray, q0: FloatArray, config: Any) -> NDArray[np.float32]:
    """The ``"joint_delta"`` action ``(..., 7)`` from ``q0`` to ``q1`` ``(..., 7)``:
    :math:`(q_1 - q_0) / (\\dot q_{step} dt)`, clipped to ``[-1, 1]``."""
    return np.clip((q1 - q0) / (config.max_joint_speed * config.dt), -1.0, 1.0).astype(np.float32)
