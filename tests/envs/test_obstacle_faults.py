"""The env's obstacle faults: movers that leave their constant velocity, perception faults of the
observed obstacle rows, and the judgement of a contact (how fast the arm moved into it)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import cadp_gym  # noqa: F401  (registers the ids)

ID = "CADP-DynamicObstacle-v0"


def _movers(obs: dict) -> np.ndarray:
    rows = obs["obstacles"][obs["obstacle_mask"] == 1]
    return rows[np.any(rows[:, 14:17] != 0.0, axis=1)]


def test_chasing_movers_are_re_aimed_at_the_tool_every_decision() -> None:
    env = gym.make(ID, mover_behavior="chase", mover_speed=0.3)
    obs, _ = env.reset(seed=0)
    assert len(_movers(obs))
    for _ in range(3):
        tcp = np.asarray(obs["ee_pos"])  # where the tool was when the movers were re-aimed
        before = _movers(obs)
        obs, *_ = env.step(np.zeros(7, np.float32))
        for row_then, row in zip(before, _movers(obs), strict=True):
            v = row[14:17]
            assert np.linalg.norm(v) == pytest.approx(0.3)
            to = tcp - row_then[4:7]
            assert v @ to / (np.linalg.norm(v) * np.linalg.norm(to)) == pytest.approx(1.0, abs=1e-9)
            np.testing.assert_allclose(row[4:7], row_then[4:7] + 0.1 * v, atol=1e-9)  # it moved so
    env.close()


def test_turning_and_accelerating_movers() -> None:
    turn = gym.make(ID, mover_behavior="turn", mover_turn_rate=1.0)
    obs, _ = turn.reset(seed=1)
    v0 = _movers(obs)[0, 14:17]
    obs, *_ = turn.step(np.zeros(7, np.float32))
    v1 = _movers(obs)[0, 14:17]
    assert np.linalg.norm(v1) == pytest.approx(np.linalg.norm(v0))
    assert abs(np.arctan2(v1[1], v1[0]) - np.arctan2(v0[1], v0[0])) == pytest.approx(0.1, abs=1e-9)
    acc = gym.make(ID, mover_behavior="accelerate", mover_speed=0.5, mover_acceleration=1.0)
    obs, _ = acc.reset(seed=1)
    s = [np.linalg.norm(_movers(obs)[0, 14:17])]
    for _ in range(8):
        obs, *_ = acc.step(np.zeros(7, np.float32))
        s.append(np.linalg.norm(_movers(obs)[0, 14:17]))
    assert np.all(np.diff(s) >= -1e-12) and s[-1] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="speed"):
        gym.make(ID, mover_behavior="chase")
    with pytest.raises(ValueError, match="behavior"):
        gym.make(ID, mover_behavior="teleport")


def test_late_noisy_and_missing_obstacle_rows_from_the_seed() -> None:
    """Latency: the rows of the decision before; noise: positions within the ball; drop-outs:
    about the share asked; the same seed gives the same faults; only the rows change."""
    true_env = gym.make(ID)
    late = gym.make(ID, fault_obstacle_latency=1)
    noisy = gym.make(ID, fault_obstacle_noise=0.02, fault_obstacle_dropout=0.2)
    again = gym.make(ID, fault_obstacle_noise=0.02, fault_obstacle_dropout=0.2)
    t_obs, _ = true_env.reset(seed=2)
    l_obs, _ = late.reset(seed=2)
    n_obs, _ = noisy.reset(seed=2)
    a_obs, _ = again.reset(seed=2)
    prev = t_obs
    missing = present = 0
    for _ in range(20):
        a = np.zeros(7, np.float32)
        t_obs, *_ = true_env.step(a)
        l_obs, *_ = late.step(a)
        n_obs, *_ = noisy.step(a)
        a_obs, *_ = again.step(a)
        np.testing.assert_array_equal(l_obs["obstacles"], prev["obstacles"])
        np.testing.assert_array_equal(l_obs["qpos"], t_obs["qpos"])
        np.testing.assert_array_equal(n_obs["obstacles"], a_obs["obstacles"])
        shown = (n_obs["obstacle_mask"] == 1) & (t_obs["obstacle_mask"] == 1)
        err = np.linalg.norm(n_obs["obstacles"][shown, 4:7] - t_obs["obstacles"][shown, 4:7], axis=1)
        assert np.all(err <= 0.02 + 1e-12) and np.any(err > 0)
        missing += int(np.sum((n_obs["obstacle_mask"] == 0) & (t_obs["obstacle_mask"] == 1)))
        present += int(np.sum(t_obs["obstacle_mask"] == 1))
        prev = t_obs
    assert 0.05 < missing / present < 0.4
    with pytest.raises(ValueError, match="dropout"):
        gym.make(ID, fault_obstacle_dropout=1.0)


def test_a_mover_that_runs_into_the_arm_at_rest_is_judged_so() -> None:
    """A fast chaser hits the arm that is held still: contact, the arm pushed (the measured speed
    of the contact point), never driven into it (the commanded speed is 0)."""
    env = gym.make(ID, mover_behavior="chase", mover_speed=0.5)
    _, info = env.reset(seed=0)
    assert info["contact_approach_speed"] is None
    judged = []
    for _ in range(60):
        _, _, term, trunc, info = env.step(np.zeros(7, np.float32))
        if info["collision_steps"]:
            judged.append((info["contact_approach_speed"], info["contact_commanded_speed"]))
        else:
            assert info["contact_approach_speed"] is None and info["contact_commanded_speed"] is None
        if term or trunc:
            break
    assert judged
    assert max(c for _, c in judged) <= 1e-9


def test_movers_top_speed_under_each_behaviour() -> None:
    from cadp_gym.envs.movers import MoverMotion

    own = np.array([0.0, 0.1, 0.3])  # a static obstacle, a slow and a fast mover
    np.testing.assert_allclose(MoverMotion().top_speed(own), own)
    np.testing.assert_allclose(MoverMotion("chase", 0.2).top_speed(own), [0.0, 0.2, 0.2])
    np.testing.assert_allclose(MoverMotion("accelerate", 0.2).top_speed(own), [0.0, 0.2, 0.3])
    np.testing.assert_allclose(MoverMotion("turn").top_speed(own), own)
    np.testing.assert_allclose(MoverMotion("turn", 0.5).top_speed(own), [0.0, 0.5, 0.5])
