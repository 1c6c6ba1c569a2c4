r"""``CADPSafetyWrapper``: any agent's actions, executed only along verified plans.

The invariant. After every decision the wrapper holds a *committed plan*: waypoints
:math:`(q_k, \dot q_k)` a decision period apart, starting at the env's reference state and ending
at rest, every dense sample of which (the cubic segments the env will execute, ``substeps`` per
period) passed the batch verifier with the wrapper's margins. Each decision:

1. the agent's action becomes a *candidate*: one segment to the target it asks for, followed by a
   braking continuation at ``a_max`` to rest;
2. the candidate is verified (Algorithm 1, stages 1-2) against the obstacles observed now, moving
   obstacles at their predicted positions; if unsafe, its target is projected (stages 3-4) and the
   candidate rebuilt and verified again;
3. a verified candidate becomes the committed plan; otherwise the wrapper keeps the previous
   committed plan, whose next segment is the start of its verified stop, after re-verifying its
   rest against the current observation (if an obstacle has moved into it, the wrapper dodges,
   projects its waypoints, or brakes along its current path, each verified; if none verifies, it
   takes the plan whose first predicted contact comes latest: ``fallback`` says so);
4. the env executes the plan's first segment with the wrapper's controller.

By induction from the rest state at reset, the executed reference is always the head of a verified
plan that ends at rest: a verified stop exists from wherever the robot is. The controller keeps the
robot within a small tube of that reference (``cadp_gym.safety.smc``), which the margins cover.
The guarantee is as strong as the verifier's model: the sphere cover (sound while clear), the
dense sampling of the segments (``substeps``), and obstacles that move as observed.

A NaN/inf action or a failing solver never reaches the robot: the step continues the committed
plan, with a ``RuntimeWarning`` and the reason in ``info["cadp"]["fallback"]``; a wrong shape
raises ``ValueError``.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike, NDArray

from cadp_gym.exceptions import InvalidActionError
from cadp_gym.robot import fr3
from cadp_gym.robot.kinematics import tcp_jacobian
from cadp_gym.safety._jit import shape_segments, stop_segments
from cadp_gym.safety.barriers import BARRIER_NAMES, Barriers
from cadp_gym.safety.clf_cbf_qp import CLFCBFQP
from cadp_gym.safety.control import ComputedTorque, Controller
from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.keyconfig import KeyConfigurations, encode_scene
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel
from cadp_gym.safety.projection import ProjectionSettings
from cadp_gym.safety.sequential import SequentialVerifier
from cadp_gym.safety.smc import SlidingModeController, SMCConfig, fr3_velocity_kick
from cadp_gym.safety.timing import hermite_path, resample
from cadp_gym.safety.unified_smc import UnifiedSlidingMode
from cadp_gym.safety.verify import BatchVerifier, VerificationReport, Verifier
from cadp_gym.scene import Obstacle, ObstacleType, Scene

__all__ = ["CONTROLLERS", "CADPSafetyWrapper", "WrapperConfig", "scene_from_observation"]

# The fixed escape directions of CADPSafetyWrapper._dodge: 12 unit vectors in joint space, spread
# by a seeded draw (deterministic: the same state always gets the same dodge).
_DODGE_DIRECTIONS: NDArray[np.float64] = np.random.default_rng(7).normal(size=(12, 7))
_DODGE_DIRECTIONS /= np.linalg.norm(_DODGE_DIRECTIONS, axis=1, keepdims=True)
# ... and 14 tool directions (the 6 axes and the 8 diagonals of a cube), mapped to the joints at the
# current configuration by damped least squares: near the tool is where the obstacles come.
_TOOL_DIRECTIONS: NDArray[np.float64] = np.array(
    [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
    + [[x, y, z] for x in (1, -1) for y in (1, -1) for z in (1, -1)],
    dtype=np.float64,
)
_TOOL_DIRECTIONS /= np.linalg.norm(_TOOL_DIRECTIONS, axis=1, keepdims=True)
_DODGE_CRUISES = (1, 2, 3, 5, 8, 12)  # decisions of cruise before the stop
_EVADE_WITHIN = 0.5  # s: an unverified evasion only when the brake's predicted contact is this near

FloatArray = NDArray[np.float64]
ControllerName = Literal["smc", "clf_cbf_qp", "nominal", "unified_smc"]
CONTROLLERS: tuple[str, ...] = get_args(ControllerName)  # WrapperConfig.controller's choices
VerifierName = Literal["batch", "sequential"]
_TYPES: tuple[ObstacleType, ...] = ("box", "sphere", "cylinder", "capsule")
# The wrapper's projection QPs: velocity and acceleration rows (dynamics=True) keep the timing that
# moving obstacles were checked at; a looser OSQP tolerance with a stiffer initial rho takes a
# quarter of the default's ADMM iterations (975 -> 300 median, greedy agent, Cluttered), and 3
# scaling iterations without polishing a fifth less time again (1.15 -> 0.96 ms a QP, 536 QPs of the
# dynamic scene; the 99th percentile of the rows' violation 6e-5 against 4e-5, the largest 3e-4 as
# before). Accuracy costs no safety here: every projected plan is verified densely before it is
# used. The slack QPs go to PIQP's interior point (see ProjectionSettings.slack_solver).
_PROJECTION = ProjectionSettings(
    dynamics=True, osqp_eps=1e-4, osqp_rho=1.0, osqp_scaling=3, osqp_polishing=False, slack_solver="piqp"
)
_V_FLOOR = 1e-3  # rad/s: a planned speed limit the disturbance's kick has used up (the plans stop)


@dataclass(frozen=True)
class WrapperConfig:
    """Margins, resolution and controller of :class:`CADPSafetyWrapper`.

    ``min_clearance`` (m) is the collision margin where the env's ``delta_safe`` is smaller (the
    narrow passage uses 0); ``joint_margin`` (rad) keeps the plan off the joint limits;
    ``torque_headroom`` and ``velocity_headroom`` scale the limits the plan is verified against,
    leaving the rest to the controller's feedback and to the tracking error.

    ``controller``: ``"smc"`` (the default vector sliding-mode tracker,
    :class:`~cadp_gym.safety.smc.SlidingModeController`), ``"clf_cbf_qp"`` (the baseline QP),
    ``"nominal"`` (computed torque) or ``"unified_smc"`` (the paper's scalar manifold,
    :class:`~cadp_gym.safety.unified_smc.UnifiedSlidingMode`, for the ablations; it takes the
    critical key configurations, :meth:`CADPSafetyWrapper.set_key_configurations`). Only
    ``"smc"`` keeps the arm within the tube the margins assume: the paper's scalar law leaves six
    of the seven error directions uncontrolled and does not hold the arm against gravity
    (``docs/paper-notes.md``), so with it the wrapper's plans are safe and the executed motion
    is not.

    ``disturbance_bound`` (N m, per joint and control tick) is the torque disturbance the wrapper
    is designed for: the ``"smc"`` controller sizes its switching gain and its velocity barrier
    from it (:mod:`cadp_gym.safety.smc`), and the plan is verified against limits lowered by what
    such a disturbance can do within one control tick: the velocity limits by the FR3's velocity
    kick ``kappa = dt || |M^-1| d_max 1 ||_2`` (rad/s)
    (:func:`~cadp_gym.safety.smc.fr3_velocity_kick`; ``v_max -> headroom (v_max - kappa)``, the
    speed zones and ``qd_max`` alike) and the torque limits by ``d_max`` itself
    (``tau_max -> headroom tau_max - d_max``), the torque the controller needs to reject it.
    """

    controller: ControllerName = "smc"
    min_clearance: float = 0.01
    joint_margin: float = 0.02
    torque_headroom: float = 0.8
    velocity_headroom: float = 0.9
    substeps: int = 5
    horizon: float = 1.5  # s: a plan is verified with its final rest held at least this long
    project: bool = True
    # also the step's wall-clock timings in info["cadp"] (verification_ms, control_ms; None there by
    # default, so that two runs with one seed give equal infos, as gymnasium's check_env demands);
    # CADPSafetyWrapper.last_timings has them either way
    report_timings: bool = False
    controller_kwargs: dict[str, Any] = field(default_factory=dict)
    disturbance_bound: float = 0.0  # N m per joint and control tick (0: the fault-free design)
    verifier: VerifierName = "batch"

    def __post_init__(self) -> None:
        if self.verifier not in ("batch", "sequential"):
            raise ValueError(f"WrapperConfig.verifier must be 'batch' or 'sequential', got {self.verifier!r}")
        if self.controller not in CONTROLLERS:
            raise ValueError(f"WrapperConfig.controller must be one of {CONTROLLERS}, got {self.controller!r}")
        if not (0 < self.torque_headroom <= 1 and 0 < self.velocity_headroom <= 1):
            raise ValueError("WrapperConfig.torque_headroom and velocity_headroom must lie in (0, 1]")
        if self.min_clearance < 0 or self.joint_margin < 0 or self.substeps < 1:
            raise ValueError("WrapperConfig: min_clearance, joint_margin >= 0 and substeps >= 1")
        if not self.disturbance_bound >= 0:
            raise ValueError(f"WrapperConfig.disturbance_bound must be >= 0, got {self.disturbance_bound!r}")

    def planned_limits(self, base: SafetyLimits, dt_control: float) -> SafetyLimits:
        """``base`` with the velocity and torque limits the plans are verified against (see the
        class docstring); the margins and zones as ``base``'s otherwise."""
        kick = fr3_velocity_kick(float(self.disturbance_bound), float(dt_control))
        h = self.velocity_headroom
        return base.replace(
            v_max=max(h * (base.v_max - kick), _V_FLOOR),
            qd_max=np.maximum(h * (base.qd_max - kick), _V_FLOOR),
            tau_max=np.maximum(self.torque_headroom * base.tau_max - self.disturbance_bound, 1e-3),
            speed_zones=tuple(
                z.__class__(z.center, z.half_extents, max(h * (z.v_max - kick), _V_FLOOR)) for z in base.speed_zones
            ),
        )


def scene_from_observation(obs: dict[str, NDArray[Any]], table_height: float | None) -> Scene:
    """The obstacles an observation shows (``obstacles`` rows with ``obstacle_mask`` set), posed at
    the observation's time (``t = 0`` of the returned scene) with their observed velocities."""
    rows = np.asarray(obs["obstacles"])
    obstacles = []
    for k in np.flatnonzero(np.asarray(obs["obstacle_mask"])):
        r = rows[k]
        kind = _TYPES[int(np.argmax(r[:4]))]
        obstacles.append(Obstacle(kind, r[4:7], r[11:14], r[7:11], r[14:17], name=f"obstacle{k}"))
    return Scene(obstacles, table_height=table_height)


class CADPSafetyWrapper(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """Wrap a cadp_gym FR3 env so that no action can make it collide or violate a limit.

    Same observation and action spaces as the wrapped env; ``info["cadp"]`` reports what the
    safety layer did (see :meth:`step`). The wrapper installs its controller in the env.
    :attr:`last_timings` holds the wall-clock cost of the last step, which ``info`` carries only
    with ``WrapperConfig(report_timings=True)`` (wall-clock figures differ between two runs of
    one seed: the default ``info`` is deterministic).
    """

    def __init__(self, env: gym.Env[Any, Any], config: WrapperConfig | None = None) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, config=config)
        gym.Wrapper.__init__(self, env)
        u: Any = env.unwrapped
        for attr in ("override_segment", "config", "controller", "cover"):
            if not hasattr(u, attr):
                raise TypeError(
                    f"CADPSafetyWrapper needs a cadp_gym FR3 env (missing {attr!r}), got {type(u).__name__}"
                )
        self.config = WrapperConfig() if config is None else config
        if not isinstance(self.config, WrapperConfig):
            raise TypeError(f"config must be a WrapperConfig, got {type(config).__name__}")
        c = u.config
        self._mode = c.action_mode
        self._dt = c.dt
        self._step = c.max_joint_speed * c.dt
        self._n = self.config.substeps
        self.controller: Controller = self._make_controller(1.0 / c.control_freq)
        u.controller = self.controller
        self._plan = np.zeros((0, 2, 7))  # committed waypoints after the reference state: (q, qd)
        self._verifier: Verifier | None = None
        self._field: Barriers | None = None  # the sequential verifier's scene as a sphere-cover field
        self._scene_key: tuple[bytes, bytes] | None = None  # the last observed obstacles (bytes)
        # the observation the verifier's scene was built from, and its env time (the scene's t = 0)
        self._scene_rows = np.zeros((0, 17))
        self._scene_mask = np.zeros(0)
        self._scene_time = 0.0
        self._limits: SafetyLimits | None = None
        self._keys: FloatArray | None = None  # (K, 7) key configurations, see set_key_configurations
        self._n_critical = 4
        self._critical: NDArray[np.intp] | None = None
        self._critical_sdf = float("nan")
        self._timings = {"verification_ms": 0.0, "control_ms": 0.0}

    @property
    def last_timings(self) -> dict[str, float]:
        """The wall-clock cost of the last step (ms; zeros after a reset), always measured:
        ``verification_ms`` from the action's arrival to the plan handed to the env (the scene
        update, the verification and whatever projection, slowing or fallback the step needed)
        and ``control_ms`` the time spent in the wrapper's controller during the env's physics
        steps. A new dict at every call."""
        return dict(self._timings)

    @property
    def verifier(self) -> Verifier | None:
        """The verifier of the current episode (``WrapperConfig.verifier``). Its scene holds the obstacles of the last
        observation, posed at the env time of the observation it was built from, and its ``t0`` is
        the time since then: 0 after a rebuild; a moving scene is kept, its ``t0`` advanced, while
        every observed obstacle is where its observed velocity predicted (within 1e-9 m)."""
        return self._verifier

    @property
    def _barriers(self) -> Barriers:
        """The sphere-cover barriers of the verifier's scene: the batch verifier's own, or a field
        made (once per scene) beside the sequential one, for the controller and the key encoding."""
        v = self._verifier
        assert v is not None
        if isinstance(v, BatchVerifier):
            return v.barriers
        if self._field is None or self._field.field.scene is not v.scene:
            self._field = Barriers(v.model, ObstacleField(v.scene), v.limits)
        return self._field

    def set_key_configurations(self, keys: KeyConfigurations | ArrayLike | None, n_critical: int = 4) -> None:
        r"""Key configurations :math:`\bar q^k` ``(K, 7)`` (e.g. a CADP policy's, ``policy.keys``)
        for the rest of this wrapper's life; None removes them.

        Whenever the observed scene changes (at reset, and when an obstacle moves, appears or
        goes), the wrapper encodes it at them (:func:`~cadp_gym.safety.keyconfig.encode_scene`:
        the SDF of each, batched) and hands the ``n_critical`` closest, ``(n, 7)``, to a controller
        that takes them (``set_key_configurations``: the ``"unified_smc"`` controller uses them in
        its manifold's statistics, Eq. 10). ``info["cadp"]["critical_keys"]`` lists their indices
        (closest first) and ``critical_key_sdf`` the smallest distance (m). The verification does
        not depend on them: every plan is checked against the whole scene."""
        if isinstance(n_critical, bool) or not isinstance(n_critical, int) or n_critical < 1:
            raise ValueError(f"n_critical must be an int >= 1, got {n_critical!r}")
        if keys is None:
            self._keys = None
        else:
            q = keys.q if isinstance(keys, KeyConfigurations) else np.asarray(keys, dtype=np.float64)
            if q.ndim != 2 or q.shape[1] != 7 or len(q) == 0 or not np.all(np.isfinite(q)):
                raise ValueError(f"key configurations must be finite (K, 7) with K >= 1, got shape {q.shape}")
            self._keys = np.array(q, dtype=np.float64)
        self._n_critical = n_critical
        if self._verifier is not None:
            self._encode_keys()

    @property
    def critical_key_configurations(self) -> FloatArray | None:
        """The critical key configurations ``(n, 7)`` of the current scene, closest first (None
        without key configurations or before the first reset)."""
        if self._keys is None or self._critical is None:
            return None
        return self._keys[self._critical].copy()

    def _encode_keys(self) -> None:
        """Encode the verifier's scene at the key configurations; hand the critical ones on."""
        assert self._verifier is not None
        take = getattr(self.controller, "set_key_configurations", None)
        if self._keys is None:
            self._critical, self._critical_sdf = None, float("nan")
            if take is not None:
                take(None)
            return
        enc = encode_scene(self._keys, self._barriers, self._verifier.t0, self._n_critical)
        self._critical = enc.critical
        self._critical_sdf = float(enc.sdf[enc.critical[0]])
        if take is not None:
            take(self._keys[enc.critical])

    def _make_controller(self, dt: float) -> Controller:
        kw = self.config.controller_kwargs
        name = self.config.controller
        if name == "smc":
            smc = dict(kw)
            smc.setdefault("config", SMCConfig(disturbance_bound=self.config.disturbance_bound, dt=dt))
            return SlidingModeController(**smc)
        if name == "nominal":
            return ComputedTorque(**kw)
        if name == "unified_smc":
            return UnifiedSlidingMode(**{"control_period": dt, **kw})
        return CLFCBFQP(**kw)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        u: Any = self.env.unwrapped
        base: SafetyLimits = u.safety_limits
        cfg = self.config
        self._limits = cfg.planned_limits(base, 1.0 / u.config.control_freq).replace(
            delta_safe=max(base.delta_safe, cfg.min_clearance), joint_margin=cfg.joint_margin
        )
        self._table = u.scene.table_height
        model = RobotModel.fr3(sphere_eps=float(u.config.sphere_eps))
        make = BatchVerifier if cfg.verifier == "batch" else SequentialVerifier
        self._verifier = make(
            scene_from_observation(obs, self._table),
            self._limits,
            model=model,
            t0=0.0,
            projection=_PROJECTION,
        )
        self.controller.reset()
        if isinstance(self.controller, SlidingModeController):
            self.controller.set_limits(base)
        if isinstance(self.controller, CLFCBFQP | UnifiedSlidingMode):
            self.controller.set_scene(self._barriers, u.time)
        self._encode_keys()
        self._plan = np.zeros((0, 2, 7))
        self._obs = obs
        self._keep_scene_of(obs, u.time)
        self._timings = {"verification_ms": 0.0, "control_ms": 0.0}
        info["cadp"] = self._cadp_info(False, 0.0, None, "not needed", float("nan"))
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """The env's step along a verified plan (module docstring). ``info["cadp"]``:

        * ``intervened``: the action was not executed as asked (slowed, projected, or replaced
          by the committed plan);
        * ``correction_norm``: ``||q1 - q_asked||`` (rad), the executed segment end against the
          target the action asks for; it can be non-zero without an intervention, since even a
          verified action's segment is shaped into the velocity and acceleration limits;
        * ``min_barrier``: the smallest barrier value of the executed plan (NaN after reset);
        * ``fallback``: None, or why the committed plan (or a stop) ran instead of the action;
        * ``solver_status``: ``"not needed"``, ``"slowed"`` or the projection solver's status;
        * ``verification_ms``, ``control_ms``: :attr:`last_timings`' with
          ``WrapperConfig(report_timings=True)``, else None;
        * ``critical_keys``, ``critical_key_sdf``: see :meth:`set_key_configurations`.
        """
        u: Any = self.env.unwrapped
        assert self._verifier is not None
        a = np.asarray(action, dtype=np.float64)
        shape = self.env.action_space.shape
        if a.shape != shape:
            raise InvalidActionError(f"action must have shape {shape}, got {a.shape}")
        tic = time.perf_counter()
        rows, mask = np.asarray(self._obs["obstacles"]), np.asarray(self._obs["obstacle_mask"])
        key = (rows.tobytes(), mask.tobytes())
        if key != self._scene_key:  # a static scene is built once, not at every decision
            if self._moved_as_predicted(rows, mask, u.time):
                self._verifier.t0 = u.time - self._scene_time
                self._scene_key = key
                if self._keys is not None:
                    self._encode_keys()  # where the obstacles are now
            else:
                self._verifier.update_scene(scene_from_observation(self._obs, self._table), t0=0.0)
                self._keep_scene_of(self._obs, u.time)
                self._encode_keys()
        q0, v0 = u.reference_state
        fallback: str | None = None
        status = "not needed"
        min_b = float("nan")
        intervened = False
        chosen: FloatArray | None = None
        if not np.all(np.isfinite(a)):
            fallback = "non-finite action"
        else:
            try:
                chosen, intervened, status, fallback, min_b = self._decide(np.clip(a, -1.0, 1.0), q0, v0)
            except Exception as e:  # a verification or solver failure must not reach the robot
                chosen, intervened, fallback = None, True, f"verification error: {type(e).__name__}: {e}"
                warnings.warn(f"CADPSafetyWrapper: {fallback}", RuntimeWarning, stacklevel=2)
        if chosen is None:
            intervened = True
            chosen, why, min_b = self._continue_committed(q0, v0)
            if why:
                fallback = f"{fallback}; {why}" if fallback else why
            if fallback and "non-finite" in fallback:
                warnings.warn(
                    f"CADPSafetyWrapper: {fallback}; continuing the verified plan", RuntimeWarning, stacklevel=2
                )
        return self._execute(u, a, q0, chosen, intervened, fallback, status, min_b, tic)

    def _keep_scene_of(self, obs: dict[str, NDArray[Any]], t: float) -> None:
        """Remember the observation the verifier's scene was built from, at env time ``t``."""
        rows, mask = np.asarray(obs["obstacles"]), np.asarray(obs["obstacle_mask"])
        self._scene_key = (rows.tobytes(), mask.tobytes())
        self._scene_rows = np.array(rows, dtype=np.float64)
        self._scene_mask = np.array(mask)
        self._scene_time = float(t)

    def _moved_as_predicted(self, rows: NDArray[Any], mask: NDArray[Any], t: float) -> bool:
        r"""Whether the observed obstacles ``rows`` (masked by ``mask``) at env time ``t`` are those
        of the verifier's scene, each where its constant velocity has taken it,
        :math:`p = p_s + v (t - t_s)` within ``1e-9`` m, with the same shape, pose, size and
        velocity otherwise. Then the scene still holds, evaluated from ``t0 = t - t_s``: a moving
        scene is not rebuilt at every decision (a new, gone or turned obstacle rebuilds it)."""
        if not np.array_equal(mask, self._scene_mask):  # (a new shape is not equal either)
            return False
        on = np.flatnonzero(mask)
        now, then = np.asarray(rows, dtype=np.float64)[on], self._scene_rows[on]
        if not (np.array_equal(now[:, :4], then[:, :4]) and np.array_equal(now[:, 7:], then[:, 7:])):
            return False
        predicted = then[:, 4:7] + then[:, 14:17] * (t - self._scene_time)
        return bool(np.all(np.abs(now[:, 4:7] - predicted) <= 1e-9))

    def _decide(
        self, a: FloatArray, q0: FloatArray, v0: FloatArray
    ) -> tuple[FloatArray | None, bool, str, str | None, float]:
        """The plan for action ``a``: verified as asked, slower, or projected; or None with the
        reason. Returns ``(plan, intervened, solver status, fallback reason, min barrier)``."""
        intervened, status, fallback = False, "not needed", None
        chosen: FloatArray | None = None
        q1, v1 = self._shape(q0, v0, self._target(a, q0)[0])
        cand = self._candidate(q1, v1)
        first = self._verify_batch(q0, v0, [cand])
        ok, min_b = bool(first.safe[0]), float(first.min_barrier[0].min())
        if ok:
            chosen = cand
        else:  # the same direction, slower: cheap, and often enough next to an obstacle
            intervened = True
            slow = [self._candidate(*self._shape(q0, v0, q0 + scale * (q1 - q0))) for scale in (0.5, 0.25)]
            i, ok, min_b = self._verify_first(q0, v0, slow)
            if ok:
                chosen, status = slow[i], "slowed"
        if chosen is None and self.config.project:
            intervened = True
            try:
                # the candidate's waypoints are every n-th of its dense samples: their configuration
                # barriers are known, and the projection need not verify them again
                at_waypoints = first.barriers["collision"][0, :: self._n] < 0
                at_waypoints |= first.barriers["joint"][0, :: self._n] < 0
                proj, status = self._project(q0, v0, q1, v1, at_waypoints)
            except Exception as e:  # a solver failure must not reach the robot
                proj, status = None, f"projection error: {type(e).__name__}: {e}"
                warnings.warn(f"CADPSafetyWrapper: {status}", RuntimeWarning, stacklevel=2)
            if proj is not None:
                chosen, min_b = proj
            else:
                fallback = f"unsafe action, projection failed ({status})"
        elif chosen is None:
            fallback = "unsafe action"
        return chosen, intervened, status, fallback, min_b

    def _execute(
        self,
        u: Any,
        a: FloatArray,
        q0: FloatArray,
        chosen: FloatArray,
        intervened: bool,
        fallback: str | None,
        status: str,
        min_b: float,
        tic: float,
    ) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """Commit ``chosen``, run the env's step along its first segment, report."""
        assert self._verifier is not None
        if isinstance(self.controller, CLFCBFQP):
            self.controller.set_scene(self._barriers, self._scene_time)
        elif isinstance(self.controller, UnifiedSlidingMode):
            self.controller.set_scene(self._barriers, self._scene_time, now=u.time)
        verification_ms = 1e3 * (time.perf_counter() - tic)
        q1, v1 = chosen[0]
        wanted = self._target(np.clip(np.nan_to_num(a), -1, 1), q0)[0] if np.all(np.isfinite(a)) else q1
        correction = float(np.linalg.norm(q1 - wanted))
        u.override_segment(q1, v1)
        self._plan = chosen[1:]
        t_ctrl = _Timed(self.controller)
        u.controller = t_ctrl
        try:
            obs, reward, terminated, truncated, info = self.env.step(
                np.where(np.isfinite(a), a, 0.0).astype(np.float32)
            )
        finally:
            u.controller = self.controller
        self._obs = obs
        self._timings = {"verification_ms": float(verification_ms), "control_ms": float(t_ctrl.ms)}
        info["cadp"] = self._cadp_info(intervened, correction, fallback, status, min_b)
        return obs, float(reward), terminated, truncated, info

    # ------------------------------------------------------------------ plans
    def _target(self, a: FloatArray, q0: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The segment end the agent asks for: position and velocity."""
        if self._mode == "joint_delta":
            q1 = q0 + a * self._step
            return q1, (q1 - q0) / self._dt
        wp = fr3.Q_MIN + (a + 1.0) * 0.5 * (fr3.Q_MAX - fr3.Q_MIN)
        q1 = wp[0]
        v1 = (wp[1] - q0) / (2 * self._dt) if len(wp) > 1 else np.zeros(7)
        return q1, v1

    def _shape(self, q0: FloatArray, v0: FloatArray, q1: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The segment end that follows the agent's target ``q1`` within the plan's velocity and
        acceleration bounds (one state: :meth:`_shape_batch` of a batch of one)."""
        q, v = self._shape_batch(q0[None], v0[None], q1[None])
        return q[0], v[0]

    def _shape_batch(self, q0: FloatArray, v0: FloatArray, q1: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Segment ends ``(B, 7)``, ``(B, 7)`` that follow the targets ``q1`` ``(B, 7)`` from the
        states ``(q0, v0)`` ``(B, 7)`` within the plan's velocity and acceleration bounds: desired
        velocity ``(q1 - q0) / dt`` scaled into the speed limits (norm, per joint, the speed zones
        at both ends), reached from ``v0`` with at most ``a_max`` (infinity norm), and
        ``q1' = q0 + (v0 + v1') dt / 2`` so that the cubic segment has constant acceleration (no
        velocity overshoot between the waypoints)."""
        assert self._limits is not None
        lim = self._limits
        B = len(q0)
        if lim.speed_zones:
            tcp = RobotModel.tcp(RobotModel.frames(np.concatenate([q0, q1])))
            v_lim = np.min(lim.speed_limit(tcp).reshape(2, B), axis=0)
        else:
            v_lim = np.full(B, lim.v_max)
        # within the limits times (1 - 1e-6), strictly inside: the next decision re-checks this
        # velocity as its start (compiled, numpy's order of operations)
        return shape_segments(
            np.ascontiguousarray(q0, np.float64),
            np.ascontiguousarray(v0, np.float64),
            np.ascontiguousarray(q1, np.float64),
            np.ascontiguousarray(v_lim, np.float64),
            lim.qd_max,
            float(lim.a_max),
            float(self._dt),
        )

    def _candidate(self, q1: FloatArray, v1: FloatArray) -> FloatArray:
        """Waypoints ``(K, 2, 7)``: the segment end ``(q1, v1)``, then :meth:`_stop` from it."""
        return np.concatenate([np.stack([q1, v1])[None], self._stop(q1, v1)], axis=0)

    def _stop(self, q: FloatArray, v: FloatArray) -> FloatArray:
        """The waypoints ``(K, 2, 7)`` after ``(q, v)`` of a stop at ``a_max`` along the current path
        (:func:`~cadp_gym.safety.timing.braking_trajectory`), the last one at rest."""
        stops, n = self._stop_batch(q[None], v[None])
        return stops[0, : n[0]]

    def _stop_batch(self, q: FloatArray, v: FloatArray) -> tuple[FloatArray, NDArray[np.intp]]:
        r""":meth:`_stop` of each state ``(q, v)`` ``(B, 7)``: waypoints ``(B, K, 2, 7)`` and their
        counts ``n`` ``(B,)`` (stop ``b`` is ``[b, :n[b]]``; after it, rest at its last waypoint).
        Each joint decelerates in proportion, :math:`\dot q(t) = \dot q_0 (1 - t / t_s)_+` with
        :math:`t_s = \lVert \dot q_0 \rVert_\infty / a_{max}`, clipped to the joint limits."""
        assert self._limits is not None
        lim = self._limits
        stops, n = stop_segments(
            np.ascontiguousarray(q, np.float64),
            np.ascontiguousarray(v, np.float64),
            float(lim.a_max),
            float(self._dt),
            lim.q_min,
            lim.q_max,
        )  # compiled, numpy's order of operations
        return stops, n.astype(np.intp)

    def _dense(self, q0: FloatArray, v0: FloatArray, plan: FloatArray) -> FloatArray:
        """The executed reference of ``plan`` sampled ``substeps`` times a period: ``(1 + K n, 7)``."""
        return hermite_path(
            np.concatenate([q0[None], plan[:, 0]]), np.concatenate([v0[None], plan[:, 1]]), self._dt, self._n
        )

    def _held_length(self, n: int) -> int:
        """The waypoints of a plan of ``n`` once :meth:`_held`: at least ``horizon`` seconds of them
        when an obstacle moves (nothing can come at a static robot), else ``n``."""
        assert self._verifier is not None
        if not self._barriers.field.moving:
            return n
        return max(n, math.ceil(self.config.horizon / self._dt - 1e-9))

    def _held(self, plan: FloatArray) -> FloatArray:
        """``plan`` with its last waypoint held at rest until it spans ``horizon`` seconds, so that
        obstacles moving towards the stopped robot are seen early enough to dodge."""
        need = self._held_length(len(plan)) - len(plan)
        if need == 0:
            return plan
        rest = np.stack([plan[-1, 0], np.zeros(7)])[None].repeat(need, axis=0)
        return np.concatenate([plan, rest], axis=0)

    def _verify(self, q0: FloatArray, v0: FloatArray, plan: FloatArray) -> tuple[bool, float]:
        return self._verify_first(q0, v0, [plan])[1:]

    def _verify_first(self, q0: FloatArray, v0: FloatArray, plans: list[FloatArray]) -> tuple[int, bool, float]:
        """Verify ``plans`` (each ``(K_i, 2, 7)``) in one batched call: ``(i, True, b_i)`` for the
        first safe one, else ``(-1, False, b_last)``."""
        rep = self._verify_batch(q0, v0, plans)
        b = rep.min_barrier.min(axis=1)  # (B,)
        for i in range(len(plans)):
            if rep.safe[i]:
                return i, True, float(b[i])
        return -1, False, float(b[-1])

    def _verify_batch(self, q0: FloatArray, v0: FloatArray, plans: list[FloatArray]) -> VerificationReport:
        """The verifier's report on ``plans`` (each ``(K_i, 2, 7)``, held by :meth:`_held`), from
        the reference state ``(q0, v0)``, sampled ``substeps`` times a period. The dense references
        are padded to one length by holding their last sample (every plan ends at rest, so the
        padding changes no barrier)."""
        assert self._verifier is not None
        lengths = np.array([self._held_length(len(p)) for p in plans])  # at rest after each plan
        K = int(lengths.max())
        stack = np.empty((2, len(plans), 1 + K, 7))  # positions, velocities
        stack[0, :, 0], stack[1, :, 0] = q0, v0
        for i, p in enumerate(plans):
            stack[:, i, 1 : 1 + len(p)] = p.transpose(1, 0, 2)
            stack[0, i, 1 + len(p) :], stack[1, i, 1 + len(p) :] = p[-1, 0], 0.0
        batch = hermite_path(stack[0], stack[1], self._dt, self._n)  # (B, 1 + K n, 7)
        for i, k in enumerate(lengths):  # the padding after the held plan: its last sample, exactly
            batch[i, 1 + k * self._n :] = batch[i, k * self._n]
        return self._verifier.verify(batch, self._dt / self._n, qd0=np.broadcast_to(v0, (len(plans), 7)))

    def _contact_scores(self, rep: VerificationReport) -> FloatArray:
        """Per verified plan, how long it stays clear of contact: the time (s) of its first sample
        whose sphere cover touches an obstacle (``sdf < 0``; the collision margin ``delta_safe``
        already broken, which every best effort is, says nothing about how close contact is), or
        deeper than the start sample if that is in contact already; the plan's whole span if none.
        ``-inf`` if it breaks a joint, velocity or torque barrier anywhere (such a plan is never a
        best effort)."""
        sdf = rep.details.sdf  # (B, T), the cover's signed distance, before the margin
        other = np.min(np.stack([rep.barriers[n] for n in BARRIER_NAMES if n != "collision"]), axis=(0, 2))
        hit = sdf < np.minimum(sdf[:, :1], 0.0)
        span = (sdf.shape[1] - 1) * self._dt / self._n
        first = np.where(hit.any(axis=1), np.argmax(hit, axis=1) * self._dt / self._n, span)
        return np.where(other >= 0, first, -np.inf)

    def _project(
        self,
        q0: FloatArray,
        v0: FloatArray,
        q1: FloatArray,
        v1: FloatArray,
        configuration_unsafe: NDArray[np.bool_] | None = None,
    ) -> tuple[tuple[FloatArray, float] | None, str]:
        """Algorithm 1 on the candidate's waypoints; the projected segment end, rebuilt with its
        own stop and verified densely (with its smallest barrier), or None.
        ``configuration_unsafe`` ``(T,)``: where the candidate's (held) waypoints, ``q0`` first,
        are known to break the collision or joint barrier (see ``BatchVerifier.enforce``)."""
        assert self._verifier is not None
        cand = self._held(self._candidate(q1, v1))
        coarse = np.concatenate([q0[None], cand[:, 0]], axis=0)
        known = None
        if configuration_unsafe is not None and len(configuration_unsafe) == len(coarse):
            known = np.asarray(configuration_unsafe, dtype=bool)[None]
        res = self._verifier.enforce(coarse, self._dt, qd0=v0, fallback=False, configuration_unsafe=known)
        if res.ok[0]:  # the whole projected plan, e.g. a dodge of a moving obstacle
            alt = self._plan_from(res.q[0], float(res.dt[0]))
            ok, b = self._verify(q0, v0, alt)
            if ok:
                return (alt, b), res.solver_status
        if not res.projected[0]:
            return None, res.solver_status
        q1p = res.q[0, 1]
        # the projected target, then slower versions of it
        alts = [self._candidate(*self._shape(q0, v0, q0 + scale * (q1p - q0))) for scale in (1.0, 0.5, 0.25)]
        i, ok, b = self._verify_first(q0, v0, alts)
        return ((alts[i], b), res.solver_status) if ok else (None, res.solver_status)

    def _continue_committed(self, q0: FloatArray, v0: FloatArray) -> tuple[FloatArray, str | None, float]:
        """The committed plan's rest (its verified stop), re-verified now; an evasive or a bare
        stop if the scene has changed under it."""
        plan = self._plan
        if len(plan) == 0:
            plan = np.stack([q0, np.zeros(7)])[None]  # at rest: hold
        committed = self._verify_batch(q0, v0, [plan])
        if committed.safe[0]:
            return plan, None, float(committed.min_barrier.min())
        brake = self._stop(q0, v0) if np.any(v0) else np.stack([q0, np.zeros(7)])[None]
        dodge = None
        try:
            dodge = self._dodge(q0, v0, plan, committed.barriers["collision"][0])
            if dodge is not None and dodge[2] == math.inf:
                return dodge[0], "the committed stop became unsafe; dodge", dodge[1]
            if self.config.project:
                assert self._verifier is not None
                coarse = np.concatenate([q0[None], self._held(plan)[:, 0]], axis=0)
                res = self._verifier.enforce(coarse, self._dt, qd0=v0, fallback=False)
                if res.ok[0]:
                    alt = self._plan_from(res.q[0], float(res.dt[0]))
                    ok2, b2 = self._verify(q0, v0, alt)
                    if ok2:
                        return alt, "the committed stop became unsafe; evasive stop", b2
        except Exception as e:  # a solver failure must not reach the robot
            warnings.warn(f"CADPSafetyWrapper: evasive planning failed ({e}); braking", RuntimeWarning, stacklevel=3)
        rep = self._verify_batch(q0, v0, [brake])
        b3 = float(rep.min_barrier.min())
        if rep.safe[0]:
            return brake, "the committed stop became unsafe; braking from here", b3
        # Nothing verifies: an obstacle is predicted to reach the robot whatever it does within the
        # horizon. Once the brake's contact is imminent, take the plan that stays clear longest (the
        # next decision plans again from there); until then hold on: the predictions are renewed
        # every decision, and an unverified motion taken early can lead into a corner.
        t_brake = float(self._contact_scores(rep)[0])
        if dodge is not None and dodge[2] > t_brake and t_brake < _EVADE_WITHIN:
            return (
                dodge[0],
                (
                    "the committed stop became unsafe and no stop verified; evading "
                    f"(first predicted contact in {dodge[2]:.2f} s, braking: {t_brake:.2f} s)"
                ),
                dodge[1],
            )
        return brake, "the committed stop became unsafe and no stop verified; braking (unverified)", b3

    def _dodge(
        self, q0: FloatArray, v0: FloatArray, plan: FloatArray, collision: FloatArray
    ) -> tuple[FloatArray, float, float] | None:
        """Move out of the predicted collision: cruise for 1-12 decisions, then stop, along one of
        ``1 + 2 N`` joint-space directions: the collision barrier's gradient ``g`` at the first
        violated sample, and ``N = 12 + 14`` unit directions ``r_i``: 12 fixed quasi-random ones
        and the 14 tool directions of a cube's axes and diagonals mapped to the joints by damped
        least squares at ``q0``, each as ``r_i`` and blended ``g + r_i`` (running straight ahead of
        an obstacle that keeps coming is often not enough; stepping out of its path is, and near
        the tool, between two obstacles, only a few directions do). Each cruise length is one
        batched verification of every direction; the first safe plan (shortest cruise, ``g``
        first) wins. Returns ``(plan, min barrier, inf)``; if none is safe, the best effort:
        the plan whose first predicted collision comes latest among those that keep every other
        barrier, as ``(plan, min barrier, contact time in s)``; None if there is none.
        ``collision`` is the committed ``plan``'s collision barrier at its dense samples, as
        :meth:`_verify_batch` gave it."""
        assert self._verifier is not None and self._limits is not None
        dense = self._dense(q0, v0, self._held(plan))
        bad = np.flatnonzero(collision < 0)
        if bad.size == 0:
            return None
        k = int(bad[0])
        t = self._verifier.t0 + k * self._dt / self._n  # the scene's time of sample k
        _, g = self._barriers.collision_gradient(dense[k : k + 1], np.array([t]))
        norm = float(np.linalg.norm(g[0]))
        dirs = [g[0] / norm] if norm > 1e-9 else []
        J = tcp_jacobian(q0)  # (3, 7)
        tool = (J.T @ np.linalg.solve(J @ J.T + 0.05**2 * np.eye(3), _TOOL_DIRECTIONS.T)).T  # (14, 7)
        tool /= np.maximum(np.linalg.norm(tool, axis=1, keepdims=True), 1e-12)
        for r in (*_DODGE_DIRECTIONS, *tool):
            dirs.append(r)
            if dirs and norm > 1e-9:
                blend = dirs[0] + r
                dirs.append(blend / max(float(np.linalg.norm(blend)), 1e-12))
        D = np.stack(dirs)  # (N_d, 7)
        qa, va = np.repeat(q0[None], len(D), axis=0), np.repeat(v0[None], len(D), axis=0)
        heads: list[FloatArray] = []
        best: tuple[FloatArray, float, float] | None = None  # (plan, contact time, min barrier)
        for n_cruise in _DODGE_CRUISES:  # each cruise extends the previous one
            while len(heads) < n_cruise:
                qa, va = self._shape_batch(qa, va, qa + D * self._limits.v_max * self._dt)
                heads.append(np.stack([qa, va], axis=1))
            cruise = np.stack(heads, axis=1)  # (N_d, n_cruise, 2, 7)
            stops, n = self._stop_batch(qa, va)
            moving = np.any(va != 0, axis=1)
            alts = [np.concatenate([cruise[i], stops[i, : n[i]]]) if moving[i] else cruise[i] for i in range(len(D))]
            rep = self._verify_batch(q0, v0, alts)
            b = rep.min_barrier.min(axis=1)  # (N_d,)
            safe = np.flatnonzero(rep.safe)
            if safe.size:
                i = int(safe[0])
                return alts[i], float(b[i]), math.inf
            score = self._contact_scores(rep)
            i = int(np.argmax(score))
            if math.isfinite(score[i]) and (best is None or score[i] > best[1]):
                best = (alts[i], float(score[i]), float(b[i]))
        return None if best is None else (best[0], best[2], best[1])

    def _plan_from(self, q: FloatArray, dt: float) -> FloatArray:
        """Waypoints ``(T, 7)`` from the reference state at period ``dt`` (Algorithm 1's output) as
        a plan at the env's period: re-sampled, central-difference velocities, at rest at the end."""
        qs = resample(q, dt, self._dt) if abs(dt - self._dt) > 1e-12 else q
        v = np.gradient(qs, self._dt, axis=0)
        v[-1] = 0.0
        return np.stack([qs[1:], v[1:]], axis=1)

    def _cadp_info(
        self,
        intervened: bool,
        correction: float,
        fallback: str | None,
        status: str,
        min_barrier: float,
    ) -> dict[str, Any]:
        timed = self.config.report_timings
        return {
            "intervened": bool(intervened),
            "correction_norm": float(correction),
            "min_barrier": float(min_barrier),
            "verification_ms": self._timings["verification_ms"] if timed else None,
            "control_ms": self._timings["control_ms"] if timed else None,
            "fallback": fallback,
            "solver_status": status,
            "critical_keys": None if self._critical is None else [int(i) for i in self._critical],
            "critical_key_sdf": None if self._critical is None else self._critical_sdf,
        }


class _Timed:
    """A controller that adds up the time spent in it (ms)."""

    def __init__(self, inner: Controller) -> None:
        self.inner = inner
        self.ms = 0.0

    def reset(self) -> None:
        self.inner.reset()

    def __call__(
        self, t: float, q: FloatArray, qd: FloatArray, q_ref: FloatArray, qd_ref: FloatArray, qdd_ref: FloatArray
    ) -> FloatArray:
        t0 = time.perf_counter()
        out = self.inner(t, q, qd, q_ref, qd_ref, qdd_ref)
        self.ms += 1e3 * (time.perf_counter() - t0)
        return out
