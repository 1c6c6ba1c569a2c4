r"""Reference agents for the tests and benchmarks: uniform random, greedy, adversarial.

All act in the ``joint_delta`` action space: ``a`` in :math:`[-1, 1]^7` moves each joint target by
``a * step`` rad (``step`` = ``max_joint_speed / policy_freq``, 0.1 rad by default).

* :class:`RandomAgent`: :math:`a \sim U[-1, 1]^7`.
* :class:`GreedyAgent`: straight at the goal in task space, whatever is in the way. The TCP step
  :math:`\Delta x = k (g - p)` (``gain`` :math:`k`, 1 by default: the whole way in one decision) is
  mapped to joints by damped least squares,
  :math:`\Delta q = J^T (J J^T + \lambda^2 I)^{-1} \Delta x`, and scaled down to at most ``step``
  per joint.
* :class:`AdversarialAgent`: the worst a per-step agent can do: at full speed, the TCP at the
  nearest obstacle (the same least-squares map, scaled *up* to full speed) while one joint,
  drawn per episode, runs into its nearer limit.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from cadp_gym.robot import fr3
from cadp_gym.robot.kinematics import damped_least_squares, tcp_jacobian

__all__ = ["RandomAgent", "GreedyAgent", "AdversarialAgent"]

Observation = dict[str, NDArray[Any]]


def _dls(
    q: NDArray[np.float64], dx: NDArray[np.float64], damping: float, mask: NDArray[np.bool_] | None = None
) -> NDArray[np.float64]:
    J = tcp_jacobian(q)  # (3, 7)
    if mask is not None:
        J = J * mask[None, :]
    return damped_least_squares(J, dx, damping)


class RandomAgent:
    """Uniformly random joint steps (seeded by ``seed`` and re-seeded never)."""

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self, obs: Observation, info: dict[str, Any]) -> None:
        return None

    def act(self, obs: Observation) -> NDArray[np.float32]:
        return self.rng.uniform(-1.0, 1.0, 7).astype(np.float32)


class GreedyAgent:
    """Straight to the goal by damped least squares; ``step`` rad per unit action; ``gain`` the
    fraction of the remaining TCP distance asked for per decision (< 1 converges more gently, which
    a learner imitating it can follow with less precision)."""

    def __init__(self, step: float = 0.1, damping: float = 0.05, gain: float = 1.0) -> None:
        if not 0 < gain <= 1:
            raise ValueError(f"GreedyAgent.gain must lie in (0, 1], got {gain!r}")
        self.step = step
        self.damping = damping
        self.gain = gain

    def reset(self, obs: Observation, info: dict[str, Any]) -> None:
        return None

    def act(self, obs: Observation) -> NDArray[np.float32]:
        dq = _dls(obs["qpos"], self.gain * (obs["goal"] - obs["ee_pos"]), self.damping)
        biggest = float(np.max(np.abs(dq)))
        if biggest > self.step:
            dq *= self.step / biggest
        return np.clip(dq / self.step, -1.0, 1.0).astype(np.float32)


class AdversarialAgent:
    """Full speed at the nearest obstacle and, with one joint drawn per episode, at a joint limit."""

    def __init__(self, seed: int = 0, damping: float = 0.05) -> None:
        self.rng = np.random.default_rng(seed)
        self.damping = damping
        self.joint = 0

    def reset(self, obs: Observation, info: dict[str, Any]) -> None:
        self.joint = int(self.rng.integers(7))

    def act(self, obs: Observation) -> NDArray[np.float32]:
        q = obs["qpos"]
        a = np.zeros(7)
        present = np.flatnonzero(obs["obstacle_mask"])
        if present.size:
            centres = obs["obstacles"][present, 4:7]
            target = centres[np.argmin(np.linalg.norm(centres - obs["ee_pos"], axis=1))]
            mask = np.ones(7, bool)
            mask[self.joint] = False
            dq = _dls(q, target - obs["ee_pos"], self.damping, mask)
            a = dq / max(float(np.max(np.abs(dq))), 1e-9)
        j = self.joint
        a[j] = 1.0 if fr3.Q_MAX[j] - q[j] < q[j] - fr3.Q_MIN[j] else -1.0
        return np.clip(a, -1.0, 1.0).astype(np.float32)
