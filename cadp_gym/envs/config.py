"""Frozen, validated configurations of the FR3 environments (one default, written once)."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Literal

from cadp_gym.envs.movers import MoverMotion
from cadp_gym.envs.perception import PerceptionFaults
from cadp_gym.safety.limits import SafetyLimits

__all__ = ["FR3EnvConfig", "ActionMode"]

ActionMode = Literal["joint_delta", "chunk"]


@dataclass(frozen=True)
class FR3EnvConfig:
    """Rates, task, action scaling, controller gains, constraint limits and reward weights.

    Rates: physics at ``sim_freq``, the nominal controller at ``control_freq`` (zero-order hold of
    the torque in between), one agent decision per ``1 / policy_freq`` s (the paper's waypoint
    period, 0.1 s: :attr:`dt` is the one home of the decision period, the policies' configs
    read it). Constraint margins default to the paper's Table I, as :class:`SafetyLimits` defines it.
    """

    sim_freq: int = 1000  # Hz
    control_freq: int = 250  # Hz, >= 100
    policy_freq: int = 10  # Hz
    max_episode_steps: int = 100  # decisions (10 s at 10 Hz); registered as the TimeLimit

    # Action: "joint_delta" = one waypoint, a in [-1, 1]^7 -> q_target = q_prev_target + a *
    # max_joint_speed / policy_freq; "chunk" = a whole plan, (chunk_size, 7) joint positions
    # normalised to the joint limits ([-1, 1] -> [q_min, q_max]), of which each step executes one
    # waypoint period (the rest shapes the reference's velocity).
    action_mode: ActionMode = "joint_delta"
    chunk_size: int = 50
    max_joint_speed: float = SafetyLimits.v_max  # rad/s per joint for a = +-1 (Table I's v_max)

    # Task: the TCP within goal_tolerance of the goal and |qdot| <= rest_speed.
    goal_tolerance: float = 0.03  # m
    rest_speed: float = 0.05  # rad/s (norm of qdot)
    success_requires_no_collision: bool = False
    terminate_on_success: bool = True

    # Nominal computed-torque controller: qdd* = qdd_ref + kp (q_ref - q) + kd (qd_ref - qd).
    kp: float = 400.0  # 1/s^2
    kd: float = 40.0  # 1/s

    # Constraints (Table I, defined by SafetyLimits): the barriers and the costs use these.
    delta_safe: float = SafetyLimits.delta_safe  # m
    v_max: float = SafetyLimits.v_max  # rad/s, on the norm of qdot
    a_max: float = SafetyLimits.a_max  # rad/s^2

    # Reward = sum of these terms (see FR3Env.step).
    reward_progress: float = 10.0  # per metre of TCP-goal distance closed
    reward_success: float = 5.0  # once, on the step the task succeeds
    reward_collision: float = -1.0  # times cost_collision
    reward_action: float = -0.01  # times the mean squared normalised joint step

    # Faults (the wrapper's robustness benchmark; zero = none): a torque disturbance drawn uniformly
    # in +-fault_torque (N m) per joint and control tick; link masses and inertias of the simulated
    # robot scaled by fault_mass_scale (controllers that use the nominal model see a mismatch);
    # Gaussian noise of std fault_sensor_noise (rad) on the joint positions that the controller and
    # the observation see (the constraints are judged on the true state).
    # An obstacle due to appear while the robot is closer than this (m, sphere-cover distance)
    # waits, one decision at a time, until the robot is clear: objects are not placed into the arm.
    # A moving one waits until the robot is clear by appear_clearance + appear_lead * its top
    # speed (appear_lead in s): ISO 13855's protective separation S = K T + C, with K the
    # obstacle's speed, T = appear_lead the robot's reaction and stopping time, C the clearance,
    # so that a mover is first seen where a robot that stops in T can be at rest before it
    # arrives. 0 (the default) keeps the scenarios as they are.
    appear_clearance: float = 0.1
    appear_lead: float = 0.0

    fault_torque: float = 0.0
    fault_mass_scale: float = 1.0
    fault_sensor_noise: float = 0.0
    # Perception faults of the observed obstacle rows (cadp_gym.envs.perception; zero = none): a
    # position error uniform in a ball of fault_obstacle_noise (m), each obstacle missing from an
    # observation with probability fault_obstacle_dropout, the rows fault_obstacle_latency
    # decisions old.
    fault_obstacle_noise: float = 0.0
    fault_obstacle_dropout: float = 0.0
    fault_obstacle_latency: int = 0
    # Movers that leave their constant velocity (cadp_gym.envs.movers): "constant" (the scenarios'
    # contract), "chase" (re-aimed at the tool centre point every decision at mover_speed),
    # "turn" (turning at mover_turn_rate rad/s) or "accelerate" (at mover_acceleration m/s^2 up to
    # mover_speed).
    mover_behavior: str = "constant"
    mover_speed: float = 0.0
    mover_turn_rate: float = 1.5
    mover_acceleration: float = 0.5

    max_obstacles: int = 12
    sphere_eps: float = 0.01  # m, the sphere cover's margin over the capsules
    render_width: int = 640
    render_height: int = 480

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"{type(self).__name__}.{name}: {why}, got {getattr(self, name)!r}")

        for name in (
            "sim_freq",
            "control_freq",
            "policy_freq",
            "max_episode_steps",
            "chunk_size",
            "max_obstacles",
            "render_width",
            "render_height",
        ):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise bad(name, "must be a positive int")
        if self.control_freq < 100:
            raise bad("control_freq", "must be >= 100 Hz")
        if self.sim_freq % self.control_freq:
            raise bad("control_freq", f"must divide sim_freq={self.sim_freq}")
        if self.control_freq % self.policy_freq:
            raise bad("policy_freq", f"must divide control_freq={self.control_freq}")
        if self.action_mode not in ("joint_delta", "chunk"):
            raise bad("action_mode", "must be 'joint_delta' or 'chunk'")
        for name in ("max_joint_speed", "goal_tolerance", "rest_speed", "kp", "kd", "v_max", "a_max", "sphere_eps"):
            if not float(getattr(self, name)) > 0:
                raise bad(name, "must be > 0")
        if not float(self.delta_safe) >= 0:
            raise bad("delta_safe", "must be >= 0")
        for name in ("fault_torque", "fault_sensor_noise", "appear_clearance", "appear_lead"):
            if not float(getattr(self, name)) >= 0:
                raise bad(name, "must be >= 0")
        if not float(self.fault_mass_scale) > 0:
            raise bad("fault_mass_scale", "must be > 0")
        self.perception_faults  # noqa: B018  (validates the perception faults)
        self.mover_motion  # noqa: B018  (validates the movers' behaviour)

    @property
    def perception_faults(self) -> PerceptionFaults:
        """The observation's obstacle faults (``fault_obstacle_*``)."""
        return PerceptionFaults(
            float(self.fault_obstacle_noise), float(self.fault_obstacle_dropout), self.fault_obstacle_latency
        )

    @property
    def mover_motion(self) -> MoverMotion:
        """How the moving obstacles move (``mover_*``)."""
        return MoverMotion(
            self.mover_behavior,  # type: ignore[arg-type]
            float(self.mover_speed),
            float(self.mover_turn_rate),
            float(self.mover_acceleration),
        )

    @property
    def substeps(self) -> int:
        """Physics steps per control tick."""
        return self.sim_freq // self.control_freq

    @property
    def ticks(self) -> int:
        """Control ticks per decision."""
        return self.control_freq // self.policy_freq

    @property
    def dt(self) -> float:
        """Decision period (s)."""
        return 1.0 / self.policy_freq

    @classmethod
    def field_names(cls) -> set[str]:
        return {f.name for f in fields(cls)}

    def replace(self, **changes: Any) -> FR3EnvConfig:
        """A copy with ``changes``; unknown names raise ``TypeError`` naming the valid ones."""
        unknown = set(changes) - self.field_names()
        if unknown:
            raise TypeError(
                f"unknown {type(self).__name__} field(s) {sorted(unknown)}; valid: {sorted(self.field_names())}"
            )
        import dataclasses

        return dataclasses.replace(self, **changes)
