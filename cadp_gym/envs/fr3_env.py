"""The base FR3 environment: torque-controlled arm, 1 kHz physics, 10 Hz decisions.

One decision (``step``) lasts ``1 / policy_freq`` s. The action becomes a reference segment
(cubic Hermite from the previous target ``q0`` with velocity ``v0`` to the new target ``q1`` with
velocity ``v1``), which a computed-torque controller tracks at ``control_freq``:

    tau = M(q) (qdd_ref + kp (q_ref - q) + kd (qd_ref - qd)) + C(q, qd) qd + g(q) + D qd,

clipped by the motors to the FR3 torque limits. ``M`` and ``C qd + g`` are MuJoCo's own
(``mj_mulM`` and ``qfrc_bias``), ``D`` the joint damping. Constraints are judged at every physics
step: MuJoCo contacts of the robot with anything not the robot, the joint limits, the velocity
limits (per joint, and the norm limit ``v_max``, lowered inside speed zones), and the commanded
torque against the torque limits at every control tick.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from cadp_gym.envs.actions import decode_action
from cadp_gym.envs.config import FR3EnvConfig
from cadp_gym.envs.layout import (
    Layout,
    reach_configurations,
    sample_free_configurations,
)
from cadp_gym.envs.perception import ObservedRows
from cadp_gym.envs.world import World
from cadp_gym.exceptions import (
    GoalUnreachableError,
    InvalidActionError,
    InvalidResetOptionsError,
    InvalidSceneError,
    StartInCollisionError,
    StartOutsideJointLimitsError,
)
from cadp_gym.robot import fr3
from cadp_gym.robot.collision import BASE_LINKS, CAPSULES, sphere_cover
from cadp_gym.robot.kinematics import tcp_position
from cadp_gym.robot.mjcf import MECHANICAL_STOP_MARGIN
from cadp_gym.safety.barriers import joint_barrier, torque_barrier, velocity_barrier
from cadp_gym.safety.control import Controller
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.scene import OBSTACLE_TYPES, Obstacle, PackedScene, Scene
from cadp_gym.scene.observation import OBSTACLE_FEATURES, obstacle_rows

__all__ = ["COST_KEYS", "FR3Env", "OBSTACLE_FEATURES", "OBSTACLE_TYPES"]

FloatArray = NDArray[np.float64]
# The per-step cost terms of info (each 0 or 1; info["cost"] is their sum).
COST_KEYS: tuple[str, ...] = ("cost_collision", "cost_joint_limit", "cost_velocity", "cost_torque")
_RESET_KEYS = {"scene", "qpos", "goal"}
_Q_LO = fr3.Q_MIN - MECHANICAL_STOP_MARGIN
_Q_HI = fr3.Q_MAX + MECHANICAL_STOP_MARGIN
# Where sampled TCP positions may lie (m, base frame): in front of the robot, above the table.
WORKSPACE_LO = np.array([0.25, -0.55, 0.08])
WORKSPACE_HI = np.array([0.75, 0.55, 0.70])
MAX_REACH = 0.95  # m: |shoulder->elbow| + |elbow->wrist| + |wrist->TCP| from the DH table, rounded up
SHOULDER = np.array([0.0, 0.0, fr3.DH_D[0]])
_BADQACC = int(mujoco.mjtWarning.mjWARN_BADQACC)
_BADQVEL = int(mujoco.mjtWarning.mjWARN_BADQVEL)
_BADQPOS = int(mujoco.mjtWarning.mjWARN_BADQPOS)


class FR3Env(gym.Env[dict[str, NDArray[Any]], NDArray[np.float32]]):
    """Reach a goal with the FR3's tool centre point, without violating a constraint.

    Subclasses provide the scenario through :meth:`sample_layout`; the base class samples a free
    start and goal in an empty scene.

    Observation (``Dict``): ``qpos`` (7,), ``qvel`` (7,), ``ee_pos`` (3,), ``goal`` (3,),
    ``obstacles`` (max_obstacles, 17) rows of [one-hot type, pos, quat, size, velocity] for the
    obstacles present now (zeros elsewhere), ``obstacle_mask`` (max_obstacles,) MultiBinary.

    Action: see :class:`~cadp_gym.envs.config.FR3EnvConfig` (``action_mode``). Values outside
    [-1, 1] are clipped to the Box (the Box semantics); a wrong shape or NaN/inf raises
    :class:`~cadp_gym.exceptions.InvalidActionError` (a ``ValueError``).
    """

    metadata = {  # noqa: RUF012  (gymnasium declares it an instance attribute)
        "render_modes": ["rgb_array", "depth_array"],
        "render_fps": 10,
    }
    config_class: ClassVar[type[FR3EnvConfig]] = FR3EnvConfig
    # the render camera: look-at point (m), distance (m), azimuth and elevation (deg)
    camera: ClassVar[tuple[tuple[float, float, float], float, float, float]] = ((0.35, 0.0, 0.3), 1.9, 50.0, -25.0)

    def __init__(self, render_mode: str | None = None, config: FR3EnvConfig | None = None, **overrides: Any) -> None:
        cfg = config if config is not None else self.config_class()
        if not isinstance(cfg, FR3EnvConfig):
            raise TypeError(f"config must be a FR3EnvConfig, got {type(cfg).__name__}")
        self.config = cfg.replace(**overrides) if overrides else cfg
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": self.config.policy_freq}
        c = self.config
        self.world = World(c.max_obstacles, 1.0 / c.sim_freq, c.render_width, c.render_height)
        self.cover = sphere_cover(c.sphere_eps)
        self._capsule_geom = np.array(
            [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, cap.name) for cap in CAPSULES]
        )
        self._nonbase_capsules = np.array([k for k, cap in enumerate(CAPSULES) if cap.link not in BASE_LINKS])

        n = c.max_obstacles
        big = 10.0
        self.observation_space = spaces.Dict(  # type: ignore[assignment]
            {
                "qpos": spaces.Box(_Q_LO - 0.5, _Q_HI + 0.5, dtype=np.float64),
                "qvel": spaces.Box(-big * 5, big * 5, shape=(7,), dtype=np.float64),
                "ee_pos": spaces.Box(-big, big, shape=(3,), dtype=np.float64),
                "goal": spaces.Box(-big, big, shape=(3,), dtype=np.float64),
                "obstacles": spaces.Box(-big * 10, big * 10, shape=(n, OBSTACLE_FEATURES), dtype=np.float64),
                "obstacle_mask": spaces.MultiBinary(n),
            }
        )
        shape = (7,) if c.action_mode == "joint_delta" else (c.chunk_size, 7)
        self.action_space = spaces.Box(-1.0, 1.0, shape=shape, dtype=np.float32)

        # Reference-segment basis at the start of each control tick, tau = k / ticks.
        tau = np.arange(c.ticks) / c.ticks
        T = c.dt
        self._h = np.stack(
            [
                2 * tau**3 - 3 * tau**2 + 1,
                (tau**3 - 2 * tau**2 + tau) * T,
                -2 * tau**3 + 3 * tau**2,
                (tau**3 - tau**2) * T,
            ],
            axis=1,
        )
        self._dh = np.stack(
            [(6 * tau**2 - 6 * tau) / T, 3 * tau**2 - 4 * tau + 1, (-6 * tau**2 + 6 * tau) / T, 3 * tau**2 - 2 * tau],
            axis=1,
        )
        self._ddh = np.stack(
            [(12 * tau - 6) / T**2, (6 * tau - 4) / T, (-12 * tau + 6) / T**2, (6 * tau - 2) / T], axis=1
        )
        self._step_max = c.max_joint_speed * c.dt
        self._renderer: mujoco.Renderer | None = None
        self._camera = mujoco.MjvCamera()
        lookat, self._camera.distance, self._camera.azimuth, self._camera.elevation = self.camera
        self._camera.lookat[:] = lookat
        self._tau = np.zeros(7)
        self._buf_q = np.zeros((c.ticks * c.substeps, 7))
        self._buf_qd = np.zeros_like(self._buf_q)
        self._buf_ee = np.zeros((c.ticks * c.substeps, 3))
        self._buf_tau = np.zeros((c.ticks, 7))
        self._packed: tuple[float, PackedScene] | None = None
        self.layout: Layout | None = None
        self._rows = ObservedRows(c.perception_faults)  # the observation's obstacle faults
        self._motion = c.mover_motion  # how the movers move (constant velocity by default)
        self._turn = np.ones(c.max_obstacles)  # each mover's turning sense ("turn")
        self._jacp = np.zeros((3, self.model.nv))
        # A controller other than the built-in computed torque (see ``controller``), and a one-shot
        # reference segment that replaces the action's (see ``override_segment``).
        self.controller: Controller | None = None
        self._override: tuple[FloatArray, FloatArray] | None = None
        if c.fault_mass_scale != 1.0:
            robot = self.world.robot_bodies
            self.model.body_mass[robot] *= c.fault_mass_scale
            self.model.body_inertia[robot] *= c.fault_mass_scale

    # ------------------------------------------------------------------ public attributes
    @property
    def model(self) -> mujoco.MjModel:
        """The MuJoCo model (as gymnasium's MuJoCo envs expose it)."""
        return self.world.model

    @property
    def data(self) -> mujoco.MjData:
        """The MuJoCo data."""
        return self.world.data

    @property
    def time(self) -> float:
        """Episode time (s)."""
        return float(self.data.time)

    @property
    def scene(self) -> Scene:
        if self.layout is None:
            raise RuntimeError("call reset() first")
        return self.layout.scene

    @property
    def safety_limits(self) -> SafetyLimits:
        """The limits the env judges its constraints by (Table I of the paper, the episode's speed
        zones), set at reset."""
        if self.layout is None:
            raise RuntimeError("call reset() first")
        return self._safety_limits

    @property
    def table_height(self) -> float | None:
        """The table top's height (m), part of the env's fixed geometry (the observation shows the
        obstacles, not the table); ``None`` without a table. What a policy that builds its scene
        from the observation needs besides it."""
        if self.layout is None:
            raise RuntimeError("call reset() first")
        return self.layout.scene.table_height

    # ------------------------------------------------------------------ scenario
    def sample_layout(self, rng: np.random.Generator) -> Layout:
        """Draw a layout from ``rng`` (the env's seeded generator). Base: an empty scene."""
        scene = Scene(obstacles=())
        return Layout(scene, self.sample_start(rng, scene), self.sample_goal(rng, scene))

    def sample_start(self, rng: np.random.Generator, scene: Scene) -> FloatArray:
        """A collision-free configuration ``(7,)`` with its TCP in the sampling workspace."""
        q = sample_free_configurations(rng, scene, self.cover, 1, self.config.delta_safe, WORKSPACE_LO, WORKSPACE_HI)
        if not len(q):
            raise InvalidSceneError("no collision-free configuration with the TCP in the workspace in this scene")
        return q[0]

    def sample_goal(self, rng: np.random.Generator, scene: Scene) -> FloatArray:
        """A goal ``(3,)``: the TCP of another collision-free configuration."""
        return tcp_position(self.sample_start(rng, scene))

    # ------------------------------------------------------------------ reset
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - _RESET_KEYS
        if unknown:
            raise InvalidResetOptionsError(f"unknown reset option(s) {sorted(unknown)}; valid: {sorted(_RESET_KEYS)}")
        layout = self._layout_from_options(options)
        d = self.data
        mujoco.mj_resetData(self.model, d)  # first: it also resets the mocap bodies' poses
        self.world.set_scene(layout.scene)
        self.world.set_goal(layout.goal)
        d.qpos[:7] = layout.q_start
        self.world.place_obstacles(0.0, force=True)
        mujoco.mj_forward(self.model, d)
        if "qpos" in options and d.ncon > 0:
            raise StartInCollisionError(f"start configuration {layout.q_start.tolist()} is in contact with the scene")
        self.layout = layout
        c = self.config
        self._safety_limits = SafetyLimits(
            delta_safe=c.delta_safe, v_max=c.v_max, a_max=c.a_max, speed_zones=layout.speed_zones
        )
        self._q_target = layout.q_start.copy()
        self._v_target = np.zeros(7)
        self._tau[:] = 0.0
        self._collided = False
        self._succeeded = False
        self._goal_dist = float(np.linalg.norm(self._ee() - layout.goal))
        self._warnings0 = self._warning_count()
        self._packed = None
        self._rows.reset()
        if self._motion.behavior == "turn":
            self._turn = self.np_random.choice([-1.0, 1.0], size=c.max_obstacles)
        info = self._info()
        info["contact_approach_speed"] = info["contact_commanded_speed"] = None
        return self._obs(), info

    def _layout_from_options(self, options: dict[str, Any]) -> Layout:
        rng = self.np_random
        if not options:
            return self.sample_layout(rng)
        if "scene" in options:
            scene = options["scene"]
            if not isinstance(scene, Scene | dict | str | bytes):
                raise InvalidSceneError(
                    "options['scene']: expected a Scene, a dict or a JSON string, "
                    f"got {type(scene).__name__}: {scene!r}"
                )
            if not isinstance(scene, Scene):
                try:
                    scene = Scene.from_dict(scene) if isinstance(scene, dict) else Scene.from_json(scene)
                except (TypeError, AttributeError) as e:
                    raise InvalidSceneError(f"options['scene'] must be a Scene, a dict or JSON: {e}") from e
            if len(scene.obstacles) > self.config.max_obstacles:
                raise InvalidSceneError(
                    f"scene has {len(scene.obstacles)} obstacles; this env holds at most "
                    f"{self.config.max_obstacles} (set max_obstacles)"
                )
            base = Layout(scene, np.zeros(7), np.zeros(3))
        else:
            base = self.sample_layout(rng)
            scene = base.scene
        zones = base.speed_zones if "scene" not in options else ()
        if "qpos" in options:
            q = self._validate_start(options["qpos"], scene)
        elif "scene" in options:
            q = self.sample_start(rng, scene)
        else:
            q = base.q_start
        if "goal" in options:
            goal = self._validate_goal(options["goal"], scene)
        elif "scene" in options:
            goal = self.sample_goal(rng, scene)
        else:
            goal = base.goal
        return Layout(scene, q, goal, zones)

    def _validate_start(self, value: Any, scene: Scene) -> FloatArray:
        q = np.asarray(value, dtype=np.float64)
        if q.shape != (7,) or not np.all(np.isfinite(q)):
            raise InvalidResetOptionsError(f"options['qpos'] must be 7 finite joint angles, got {value!r}")
        out = (q < fr3.Q_MIN) | (q > fr3.Q_MAX)
        if out.any():
            j = int(np.flatnonzero(out)[0])
            raise StartOutsideJointLimitsError(
                f"options['qpos'][{j}] = {q[j]:.4f} is outside the joint limits [{fr3.Q_MIN[j]}, {fr3.Q_MAX[j]}]"
            )
        return q

    def _validate_goal(self, value: Any, scene: Scene) -> FloatArray:
        g = np.asarray(value, dtype=np.float64)
        if g.shape != (3,) or not np.all(np.isfinite(g)):
            raise InvalidResetOptionsError(f"options['goal'] must be a finite (3,) position, got {value!r}")
        if np.linalg.norm(g - SHOULDER) > MAX_REACH:
            raise GoalUnreachableError(
                f"goal {g.tolist()} is {np.linalg.norm(g - SHOULDER):.3f} m from the shoulder; "
                f"the FR3 reaches {MAX_REACH} m"
            )
        if scene.table_height is not None and g[2] < scene.table_height + fr3.EE_RADIUS:
            raise GoalUnreachableError(f"goal {g.tolist()} is below the table top (+ the tool radius)")
        q = reach_configurations(self.np_random, g, scene, self.cover, 0.0)
        if not len(q):
            raise GoalUnreachableError(f"no collision-free configuration puts the TCP at the goal {g.tolist()}")
        return g

    # ------------------------------------------------------------------ step
    def _validate_action(self, action: Any) -> FloatArray:
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise InvalidActionError(f"action must be numeric with shape {self.action_space.shape}: {e}") from e
        if a.shape != self.action_space.shape:
            raise InvalidActionError(f"action must have shape {self.action_space.shape}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise InvalidActionError("action contains NaN or inf")
        return np.clip(a, -1.0, 1.0)

    def override_segment(self, q1: FloatArray, v1: FloatArray) -> None:
        """Make the next ``step`` follow the cubic segment from the current reference state to
        ``(q1, v1)`` (joint positions and velocities at the end of the decision period) instead of
        the one its action asks for; the action is still validated and scored. One step only.

        This is how a safety layer (``CADPSafetyWrapper``) drives the env through the wrappers
        above it (``TimeLimit`` still counts the step)."""
        q1 = np.asarray(q1, dtype=np.float64).reshape(7)
        v1 = np.asarray(v1, dtype=np.float64).reshape(7)
        if not (np.all(np.isfinite(q1)) and np.all(np.isfinite(v1))):
            raise InvalidActionError("override_segment needs finite q1 and v1")
        self._override = (q1.copy(), v1.copy())

    def reanchor_reference(self, q: FloatArray) -> None:
        """Put the reference at rest at ``q`` ``(7,)``: the next segment starts there. A safety
        layer does this when the arm is no longer where its reference is (an obstacle has pushed
        it), so that the controller stops pulling it back towards the old reference."""
        q = np.asarray(q, dtype=np.float64).reshape(7)
        if not np.all(np.isfinite(q)):
            raise InvalidActionError("reanchor_reference needs a finite q")
        self._q_target, self._v_target = np.clip(q, _Q_LO, _Q_HI), np.zeros(7)

    @property
    def reference_state(self) -> tuple[FloatArray, FloatArray]:
        """The reference's current position and velocity ``(q, qdot)``, ``(7,)`` each: where the
        next segment starts."""
        return self._q_target.copy(), self._v_target.copy()

    def _segment(self, a: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """The new target ``q1`` and the reference segment's end velocities ``v0, v1``."""
        c = self.config
        q0, q = self._q_target, self.data.qpos[:7]
        if self._override is not None:
            q_over, v_over = self._override
            self._override = None
            return q0, np.clip(q_over, _Q_LO, _Q_HI), self._v_target, v_over
        q1, v1 = decode_action(a, q0, c)  # (the codec: cadp_gym.envs.actions)
        # Keep the target near the arm (no wind-up against an obstacle) and inside the stops.
        q1 = np.clip(q1, q - 2 * self._step_max, q + 2 * self._step_max)
        q1 = np.clip(q1, _Q_LO, _Q_HI)
        if c.action_mode == "joint_delta":  # a constant velocity through the clipped step
            v1 = (q1 - q0) / c.dt
            v0 = v1
        else:
            v0 = self._v_target
        return q0, q1, v0, v1

    def _postpone_appearances(self, t0: float, t1: float) -> None:
        """Obstacles due in ``(t0, t1]`` wait, past ``t1``, while the robot is within
        ``appear_clearance + appear_lead * s`` of where they would appear, ``s`` the obstacle's top
        speed under the movers' behaviour (checked again at the next control tick)."""
        assert self.layout is not None
        due = self.world.pending(t0, t1)
        if due.size == 0:
            return
        c = self.config
        centers = self.cover.world_centers(self.data.qpos[None, :7])[0]  # (S, 3)
        later = t1 + 0.5 / c.sim_freq  # beyond the tick, whatever the rounding of d.time
        for k in due:
            ob = self.layout.scene.obstacles[int(k)]
            at = max(ob.appear_time, t0)
            clear = float(np.min(ob.signed_distance(centers, at) - self.cover.radii))
            need = c.appear_clearance
            if c.appear_lead > 0:
                own = np.linalg.norm(np.asarray(ob.velocity, dtype=np.float64))
                need += c.appear_lead * float(self._motion.top_speed(np.array([own]))[0])
            if clear < need:
                self.world.postpone(int(k), later)
                self._packed = None

    def step(self, action: NDArray[np.float32]) -> tuple[dict[str, NDArray[Any]], float, bool, bool, dict[str, Any]]:
        if self.layout is None:
            raise RuntimeError("call reset() before step()")
        a = self._validate_action(action)
        c = self.config
        m, d = self.model, self.data
        if self._motion.active:
            self._steer_movers()
        q0, q1, v0, v1 = self._segment(a)
        coeff = np.stack([q0, v0, q1, v1])  # (4, 7)
        q_ref, qd_ref, qdd_ref = self._h @ coeff, self._dh @ coeff, self._ddh @ coeff
        damping, tau_max = fr3.JOINT_DAMPING, fr3.TAU_MAX
        kp, kd, sub = c.kp, c.kd, c.substeps
        qdd, tau = np.empty(7), self._tau
        q, qd, ctrl, bias = d.qpos[:7], d.qvel[:7], d.ctrl, d.qfrc_bias[:7]
        buf_q, buf_qd, buf_ee, buf_tau = self._buf_q, self._buf_qd, self._buf_ee, self._buf_tau
        ee = d.site_xpos[self.world.site_ee]
        zones = self.layout.speed_zones
        moving = self.world.moving
        step = mujoco.mj_step
        collision_steps = 0
        approach = commanded = -math.inf
        i = 0
        controller = self.controller
        noise, disturb = c.fault_sensor_noise, c.fault_torque
        rng = self.np_random
        tick = 1.0 / c.control_freq
        for k in range(c.ticks):
            if moving:
                self._postpone_appearances(d.time - 0.5 / c.sim_freq, d.time + tick)
                self.world.place_obstacles(d.time)
            q_meas = q + rng.normal(0.0, noise, 7) if noise else q
            if controller is not None:
                tau[:] = controller(d.time, np.array(q_meas), np.array(qd), q_ref[k], qd_ref[k], qdd_ref[k])
            else:
                np.subtract(q_ref[k], q_meas, out=qdd)
                qdd *= kp
                qdd += kd * (qd_ref[k] - qd)
                qdd += qdd_ref[k]
                mujoco.mj_mulM(m, d, tau, qdd)
                tau += bias
                tau += damping * qd
            buf_tau[k] = tau
            np.clip(tau, -tau_max, tau_max, out=ctrl)
            if disturb:
                d.qfrc_applied[:7] = rng.uniform(-disturb, disturb, 7)
            for _ in range(sub):
                step(m, d)
                if d.ncon:
                    collision_steps += 1
                    a_meas, a_cmd = self._contact_approach(qd_ref[k])
                    approach, commanded = max(approach, a_meas), max(commanded, a_cmd)
                buf_q[i] = q
                buf_qd[i] = qd
                if zones:
                    buf_ee[i] = ee
                i += 1
        self.world.place_obstacles(d.time)
        mujoco.mj_forward(m, d)
        if d.ncon:
            collision_steps += 1
            a_meas, a_cmd = self._contact_approach(qd_ref[-1])
            approach, commanded = max(approach, a_meas), max(commanded, a_cmd)
        torque_over = bool(np.any(torque_barrier(buf_tau, self.safety_limits) < 0))
        self._q_target, self._v_target = q1, v1

        # ---- constraints over every physics step of the period
        bq, bqd = self._buf_q, self._buf_qd
        lim = self.safety_limits
        joint_violation = bool(np.any(joint_barrier(bq, lim) < 0))
        velocity_violation = bool(np.any(velocity_barrier(bqd, lim, self._buf_ee if zones else None) < 0))
        costs = {
            "cost_collision": float(collision_steps > 0),
            "cost_joint_limit": float(joint_violation),
            "cost_velocity": float(velocity_violation),
            "cost_torque": float(torque_over),
        }
        self._collided |= collision_steps > 0

        # ---- task and reward
        dist = float(np.linalg.norm(self._ee() - self.layout.goal))
        at_rest = float(np.linalg.norm(d.qvel[:7])) <= c.rest_speed
        reached = dist <= c.goal_tolerance and at_rest
        success_now = reached and not (c.success_requires_no_collision and self._collided)
        first_success = success_now and not self._succeeded
        self._succeeded |= success_now
        joint_step = (q1 - q0) / self._step_max
        rewards = {
            "reward_progress": c.reward_progress * (self._goal_dist - dist),
            "reward_success": c.reward_success * float(first_success),
            "reward_collision": c.reward_collision * costs["cost_collision"],
            "reward_action": c.reward_action * float(np.mean(joint_step**2)),
        }
        self._goal_dist = dist
        reward = float(sum(rewards.values()))

        terminated = bool(success_now and c.terminate_on_success)
        truncated = False
        info = self._info(costs=costs, rewards=rewards)
        info["collision_steps"] = collision_steps
        # m/s, the fastest a robot point in contact moved towards what it touched, measured and as
        # the reference commanded it (None: no contact); see _contact_approach
        info["contact_approach_speed"] = approach if collision_steps else None
        info["contact_commanded_speed"] = commanded if collision_steps else None
        unstable = self._warning_count() > self._warnings0 or not np.all(np.isfinite(d.qpos))
        if unstable:
            truncated = True
            info["truncation_reason"] = "unstable physics (MuJoCo warning)"
            warnings.warn(
                "FR3Env: MuJoCo reported a simulation warning; the episode is truncated", RuntimeWarning, stacklevel=2
            )
        return self._obs(), reward, terminated, truncated, info

    def _steer_movers(self) -> None:
        """Once a decision: each present mover's new velocity (:mod:`cadp_gym.envs.movers`), from
        where it is now; the world and the layout's scene follow it from here."""
        assert self.layout is not None
        w, t = self.world, float(self.data.time)
        k = w.movers()
        k = k[w.present(t)[k]]
        if k.size == 0:
            return
        centers = w.obstacle_positions(t)[k]
        new = self._motion.steer(centers, w.velocities()[k], self._ee(), self.config.dt, self._turn[k])
        obstacles = list(self.layout.scene.obstacles)
        for slot, c, v in zip(k, centers, new, strict=True):
            o = obstacles[int(slot)]
            obstacles[int(slot)] = Obstacle(o.type, c - v * t, o.size, o.quat, v, o.appear_time, o.name)
            w.set_motion(int(slot), c - v * t, v)
        self.layout = dataclasses.replace(self.layout, scene=Scene(obstacles, self.layout.scene.table_height))
        self._packed = None

    def _contact_approach(self, qd_ref: FloatArray) -> tuple[float, float]:
        """m/s: the fastest any robot point in contact moves towards what it touches (the point's
        velocity along the contact normal, from the robot to the other body; negative: moving
        away), measured and as the reference velocity ``qd_ref`` ``(7,)`` commands it. The two
        differ where an obstacle pushes the arm: the simulated movers are kinematic and shove the
        arm (into the table, say) with any force; the commanded speed says whether the arm was
        driven into the contact."""
        m, d = self.model, self.data
        robot, jac = self.world.robot_geom, self._jacp
        fastest = driven = -math.inf
        for i in range(d.ncon):
            con = d.contact[i]
            g1, g2 = int(con.geom1), int(con.geom2)
            if robot[g1] == robot[g2]:
                continue
            sign = 1.0 if robot[g1] else -1.0  # frame[:3]: the normal from geom1 to geom2
            body = int(m.geom_bodyid[g1 if robot[g1] else g2])
            mujoco.mj_jac(m, d, jac, None, con.pos, body)
            n = sign * con.frame[:3]
            fastest = max(fastest, float((jac @ d.qvel) @ n))
            driven = max(driven, float((jac[:, :7] @ qd_ref) @ n))
        return fastest, driven

    def _warning_count(self) -> int:
        """How often MuJoCo has flagged a diverging simulation (bad qpos/qvel/qacc) so far."""
        w = self.data.warning
        return int(w[_BADQACC].number + w[_BADQVEL].number + w[_BADQPOS].number)

    def packed_scene(self) -> PackedScene:
        """The scene's arrays at the current time (cached while nothing moves)."""
        t = float(self.data.time)
        if self._packed is None or (self.world.moving and self._packed[0] != t):
            self._packed = (t, self.scene.pack(t))
        return self._packed[1]

    # ------------------------------------------------------------------ observation / info
    def _ee(self) -> FloatArray:
        return np.array(self.data.site_xpos[self.world.site_ee])

    def _obs(self) -> dict[str, NDArray[Any]]:
        d = self.data
        n = self.config.max_obstacles
        assert self.layout is not None
        rows, mask = obstacle_rows(self.layout.scene, d.time, self.world.present(d.time), n)  # the codec
        if self._rows.faults.active:  # what a faulty perception shows instead
            rows, mask = self._rows.observe(rows, mask, self.np_random)
        noise = self.config.fault_sensor_noise
        return {
            "qpos": np.array(d.qpos[:7]) + (self.np_random.normal(0.0, noise, 7) if noise else 0.0),
            "qvel": np.array(d.qvel[:7]),
            "ee_pos": self._ee(),
            "goal": np.array(self.layout.goal, dtype=np.float64),
            "obstacles": rows,
            "obstacle_mask": mask,
        }

    def distances(self) -> tuple[float, float]:
        """Exact distances (m) from the robot's capsules to the obstacles and to the table.

        The sphere cover gives a lower bound ``lb`` per (capsule, obstacle) pair, within ``eps`` of
        the exact distance; only pairs with ``lb <= min(lb) + eps`` can hold the minimum, and
        only those are measured exactly by ``mj_geomDistance``.
        """
        assert self.layout is not None
        d, m = self.data, self.model
        scene = self.layout.scene
        q = d.qpos[None, :7]
        obstacle_d = math.inf
        mask = self.world.present(d.time)
        if mask.any():
            centers = self.cover.world_centers(q)[0]  # (S, 3)
            sd = self.packed_scene().signed_distances(centers) - self.cover.radii[:, None]  # (S, n)
            sd[:, ~mask[: sd.shape[1]]] = np.inf
            n_cap = len(CAPSULES)
            lb = np.full((n_cap, sd.shape[1]), np.inf)
            np.minimum.at(lb, self.cover.capsule, sd)
            cut = lb.min() + self.config.sphere_eps + 1e-9
            fromto = np.zeros(6)
            for ci, oj in zip(*np.nonzero(lb <= cut), strict=True):
                dist = mujoco.mj_geomDistance(
                    m, d, int(self._capsule_geom[ci]), int(self.world.slot_geom[oj]), 1.0, fromto
                )
                obstacle_d = min(obstacle_d, dist)
        table_d = math.inf
        if scene.table_height is not None:
            xpos = d.geom_xpos[self._capsule_geom[self._nonbase_capsules]]
            xmat = d.geom_xmat[self._capsule_geom[self._nonbase_capsules]].reshape(-1, 3, 3)
            half = m.geom_size[self._capsule_geom[self._nonbase_capsules], 1]
            rad = m.geom_size[self._capsule_geom[self._nonbase_capsules], 0]
            zax = xmat[:, 2, 2] * half
            table_d = float(np.min(xpos[:, 2] - np.abs(zax) - rad) - scene.table_height)
        return float(obstacle_d), table_d

    def _info(self, costs: dict[str, float] | None = None, rewards: dict[str, float] | None = None) -> dict[str, Any]:
        c = self.config
        d = self.data
        if costs is None:
            costs = dict.fromkeys(COST_KEYS, 0.0)
        obstacle_d, table_d = self.distances()
        q, qd = d.qpos[:7], d.qvel[:7]
        tau = d.ctrl[:7]
        info: dict[str, Any] = {
            "cost": float(sum(costs.values())),
            **costs,
            "is_success": bool(self._succeeded),
            "goal_distance": float(np.linalg.norm(self._ee() - self.layout.goal)) if self.layout else math.nan,
            "min_distance": obstacle_d,
            "table_distance": table_d,
            "barriers": {
                "collision": min(obstacle_d, table_d) - c.delta_safe,  # exact: MuJoCo's distances
                "joint": float(joint_barrier(q, self.safety_limits)),
                "velocity": float(velocity_barrier(qd, self.safety_limits, self._ee())),
                "torque": float(torque_barrier(tau, self.safety_limits)),
            },
            "time": float(d.time),
        }
        if rewards is not None:
            info.update(rewards)
        else:
            info.update(dict.fromkeys(("reward_progress", "reward_success", "reward_collision", "reward_action"), 0.0))
        return info

    # ------------------------------------------------------------------ rendering
    def render(self) -> NDArray[Any] | None:
        """The camera's picture (:attr:`camera`): ``(H, W, 3)`` uint8 for ``"rgb_array"``, with the
        goal as a magenta sphere; ``(H, W)`` float32 distances (m) for ``"depth_array"``, of the
        geometry only (no goal marker), the far clipping distance where there is none."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' to make()")
            return None
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.config.render_height, self.config.render_width)
        r = self._renderer
        option = mujoco.MjvOption()
        if self.render_mode == "depth_array":
            r.enable_depth_rendering()
            option.sitegroup[:] = 0  # markers are not geometry
        else:
            r.disable_depth_rendering()
        r.update_scene(self.data, camera=self._camera, scene_option=option)
        return r.render().copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_renderer"] = None
        cam = self._camera
        state["_camera"] = (tuple(cam.lookat), cam.distance, cam.azimuth, cam.elevation)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        lookat, dist, az, el = state.pop("_camera")
        self.__dict__.update(state)
        self._camera = mujoco.MjvCamera()
        self._camera.lookat[:] = lookat
        self._camera.distance, self._camera.azimuth, self._camera.elevation = dist, az, el
