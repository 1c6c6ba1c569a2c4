"""The Policy protocol: what the evaluation harness, the benchmarks and the wrapper expect of an agent.

A policy sees what the environment returns and nothing else (no env internals):

* ``reset(obs, info)`` at the start of an episode;
* ``act(obs) -> action``, an element of the env's action space (a joint step ``(7,)`` in
  ``[-1, 1]`` for the default ``joint_delta`` mode).

A planner also offers ``plan(obs) -> (T, 7)`` joint waypoints at the env's policy period;
:func:`plan_action` turns such a plan into the env's action at a decision.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from cadp_gym.envs.actions import encode_chunk, encode_joint_delta

__all__ = ["Policy", "Planner", "chunk_action", "plan_action"]

Observation = dict[str, NDArray[Any]]


@runtime_checkable
class Policy(Protocol):
    """An agent: ``reset`` once per episode, then ``act`` once per decision."""

    def reset(self, obs: Observation, info: dict[str, Any]) -> None: ...

    def act(self, obs: Observation) -> NDArray[np.float32]: ...


@runtime_checkable
class Planner(Policy, Protocol):
    """A policy that can also return its whole plan: ``(T, 7)`` joint positions, one per decision."""

    def plan(self, obs: Observation) -> NDArray[np.float64]: ...


def chunk_action(q: NDArray[np.float64]) -> NDArray[np.float32]:
    """Joint positions ``(..., 7)`` -> the ``"chunk"`` action (the env's codec,
    :func:`cadp_gym.envs.actions.encode_chunk`)."""
    return encode_chunk(q)


def plan_action(plan: NDArray[np.float64], k: int, config: Any) -> NDArray[np.float32]:
    """The env action at decision ``k`` of ``plan`` ``(T, 7)`` (``plan[k]`` the reference now), for
    an env ``config`` (``action_mode``, ``chunk_size``, ``max_joint_speed``, ``dt``).

    ``"joint_delta"``: ``(plan[k+1] - plan[k]) / (max_joint_speed dt)``, clipped to ``[-1, 1]``
    (indices held at the last waypoint); ``"chunk"``: :func:`chunk_action` of
    ``plan[k+1 : k+1+chunk_size]``, padded with its last waypoint (the env executes the first, the
    second shapes its velocity)."""
    if config.action_mode == "joint_delta":
        nxt, cur = plan[min(k + 1, len(plan) - 1)], plan[min(k, len(plan) - 1)]
        return encode_joint_delta(nxt, cur, config)
    rest = plan[k + 1 : k + 1 + config.chunk_size]
    if len(rest) == 0:
        rest = plan[-1:]
    return chunk_action(np.concatenate([rest, np.repeat(rest[-1:], config.chunk_size - len(rest), axis=0)]))
