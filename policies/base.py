"""The Policy protocol: what the evaluation harness, the benchmarks and the wrapper expect of an agent.

A policy sees what the environment returns and nothing else (no env internals):

* ``reset(obs, info)`` at the start of an episode;
* ``act(obs) -> action``, an element of the env's action space (a joint step ``(7,)`` in
  ``[-1, 1]`` for the default ``joint_delta`` mode).

A planner also offers ``plan(obs) -> (T, 7)`` joint waypoints at the env's policy period.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

__all__ = ["Policy", "Planner"]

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
