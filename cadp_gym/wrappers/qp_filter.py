r"""The CLF-CBF-QP safety filter as the paper's baseline: an agent's references, unverified, tracked
by :class:`~cadp_gym.safety.clf_cbf_qp.CLFCBFQP` at every control tick.

This is the configuration of the paper's Tables II and V: no plan verification, no projection, no
committed stop; whatever reference the agent commands is tracked by the QP, whose hard CBF rows
(collision, joint limits, velocity) must hold at every tick under the torque limits. When they
cannot all hold, the QP is infeasible: :class:`CLFCBFQP` counts the tick and brakes. Inside
:class:`~cadp_gym.wrappers.CADPSafetyWrapper` the same controller only ever tracks verified
references; this wrapper measures what it does without them.

``info["qp"]`` after each step: ``ticks`` and ``infeasible`` (this episode, so far),
``infeasible_rate``, ``status`` (OSQP's last status). :attr:`CLFCBFQPFilter.episodes` keeps one
``(ticks, infeasible)`` pair per finished episode.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from cadp_gym.safety.barriers import Barriers
from cadp_gym.safety.clf_cbf_qp import CLFCBFQP
from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.model import RobotModel

__all__ = ["CLFCBFQPFilter"]


class CLFCBFQPFilter(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    r"""Install a :class:`CLFCBFQP` as the env's controller; same spaces as the env.

    The QP sees the env's true scene (moving obstacles at their true times, appearing ones from
    when they appear) and the env's :attr:`safety_limits`: its collision barriers are
    :math:`d - \delta_{safe}`, its rates and activation distance those of ``qp_kwargs``.
    """

    def __init__(self, env: gym.Env[Any, Any], **qp_kwargs: Any) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, **qp_kwargs)
        gym.Wrapper.__init__(self, env)
        u: Any = env.unwrapped
        for attr in ("controller", "config", "override_segment"):
            if not hasattr(u, attr):
                raise TypeError(f"CLFCBFQPFilter needs a cadp_gym FR3 env (missing {attr!r}), got {type(u).__name__}")
        self.qp = CLFCBFQP(**qp_kwargs)
        u.controller = self.qp
        self._model = RobotModel.fr3(sphere_eps=float(u.config.sphere_eps))
        self.episodes: list[tuple[int, int]] = []
        self._running = False

    def _close_episode(self) -> None:
        if self._running:
            self.episodes.append((self.qp.ticks, self.qp.infeasible))
        self._running = False

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        self._close_episode()
        obs, info = self.env.reset(seed=seed, options=options)
        u: Any = self.env.unwrapped
        self.qp.reset()
        self.qp.set_scene(Barriers(self._model, ObstacleField(u.scene), u.safety_limits), 0.0)
        self._running = True
        info["qp"] = self._info()
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["qp"] = self._info()
        if terminated or truncated:
            self._close_episode()
        return obs, float(reward), terminated, truncated, info

    def _info(self) -> dict[str, Any]:
        q = self.qp
        return {
            "ticks": q.ticks,
            "infeasible": q.infeasible,
            "infeasible_rate": q.infeasible_rate,
            "status": q.last_status,
        }

    def close(self) -> None:
        self._close_episode()
        super().close()
