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


def _ball_under_the_tool(env: CADPSafetyWrapper, gap: float) -> tuple[dict[str, object], np.ndarray]:
    """Seed 0's start and goal with one ball of 4 cm radius ``gap`` m below the tool centre point."""
    from cadp_gym.robot.kinematics import tcp_position
    from cadp_gym.scene import Obstacle, Scene

    obs, _ = env.reset(seed=0)
    q = obs["qpos"].copy()
    ball = Obstacle("sphere", tcp_position(q) - np.array([0.0, 0.0, gap]), (0.04, 0.0, 0.0), name="ball")
    scene = Scene([ball], table_height=env.unwrapped.scene.table_height)  # type: ignore[attr-defined]
    return {"scene": scene, "qpos": q, "goal": obs["goal"]}, q


def test_a_start_whose_cover_touches_an_obstacle_is_refused_with_a_typed_error() -> None:
    """4.5 cm between the ball's centre and the tool: MuJoCo sees no contact (the env accepts the
    start), but the wrapper's sphere cover overlaps the ball, and no motion from there could be
    verified: the wrapper's reset says so instead of holding the arm for the episode."""
    from cadp_gym.exceptions import StartInCollisionError

    env = CADPSafetyWrapper(gym.make("CADP-Cluttered-v0"))
    options, _ = _ball_under_the_tool(env, 0.045)
    env.unwrapped.reset(seed=0, options=options)  # the env alone accepts it
    with pytest.raises(StartInCollisionError, match="collision cover"):
        env.reset(seed=0, options=options)
    env.close()


def test_a_start_inside_the_collision_margin_moves_away_from_the_obstacle() -> None:
    """5.7 cm: the cover clear of the ball by 5 mm, inside the wrapper's 1 cm clearance. Asked up,
    away from the ball, the arm moves (no fallback); the distance grows."""
    from cadp_gym.robot.kinematics import tcp_jacobian

    env = CADPSafetyWrapper(gym.make("CADP-Cluttered-v0"))
    options, q = _ball_under_the_tool(env, 0.057)
    _, info = env.reset(seed=0, options=options)
    d0 = info["min_distance"]
    J = tcp_jacobian(q)
    up = J.T @ np.linalg.solve(J @ J.T + 0.05**2 * np.eye(3), np.array([0.0, 0.0, 0.05]))
    a = (up / np.abs(up).max()).astype(np.float32)
    for _ in range(3):
        _, _, _, _, info = env.step(a)
        assert info["cadp"]["fallback"] is None and info["cost"] == 0.0
    assert info["min_distance"] > d0 + 0.01
    env.close()


@pytest.mark.parametrize("agent_plans", [True, False])
def test_a_chunk_agents_plan_is_executed_as_planned_where_it_verifies(agent_plans: bool) -> None:
    """A planner's chunk (a short joint-space move, padded with its end) through the wrapper: with
    ``agent_plans`` the segment is the plan's own (its first waypoint, the env's central-difference
    velocity), else the shaped step towards that waypoint (reached from rest at ``a_max``)."""
    from cadp_gym.envs.actions import chunk_waypoints, encode_chunk

    env = CADPSafetyWrapper(gym.make("CADP-Cluttered-v0", action_mode="chunk"), WrapperConfig(agent_plans=agent_plans))
    obs, _ = env.reset(seed=0)
    q0 = obs["qpos"].astype(np.float64)
    H = env.action_space.shape[0]
    s = np.minimum(np.arange(1, H + 1) / 10, 1.0)
    wp = q0 + ((1 - np.cos(np.pi * s)) / 2)[:, None] * np.array([0.1, 0, 0, 0, 0, 0, 0])  # 10 moving, then rest
    action = encode_chunk(wp)
    asked = chunk_waypoints(action.astype(np.float64))
    _, _, _, _, info = env.step(action)
    q1, v1 = env.unwrapped.reference_state  # type: ignore[attr-defined]
    assert not info["cadp"]["intervened"] and info["cost"] == 0.0
    if agent_plans:
        np.testing.assert_allclose(q1, asked[0], atol=1e-12)
        np.testing.assert_allclose(v1, (asked[1] - q0) / (2 * 0.1), atol=1e-9)
        assert len(env.shield.committed) == 10  # type: ignore[union-attr]  # the plan's rest, to its end
    else:
        assert not np.allclose(v1, (asked[1] - q0) / (2 * 0.1), atol=1e-6)
    env.close()
