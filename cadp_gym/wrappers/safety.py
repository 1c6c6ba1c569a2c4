"""``CADPSafetyWrapper``: any agent's actions, executed only along verified plans.

The wrapper is the gymnasium adapter of :class:`cadp_gym.safety.shield.Shield`, which holds the
invariant (every executed segment is the head of a verified plan that ends at rest). It has four
jobs: decode the action into a joint target (:mod:`cadp_gym.envs.actions`), call the shield with
the scene the observation shows (:mod:`cadp_gym.scene.observation`), drive the env through its
:class:`~cadp_gym.wrappers.port.SafetyPort` (the shield's segment, the wrapper's controller), and
build ``info["cadp"]``.

A NaN/inf action never reaches the robot: the step continues the committed plan, with a
``RuntimeWarning`` and the reason in ``info["cadp"]["fallback"]``; a wrong shape or a
non-numeric action raises :class:`~cadp_gym.exceptions.InvalidActionError` (a ``ValueError``),
as the env does. The wrapper reads the obstacles from the observations it sees, so it must wrap
the env (or wrappers that leave the observations as they are, such as ``gym.make``'s own): over an
observation wrapper (``FlattenObservation``, ``TimeAwareObservation``) it raises
:class:`~cadp_gym.exceptions.WrapperOrderError` at construction; put those outside it.
"""

from __future__ import annotations

import time
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike, NDArray

from cadp_gym.envs.actions import chunk_waypoints, decode_action
from cadp_gym.exceptions import InvalidActionError, StartInCollisionError, WrapperOrderError
from cadp_gym.safety.barriers import Barriers
from cadp_gym.safety.clf_cbf_qp import CLFCBFQP
from cadp_gym.safety.control import Controller
from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.keyconfig import KeyConfigurations
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel
from cadp_gym.safety.sequential import SequentialVerifier
from cadp_gym.safety.shield import PROJECTION, Decision, Shield, ShieldConfig
from cadp_gym.safety.smc import SlidingModeController
from cadp_gym.safety.unified_smc import UnifiedSlidingMode
from cadp_gym.safety.verify import BatchVerifier, Verifier
from cadp_gym.scene.observation import scene_from_observation
from cadp_gym.wrappers.config import CONTROLLERS, WrapperConfig, make_controller
from cadp_gym.wrappers.port import SafetyPort, check_port

__all__ = ["CONTROLLERS", "CADPSafetyWrapper", "WrapperConfig", "scene_from_observation"]

FloatArray = NDArray[np.float64]


class CADPSafetyWrapper(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """Wrap a cadp_gym FR3 env so that no action can make it collide or violate a limit.

    Same observation and action spaces as the wrapped env; ``info["cadp"]`` reports what the
    safety layer did (see :meth:`step`). The wrapper's controller runs the env's control ticks
    during the wrapper's steps only: the env itself, stepped directly, steps as it did before it
    was wrapped. :attr:`last_timings` holds the wall-clock cost of the last step, which ``info``
    carries only with ``WrapperConfig(report_timings=True)`` (the default ``info`` is
    deterministic).

    Raises:
        TypeError: the env lacks the :class:`~cadp_gym.wrappers.port.SafetyPort` (the message
            names the missing members), or ``config`` is not a :class:`WrapperConfig`.
        cadp_gym.exceptions.StartInCollisionError: from :meth:`reset`, a start whose collision
            cover touches an obstacle (no motion from it can be verified); a start inside the
            margins but clear of that is accepted and left by motions that go no deeper.
    """

    def __init__(self, env: gym.Env[Any, Any], config: WrapperConfig | None = None) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, config=config)
        gym.Wrapper.__init__(self, env)
        self._port: SafetyPort = check_port(env.unwrapped, "CADPSafetyWrapper")
        if env.observation_space != env.unwrapped.observation_space:
            raise WrapperOrderError(
                "CADPSafetyWrapper reads the obstacles from the env's own observations, but "
                f"{env} changes them; wrap the cadp_gym env first and put observation wrappers "
                "around CADPSafetyWrapper"
            )
        self.config = WrapperConfig() if config is None else config
        if not isinstance(self.config, WrapperConfig):
            raise TypeError(f"config must be a WrapperConfig, got {type(config).__name__}")
        c = self._port.config
        self._shield_config = ShieldConfig(
            dt=c.dt,
            substeps=self.config.substeps,
            horizon=self.config.horizon,
            project=self.config.project,
            deadlock=self.config.resolved_deadlock(c.action_mode),
            detour=self.config.detour,
            obstacles=self.config.obstacles,
        )
        self.controller: Controller = make_controller(self.config, 1.0 / c.control_freq)
        self._shield: Shield | None = None
        self._keys: FloatArray | None = None  # (K, 7), see set_key_configurations
        self._n_critical = 4
        self._obs: dict[str, NDArray[Any]] = {}
        self._timings = {"verification_ms": 0.0, "control_ms": 0.0}

    @property
    def shield(self) -> Shield | None:
        """The shield of the current episode (None before the first reset)."""
        return self._shield

    @property
    def planned_limits(self) -> SafetyLimits | None:
        """The limits the shield verifies every plan against in the current episode (the env's,
        with the wrapper's margins and headroom, and each speed zone's ladder,
        :meth:`WrapperConfig.zone_ladder`), None before the first reset. An agent that times its
        own plans to these (rather than to the env's) has them run as planned."""
        return None if self._shield is None else self._shield.limits

    @property
    def verifier(self) -> Verifier | None:
        """The shield's verifier: its scene holds the obstacles of the last observation that
        changed it, its ``t0`` the time since (see :meth:`Shield.observe`)."""
        return None if self._shield is None else self._shield.verifier

    @property
    def last_timings(self) -> dict[str, float]:
        """The wall-clock cost of the last step (ms; zeros after a reset), always measured:
        ``verification_ms`` from the action's arrival to the plan handed to the env (the scene
        update, the verification and whatever projection, slowing or fallback the step needed)
        and ``control_ms`` the time spent in the wrapper's controller during the env's physics
        steps. A new dict at every call."""
        return dict(self._timings)

    def set_key_configurations(self, keys: KeyConfigurations | ArrayLike | None, n_critical: int = 4) -> None:
        r"""Key configurations :math:`\bar q^k` ``(K, 7)`` (e.g. a CADP policy's, ``policy.keys``)
        for the rest of this wrapper's life; None removes them. The shield encodes every observed
        scene at them (:meth:`Shield.set_key_configurations`) and the ``n_critical`` closest go to
        a controller that takes them (``set_key_configurations``: the ``"unified_smc"``
        controller). ``info["cadp"]["critical_keys"]`` lists their indices (closest first) and
        ``critical_key_sdf`` the smallest distance (m).

        Raises:
            ValueError: keys not finite ``(K, 7)``, or ``n_critical < 1``.
        """
        q = keys.q if isinstance(keys, KeyConfigurations) else keys
        self._keys, self._n_critical = Shield.check_keys(q, n_critical), n_critical
        if self._shield is not None:
            self._shield.set_key_configurations(self._keys, n_critical)
            self._hand_keys()

    @property
    def critical_key_configurations(self) -> FloatArray | None:
        """The critical key configurations ``(n, 7)`` of the current scene, closest first (None
        without key configurations or before the first reset)."""
        return None if self._shield is None else self._shield.critical_key_configurations

    def _hand_keys(self) -> None:
        take = getattr(self.controller, "set_key_configurations", None)
        if take is not None and self._shield is not None:
            take(self._shield.critical_key_configurations)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        port, cfg = self._port, self.config
        base = port.safety_limits
        limits = cfg.planned_limits(base, 1.0 / port.config.control_freq).replace(
            delta_safe=max(base.delta_safe, cfg.min_clearance), joint_margin=cfg.joint_margin
        )
        make = BatchVerifier if cfg.verifier == "batch" else SequentialVerifier
        scene = scene_from_observation(obs, port.table_height)
        model = RobotModel.fr3(sphere_eps=float(port.config.sphere_eps))
        verifier = make(scene, limits, model=model, t0=0.0, projection=PROJECTION)
        self._shield = shield = Shield(verifier, limits, self._shield_config, t=port.time)
        self._check_start(Barriers(model, ObstacleField(scene), limits), np.asarray(obs["qpos"], dtype=np.float64))
        shield.set_key_configurations(self._keys, self._n_critical)
        self.controller.reset()
        if isinstance(self.controller, SlidingModeController):
            self.controller.set_limits(base)
        if isinstance(self.controller, CLFCBFQP | UnifiedSlidingMode):
            self.controller.set_scene(shield.barriers, port.time)
        self._hand_keys()
        self._obs = obs
        self._timings = {"verification_ms": 0.0, "control_ms": 0.0}
        info["cadp"] = self._cadp_info(None, 0.0)
        return obs, info

    @staticmethod
    def _check_start(observed: Barriers, q: FloatArray) -> None:
        """A start the wrapper could never leave is refused: its sphere cover touching an obstacle
        as observed (``observed``: the observed scene's barriers, not grown by an obstacle model;
        the env accepts the start when the true geometry does not touch). A start inside the
        margins but clear of that is left by any motion that goes no deeper (the barrier floors)."""
        sdf = float(observed.sdf(q[None], 0.0)[0][0])
        if sdf <= 0.0:
            raise StartInCollisionError(
                f"start configuration {q.tolist()} puts the safety layer's collision cover {-sdf:.4f} m into "
                "an obstacle: no motion from it can be verified (move the start clear of the obstacles)"
            )

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """The env's step along the shield's plan. ``info["cadp"]``:

        * ``intervened``: the action was not executed as asked (slowed, projected, or replaced
          by the committed plan);
        * ``correction_norm``: ``||q1 - q_asked||`` (rad), the executed segment end against the
          target the action asks for; it can be non-zero without an intervention, since even a
          verified action's segment is shaped into the velocity and acceleration limits;
        * ``min_barrier``: the smallest barrier value of the executed plan (NaN after reset);
        * ``fallback``: None, or why the committed plan (or a stop) ran instead of the action;
        * ``solver_status``: ``"not needed"``, ``"slowed"``, ``"sidestep"``, ``"detour"``,
          ``"shaped"`` (an agent's whole plan, in the ``chunk`` mode, did not verify, and its first
          waypoint ran as a shaped step instead) or the projection solver's status;
        * ``verification_ms``, ``control_ms``: :attr:`last_timings`' with
          ``WrapperConfig(report_timings=True)``, else None;
        * ``critical_keys``, ``critical_key_sdf``: see :meth:`set_key_configurations`;
        * ``detour``: None, or what the deadlock resolution did (``WrapperConfig.deadlock``):
          ``"taken: ..."``, ``"continuing: ..."``, ``"ended: ..."`` or ``"refused: ..."``;
        * ``reanchored``: the measured arm was farther than ``WrapperConfig.reanchor_tolerance``
          from its reference (pushed off it), and the reference was put at rest where the arm is;
        * ``contact_unavoidable``: no stop verified against the obstacle model
          (``WrapperConfig.obstacles``): an obstacle is predicted to reach the arm whatever it
          does, and the arm brakes (or evades, moving away) unverified; ``fallback`` says which.
        """
        port, shield = self._port, self._shield
        if shield is None:
            raise RuntimeError("call reset() before step()")
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise InvalidActionError(f"action must be numeric with shape {self.env.action_space.shape}: {e}") from e
        if a.shape != self.env.action_space.shape:
            raise InvalidActionError(f"action must have shape {self.env.action_space.shape}, got {a.shape}")
        tic = time.perf_counter()
        if shield.observe(scene_from_observation(self._obs, port.table_height), port.time):
            self._hand_keys()
        q0, v0 = port.reference_state
        reanchored = self._reanchor(q0)
        if reanchored:
            q0, v0 = port.reference_state
        finite = bool(np.all(np.isfinite(a)))
        target = decode_action(np.clip(a, -1.0, 1.0), q0, port.config).q if finite else np.full(7, np.nan)
        ahead = None  # a chunk's waypoints after the target: the agent's own plan is a candidate
        if finite and a.ndim == 2 and len(a) > 1 and self.config.agent_plans:
            ahead = chunk_waypoints(np.clip(a[1:], -1.0, 1.0))
        decision = shield.decide(q0, v0, target, ahead)
        if isinstance(self.controller, CLFCBFQP):
            self.controller.set_scene(shield.barriers, shield.scene_time)
        elif isinstance(self.controller, UnifiedSlidingMode):
            self.controller.set_scene(shield.barriers, shield.scene_time, now=port.time)
        verification_ms = 1e3 * (time.perf_counter() - tic)
        q1, v1 = decision.segment
        correction = float(np.linalg.norm(q1 - target)) if finite else 0.0
        port.override_segment(q1, v1)
        timed, before = _Timed(self.controller), port.controller
        port.controller = timed
        try:
            obs, reward, terminated, truncated, info = self.env.step(
                np.where(np.isfinite(a), a, 0.0).astype(np.float32)
            )
        finally:
            port.controller = before
        self._obs = obs
        self._timings = {"verification_ms": float(verification_ms), "control_ms": float(timed.ms)}
        info["cadp"] = self._cadp_info(decision, correction, reanchored)
        return obs, float(reward), terminated, truncated, info

    def _reanchor(self, q_ref: FloatArray) -> bool:
        """Where the measured arm is farther than ``WrapperConfig.reanchor_tolerance`` from its
        reference (pushed off it: the shield's plans no longer describe the arm), the reference is
        put at rest at the measured configuration and the committed plan restarts there; without
        it the controller would pull the arm back into what pushed it. Whether it did."""
        tol = self.config.reanchor_tolerance
        q = np.asarray(self._obs["qpos"], dtype=np.float64)
        if tol is None or not np.all(np.isfinite(q)) or float(np.max(np.abs(q - q_ref))) <= tol:
            return False
        assert self._shield is not None
        self._port.reanchor_reference(q)
        self._shield.commit(np.zeros((0, 2, 7)))
        return True

    def _cadp_info(self, d: Decision | None, correction: float, reanchored: bool = False) -> dict[str, Any]:
        timed = self.config.report_timings
        assert self._shield is not None
        crit = self._shield.critical_keys
        return {
            "intervened": False if d is None else d.intervened,
            "correction_norm": float(correction),
            "min_barrier": float("nan") if d is None else d.min_barrier,
            "verification_ms": self._timings["verification_ms"] if timed else None,
            "control_ms": self._timings["control_ms"] if timed else None,
            "fallback": None if d is None else d.fallback,
            "solver_status": "not needed" if d is None else d.solver_status,
            "critical_keys": None if crit is None else [int(i) for i in crit],
            "critical_key_sdf": None if crit is None else self._shield.critical_key_sdf,
            "detour": None if d is None else d.detour,
            "contact_unavoidable": False if d is None else d.contact_unavoidable,
            "reanchored": bool(reanchored),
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
