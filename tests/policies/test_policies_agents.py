"""The reference agents and the kept SB3 checkpoint: actions in the space, behaviour as named."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import cadp_gym  # noqa: F401
from cadp_gym.scene import Scene
from policies.agents import AdversarialAgent, GreedyAgent, RandomAgent
from policies.base import Policy


def test_agents_follow_the_protocol_and_stay_in_the_box() -> None:
    env = gym.make("CADP-Cluttered-v0")
    obs, info = env.reset(seed=0)
    for agent in (RandomAgent(0), GreedyAgent(), AdversarialAgent(0)):
        assert isinstance(agent, Policy)
        agent.reset(obs, info)
        a = agent.act(obs)
        assert env.action_space.contains(a)


def test_greedy_closes_in_on_the_goal_in_free_space() -> None:
    env = gym.make("CADP-Cluttered-v0")
    obs, info = env.reset(seed=0, options={"scene": Scene([])})
    agent = GreedyAgent()
    d0 = info["goal_distance"]
    for _ in range(5):
        obs, _, _, _, info = env.step(agent.act(obs))
    assert info["goal_distance"] < d0 - 0.05  # straight at it (it ignores joint limits, so it can stall later)


def test_adversary_drives_a_joint_at_its_limit() -> None:
    env = gym.make("CADP-Cluttered-v0")
    obs, info = env.reset(seed=0)
    agent = AdversarialAgent(seed=3)
    agent.reset(obs, info)
    a = agent.act(obs)
    assert abs(a[agent.joint]) == 1.0


def test_the_kept_ppo_checkpoint_loads_and_acts() -> None:
    from policies.rl import load_pretrained

    agent = load_pretrained("ppo_cluttered")
    env = gym.make("CADP-Cluttered-v0")
    obs, info = env.reset(seed=0)
    agent.reset(obs, info)
    a1, a2 = agent.act(obs), agent.act(obs)
    assert env.action_space.shape == a1.shape and np.array_equal(a1, a2)  # deterministic
