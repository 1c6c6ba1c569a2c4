"""Behaviour cloning into the PPO policy: the expert's decisions as joint_delta pairs, a falling
loss, and a trained checkpoint whose observation normalisation SB3Agent applies."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import cadp_gym  # noqa: F401
from policies.expert.collect import default_dataset_id
from policies.expert.dataset import load_demonstrations

pytest.importorskip("stable_baselines3")
pytest.importorskip("minari")

ENV = "CADP-Cluttered-v0"


@pytest.fixture
def root(expert_root: Path) -> Path:
    return expert_root


def test_expert_pairs_are_the_plans_steps(root: Path) -> None:
    from policies.rl.bc import expert_pairs

    demos = load_demonstrations(default_dataset_id(ENV), root=root)
    obs, act = expert_pairs(demos, max_joint_speed=1.0, dt=0.1)
    n = sum(d.steps for d in demos)
    assert act.shape == (n, 7) and obs["qpos"].shape == (n, 7) and obs["obstacles"].shape[0] == n
    d0 = demos[0]
    np.testing.assert_allclose(act[0], np.clip((d0.plan[1] - d0.plan[0]) / 0.1, -1, 1), rtol=1e-6)
    np.testing.assert_array_equal(obs["qpos"][: d0.steps], d0.observations["qpos"][:-1])
    assert np.all(np.abs(act) <= 1.0)
    with pytest.raises(ValueError):
        expert_pairs([], 1.0, 0.1)


def test_cloning_lowers_the_loss_and_the_checkpoint_normalises(root: Path, tmp_path: Path) -> None:
    from stable_baselines3 import PPO

    from policies.rl.agent import SB3Agent
    from policies.rl.train import train

    out = tmp_path / "bc.zip"
    meta = train(ENV, "ppo", 0, 0, out, n_envs=1, bc_dataset=default_dataset_id(ENV), bc_root=str(root), bc_epochs=8)
    bc = meta["behaviour_cloning"]
    assert isinstance(bc, dict)
    first, last = bc["loss_first_last"]
    assert last < first
    model = PPO.load(out, device="cpu")
    np.testing.assert_allclose(model.policy.log_std.detach().numpy(), 0.0)  # train()'s log_std_init
    saved = json.loads(out.with_suffix(".json").read_text())
    norm = saved["observation_normalization"]
    agent = SB3Agent.load(out, "ppo")
    demos = load_demonstrations(default_dataset_id(ENV), root=root)
    o = {k: v[0] for k, v in demos[0].observations.items()}
    z = agent.normalize(o)
    mu, var = np.array(norm["keys"]["qpos"]["mean"]), np.array(norm["keys"]["qpos"]["var"])
    np.testing.assert_allclose(z["qpos"], np.clip((o["qpos"] - mu) / np.sqrt(var + norm["epsilon"]), -10, 10))
    np.testing.assert_array_equal(z["obstacle_mask"], o["obstacle_mask"])  # not normalised
    a = agent.act(o)
    assert a.shape == (7,) and np.all(np.abs(a) <= 1.0)
    with pytest.raises(ValueError, match="PPO"):
        train(ENV, "sac", 0, 0, tmp_path / "x.zip", bc_dataset=default_dataset_id(ENV), bc_root=str(root))
