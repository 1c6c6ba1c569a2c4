"""The wrapper lets the arm out of its margins and says what its deadlock resolution did."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import cadp_gym  # noqa: F401
from cadp_gym.robot import fr3
from cadp_gym.wrappers import CADPSafetyWrapper, WrapperConfig


@pytest.mark.parametrize("inside", [0.005, 0.015])
def test_a_start_inside_the_joint_margin_moves_away_from_the_limit(inside: float) -> None:
    """The issue's new user: seed 0's start with joint 1 inside the wrapper's 0.02 rad margin.
    Reset accepts it (inside the hard limits); a step away from the limit is executed, verified,
    with no fallback (it froze the arm for the whole episode before the barrier floors)."""
    env = CADPSafetyWrapper(gym.make("CADP-Cluttered-v0"))
    obs, _ = env.reset(seed=0)
    q = obs["qpos"].copy()
    q[1] = fr3.Q_MIN[1] + inside
    obs, info = env.reset(seed=0, options={"qpos": q})
    a = np.zeros(7, np.float32)
    a[1] = 1.0
    for _ in range(3):
        obs, _, _, _, info = env.step(a)
        assert info["cadp"]["fallback"] is None and info["cost"] == 0.0
    assert obs["qpos"][1] > q[1] + 0.05
    env.close()


def test_the_deadlock_option_is_checked_and_reported() -> None:
    with pytest.raises(ValueError):
        WrapperConfig(deadlock="wiggle")  # type: ignore[arg-type]
    assert WrapperConfig().deadlock == "auto"
    assert WrapperConfig().resolved_deadlock("joint_delta") == "detour"
    assert WrapperConfig().resolved_deadlock("chunk") == "hold"
    env = CADPSafetyWrapper(gym.make("CADP-Cluttered-v0"), WrapperConfig(deadlock="hold"))
    _, info = env.reset(seed=0)
    assert info["cadp"]["detour"] is None
    assert env.shield is not None and env.shield.detours is None
    env.close()
