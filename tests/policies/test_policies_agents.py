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


def test_greedy_gain_asks_for_that_fraction_of_the_way() -> None:
    """Near the goal (no step clipping) the joint step is linear in the gain; gain is validated."""
    import pytest

    env = gym.make("CADP-Cluttered-v0")
    obs, _ = env.reset(seed=0, options={"scene": Scene([])})
    obs = dict(obs, goal=obs["ee_pos"] + np.array([0.004, -0.003, 0.002]))  # 5 mm away: unclipped
    full, half = GreedyAgent().act(obs), GreedyAgent(gain=0.5).act(obs)
    assert np.max(np.abs(full)) < 1.0
    np.testing.assert_allclose(half, 0.5 * full, rtol=1e-5, atol=1e-7)
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="gain"):
            GreedyAgent(gain=bad)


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


def test_the_kept_ppo_checkpoint_reaches_goals() -> None:
    """The DAgger-trained checkpoint (its JSON has the command) reaches the goal, at rest, in three
    seeded CADP-Cluttered-v0 episodes it solved when it was trained (10-20 decisions each)."""
    from policies.rl import load_pretrained

    agent = load_pretrained("ppo_cluttered")
    env = gym.make("CADP-Cluttered-v0")
    for seed in (3, 4, 5):
        obs, info = env.reset(seed=seed)
        agent.reset(obs, info)
        for _ in range(40):
            obs, _, term, trunc, info = env.step(agent.act(obs))
            if term or trunc:
                break
        assert info["is_success"], f"seed {seed}: goal distance {info['goal_distance']:.3f} m"
