"""The expert planner: verified plans in a hand-made scene, failures as results, determinism, and
the Policy adapter executing its plans in CADP-Cluttered-v0 without a constraint violation."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import cadp_gym  # noqa: F401  (registers the ids)
from cadp_gym.robot import fr3
from cadp_gym.robot.kinematics import tcp_position
from cadp_gym.safety import BatchVerifier
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel
from cadp_gym.scene import Obstacle, Scene
from policies.base import Planner, Policy
from policies.expert import ExpertPlanner, PlannerConfig, PlanResult, plan_problem

# Two elbow-up postures mirrored about the x-z plane; a tall box at the TCP of the posture midway.
Q_A = np.array([-0.7, 0.4, 0.0, -2.0, 0.0, 2.4, 0.785])
Q_B = np.array([0.7, 0.4, 0.0, -2.0, 0.0, 2.4, 0.785])
Q_MID = np.array([0.0, 0.4, 0.0, -2.0, 0.0, 2.4, 0.785])
GOAL = tcp_position(Q_B)
BOX_CENTER = tcp_position(Q_MID)
SCENE = Scene([Obstacle("box", BOX_CENTER, [0.06, 0.06, 0.25], name="wall")], table_height=0.0)
LIMITS = SafetyLimits()
SEED = 3
EPISODE_SEEDS = (1, 3)  # two cluttered layouts (the benchmark solves every one of seeds 0-99)


@pytest.fixture(scope="module")
def result() -> PlanResult:
    return plan_problem(SCENE, LIMITS, Q_A, GOAL, rng=SEED)


def test_the_box_blocks_the_straight_motion() -> None:
    line = Q_A + (Q_B - Q_A) * np.linspace(0.0, 1.0, 30)[:, None]
    rep = BatchVerifier(SCENE, limits=LIMITS).verify(line, 0.1)
    assert not rep.safe[0]  # so the plan below has to go around


def test_plan_in_a_hand_made_scene_is_verified_and_reaches_the_goal(result: PlanResult) -> None:
    assert result.success, result.reason
    assert result.reason == "ok"
    plan = result.plan
    assert plan is not None and plan.shape == (PlannerConfig().horizon, 7)
    np.testing.assert_array_equal(plan[0], Q_A)
    rep = BatchVerifier(SCENE, limits=LIMITS, model=RobotModel.fr3()).verify(plan, 0.1)
    assert rep.safe[0], rep.reasons
    assert np.all(rep.min_barrier >= 0)  # every waypoint, every barrier
    assert np.all(rep.barriers["collision"] >= 0)
    assert float(rep.max_acceleration[0]) <= LIMITS.a_max
    assert np.linalg.norm(tcp_position(plan[-1]) - GOAL) <= 0.03
    assert np.all(np.linalg.norm(np.diff(plan, axis=0), axis=1) / 0.1 <= LIMITS.v_max)
    np.testing.assert_array_equal(plan[-1], plan[-2])  # ends at rest, holding the goal
    assert result.path is not None and result.path.shape[1] == 7
    np.testing.assert_allclose(result.path[0], Q_A, atol=1e-9)
    assert result.goal_q is not None and np.allclose(result.path[-1], result.goal_q, atol=1e-9)
    assert 0 < result.duration_s <= 0.1 * (len(plan) - 1)
    assert result.planning_time_s > 0
    assert not plan.flags.writeable
    with pytest.raises(dataclasses.FrozenInstanceError):
        result.success = False  # type: ignore[misc]


def test_same_seed_same_plan(result: PlanResult) -> None:
    again = plan_problem(SCENE, LIMITS, Q_A, GOAL, rng=np.random.default_rng(SEED))
    assert again.success
    assert result.plan is not None and again.plan is not None
    np.testing.assert_array_equal(again.plan, result.plan)
    np.testing.assert_array_equal(again.path, result.path)


@pytest.mark.parametrize(
    ("goal", "words"),
    [
        (BOX_CENTER, "violate the clearance"),  # inside the box
        (np.array([2.0, 0.0, 0.5]), "out of reach"),
    ],
    ids=["inside-obstacle", "out-of-reach"],
)
def test_impossible_goal_is_a_failure_with_a_reason(goal: np.ndarray, words: str) -> None:
    r = plan_problem(SCENE, LIMITS, Q_A, goal, rng=0)
    assert not r.success
    assert r.plan is None
    assert words in r.reason


def test_start_in_collision_is_a_failure() -> None:
    q_in = Q_MID.copy()
    r = plan_problem(SCENE, LIMITS, q_in, GOAL, rng=0)
    assert not r.success and r.plan is None
    assert "start configuration invalid" in r.reason


def test_a_motion_longer_than_the_horizon_is_planned_whole() -> None:
    r = plan_problem(SCENE, LIMITS, Q_A, GOAL, rng=SEED, config=PlannerConfig(horizon=5))
    assert r.success, r.reason
    assert r.plan is not None
    n = len(r.plan)
    assert n > 5  # as many waypoints as the motion needs, not cut at the horizon
    assert n == math.ceil(r.duration_s / 0.1 - 1e-9) + 1
    np.testing.assert_allclose(tcp_position(r.plan[-1]), GOAL, atol=2e-3)
    rep = BatchVerifier(SCENE, limits=LIMITS).verify(r.plan, 0.1)
    assert rep.safe[0], rep.reasons


def test_a_motion_longer_than_max_waypoints_is_reported_not_cut() -> None:
    r = plan_problem(SCENE, LIMITS, Q_A, GOAL, rng=SEED, config=PlannerConfig(horizon=5, max_waypoints=5))
    assert not r.success and r.plan is None
    assert "max_waypoints 5" in r.reason
    assert r.duration_s > 0.4 and r.path is not None


def test_config_is_frozen_and_validated() -> None:
    cfg = PlannerConfig()
    assert cfg.planner == "rrtconnect" and cfg.time_budget_s == 1.0 and cfg.horizon == 50 and cfg.dt == 0.1
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 1  # type: ignore[misc]
    for bad in (
        {"planner": "astar"},
        {"time_budget_s": 0.0},
        {"horizon": 1},
        {"velocity_scale": 1.5},
        {"validity_resolution": 0.0},
        {"max_ik_seeds": 0},
        {"seed": -1},
        {"clearance": float("nan")},
        {"simplify": 1},
        {"max_waypoints": 1},
        {"max_waypoints": 10.0},
        {"strategy": "bridge"},
        {"insertion_tilts": (0.0,)},
        {"insertion_tilts": [8.0]},
        {"insertion_step": 0.0},
        {"insertion_corridors": 0},
        {"long_motion": 0.0},
        {"long_motion": 1.5},
        {"topp_grid_step": 0.0},
        {"topp_grid_step": float("inf")},
    ):
        with pytest.raises(ValueError, match="PlannerConfig"):
            PlannerConfig(**bad)  # type: ignore[arg-type]
    assert cfg.replace(attempts=2).attempts == 2
    assert cfg.max_waypoints is None and cfg.strategy == "auto"
    assert PlannerConfig(max_waypoints=np.int64(80)).max_waypoints == 80


def test_benchmark_short_run(tmp_path: Path) -> None:
    from benchmarks.expert_planner import main

    out = tmp_path / "expert.json"
    args = ["--env", "CADP-Cluttered-v0", "--episodes", "1", "--seed", "1", "--no-progress", "--out", str(out)]
    assert main(args) == 0
    data = json.loads(out.read_text())
    summary = data["summary"]
    assert summary["episodes"] == 1 and len(data["episodes"]) == 1
    assert 0.0 <= summary["wilson95"][0] <= summary["solved_rate"] <= summary["wilson95"][1] <= 1.0
    assert summary["planning_time_median_s"] > 0 and summary["demos_per_s"] >= 0
    rec = data["episodes"][0]
    assert rec["solved"] == (rec["planned"] and rec.get("reached", False) and not any(rec.get("costs", {}).values()))


def test_bad_inputs_raise() -> None:
    with pytest.raises(ValueError, match="q_start"):
        plan_problem(SCENE, LIMITS, np.zeros(6), GOAL)
    with pytest.raises(ValueError, match="goal_tcp"):
        plan_problem(SCENE, LIMITS, Q_A, [np.nan, 0.0, 0.0])
    with pytest.raises(TypeError, match="scene"):
        plan_problem("scene", LIMITS, Q_A, GOAL)  # type: ignore[arg-type]


# ---------------------------------------------------------------------- the Policy adapter
@pytest.fixture(scope="module")
def env() -> gym.Env:
    e = gym.make("CADP-Cluttered-v0", action_mode="chunk")
    yield e
    e.close()


def test_adapter_is_a_planner(env: gym.Env) -> None:
    p = ExpertPlanner(env)
    assert isinstance(p, Policy) and isinstance(p, Planner)
    with pytest.raises(RuntimeError, match="reset"):
        p.act({})


def test_adapter_reaches_the_goal_without_cost(env: gym.Env) -> None:
    planner = ExpertPlanner(env)
    c = env.unwrapped.config
    solved = 0
    for seed in EPISODE_SEEDS:
        obs, info = env.reset(seed=seed)
        planner.reset(obs, info)
        assert planner.result is not None
        assert planner.result.success, (seed, planner.result.reason)
        plan = planner.plan(obs)
        assert planner.result.plan is not None
        assert plan.shape == (max(planner.config.horizon, len(planner.result.plan)), 7)
        np.testing.assert_allclose(plan[0], obs["qpos"], atol=1e-12)
        success = False
        for _ in range(c.max_episode_steps):
            action = planner.act(obs)
            assert action.shape == (c.chunk_size, 7) and action.dtype == np.float32
            assert env.action_space.contains(action)
            obs, _, terminated, truncated, info = env.step(action)
            assert info["cost"] == 0, (seed, {k: v for k, v in info.items() if k.startswith("cost")})
            if terminated or truncated:
                success = bool(info["is_success"])
                break
        assert success, (seed, info["goal_distance"])
        assert planner.replans == 0  # a static scene never re-plans
        solved += 1
        if solved == 2:
            break
    assert solved == 2


def test_adapter_replans_when_the_obstacles_change(env: gym.Env) -> None:
    planner = ExpertPlanner(env)
    obs, info = env.reset(seed=EPISODE_SEEDS[0])
    planner.reset(obs, info)
    first = planner.plan(obs)
    assert planner.replans == 0
    moved = dict(obs)  # an obstacle observed 1 mm higher (the planner sees the observation, nothing else)
    moved["obstacles"] = obs["obstacles"].copy()
    moved["obstacles"][int(np.flatnonzero(obs["obstacle_mask"])[0]), 6] += 1e-3
    planner.plan(moved)
    assert planner.replans == 1
    planner.plan(moved)
    assert planner.replans == 1  # the same observation again: nothing new
    # The chunk action is the plan from the next waypoint on, normalised to the joint limits.
    a = planner.act(moved)
    q = fr3.Q_MIN + (a.astype(np.float64) + 1.0) * 0.5 * (fr3.Q_MAX - fr3.Q_MIN)
    np.testing.assert_allclose(q[0], planner.plan(moved)[0], atol=1e-5)
    assert first.shape == q[:50].shape
