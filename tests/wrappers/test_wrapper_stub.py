"""CADPSafetyWrapper on a stub env of a few dozen lines that records what it was asked to execute
(Gymnasium's ``GenericTestEnv`` habit): the adapter's four jobs without MuJoCo physics."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from cadp_gym.envs.actions import decode_action
from cadp_gym.envs.config import FR3EnvConfig
from cadp_gym.robot import fr3
from cadp_gym.robot.kinematics import tcp_position
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.scene import Obstacle, Scene
from cadp_gym.scene.observation import obstacle_rows
from cadp_gym.wrappers import CADPSafetyWrapper


class StubEnv(gym.Env[dict[str, Any], np.ndarray]):
    """The SafetyPort and nothing else: the reference jumps to each segment end it is given."""

    def __init__(self, scene: Scene | None = None) -> None:
        self.config = FR3EnvConfig()
        self.controller: Any = None
        self.scene_ = Scene() if scene is None else scene
        n = self.config.max_obstacles
        self.observation_space = spaces.Dict(
            {
                "qpos": spaces.Box(-10, 10, (7,), np.float64),
                "obstacles": spaces.Box(-100, 100, (n, 17), np.float64),
                "obstacle_mask": spaces.MultiBinary(n),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, (7,), np.float32)
        self.executed: list[tuple[np.ndarray, np.ndarray]] = []  # the override segments, in order
        self.controllers: list[Any] = []  # the controller installed during each step
        self.actions: list[np.ndarray] = []

    reference_state = property(lambda self: (self._q.copy(), self._v.copy()))
    safety_limits = property(lambda self: SafetyLimits(delta_safe=self.config.delta_safe))
    time = property(lambda self: self._t)
    table_height = property(lambda self: 0.0)

    def override_segment(self, q1: np.ndarray, v1: np.ndarray) -> None:
        self._override = (np.array(q1), np.array(v1))

    def reanchor_reference(self, q: np.ndarray) -> None:
        self._q, self._v = np.array(q), np.zeros(7)

    def _obs(self) -> dict[str, Any]:
        n = self.config.max_obstacles
        rows, mask = obstacle_rows(self.scene_, self._t, np.arange(n) < len(self.scene_), n)
        return {"qpos": self._q.copy(), "obstacles": rows, "obstacle_mask": mask}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        super().reset(seed=seed)
        self._q, self._v, self._t, self._override = fr3.Q_HOME.copy(), np.zeros(7), 0.0, None
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        self.actions.append(np.array(action))
        self.controllers.append(self.controller)
        if self._override is not None:
            self._q, self._v = self._override
            self.executed.append(self._override)
            self._override = None
        else:
            self._q = decode_action(np.clip(action, -1, 1), self._q, self.config).q
        self._t += self.config.dt
        return self._obs(), 0.0, False, False, {}


def test_the_wrapper_executes_the_shields_segment_with_its_controller_during_the_step_only() -> None:
    stub = StubEnv()
    env = CADPSafetyWrapper(stub)
    _, info = env.reset(seed=0)
    assert info["cadp"]["intervened"] is False and np.isnan(info["cadp"]["min_barrier"])
    a = np.full(7, 0.3, np.float32)
    _, _, _, _, info = env.step(a)
    assert len(stub.executed) == 1 and env.shield is not None
    q1, _ = stub.executed[0]
    target = decode_action(a.astype(np.float64), fr3.Q_HOME, stub.config).q
    assert info["cadp"]["correction_norm"] == pytest.approx(float(np.linalg.norm(q1 - target)))
    assert not info["cadp"]["intervened"] and info["cadp"]["min_barrier"] >= 0
    assert getattr(stub.controllers[0], "inner", None) is env.controller  # the wrapper's, timed
    assert stub.controller is None  # and gone again: the env steps as before it was wrapped
    np.testing.assert_array_equal(env.shield.committed[-1, 1], 0.0)  # the rest of the plan ends at rest
    np.testing.assert_array_equal(stub.actions[0], a)  # the action still reaches the env


def test_an_obstacle_in_the_way_is_not_run_into() -> None:
    blocker = Obstacle("sphere", tcp_position(fr3.Q_HOME) + np.array([0.0, 0.0, -0.12]), (0.05, 0, 0))
    stub = StubEnv(Scene([blocker]))
    env = CADPSafetyWrapper(stub)
    env.reset(seed=0)
    down = np.array([0.0, 1.0, 0.0, 1.0, 0.0, -1.0, 0.0], np.float32)
    intervened = []
    for _ in range(10):
        _, _, _, _, info = env.step(down)
        intervened.append(info["cadp"]["intervened"])
        assert info["cadp"]["min_barrier"] >= 0.0  # every executed plan verified
    assert any(intervened)


def test_a_non_finite_action_is_a_stop_and_the_env_gets_a_finite_one() -> None:
    stub = StubEnv()
    env = CADPSafetyWrapper(stub)
    env.reset(seed=0)
    env.step(np.full(7, 0.5, np.float32))
    with pytest.warns(RuntimeWarning, match="non-finite"):
        _, _, _, _, info = env.step(np.full(7, np.nan, np.float32))
    assert info["cadp"]["intervened"] and "non-finite" in info["cadp"]["fallback"]
    assert np.all(np.isfinite(stub.actions[-1]))


def test_an_env_without_the_port_is_refused_with_what_it_lacks() -> None:
    with pytest.raises(TypeError, match="'override_segment'") as e:
        CADPSafetyWrapper(gym.make("CartPole-v1"))
    assert "'reference_state'" in str(e.value) and "'safety_limits'" in str(e.value)
