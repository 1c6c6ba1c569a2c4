"""Scenario-specific properties, the CLI and the benchmarks' short versions."""

from __future__ import annotations

import json
import os
import warnings

import gymnasium as gym
import numpy as np
import pytest

from cadp_gym.envs import ClutteredEnv, FR3Env, NarrowPassageEnv, NovelObstacleEnv
from cadp_gym.envs.layout import SAMPLE_Q_HI, SAMPLE_Q_LO, clearance
from cadp_gym.robot import fr3
from cadp_gym.robot.ik import solve_ik
from cadp_gym.robot.kinematics import tcp_position


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_narrow_passage_goal_is_reachable_without_contact(seed: int) -> None:
    env = NarrowPassageEnv()
    env.reset(seed=seed)
    layout = env.layout
    rng = np.random.default_rng(seed)
    q, err = solve_ik(layout.goal, rng.uniform(SAMPLE_Q_LO, SAMPLE_Q_HI, size=(256, 7)), axis=[1, 0, 0], iterations=150)
    q = q[err < 1e-3]
    assert len(q) and clearance(q, layout.scene, env.cover).max() > 0.0
    # The goal is behind the wall, the start in front of the entrance.
    front = min(o.pos[0] - o.size[0] for o in layout.scene.obstacles)
    back = max(o.pos[0] + o.size[0] for o in layout.scene.obstacles)
    assert layout.goal[0] > back and tcp_position(layout.q_start)[0] < front


def test_cluttered_layouts_follow_the_config() -> None:
    env = ClutteredEnv()
    for seed in range(20):
        obs, info = env.reset(seed=seed)
        n = int(obs["obstacle_mask"].sum())
        assert 5 <= n <= 10
        types = {o.type for o in env.layout.scene.obstacles}
        assert types <= {"box", "sphere", "cylinder"}
        assert info["min_distance"] > env.config.delta_safe
        assert np.linalg.norm(tcp_position(env.layout.q_start) - env.layout.goal) >= 0.3


def test_novel_obstacles_are_outside_the_training_distribution() -> None:
    env, train = NovelObstacleEnv(), ClutteredEnv().config.shapes
    seen_out = total = 0
    for seed in range(20):
        env.reset(seed=seed)
        total += len(env.layout.scene.obstacles)
        for o in env.layout.scene.obstacles:
            used = [x for x in o.size if x > 0]
            stretched = max(used) / min(used) > train.aspect_range[1]
            too_big = min(used) > train.size_range[1]
            seen_out += o.type == "capsule" or stretched or too_big
    assert seen_out > 0.8 * total


def test_unstable_physics_truncates_with_a_reason(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working directory
    env = FR3Env()
    env.reset(seed=0)
    env.data.qvel[:7] = 1e12  # blows the integration up
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, _, _, truncated, info = env.step(np.zeros(7, np.float32))
    assert truncated and "unstable" in info["truncation_reason"]


@pytest.mark.skipif(os.environ.get("MUJOCO_GL") not in ("egl", "osmesa", "glfw"), reason="no GL backend")
def test_show_cli_writes_a_png(tmp_path) -> None:
    from cadp_gym.show import main

    out = tmp_path / "x.png"
    assert main(["CADP-Cluttered-v0", "--out", str(out), "--width", "96", "--height", "64", "--steps", "2"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_quick_benchmark_runs(tmp_path) -> None:
    from benchmarks.quick import main

    args = ["--out", str(tmp_path), "--episodes", "1", "--steps", "3", "--no-render"]
    assert main([*args, "--compare-episodes", "1", "--compare-steps", "3"]) == 0
    saved = json.loads((tmp_path / "results.json").read_text())
    results = saved["random_rollouts"]
    assert set(results) >= {"CADP-Cluttered-v0"} and all(0 <= r["cost_collision"] <= 1 for r in results.values())
    assert len(saved["compare"]) >= 18 and all(r["n_episodes"] == 1 for r in saved["compare"])
    text = (tmp_path / "compare.md").read_text()
    assert text.startswith("Wrapped against unwrapped: 1 episode a row, seeds 0-0, at most 3 decisions")
    from policies.path_diffusion import pretrained_names as path_names

    kept = len(path_names())  # each kept path policy: a wrapped and an unwrapped row
    assert text.count("CADPSafetyWrapper") == 4 + 1 + 2 + kept  # greedy x 4 scenarios, PPO, expert x 2
    assert "| diffusion:" not in text  # the retired U-Net policies are benchmarks.diffusion_policy's
    assert text.count("ExpertPlanner") == 4 and text.count("SB3Agent") == 2
    assert text.count("| path_diffusion:cadp |") == 2 and text.count("| path_diffusion:vanilla |") == 2


def test_throughput_benchmark_measures(tmp_path) -> None:
    from benchmarks.env_throughput import main

    path = tmp_path / "t.json"
    assert (
        main(["--env", "CADP-Cluttered-v0", "--decisions", "3", "--rounds", "1", "--resets", "2", "--json", str(path)])
        == 0
    )
    r = json.loads(path.read_text())["CADP-Cluttered-v0"]
    assert r["env_decisions_per_s"] > 0 and r["ratio"] > 0


def test_joint_limit_violation_is_a_cost() -> None:
    env = FR3Env()
    q = fr3.Q_HOME.copy()
    q[0] = fr3.Q_MAX[0] - 0.02
    env.reset(seed=0, options={"qpos": q, "goal": [0.45, 0.2, 0.4]})
    a = np.zeros(7, np.float32)
    a[0] = 1.0
    costs = [env.step(a)[4]["cost_joint_limit"] for _ in range(3)]
    assert max(costs) == 1.0


def test_dynamic_movers_never_run_over_a_robot_waiting_at_its_start() -> None:
    env = gym.make("CADP-DynamicObstacle-v0").unwrapped
    for seed in range(5):
        env.reset(seed=seed)
        start = env.cover.world_centers(env.layout.q_start[None])[0]
        horizon = env.config.max_episode_steps * env.config.dt
        for ob in env.scene.obstacles:
            if not any(ob.velocity):
                continue
            for t in np.linspace(0.0, horizon, 61):
                assert np.min(ob.signed_distance(start, t) - env.cover.radii) > 0.0
    env.close()


def test_an_obstacle_does_not_appear_inside_the_arm() -> None:
    from cadp_gym.robot.kinematics import tcp_position
    from cadp_gym.scene import Obstacle, Scene

    env = gym.make("CADP-Cluttered-v0").unwrapped
    q = env.sample_start(np.random.default_rng(0), Scene([]))
    tcp = tcp_position(q)
    late = Obstacle("sphere", tcp + np.array([0.0, 0.0, 0.12]), (0.03, 0, 0), appear_time=0.05)
    obs, _ = env.reset(options={"scene": Scene([late]), "qpos": q, "goal": tcp + np.array([0.3, 0.0, 0.0])})
    for _ in range(3):  # the robot holds still right under it: the obstacle waits
        obs, _, _, _, info = env.step(np.zeros(7, np.float32))
        assert obs["obstacle_mask"][0] == 0 and info["cost_collision"] == 0.0
    env.close()


def test_simulated_obstacles_have_the_scenes_poses() -> None:
    """MuJoCo's obstacle geoms sit exactly where the scene (and so the verifier) puts them."""
    import mujoco

    env = gym.make("CADP-NovelObstacle-v0").unwrapped  # rotated capsules, rods and plates
    for seed in range(3):
        env.reset(seed=seed)
        d = env.data
        mujoco.mj_forward(env.model, d)
        for k, ob in enumerate(env.scene.obstacles):
            g = env.world.slot_geom[k]
            np.testing.assert_allclose(d.geom_xmat[g].reshape(3, 3), ob.rotation_matrix(), atol=1e-9)
            np.testing.assert_allclose(d.geom_xpos[g], ob.pos, atol=1e-9)
    env.close()


def test_a_mover_appears_no_closer_than_its_protective_separation() -> None:
    """With ``appear_lead`` T, a mover of top speed K waits until the arm is clear by C + K T
    (ISO 13855's S = K T + C); a chaser's top speed is its chase speed, not its own."""
    from cadp_gym.robot.kinematics import tcp_position
    from cadp_gym.scene import Obstacle, Scene

    def first_seen(gap: float, **kw: float | str) -> bool:
        env = gym.make("CADP-Cluttered-v0", **kw).unwrapped
        q = env.sample_start(np.random.default_rng(0), Scene([]))
        tcp = tcp_position(q)
        # a slow mover above the tool, its sphere-cover clearance about `gap` when it is due
        probe = Obstacle("sphere", tcp + np.array([0.0, 0.0, 1.0]), (0.03, 0, 0))
        lift = float(np.min(probe.signed_distance(env.cover.world_centers(q[None])[0], 0.0) - env.cover.radii))
        pos = tcp + np.array([0.0, 0.0, 1.0 - (lift - gap)])
        late = Obstacle("sphere", pos, (0.03, 0, 0), velocity=(0.01, 0.0, 0.0), appear_time=0.05)
        env.reset(options={"scene": Scene([late]), "qpos": q, "goal": tcp + np.array([0.3, 0.0, 0.0])})
        obs, *_ = env.step(np.zeros(7, np.float32))
        env.close()
        return bool(obs["obstacle_mask"][0])

    assert first_seen(0.15)  # 15 cm clear of the arm: beyond the 10 cm clearance
    assert first_seen(0.15, appear_lead=0.6)  # its 0.01 m/s adds 6 mm: still beyond
    assert first_seen(0.15, appear_lead=0.6, mover_behavior="chase", mover_speed=0.05)  # 0.13 m
    assert not first_seen(0.15, appear_lead=0.6, mover_behavior="chase", mover_speed=0.5)  # 0.4 m
    with pytest.raises(ValueError, match="appear_lead"):
        gym.make("CADP-Cluttered-v0", appear_lead=-1.0)
