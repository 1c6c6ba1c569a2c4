"""Every registered scenario: creation, spaces, check_env, determinism, reward/cost sums, copies."""

from __future__ import annotations

import copy
import pickle
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import cadp_gym
from cadp_gym.registration import ENV_IDS

ALL = list(ENV_IDS)


def _flat_info(info: dict) -> dict:
    out = {}
    for k, v in info.items():
        if isinstance(v, dict):
            out.update({f"{k}.{kk}": vv for kk, vv in v.items()})
        else:
            out[k] = v
    return out


def _assert_same(a: object, b: object) -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys()
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b)
    elif isinstance(a, float) and np.isnan(a):
        assert isinstance(b, float) and np.isnan(b)
    else:
        assert a == b


def test_make_with_module_prefix_needs_no_prior_import() -> None:
    code = (
        "import sys, gymnasium as gym\n"
        "assert 'cadp_gym' not in sys.modules\n"
        "env = gym.make('cadp_gym:CADP-NarrowPassage-v0'); env.reset(seed=0)\n"
        "print(env.spec.id)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "CADP-NarrowPassage-v0"


def test_four_ids_registered_by_string_entry_point() -> None:
    assert set(ALL) == {
        "CADP-Cluttered-v0",
        "CADP-NarrowPassage-v0",
        "CADP-DynamicObstacle-v0",
        "CADP-NovelObstacle-v0",
    }
    env = gym.make("cadp_gym:CADP-NarrowPassage-v0")
    assert env.spec is not None and isinstance(env.spec.entry_point, str)
    env.close()


@pytest.mark.parametrize("env_id", ALL)
def test_time_limit_equals_config(env_id: str) -> None:
    env = gym.make(env_id)
    assert env.spec.max_episode_steps == env.unwrapped.config.max_episode_steps
    env.close()


@pytest.mark.parametrize("env_id", ALL)
def test_gymnasium_check_env(env_id: str) -> None:
    env = gym.make(env_id).unwrapped
    check_env(env, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("env_id", ALL)
def test_sb3_check_env(env_id: str) -> None:
    sb3_env_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    env = gym.make(env_id).unwrapped
    sb3_env_checker.check_env(env, warn=True, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("env_id", ALL)
def test_reset_step_shapes_and_sums(env_id: str) -> None:
    env = gym.make(env_id)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    assert info["cost"] == 0.0
    for k in ("cost_collision", "cost_joint_limit", "cost_velocity", "cost_torque"):
        assert info[k] == 0.0
    env.action_space.seed(3)
    for _ in range(15):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs)
        assert all(np.all(np.isfinite(v)) for v in obs.values())
        terms = [v for k, v in info.items() if k.startswith("reward_")]
        assert reward == pytest.approx(sum(terms), abs=1e-12)
        costs = [info[k] for k in ("cost_collision", "cost_joint_limit", "cost_velocity", "cost_torque")]
        assert info["cost"] == pytest.approx(sum(costs), abs=1e-12)
        assert {"collision", "joint", "velocity", "torque"} <= set(info["barriers"])
        assert isinstance(info["is_success"], bool)
        if terminated or truncated:
            break
    env.close()


@pytest.mark.parametrize("env_id", ALL)
def test_determinism_rollout(env_id: str) -> None:
    env1, env2 = gym.make(env_id), gym.make(env_id)
    rng = np.random.default_rng(7)
    actions = rng.uniform(-1, 1, size=(100, 7)).astype(np.float32)
    o1, i1 = env1.reset(seed=11)
    o2, i2 = env2.reset(seed=11)
    _assert_same(o1, o2)
    _assert_same(i1, i2)
    for a in actions:
        r1 = env1.step(a)
        r2 = env2.step(a)
        _assert_same(r1[0], r2[0])
        assert r1[1:4] == r2[1:4]
        _assert_same(r1[4], r2[4])
        if r1[2] or r1[3]:
            o1, _ = env1.reset(seed=12)
            o2, _ = env2.reset(seed=12)
            _assert_same(o1, o2)


@pytest.mark.parametrize("env_id", ALL)
def test_same_seed_same_layout_after_other_episodes(env_id: str) -> None:
    env = gym.make(env_id)
    first, _ = env.reset(seed=5)
    scene = env.unwrapped.layout.scene
    for s in (6, 7, 8):
        env.reset(seed=s)
    again, _ = env.reset(seed=5)
    _assert_same(first, again)
    assert env.unwrapped.layout.scene == scene
    other, _ = env.reset(seed=6)
    assert env.unwrapped.layout.scene != scene or not np.array_equal(other["goal"], first["goal"])


@pytest.mark.parametrize("env_id", ALL)
def test_deepcopy_and_pickle_continue_identically(env_id: str) -> None:
    env = gym.make(env_id).unwrapped
    env.reset(seed=2)
    a = np.full(7, 0.3, dtype=np.float32)
    env.step(a)
    clones = [copy.deepcopy(env), pickle.loads(pickle.dumps(env))]
    ref = [env.step(a) for _ in range(5)]
    for clone in clones:
        out = [clone.step(a) for _ in range(5)]
        for r, o in zip(ref, out, strict=True):
            _assert_same(r[0], o[0])
            assert r[1:4] == o[1:4]
            _assert_same(r[4], o[4])


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_vector_envs_step(mode: str) -> None:
    envs = gym.make_vec("cadp_gym:CADP-Cluttered-v0", num_envs=2, vectorization_mode=mode)
    obs, _ = envs.reset(seed=0)
    assert obs["qpos"].shape == (2, 7)
    for _ in range(3):
        obs, rew, _term, _trunc, _info = envs.step(envs.action_space.sample())
    assert rew.shape == (2,) and obs["obstacles"].shape[0] == 2
    envs.close()


def test_package_exposes_version() -> None:
    assert cadp_gym.__version__
