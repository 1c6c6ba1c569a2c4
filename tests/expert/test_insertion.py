"""The insertion strategy: the corridor out of a slot, the limit-aware IK continuation, and a
narrow-passage episode planned by insertion (longer than one policy window) executed without cost."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import cadp_gym  # noqa: F401  (registers the ids)
from cadp_gym.envs.narrow_passage import wall_with_slot
from cadp_gym.planning import goal_configuration
from cadp_gym.planning.insertion import approach_corridor, fibonacci_sphere, point_clearance, track_point
from cadp_gym.robot import fr3
from cadp_gym.robot.kinematics import link_frames, tcp_position
from cadp_gym.safety import BatchVerifier
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.scene import Scene
from policies.base import chunk_action
from policies.expert import ExpertPlanner, PlannerConfig, plan_problem

# A slot 15 cm wide and 20 cm high through a 12 cm wall whose front face is at x = 0.32.
SLOT = Scene(wall_with_slot(0.32, 0.12, 0.9, 0.75, 0.02, 0.44, 0.15, 0.20))
GOAL = np.array([0.32 + 0.12 + 0.02, 0.02, 0.44])
NP_SEED = 100  # a narrow-passage layout (the benchmark solved all of seeds 0-99 and 1000-1299)


def test_fibonacci_sphere_is_unit_and_spread() -> None:
    d = fibonacci_sphere(200)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    assert np.linalg.norm(d.mean(axis=0)) < 0.02
    with pytest.raises(ValueError):
        fibonacci_sphere(0)


def test_the_corridor_runs_down_the_slot_axis() -> None:
    corridors = approach_corridor(SLOT, GOAL, toward=np.array([0.1, 0.0, 0.44]), tilts=(8.0,))
    best = corridors[0]
    assert np.degrees(np.arccos(-best.direction[0])) < 1.0  # back out towards -x
    # It ends in free space in front of the entrance, past the wall's 12 cm and the 2 cm behind.
    pre = GOAL + best.length * best.direction
    assert pre[0] < 0.32 and point_clearance(SLOT, pre) >= PlannerConfig().free_clearance
    assert best.bottleneck == pytest.approx(0.075, abs=2e-3)  # half the slot's width
    # The tilted corridors lie at 8 degrees from the best one and are feasible for the tool.
    assert len(corridors) > 1
    for c in corridors[1:]:
        assert np.degrees(np.arccos(np.clip(c.direction @ best.direction, -1, 1))) == pytest.approx(8.0, abs=1e-6)
        assert c.bottleneck >= fr3.EE_RADIUS


def test_no_corridor_through_a_wall() -> None:
    blocked = Scene(wall_with_slot(0.32, 0.12, 0.9, 0.75, 0.02, 0.44, 0.15, 0.20)[:2] + SLOT.obstacles[2:3])
    inside = np.array([0.38, -0.3, 0.44])  # inside the left wall block
    assert point_clearance(blocked, inside) < 0
    assert approach_corridor(blocked, inside, toward=np.zeros(3)) == []


def test_bad_inputs_raise() -> None:
    with pytest.raises(ValueError, match="goal"):
        approach_corridor(SLOT, np.zeros(2), toward=np.zeros(3))
    with pytest.raises(ValueError, match="toward"):
        approach_corridor(SLOT, GOAL, toward=[np.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="tilts"):
        approach_corridor(SLOT, GOAL, toward=np.zeros(3), tilts=(90.0,))
    with pytest.raises(ValueError, match=r"\(B, 7\)"):
        track_point(np.zeros(7), GOAL, [1.0, 0.0, 0.0], fr3.Q_MIN, fr3.Q_MAX)
    with pytest.raises(ValueError, match="non-zero"):
        track_point(np.zeros((1, 7)), GOAL, np.zeros(3), fr3.Q_MIN, fr3.Q_MAX)


def test_track_point_reaches_the_target_inside_the_limits() -> None:
    q0 = np.array([[0.0, 0.2, 0.0, -2.0, 0.0, 2.2, 0.785]])
    z0 = link_frames(q0)[0, -1, :3, 2]
    target = tcp_position(q0)[0] + np.array([0.03, 0.0, -0.02])
    q, err, tilt = track_point(q0, target, z0, fr3.Q_MIN, fr3.Q_MAX)
    assert err[0] < 1e-4 and tilt[0] < np.radians(2.0)
    assert np.all(q >= fr3.Q_MIN) and np.all(q <= fr3.Q_MAX)
    # With a joint held at its limit by a narrow box, the others still reach the target.
    lo, hi = fr3.Q_MIN.copy(), fr3.Q_MAX.copy()
    lo[3] = hi[3] = q0[0, 3]
    q, err, _ = track_point(q0, target, z0, lo, hi, iterations=40)
    assert err[0] < 1e-3 and q[0, 3] == q0[0, 3]


@pytest.fixture(scope="module")
def narrow() -> gym.Env:
    e = gym.make("CADP-NarrowPassage-v0", action_mode="chunk")
    yield e
    e.close()


def test_insertion_plan_verifies_is_longer_than_a_window_and_executes_without_cost(narrow: gym.Env) -> None:
    planner = ExpertPlanner(narrow)
    u = narrow.unwrapped
    obs, info = narrow.reset(seed=NP_SEED)
    planner.reset(obs, info)
    r = planner.result
    assert r is not None and r.success, r.reason
    assert r.strategy == "insertion"
    plan = r.plan
    assert plan is not None
    horizon, chunk = planner.config.horizon, u.config.chunk_size
    assert len(plan) > horizon  # the slot's speed zone makes the motion longer than one window
    assert len(plan) <= u.config.max_episode_steps
    rep = BatchVerifier(u.scene, limits=u.safety_limits, model=planner.model).verify(plan, u.config.dt)
    assert rep.safe[0], rep.reasons
    np.testing.assert_allclose(tcp_position(plan[-1]), obs["goal"], atol=2e-3)
    assert planner.plan(obs).shape == plan.shape
    for k in range(u.config.max_episode_steps):
        rest = planner.plan(obs)
        assert rest.shape == (max(horizon, len(plan) - k), 7)
        np.testing.assert_array_equal(rest[0], plan[min(k, len(plan) - 1)])
        action = planner.act(obs)
        window = plan[k + 1 : k + 1 + chunk]
        if len(window):  # the next chunk_size waypoints, the last one repeated at the end
            np.testing.assert_array_equal(action[: len(window)], chunk_action(window))
        assert np.all(action[len(window) :] == chunk_action(plan[-1]))
        obs, _, terminated, truncated, info = narrow.step(action)
        assert info["cost"] == 0, (k, {n: v for n, v in info.items() if n.startswith("cost")})
        if terminated or truncated:
            break
    assert terminated and info["is_success"]
    assert k + 1 >= len(plan) - 1  # it ran the whole plan, not a 50-waypoint cut of it


def test_the_episode_length_bounds_the_plan() -> None:
    short = gym.make("CADP-NarrowPassage-v0", action_mode="chunk", max_episode_steps=30)
    # (one strategy and a few corridors: each of them fails the same way, on the length)
    planner = ExpertPlanner(short, PlannerConfig(strategy="insertion", insertion_corridors=3))
    assert planner.episode_steps == 30 and planner.config.max_waypoints is None
    obs, info = short.reset(seed=NP_SEED)
    planner.reset(obs, info)
    assert planner.result is not None and not planner.result.success
    assert "max_waypoints 27" in planner.result.reason  # 30 decisions less 3 to settle
    short.close()


def test_auto_uses_direct_when_the_goal_is_in_the_open() -> None:
    q_a = np.array([-0.7, 0.4, 0.0, -2.0, 0.0, 2.4, 0.785])
    goal = tcp_position(np.array([0.7, 0.4, 0.0, -2.0, 0.0, 2.4, 0.785]))
    free = Scene((), table_height=0.0)
    r = plan_problem(free, SafetyLimits(), q_a, goal, rng=0, config=PlannerConfig(strategy="insertion"))
    assert not r.success and "in no opening" in r.reason
    r = plan_problem(free, SafetyLimits(), q_a, goal, rng=0)
    assert r.success and r.strategy == "direct"


def test_goal_configuration_follows_the_strategy_rule() -> None:
    """In the slot the goal configuration is the insertion's the expert plans to (the tool along
    the slot, a straight way out of it), not the IK solution nearest the start; in the open the
    direct rule's."""
    env = gym.make("CADP-NarrowPassage-v0")
    obs, _ = env.reset(seed=1)  # a layout whose nearest IK solution enters the slot at a slant
    u = env.unwrapped
    scene, limits, q_start = u.scene, u.safety_limits, obs["qpos"].astype(np.float64)
    env.close()
    q_ins = goal_configuration(scene, limits, q_start, obs["goal"], rng=0)
    q_dir = goal_configuration(scene, limits, q_start, obs["goal"], rng=0, config=PlannerConfig(strategy="direct"))
    assert q_ins is not None and q_dir is not None
    for q in (q_ins, q_dir):
        np.testing.assert_allclose(tcp_position(q), obs["goal"], atol=2e-3)
    # the configuration the expert's plan ends at (the same rule, the same IK seeds), not the direct one
    r = plan_problem(scene, limits, q_start, obs["goal"], rng=0)
    assert r.success and r.strategy == "insertion" and r.goal_q is not None
    np.testing.assert_array_equal(q_ins, r.goal_q)
    assert float(np.abs(q_ins - q_dir).max()) > 0.5
    # with the strategy "insertion" and the goal in the open there is none; "auto" falls back to direct
    free = Scene((), table_height=0.0)
    goal = tcp_position(np.array([0.7, 0.4, 0.0, -2.0, 0.0, 2.4, 0.785]))
    assert goal_configuration(free, limits, q_start, goal, rng=0, config=PlannerConfig(strategy="insertion")) is None
    q_free = goal_configuration(free, limits, q_start, goal, rng=0)
    assert q_free is not None
    np.testing.assert_array_equal(
        q_free, goal_configuration(free, limits, q_start, goal, rng=0, config=PlannerConfig(strategy="direct"))
    )
