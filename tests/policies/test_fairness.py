"""Fairness: an evaluated agent sees the observation and nothing else. In the dynamic scenario,
before an obstacle appears, the agent's plan is the same whether or not that obstacle is in the
env's scene (the wrapper is held to this too: it builds its scene from the observation)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import cadp_gym  # noqa: F401
from cadp_gym.robot.kinematics import tcp_position
from cadp_gym.scene import Obstacle, Scene


def _twin_envs(seed: int) -> tuple[Any, Any, dict[str, Any], dict[str, Any], float]:
    """Two chunk-mode dynamic envs at one start and goal: one with the seed's scene (its
    appearing obstacles last, and a sphere that appears after 0.2 s three quarters of the way
    from the start's tool to the goal, in the way), one without the appearing obstacles; their
    first observations. (The old ExpertPlanner, which planned in env.unwrapped.scene, failed
    the first and planned the second.)"""
    probe = gym.make("CADP-DynamicObstacle-v0", action_mode="chunk")
    obs, _ = probe.reset(seed=seed)
    u: Any = probe.unwrapped
    scene, q, goal = u.scene, np.array(obs["qpos"]), np.array(obs["goal"])
    probe.close()
    now = [o for o in scene.obstacles if o.appear_time == 0.0]
    mid = 0.25 * tcp_position(q) + 0.75 * goal
    later = [o for o in scene.obstacles if o.appear_time > 0.0]
    later.append(Obstacle("sphere", mid, (0.05, 0.0, 0.0), appear_time=0.2, name="in_the_way"))
    full = Scene(now + later, table_height=scene.table_height)
    seen = Scene(now, table_height=scene.table_height)
    envs, first = [], []
    for sc in (full, seen):
        env = gym.make("CADP-DynamicObstacle-v0", action_mode="chunk")
        o, _ = env.reset(seed=seed, options={"scene": sc, "qpos": q, "goal": goal})
        envs.append(env)
        first.append(o)
    np.testing.assert_array_equal(first[0]["obstacles"], first[1]["obstacles"])  # one observation
    np.testing.assert_array_equal(first[0]["obstacle_mask"], first[1]["obstacle_mask"])
    return envs[0], envs[1], first[0], first[1], min(o.appear_time for o in later)


@pytest.mark.parametrize("agent", ["expert", "diffusion"])
def test_the_plan_before_an_obstacle_appears_does_not_know_it(agent: str) -> None:
    from policies.catalog import make_agent

    a_env, b_env, a_obs, b_obs, _ = _twin_envs(seed=0)
    plans = []
    for env, obs in ((a_env, a_obs), (b_env, b_obs)):
        pol: Any = make_agent(agent, env, seed=0)
        pol.reset(obs, {})
        plans.append(np.array(pol.plan(obs)))
        env.close()
    np.testing.assert_array_equal(plans[0], plans[1])
