"""Behaviour of the base env: contacts become costs, bad input is a typed error, user layouts."""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
import pytest

import cadp_gym  # noqa: F401
from cadp_gym.envs import ClutteredEnv, FR3Env, NarrowPassageEnv
from cadp_gym.exceptions import (
    GoalUnreachableError,
    InvalidActionError,
    InvalidObstacleError,
    InvalidResetOptionsError,
    InvalidSceneError,
    StartInCollisionError,
    StartOutsideJointLimitsError,
)
from cadp_gym.registration import ENV_IDS
from cadp_gym.robot import fr3
from cadp_gym.robot.kinematics import tcp_position
from cadp_gym.scene import Obstacle, Scene

WALL = Scene((Obstacle(type="box", pos=(0.76, 0.0, 0.45), size=(0.05, 0.3, 0.3), name="wall"),))
GOAL = [0.45, 0.2, 0.4]


def _env(**kw: object) -> FR3Env:
    return FR3Env(**kw)


def test_pushing_into_an_obstacle_costs_collision() -> None:
    env = _env()
    _, info = env.reset(seed=0, options={"scene": WALL, "qpos": fr3.Q_HOME, "goal": GOAL})
    assert info["min_distance"] > 0.05 and info["cost"] == 0.0
    push = np.zeros(7, np.float32)
    push[1] = 1.0  # shoulder forward: the tool moves into the wall
    costs = []
    for _ in range(12):
        _obs, r, _term, _trunc, info = env.step(push)
        costs.append(info["cost_collision"])
        assert r == pytest.approx(sum(v for k, v in info.items() if k.startswith("reward_")))
    assert max(costs) == 1.0
    assert info["min_distance"] < 0.005
    assert info["reward_collision"] == -1.0 * info["cost_collision"]


def test_free_rollout_has_no_cost() -> None:
    env = _env()
    env.reset(seed=0, options={"scene": Scene(()), "qpos": fr3.Q_HOME, "goal": GOAL})
    a = np.zeros(7, np.float32)
    a[0] = 0.3
    for _ in range(20):
        _, _, _, _, info = env.step(a)
        assert info["cost"] == 0.0, info
    assert info["min_distance"] == np.inf


def test_reaching_the_goal_and_resting_is_success() -> None:
    q_goal = fr3.Q_HOME + np.array([0.3, 0.1, 0.0, 0.1, 0.0, 0.0, 0.0])
    env = _env()
    env.reset(seed=0, options={"scene": Scene(()), "qpos": fr3.Q_HOME, "goal": tcp_position(q_goal)})
    done, info = False, {}
    for _ in range(40):
        err = q_goal - env.data.qpos[:7]
        a = np.clip(err / (env.config.max_joint_speed * env.config.dt), -1, 1).astype(np.float32)
        _, _, done, _, info = env.step(a)
        if done:
            break
    assert done and info["is_success"] and info["reward_success"] == env.config.reward_success
    assert info["goal_distance"] <= env.config.goal_tolerance


@pytest.mark.parametrize(
    "bad", [np.zeros(6), np.zeros((7, 1)), np.full(7, np.nan), np.array([0, 0, 0, np.inf, 0, 0, 0])]
)
def test_bad_actions_raise_value_errors(bad: np.ndarray) -> None:
    env = _env()
    env.reset(seed=0)
    with pytest.raises(InvalidActionError) as e:
        env.step(bad)
    assert isinstance(e.value, ValueError)
    assert "shape" in str(e.value) or "NaN" in str(e.value)


def test_out_of_box_actions_are_clipped() -> None:
    e1, e2 = _env(), _env()
    e1.reset(seed=4)
    e2.reset(seed=4)
    big = np.full(7, 5.0, np.float32)
    o1 = e1.step(big)[0]
    o2 = e2.step(np.ones(7, np.float32))[0]
    np.testing.assert_array_equal(o1["qpos"], o2["qpos"])


def test_reset_option_errors() -> None:
    env = _env()
    with pytest.raises(InvalidResetOptionsError, match="unknown reset option"):
        env.reset(options={"scenery": WALL})
    with pytest.raises(StartInCollisionError):
        # The tool inside the wall.
        inside = Scene((Obstacle(type="sphere", pos=tuple(tcp_position(fr3.Q_HOME)), size=(0.1, 0, 0)),))
        env.reset(options={"scene": inside, "qpos": fr3.Q_HOME, "goal": GOAL})
    with pytest.raises(StartOutsideJointLimitsError, match="joint limits") as limit:
        env.reset(options={"qpos": [5.0] * 7, "goal": GOAL})
    assert isinstance(limit.value, ValueError) and not isinstance(limit.value, StartInCollisionError)
    with pytest.raises(StartOutsideJointLimitsError, match=r"qpos'\]\[0\]"):
        env.reset(options={"qpos": fr3.Q_MAX + 0.1, "goal": GOAL})
    with pytest.raises(InvalidSceneError, match="expected a Scene, a dict or a JSON string, got int: 42"):
        env.reset(options={"scene": 42})
    with pytest.raises(InvalidSceneError, match="could not be parsed"):  # a string that is not JSON
        env.reset(options={"scene": "{not json"})
    with pytest.raises(InvalidResetOptionsError, match="7 finite"):
        env.reset(options={"qpos": [0.0, 1.0]})
    with pytest.raises(GoalUnreachableError, match="reaches"):
        env.reset(options={"goal": [2.0, 0.0, 0.5]})
    with pytest.raises(GoalUnreachableError, match="table"):
        env.reset(options={"goal": [0.5, 0.0, -0.2]})
    with pytest.raises(InvalidObstacleError):
        env.reset(options={"scene": {"obstacles": [{"type": "cone", "pos": [0, 0, 0], "size": [1, 1, 1]}]}})
    with pytest.raises(InvalidResetOptionsError, match="finite"):
        env.reset(options={"goal": [np.nan, 0.0, 0.5]})
    # After all those errors the env still works.
    _obs, info = env.reset(seed=1)
    assert info["cost"] == 0.0


def test_user_scene_as_dict_or_json_and_sampled_start() -> None:
    env = _env()
    obs, _ = env.reset(seed=0, options={"scene": WALL.to_dict()})
    assert obs["obstacle_mask"].sum() == 1
    obs2, _ = env.reset(seed=0, options={"scene": WALL.to_json()})
    np.testing.assert_array_equal(obs["obstacles"], obs2["obstacles"])
    np.testing.assert_array_equal(obs["qpos"], obs2["qpos"])


def test_chunk_mode_tracks_the_first_waypoint() -> None:
    env = _env(action_mode="chunk", chunk_size=5)
    assert env.action_space.shape == (5, 7)
    env.reset(seed=0, options={"scene": Scene(()), "qpos": fr3.Q_HOME, "goal": GOAL})
    target = fr3.Q_HOME + 0.05
    norm = 2 * (target - fr3.Q_MIN) / (fr3.Q_MAX - fr3.Q_MIN) - 1
    chunk = np.repeat(norm[None], 5, axis=0).astype(np.float32)
    for _ in range(10):
        obs, *_ = env.step(chunk)
    np.testing.assert_allclose(obs["qpos"], target, atol=5e-3)


def test_narrow_passage_speed_zone_and_success_rule() -> None:
    env = NarrowPassageEnv()
    env.reset(seed=0)
    assert env.config.success_requires_no_collision
    (zone,) = env.layout.speed_zones
    assert zone.v_max == 0.3
    assert zone.contains(np.asarray(zone.center))
    walls = [o for o in env.layout.scene.obstacles if o.name.startswith("wall")]
    assert len(walls) == 4


def test_dynamic_obstacles_move_and_appear() -> None:
    env = gym.make("CADP-DynamicObstacle-v0").unwrapped
    obs0, _ = env.reset(seed=1)
    scene = env.layout.scene
    moving = [k for k, o in enumerate(scene.obstacles) if any(o.velocity)]
    late = [k for k, o in enumerate(scene.obstacles) if o.appear_time > 0]
    assert moving and late
    assert all(obs0["obstacle_mask"][k] == 0 for k in late)
    t_appear = max(scene.obstacles[k].appear_time for k in late)
    obs = obs0
    for _ in range(int(np.ceil(t_appear / env.config.dt)) + 1):
        obs, *_ = env.step(np.zeros(7, np.float32))
    assert all(obs["obstacle_mask"][k] == 1 for k in late)
    k = moving[0]
    ob = scene.obstacles[k]
    np.testing.assert_allclose(obs["obstacles"][k, 4:7], ob.position_at(env.time))
    np.testing.assert_allclose(env.data.mocap_pos[env.world.slot_mocap[k]], ob.position_at(env.time))


def test_every_dynamic_layout_has_movers_and_late_obstacles() -> None:
    env = gym.make("CADP-DynamicObstacle-v0").unwrapped
    for seed in range(25):
        env.reset(seed=seed)
        obstacles = env.layout.scene.obstacles
        assert any(any(o.velocity) for o in obstacles) and any(o.appear_time > 0 for o in obstacles)


def test_kwargs_override_config_and_unknown_ones_fail() -> None:
    env = gym.make("CADP-Cluttered-v0", control_freq=500)
    assert env.unwrapped.config.control_freq == 500
    with pytest.raises(TypeError, match="unknown"):
        gym.make("CADP-Cluttered-v0", contrl_freq=500)
    with pytest.raises(ValueError, match="control_freq"):
        ClutteredEnv(control_freq=50)


@pytest.mark.skipif(os.environ.get("MUJOCO_GL") not in ("egl", "osmesa", "glfw"), reason="no GL backend")
@pytest.mark.parametrize("mode", ["rgb_array", "depth_array"])
def test_render_modes(mode: str) -> None:
    env = gym.make("CADP-Cluttered-v0", render_mode=mode, render_width=160, render_height=120)
    env.reset(seed=0)
    img = env.render()
    if mode == "rgb_array":
        assert img.shape == (120, 160, 3) and img.dtype == np.uint8 and img.std() > 5
    else:
        assert img.shape == (120, 160) and np.isfinite(img).all() and img.max() > img.min()
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_the_goal_marker_is_at_the_goal_and_drawn_only(env_id: str) -> None:
    env = gym.make(env_id)
    u = env.unwrapped
    w = u.world
    body = u.model.site_bodyid[w.site_goal]
    assert u.model.body_geomnum[body] == 0  # no geometry: no contact, no obstacle row
    for seed in (0, 1):
        obs, _ = env.reset(seed=seed)
        np.testing.assert_allclose(u.data.site_xpos[w.site_goal], obs["goal"], atol=1e-12)
        assert obs["obstacle_mask"].sum() == sum(o.appear_time <= 0 for o in u.scene.obstacles)
        env.step(np.zeros(7, np.float32))
        np.testing.assert_allclose(u.data.site_xpos[w.site_goal], obs["goal"], atol=1e-12)


@pytest.mark.skipif(os.environ.get("MUJOCO_GL") not in ("egl", "osmesa", "glfw"), reason="no GL backend")
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_the_goal_marker_is_visible_in_the_scenario_picture(env_id: str) -> None:
    from cadp_gym.envs.world import _COLORS

    env = gym.make(env_id, render_mode="rgb_array", render_width=320, render_height=240)
    env.reset(seed=0)
    img = env.render().astype(int)
    magenta = (img[..., 0] > 180) & (img[..., 1] < 80) & (img[..., 2] > 140)
    assert magenta.sum() >= 10  # the marker, in front of everything at seed 0
    assert np.all(np.abs(_COLORS[:, :3] - [1.0, 0.0, 0.8]).max(axis=1) > 0.4)  # no obstacle of its colour
    env.close()
    depth = gym.make(env_id, render_mode="depth_array", render_width=320, render_height=240)
    depth.reset(seed=0)
    marked = depth.render()
    u = depth.unwrapped
    u.data.mocap_pos[u.world.goal_mocap] = (0.0, 0.0, -10.0)  # the marker out of sight
    plain = depth.render()
    np.testing.assert_array_equal(marked, plain)  # the depth picture is the geometry's only
    depth.close()


def test_rendering_not_asked_for_costs_nothing() -> None:
    env = _env()
    env.reset(seed=0)
    env.step(np.zeros(7, np.float32))
    assert env._renderer is None
