"""DAgger from the greedy teacher into the PPO policy: the data set grows by the learner's visits,
labels are the teacher's, the fit moves the policy towards the teacher, and train() freezes the
teacher's observation statistics in VecNormalize and in the checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import cadp_gym  # noqa: F401
from policies.agents import GreedyAgent

pytest.importorskip("stable_baselines3")

ENV = "CADP-Cluttered-v0"


def _teacher_gap(agent_act, seeds: range) -> float:
    """Mean |learner - teacher| over the first observations of a few episodes."""
    env = gym.make(ENV)
    gaps = []
    for s in seeds:
        obs, _ = env.reset(seed=s)
        gaps.append(float(np.abs(agent_act(obs) - GreedyAgent().act(obs)).mean()))
    env.close()
    return float(np.mean(gaps))


def test_dagger_aggregates_teacher_labels_and_fits_towards_the_teacher() -> None:
    import copy

    from stable_baselines3 import PPO

    from policies.rl.bc import standardise
    from policies.rl.dagger import dagger
    from policies.rl.train import NORMALIZED_KEYS

    model = PPO("MultiInputPolicy", gym.make(ENV), seed=0, device="cpu", policy_kwargs={"log_std_init": -1.0})
    untrained = copy.deepcopy(model.policy.state_dict())
    res = dagger(model, ENV, GreedyAgent, NORMALIZED_KEYS, iterations=2, steps=120, epochs=150, n_envs=2, seed=5,
                 progress=False)  # fmt: skip
    assert res.pairs == [120, 120] and res.beta == [1.0, 0.5]
    assert set(res.statistics) == set(NORMALIZED_KEYS)
    mean, var = res.statistics["qpos"]
    assert mean.shape == (7,) and np.all(var > 0)
    np.testing.assert_allclose(model.policy.log_std.detach().numpy(), -1.0)  # held

    def act(obs: dict) -> np.ndarray:
        return model.predict(standardise(obs, res.statistics, 1e-8, 10.0), deterministic=True)[0]

    after = _teacher_gap(act, range(5, 7))  # the first observations the teacher labelled
    trained = copy.deepcopy(model.policy.state_dict())
    model.policy.load_state_dict(untrained)
    before = _teacher_gap(act, range(5, 7))
    model.policy.load_state_dict(trained)
    assert after < 0.5 * before
    with pytest.raises(ValueError):
        dagger(model, ENV, GreedyAgent, NORMALIZED_KEYS, iterations=0)


def test_train_with_dagger_freezes_the_teacher_statistics(tmp_path: Path) -> None:
    from policies.rl.agent import SB3Agent
    from policies.rl.train import train

    out = tmp_path / "dagger.zip"
    meta = train(ENV, "ppo", 64, 0, out, n_envs=2, dagger_teacher="greedy", dagger_iterations=1, dagger_steps=40)
    dag = meta["dagger"]
    assert isinstance(dag, dict) and dag["pairs"] == [40] and dag["teacher"] == "greedy"
    saved = json.loads(out.with_suffix(".json").read_text())
    assert saved["dagger"]["pairs"] == [40]
    norm = saved["observation_normalization"]
    # the teacher's rollout statistics (40 observations), not updated by the 64 PPO steps after it
    assert all(norm["keys"][k]["count"] == 40.0 for k in norm["keys"])
    assert np.all(np.array(norm["keys"]["goal"]["var"]) > 0)
    agent = SB3Agent.load(out, "ppo")
    obs, _ = gym.make(ENV).reset(seed=1)
    assert agent.act(obs).shape == (7,)
    with pytest.raises(ValueError, match="DAgger"):
        train(ENV, "sac", 0, 0, tmp_path / "x.zip", dagger_teacher="greedy")
    with pytest.raises(ValueError, match="teacher"):
        train(ENV, "ppo", 0, 0, tmp_path / "y.zip", n_envs=1, dagger_teacher="oracle")
