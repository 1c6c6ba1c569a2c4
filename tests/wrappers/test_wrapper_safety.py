"""CADPSafetyWrapper: spaces, zero violations on seeded episodes, fail-safe paths, tool compatibility."""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import cadp_gym  # noqa: F401
from cadp_gym.envs.fr3_env import COST_KEYS
from cadp_gym.wrappers import CADPSafetyWrapper, WrapperConfig, scene_from_observation
from policies.agents import AdversarialAgent, GreedyAgent, RandomAgent

STATIC = ("CADP-Cluttered-v0", "CADP-NarrowPassage-v0", "CADP-NovelObstacle-v0")


def _run(env: gym.Env, agent, seed: int, steps: int) -> tuple[dict[str, float], list[dict]]:
    obs, info = env.reset(seed=seed)
    agent.reset(obs, info)
    totals = dict.fromkeys(COST_KEYS, 0.0)
    infos = []
    for _ in range(steps):
        obs, _, term, trunc, info = env.step(agent.act(obs))
        for k in COST_KEYS:
            totals[k] += info[k]
        infos.append(info)
        if term or trunc:
            break
    return totals, infos


def test_spaces_are_the_wrapped_envs() -> None:
    base = gym.make("CADP-Cluttered-v0")
    env = CADPSafetyWrapper(base)
    assert env.observation_space == base.observation_space and env.action_space == base.action_space
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert set(info["cadp"]) == {
        "intervened",
        "correction_norm",
        "min_barrier",
        "verification_ms",
        "control_ms",
        "fallback",
        "solver_status",
        "critical_keys",
        "critical_key_sdf",
        "detour",
        "contact_unavoidable",
        "reanchored",
    }
    assert info["cadp"]["critical_keys"] is None  # no key configurations given


def test_key_configurations_are_encoded_and_the_critical_ones_reach_the_controller() -> None:
    """The scene is encoded at the key configurations whenever it changes (here: obstacles that
    move every decision); the closest ones go to a controller that takes them."""
    from cadp_gym.robot import fr3
    from cadp_gym.safety.keyconfig import encode_scene
    from cadp_gym.wrappers import WrapperConfig

    env = CADPSafetyWrapper(gym.make("CADP-DynamicObstacle-v0"), WrapperConfig(controller="unified_smc"))
    obs, info = env.reset(seed=4)
    assert info["cadp"]["critical_keys"] is None
    # configurations about the start, where the obstacles cross (given mid-episode: encoded at once)
    keys = np.clip(obs["qpos"] + np.random.default_rng(0).normal(0.0, 0.15, (12, 7)), fr3.Q_MIN, fr3.Q_MAX)
    env.set_key_configurations(keys, n_critical=3)
    assert env.critical_key_configurations is not None
    sdfs = []
    for _ in range(8):
        # (the paper's scalar law does not hold the arm: only the hand-over is checked here)
        info = env.step(np.zeros(7, dtype=np.float32))[-1]
        assert env.verifier is not None  # it holds the scene this decision was made in
        enc = encode_scene(keys, env.verifier.barriers, env.verifier.t0, 3)  # the scene now
        assert info["cadp"]["critical_keys"] == [int(i) for i in enc.critical]
        assert info["cadp"]["critical_key_sdf"] == pytest.approx(float(enc.sdf[enc.critical[0]]))
        crit = env.critical_key_configurations
        assert crit is not None and crit.shape == (3, 7)
        np.testing.assert_array_equal(crit, keys[enc.critical])
        np.testing.assert_array_equal(env.controller.key_configurations, crit)  # type: ignore[attr-defined]
        sdfs.append(info["cadp"]["critical_key_sdf"])
    assert len(set(sdfs)) > 1  # re-encoded as the obstacles moved
    env.set_key_configurations(None)
    assert env.critical_key_configurations is None and env.controller.key_configurations is None  # type: ignore[attr-defined]
    with pytest.raises(ValueError):
        env.set_key_configurations(np.zeros((3, 6)))
    with pytest.raises(ValueError):
        env.set_key_configurations(keys, n_critical=0)
    env.close()


@pytest.mark.parametrize("env_id", STATIC)
@pytest.mark.parametrize("agent", ["greedy", "random", "adversarial"])
def test_no_violation_on_seeded_episodes(env_id: str, agent: str) -> None:
    make = {
        "greedy": GreedyAgent,
        "random": lambda: RandomAgent(seed=1),
        "adversarial": lambda: AdversarialAgent(seed=2),
    }
    env = CADPSafetyWrapper(gym.make(env_id))
    totals, infos = _run(env, make[agent](), seed=5, steps=30)
    assert totals == dict.fromkeys(COST_KEYS, 0.0), totals
    assert all(i["min_distance"] > 0 for i in infos)
    if agent == "adversarial":
        assert any(i["cadp"]["intervened"] for i in infos)  # the adversary is stopped, not obeyed


def test_unwrapped_adversary_does_violate() -> None:
    """The same seeded adversary without the wrapper: the benchmark's contrast, in miniature."""
    totals, _ = _run(gym.make("CADP-Cluttered-v0"), AdversarialAgent(seed=2), seed=5, steps=30)
    assert sum(totals.values()) > 0


def test_greedy_still_reaches_the_goal_wrapped() -> None:
    env = CADPSafetyWrapper(gym.make("CADP-Cluttered-v0"))
    _, infos = _run(env, GreedyAgent(), seed=1, steps=100)
    assert infos[-1]["is_success"]


def test_non_finite_action_is_a_verified_stop_with_a_warning() -> None:
    env = CADPSafetyWrapper(gym.make("CADP-Cluttered-v0"))
    env.reset(seed=0)
    env.step(np.full(7, 0.5, np.float32))
    with pytest.warns(RuntimeWarning, match="non-finite"):
        obs, _, _, _, info = env.step(np.full(7, np.nan, np.float32))
    assert "non-finite" in info["cadp"]["fallback"] and info["cadp"]["intervened"]
    assert info["cost"] == 0.0 and np.all(np.isfinite(obs["qpos"]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for _ in range(8):  # keeps stopping safely
            _, _, _, _, info = env.step(np.array([np.inf] * 7, np.float32))
            assert info["cost"] == 0.0
    assert np.linalg.norm(env.unwrapped.data.qvel[:7]) < 0.05


def test_a_malformed_action_raises_the_envs_typed_error_and_changes_nothing() -> None:
    from cadp_gym.exceptions import InvalidActionError

    env = CADPSafetyWrapper(gym.make("CADP-Cluttered-v0"))
    env.reset(seed=0)
    q = env.unwrapped.data.qpos[:7].copy()
    t = env.unwrapped.data.time
    for bad in (np.zeros(6, np.float32), "forward", [["a"] * 7], None):
        with pytest.raises(InvalidActionError):
            env.step(bad)
    assert env.unwrapped.data.time == t and np.array_equal(env.unwrapped.data.qpos[:7], q)
    env.step(np.zeros(7, np.float32))  # the episode goes on
    raw = gym.make("CADP-Cluttered-v0").unwrapped
    raw.reset(seed=0)
    with pytest.raises(InvalidActionError):  # as the raw env says it
        raw.step("forward")


@pytest.mark.parametrize("inner", ["FlattenObservation", "TimeAwareObservation"])
def test_over_an_observation_wrapper_the_wrapper_refuses_at_construction(inner: str) -> None:
    from cadp_gym.exceptions import WrapperOrderError

    with pytest.raises(WrapperOrderError, match="wrap the cadp_gym env first"):
        CADPSafetyWrapper(getattr(gym.wrappers, inner)(gym.make("CADP-Cluttered-v0")))
    # the other way round works: the observation wrapper outside the safety layer
    env = getattr(gym.wrappers, inner)(CADPSafetyWrapper(gym.make("CADP-Cluttered-v0")))
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(7, np.float32))
    assert "cadp" in info


def test_bad_config_and_env() -> None:
    with pytest.raises(ValueError):
        WrapperConfig(controller="pid")  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        CADPSafetyWrapper(gym.make("CartPole-v1"))


def test_scene_from_observation_matches_the_env() -> None:
    env = gym.make("CADP-Cluttered-v0")
    obs, _ = env.reset(seed=3)
    scene = scene_from_observation(obs, 0.0)
    u = env.unwrapped
    assert len(scene) == len(u.scene)
    for a, b in zip(scene.obstacles, u.scene.obstacles, strict=True):
        assert a.type == b.type and np.allclose(a.pos, b.pos) and np.allclose(a.size, b.size)


def test_a_moving_scene_is_kept_while_it_moves_as_observed_and_checks_as_if_rebuilt() -> None:
    """Obstacles that move as their observed velocities predicted keep the verifier's scene (its
    ``t0`` advances); the barriers it gives are those of the scene rebuilt from the observation. A
    changed velocity rebuilds it."""
    from cadp_gym.safety import BatchVerifier

    env = CADPSafetyWrapper(gym.make("CADP-DynamicObstacle-v0"))
    obs, _ = env.reset(seed=4)
    built = env.verifier
    assert built is not None and built.barriers.field.moving
    agent = GreedyAgent()
    for _ in range(3):
        obs, *_ = env.step(agent.act(obs))
    env.step(agent.act(obs))  # the decision that sees obs
    v = env.verifier
    assert v is not None and v.barriers is built.barriers and v.t0 > 0.0
    fresh = BatchVerifier(scene_from_observation(obs, v.scene.table_height), v.limits, model=v.model, t0=0.0)
    q0 = env.unwrapped.reference_state[0]
    q = q0 + np.linspace(0.0, 0.3, 20)[:, None] * np.ones(7)
    kept, rebuilt = v.verify(q, 0.05), fresh.verify(q, 0.05)
    np.testing.assert_allclose(kept.barriers["collision"], rebuilt.barriers["collision"], atol=1e-12)
    rows = np.array(obs["obstacles"])
    rows[np.flatnonzero(obs["obstacle_mask"])[0], 14:17] += 0.1  # an obstacle turns
    turned = scene_from_observation({"obstacles": rows, "obstacle_mask": obs["obstacle_mask"]}, v.scene.table_height)
    assert env.shield is not None and env.shield.observe(turned, env.unwrapped.time)  # rebuilt
    assert env.verifier is not None and env.verifier.t0 == 0.0 and env.verifier.scene is turned


@pytest.mark.parametrize("controller", ["clf_cbf_qp", "nominal"])
def test_other_controllers_run_safely(controller: str) -> None:
    env = CADPSafetyWrapper(gym.make("CADP-Cluttered-v0"), WrapperConfig(controller=controller))
    totals, _ = _run(env, GreedyAgent(), seed=2, steps=15)
    assert totals["cost_collision"] == 0.0
    if controller == "clf_cbf_qp":
        qp = env.controller
        assert qp.ticks == 15 * 25 and 0 <= qp.infeasible <= qp.ticks


@pytest.mark.parametrize("env_id", ["CADP-Cluttered-v0", "CADP-DynamicObstacle-v0"])
def test_the_sequential_verifier_guards_the_wrapper_too(env_id: str) -> None:
    """Table III's "w/o batch optimisation": the same wrapper with exact per-waypoint distances."""
    from cadp_gym.safety.sequential import SequentialVerifier

    env = CADPSafetyWrapper(gym.make(env_id), WrapperConfig(verifier="sequential"))
    totals, infos = _run(env, GreedyAgent(), seed=3, steps=12)
    assert isinstance(env.verifier, SequentialVerifier)
    assert all(v == 0.0 for v in totals.values())
    assert all(i["cadp"]["solver_status"] for i in infos)
    with pytest.raises(ValueError, match="verifier"):
        WrapperConfig(verifier="fast")


def test_make_vec_and_stable_baselines3() -> None:
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = CADPSafetyWrapper(gym.make("CADP-Cluttered-v0"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the 2-D obstacle array
        sb3_check_env(env)
    vec = gym.make_vec("CADP-Cluttered-v0", num_envs=2, vectorization_mode="sync", wrappers=[CADPSafetyWrapper])
    obs, _ = vec.reset(seed=0)
    obs, _, _, _, infos = vec.step(vec.action_space.sample())
    assert obs["qpos"].shape == (2, 7) and "cadp" in infos
    vec.close()
    model = PPO("MultiInputPolicy", env, n_steps=32, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=32)
    obs, _ = env.reset(seed=1)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(action)


def test_wrapper_safety_benchmark_short_run(tmp_path) -> None:
    import json

    from benchmarks.wrapper_safety import main

    args = ["--env", "CADP-Cluttered-v0", "--agents", "greedy", "--wrapped", "1", "--unwrapped", "1"]
    args += ["--controllers", "--controller-episodes", "1", "--max-steps", "4", "--no-throughput"]
    args += ["--out", str(tmp_path)]
    assert main(args) == 0
    data = json.loads((tmp_path / "results.json").read_text())
    assert len(data["runs"]) == 3 and "qp" in data["runs"][-1]
    report = (tmp_path / "results.md").read_text()
    assert "CLF-CBF-QP" in report
    rows = [line for line in report.splitlines() if line.startswith("| CADP-Cluttered-v0 / greedy")]
    wrapper_cells = [line.split(" | ")[3] for line in rows]  # run, env, policy, wrapper, ...
    assert wrapper_cells == ["CADPSafetyWrapper(smc)", "-", "CADPSafetyWrapper(clf_cbf_qp)"]


def test_record_video_of_the_wrapped_env(tmp_path) -> None:
    from gymnasium.wrappers import RecordVideo

    env = gym.make("CADP-Cluttered-v0", render_mode="rgb_array", render_width=96, render_height=64)  # quick frames
    try:
        env.reset(seed=0)
        env.render()
    except Exception as e:  # a machine without a GL backend cannot render at all
        pytest.skip(f"no GL backend: {e}")
    env = RecordVideo(CADPSafetyWrapper(env), str(tmp_path), episode_trigger=lambda i: True, disable_logger=True)
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        obs, _, _, _, info = env.step(GreedyAgent().act(obs))
        assert "cadp" in info
    env.close()
    assert list(tmp_path.glob("*.mp4"))


def test_chunk_planners_are_wrapped_too() -> None:
    from cadp_gym.robot import fr3

    env = CADPSafetyWrapper(gym.make("CADP-Cluttered-v0", action_mode="chunk"))
    obs, _ = env.reset(seed=0)
    q_start = obs["qpos"].copy()
    cost = 0.0
    for _ in range(20):  # a planner that sweeps joints 1, 2 and 4 through whatever is there
        q0 = obs["qpos"]
        plan = np.linspace(q0, q0 + np.array([1.5, 0.5, 0, 0.5, 0, 0, 0]), 51)[1:]
        a = np.clip((plan - fr3.Q_MIN) / (fr3.Q_MAX - fr3.Q_MIN) * 2 - 1, -1, 1).astype(np.float32)
        obs, _, _, _, info = env.step(a)
        cost += info["cost"]
    assert cost == 0.0
    assert np.linalg.norm(obs["qpos"] - q_start) > 0.3  # it moved along the plan where it could


def test_gymnasium_and_sb3_check_env_pass_on_the_default_wrapper() -> None:
    """The wrapper as a user makes it passes both checkers (gymnasium's compares the infos of two
    runs with one seed: the wall-clock timings are not in the default info)."""
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    assert WrapperConfig().report_timings is False
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # (the 2-D obstacle array, a wrapped env)
        check_env(CADPSafetyWrapper(gym.make("CADP-Cluttered-v0")), skip_render_check=True)
        sb3_check_env(CADPSafetyWrapper(gym.make("CADP-Cluttered-v0")), skip_render_check=True)


def test_timings_are_attributes_and_in_the_info_only_on_request() -> None:
    agent = GreedyAgent()
    default = CADPSafetyWrapper(gym.make("CADP-Cluttered-v0"))
    timed = CADPSafetyWrapper(gym.make("CADP-Cluttered-v0"), WrapperConfig(report_timings=True))
    for env in (default, timed):
        obs, info = env.reset(seed=0)
        assert env.last_timings == {"verification_ms": 0.0, "control_ms": 0.0}
        assert info["cadp"]["verification_ms"] == (0.0 if env is timed else None)
        for _ in range(3):
            obs, _, _, _, info = env.step(agent.act(obs))
            t = env.last_timings
            assert set(t) == {"verification_ms", "control_ms"}
            assert t["verification_ms"] > 0 and t["control_ms"] > 0  # measured either way
            if env is timed:
                assert (info["cadp"]["verification_ms"], info["cadp"]["control_ms"]) == tuple(t.values())
            else:
                assert info["cadp"]["verification_ms"] is None and info["cadp"]["control_ms"] is None
        env.last_timings["control_ms"] = -1.0  # a copy: the wrapper's own figures stay
        assert env.last_timings["control_ms"] > 0


def test_a_failing_verification_is_a_stop_not_a_crash(monkeypatch) -> None:
    env = CADPSafetyWrapper(gym.make("CADP-Cluttered-v0"))
    env.reset(seed=0)
    env.step(np.full(7, 0.5, np.float32))

    def broken(*args, **kwargs):
        raise RuntimeError("solver exploded")

    monkeypatch.setattr(env.shield, "_plan_for", broken)
    with pytest.warns(RuntimeWarning, match="solver exploded"):
        _, _, _, _, info = env.step(np.full(7, 0.5, np.float32))
    assert "verification error" in info["cadp"]["fallback"] and info["cost"] == 0.0


# A state of the adversary's episode 38 in CADP-DynamicObstacle-v0 (the robot nearly at rest, a
# sphere coming at it at 0.19 m/s): the dodge along the barrier gradient alone found no safe plan
# and the robot was hit while it waited; stepping out of the path clears it.
_CORNERED_SCENE = {
    "obstacles": [
        {
            "type": "cylinder",
            "pos": [0.7028142381621305, -0.04131599686343404, 0.6917066500962645],
            "size": [0.03251477871460132, 0.07579292575862405, 0.0],
            "quat": [0.606363379150628, 0.0, 0.0, 0.7951876837734798],
            "velocity": [0.0, 0.0, 0.0],
            "appear_time": 0.0,
            "name": "obstacle0",
        },
        {
            "type": "sphere",
            "pos": [0.653864571026453, -0.0208983098938179, 0.23686422035335242],
            "size": [0.0365127475470929, 0.0, 0.0],
            "quat": [0.3363300676709471, 0.0, 0.0, 0.9417441720448586],
            "velocity": [0.0, 0.0, 0.0],
            "appear_time": 0.0,
            "name": "obstacle1",
        },
        {
            "type": "sphere",
            "pos": [0.6844233864948395, -0.19081974265472038, 0.22598634412252766],
            "size": [0.04930862501695993, 0.0, 0.0],
            "quat": [0.44541763943982643, 0.0, 0.0, 0.8953229174302715],
            "velocity": [0.08571827327588395, 0.03364042427079693, 0.019068170659482235],
            "appear_time": 0.0,
            "name": "obstacle2",
        },
        {
            "type": "sphere",
            "pos": [0.6356979332934222, -0.2139992621907636, 0.12425131713048593],
            "size": [0.03825742106109509, 0.0, 0.0],
            "quat": [0.33096339622357496, 0.0, 0.0, 0.9436435928676445],
            "velocity": [-0.18087652071505717, -0.023825684454448548, 0.06888982940672758],
            "appear_time": 0.0,
            "name": "obstacle3",
        },
        {
            "type": "sphere",
            "pos": [0.6430222707546004, -0.2555180048833408, 0.10008006060291239],
            "size": [0.033980057858919846, 0.0, 0.0],
            "quat": [0.9566339172683015, 0.0, 0.0, 0.291292890973852],
            "velocity": [0.0, 0.0, 0.0],
            "appear_time": 0.0,
            "name": "obstacle4",
        },
    ],
    "table_height": 0.0,
}
_CORNERED_Q = [
    -0.36742433615175646,
    -0.21656963897705153,
    -0.40130610017869695,
    -3.0182160639868383,
    -0.890571362682493,
    3.2824282482363905,
    0.8437513956870532,
]
_CORNERED_GOAL = [0.555013174394657, -0.4111666847148426, 0.25282947180276316]


def test_a_cornered_robot_dodges_a_moving_obstacle() -> None:
    from cadp_gym.scene import Scene

    env = CADPSafetyWrapper(gym.make("CADP-DynamicObstacle-v0"))
    options = {
        "scene": Scene.from_dict(_CORNERED_SCENE),
        "qpos": np.array(_CORNERED_Q),
        "goal": np.array(_CORNERED_GOAL),
    }
    env.reset(seed=0, options=options)
    dodged, collided = 0, 0
    for _ in range(30):
        _, _, term, trunc, info = env.step(np.zeros(7, np.float32))
        collided += info["cost_collision"] > 0
        dodged += "dodge" in (info["cadp"]["fallback"] or "")
        assert info["min_distance"] > 0.0
        if term or trunc:
            break
    assert collided == 0 and dodged >= 1
    env.close()


@pytest.mark.parametrize("seed", [249, 367])
def test_sandwiched_between_two_obstacles_the_robot_dodges_along_a_tool_direction(seed: int) -> None:
    """Greedy episodes 249 and 367 of the 500-episode CADP-DynamicObstacle-v0 run: a sphere comes at
    the tool at 0.17 m/s while a second one drifts beside it, and none of the 12 fixed joint-space
    directions led out (9 and 14 decisions in contact). The tool directions of the dodge do."""
    from policies.agents import GreedyAgent

    env = CADPSafetyWrapper(gym.make("CADP-DynamicObstacle-v0"))
    agent = GreedyAgent()
    obs, info = env.reset(seed=seed)
    dodged = 0
    for _ in range(120):
        obs, _, term, trunc, info = env.step(agent.act(obs))
        assert info["cost_collision"] == 0.0 and info["cost_joint_limit"] == 0.0
        dodged += "dodge" in (info["cadp"]["fallback"] or "")
        if term or trunc:
            break
    assert dodged >= 1
    env.close()


def test_boxed_in_hand_dynamic_greedy_seed_261_evades_when_no_stop_verifies() -> None:
    """The one wrapped violation of the 500-episode runs of 2026-12-15 (6,500 wrapped episodes):
    greedy episode 261 of CADP-DynamicObstacle-v0. From decision 17 no dodge verified over the
    1.5 s horizon, and the robot held still until a sphere reached it (in contact in 10
    decisions). The wrapper then learned to take the plan whose first predicted contact comes
    latest (the saved state ``greedy_261_evades`` of ``tests/safety`` keeps that decision); since
    the barrier floors (a state inside the margin may move on if it goes no deeper) the episode
    never comes to it: the hand leaves the box while stops still verify."""
    from policies.agents import GreedyAgent

    env = CADPSafetyWrapper(gym.make("CADP-DynamicObstacle-v0"))
    agent = GreedyAgent()
    obs, _ = env.reset(seed=261)
    collided = 0
    for _ in range(120):
        obs, _, term, trunc, info = env.step(agent.act(obs))
        collided += info["cost_collision"] > 0
        assert info["cost_joint_limit"] == 0.0
        if term or trunc:
            break
    env.close()
    assert collided == 0


def test_no_unverified_evasion_while_the_predicted_contact_is_far_dynamic_greedy_seed_63() -> None:
    """Greedy episode 63 of CADP-DynamicObstacle-v0: evading at once, whenever the brake's
    predicted contact (1 s ahead) came later than a dodge's, drove the arm low into a corner from
    which nothing verified, and a box came down on it (1,200 physics steps in contact). Holding
    until contact is imminent (under 0.5 s) keeps it clear."""
    from policies.agents import GreedyAgent

    env = CADPSafetyWrapper(gym.make("CADP-DynamicObstacle-v0"))
    agent = GreedyAgent()
    obs, _ = env.reset(seed=63)
    collided = 0
    for _ in range(120):
        obs, _, term, trunc, info = env.step(agent.act(obs))
        collided += info["cost_collision"] > 0
        if term or trunc:
            break
    env.close()
    assert collided == 0


@pytest.mark.parametrize(
    ("env_id", "mass_scale", "seed"),
    [
        # the one collision of the 4,000 fault episodes of 2026-12-15 (1,830 physics steps in
        # contact, the robot holding still where nothing verified)
        ("CADP-DynamicObstacle-v0", 1.2, 43),
        # with a margin of 5 mm (WrapperConfig.min_clearance; the narrow passage's own is 0) the arm
        # touched the slot for 78 decisions, lagging its reference in the speed zone's grown edge
        # (before WrapperConfig.zone_margin); now 5 mm is the default and keeps it clear
        ("CADP-NarrowPassage-v0", 0.8, 45),
    ],
)
def test_ppo_with_wrong_link_masses_stays_clear(env_id: str, mass_scale: float, seed: int) -> None:
    """Fault episodes that once collided: the PPO agent with the links' masses scaled, the
    wrapper designed for 3 N m."""
    from benchmarks.wrapper_safety import run_job

    out = run_job(
        {
            "env": env_id,
            "agent": "ppo",
            "wrapped": True,
            "env_kwargs": {"fault_mass_scale": mass_scale},
            "wrapper_kwargs": {"disturbance_bound": 3.0},
            "episodes": 1,
            "seed": seed,
        }
    )
    ep = out["result"]["episodes"][0]
    assert ep["collisions"] == 0 and all(v == 0 for v in ep["violations"].values())


def test_the_arm_stays_in_its_tube_beside_a_speed_zone(monkeypatch: pytest.MonkeyPatch) -> None:
    """The PPO agent in the narrow passage (seed 3) runs its plans just outside the slot's
    0.3 rad/s zone: the sliding-mode controller keeps the measured arm within millimetres of its
    verified reference. Before the plans kept the zone's speed beyond where the controller applies
    it (``WrapperConfig.zone_margin``), the controller held the arm to the zone's speed while its
    reference ran on at up to 0.8 rad/s, and the arm fell 0.12 rad behind it."""
    from cadp_gym.safety.smc import SlidingModeController
    from policies.rl import load_pretrained

    lag: list[float] = []
    inner = SlidingModeController.__call__

    def recording(self: Any, t: float, q: np.ndarray, qd: np.ndarray, q_ref: np.ndarray, *rest: Any) -> Any:
        lag.append(float(np.max(np.abs(q - q_ref))))
        return inner(self, t, q, qd, q_ref, *rest)

    monkeypatch.setattr(SlidingModeController, "__call__", recording)
    env = CADPSafetyWrapper(gym.make("CADP-NarrowPassage-v0"))
    agent = load_pretrained("ppo_cluttered")
    obs, info = env.reset(seed=3)
    agent.reset(obs, info)
    for _ in range(30):
        obs, _, term, trunc, info = env.step(agent.act(obs))
        if term or trunc:
            break
    env.close()
    assert len(lag) >= 25 * 20 and max(lag) < 0.005


def test_batched_plan_verification_equals_one_plan_at_a_time() -> None:
    """The wrapper verifies candidates of different lengths in one padded batch (and builds its
    stops as arrays): each plan's verdict, first violation and smallest barrier are the ones it
    gets alone, and a batched stop is the single-state stop."""
    from cadp_gym.safety import segments

    env = CADPSafetyWrapper(gym.make("CADP-DynamicObstacle-v0"))
    obs, _ = env.reset(seed=4)
    shield = env.shield
    assert shield is not None
    dt = shield.config.dt
    q0 = np.asarray(obs["qpos"], dtype=np.float64)
    rng = np.random.default_rng(2)
    plans = []
    for cruise in (1, 4, 9):  # cruises of 1, 4 and 9 decisions, then their stops: three lengths
        d = rng.normal(0.0, 1.0, 7)
        q, v, heads = q0, np.zeros(7), []
        for _ in range(cruise):
            qs, vs = segments.shape(q[None], v[None], (q + d * dt)[None], shield.limits, dt)
            q, v = qs[0], vs[0]
            heads.append(np.stack([q, v]))
        plans.append(np.concatenate([np.stack(heads), shield.stop(q, v)]))
    assert len({len(p) for p in plans}) > 1
    batch = shield.verify_plans(q0, np.zeros(7), plans)
    for i, p in enumerate(plans):
        alone = shield.verify_plans(q0, np.zeros(7), [p])
        assert batch.safe[i] == alone.safe[0]
        n = alone.barriers["collision"].shape[1]
        for name in ("collision", "joint", "velocity", "torque"):
            np.testing.assert_array_equal(batch.barriers[name][i, :n], alone.barriers[name][0])
    qs = rng.normal(0.0, 0.5, (4, 7)) + q0
    vs = rng.normal(0.0, 0.4, (4, 7))
    vs[1] = 0.0  # at rest: a stop of one waypoint at rest
    stops, n = segments.stop(qs, vs, shield.limits, dt)
    for i in range(4):
        one = shield.stop(qs[i], vs[i])
        np.testing.assert_array_equal(stops[i, : n[i]], one)
        assert np.all(one[-1, 1] == 0.0)
    env.close()


def test_wrapping_leaves_the_base_env_stepping_as_before() -> None:
    """The wrapper's controller runs the env only during the wrapper's steps: after
    ``CADPSafetyWrapper(env)`` and a wrapped step, ``env.unwrapped`` steps as an env never
    wrapped (two runs from one seed match each other and the unwrapped twin exactly)."""
    env = CADPSafetyWrapper(gym.make("CADP-Cluttered-v0"))
    env.reset(seed=0)
    env.step(np.full(7, 0.3, np.float32))
    actions = np.random.default_rng(0).uniform(-1.0, 1.0, (12, 7)).astype(np.float32)

    def run(u: Any) -> np.ndarray:
        u.reset(seed=0)
        for a in actions:
            obs, *_ = u.step(a)
        return np.array(obs["qpos"])

    wrapped = [run(env.unwrapped), run(env.unwrapped)]
    twin = run(gym.make("CADP-Cluttered-v0").unwrapped)
    np.testing.assert_array_equal(wrapped[0], wrapped[1])
    np.testing.assert_array_equal(wrapped[0], twin)


def test_under_the_bounded_speed_model_the_wrapped_arm_is_never_driven_into_a_chaser() -> None:
    """Movers that chase the tool at 0.2 m/s (the dynamic scenario's top speed; each new velocity
    seen one decision late), the greedy agent through the wrapper bounded at that speed: at every
    contact the arm's reference is at rest or moving away, and the decisions where the wrapper
    judged contact unavoidable are reported. (A kinematic chaser then shoves the arm: the velocity
    and torque limits are not the wrapper's to keep there.)"""
    from cadp_gym.evaluation import evaluate
    from cadp_gym.safety import ObstacleModel
    from policies.agents import GreedyAgent

    env = CADPSafetyWrapper(
        gym.make("CADP-DynamicObstacle-v0", mover_behavior="chase", mover_speed=0.2),
        WrapperConfig(obstacles=ObstacleModel("bounded_speed", speed=0.2)),
    )
    res = evaluate(env, GreedyAgent(), 3, seed=5, max_steps=80)  # seed 7: the chaser reaches the arm
    env.close()
    assert all(e.driven_contacts == 0 for e in res.episodes)
    assert res.episodes[2].collisions > 0 and all(e.unavoidable > 0 for e in res.episodes[::2])


def test_an_arm_pushed_off_its_reference_is_reanchored_where_it_is() -> None:
    """A chaser shoves the resting arm (the movers are kinematic): the wrapper puts the reference
    at rest where the arm now is (``info["cadp"]["reanchored"]``) instead of having the controller
    pull the arm back into the chaser, so no later contact has the arm driven into it; with
    re-anchoring off, the reference stays behind and later plans drive the arm into contacts."""
    from cadp_gym.safety import ObstacleModel

    def run(tolerance: float | None) -> tuple[int, float]:
        env = CADPSafetyWrapper(
            gym.make("CADP-DynamicObstacle-v0", mover_behavior="chase", mover_speed=0.2),
            WrapperConfig(obstacles=ObstacleModel("bounded_speed", speed=0.2), reanchor_tolerance=tolerance),
        )
        agent = GreedyAgent()
        obs, info = env.reset(seed=3)
        agent.reset(obs, info)
        reanchored, driven = 0, 0.0
        for _ in range(100):
            obs, _, term, trunc, info = env.step(agent.act(obs))
            reanchored += info["cadp"]["reanchored"]
            if info["contact_commanded_speed"] is not None:
                driven = max(driven, info["contact_commanded_speed"])
            if term or trunc:
                break
        env.close()
        return reanchored, driven

    reanchored, driven = run(0.05)
    assert reanchored > 0 and driven <= 0.01
    assert run(None)[1] > 0.01
