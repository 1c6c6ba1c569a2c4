"""The configuration of :class:`~cadp_gym.wrappers.CADPSafetyWrapper` and its controllers by name.

:data:`CONTROLLERS` is the one list of the controller names (the wrapper's ``controller`` choices,
``python -m benchmarks.evaluate --controller``); :func:`make_controller` builds one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import numpy as np

from cadp_gym.safety.clf_cbf_qp import CLFCBFQP
from cadp_gym.safety.control import ComputedTorque, Controller
from cadp_gym.safety.detour import DetourConfig
from cadp_gym.safety.limits import SafetyLimits, SpeedLimitZone
from cadp_gym.safety.obstacle_model import ObstacleModel
from cadp_gym.safety.shield_config import DeadlockMode
from cadp_gym.safety.smc import SlidingModeController, SMCConfig, fr3_velocity_kick, zone_growth_bound
from cadp_gym.safety.unified_smc import UnifiedSlidingMode

__all__ = ["CONTROLLERS", "ControllerName", "VerifierName", "WrapperConfig", "make_controller"]

ControllerName = Literal["smc", "clf_cbf_qp", "nominal", "unified_smc"]
CONTROLLERS: tuple[str, ...] = get_args(ControllerName)  # WrapperConfig.controller's choices
VerifierName = Literal["batch", "sequential"]
_V_FLOOR = 1e-3  # rad/s: a planned speed limit the disturbance's kick has used up (the plans stop)


@dataclass(frozen=True)
class WrapperConfig:
    """Margins, resolution and controller of :class:`CADPSafetyWrapper`.

    ``min_clearance`` (m) is the collision margin where the env's ``delta_safe`` is smaller (the
    narrow passage uses 0): the tracking error's share. The measured arm stays within 0.2 mm of
    its reference without faults, 1.8 mm with the link masses 20 % off, 0.5 mm under a 3 N m
    torque disturbance (the narrow passage, PPO, 20 episodes each); 5 mm once let the arm touch the
    slot (link masses -20 %), from the controller's speed-zone lag that :meth:`zone_margin` now
    removes, not from the margin. The slot's goals clear its walls by only 2-8 mm of the sphere
    cover, so the margin decides how close a wrapped arm gets to them; ``joint_margin`` (rad) keeps
    the plan off the joint limits; ``torque_headroom`` and ``velocity_headroom`` scale the limits
    the plan is verified against, leaving the rest to the controller's feedback and to the
    tracking error.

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
    The plans keep each speed zone's limit beyond the zone as far as the controller would apply it
    to the measured arm (the tracking tube plus how far the controller looks ahead, which grows
    with the arm's speed), so that the controller never holds an arm to a zone's speed that its
    verified reference does not keep: a ladder of ``zone_steps`` nested zones round each zone,
    the slower the nearer (:meth:`zone_ladder`).

    ``deadlock``: what the wrapper does when an agent keeps pushing at an obstacle and the arm
    makes no progress. ``"detour"``: where the asked step does not verify, it first tries the step
    with the arm moved off the obstacle in the tool's null space (a sidestep); after
    ``detour.window`` decisions of push without progress it looks for a verified detour around
    what blocks it, towards where the agent's own targets head (never the env's goal): a path
    planned by OMPL to that point (``detour.search``, :mod:`cadp_gym.safety.detour_search`), run
    until the way there is open (``detour.search_decisions`` decisions at most), and where none
    verifies a local move round the obstacle for up to two legs of ``detour.max_decisions``
    decisions; the agent's targets then take over again; ``info["cadp"]["detour"]`` says
    when one was taken, refused or ended, and why (:mod:`cadp_gym.safety.detour`). ``"hold"``:
    keep the arm where the barriers stop it, as a plain safety filter does. ``"auto"`` (the
    default): ``"detour"`` for an env in the ``joint_delta`` action mode (an agent that steps),
    ``"hold"`` in the ``chunk`` mode (an agent that hands whole plans re-plans itself, and a
    detour would leave its plan).

    ``obstacles``: the obstacle model the plans are verified against
    (:class:`~cadp_gym.safety.obstacle_model.ObstacleModel`). The default,
    ``"constant_velocity"``, predicts each obstacle from its last observation at the velocity it
    was observed with (the scenarios' contract); ``"bounded_speed"`` with ``speed`` lets every
    obstacle observed moving go anywhere at up to that speed, so that the arm is at rest before
    any obstacle that keeps to the bound can reach it, whatever the obstacle does. ``latency``,
    ``noise`` and ``memory`` allow for late, noisy and dropped observations.

    ``agent_plans``: in the ``chunk`` mode the agent's whole chunk (its plan) is verified before
    the shaped step towards its first waypoint, and runs as planned where it verifies (then its
    first 10 and 3 waypoints, each followed by a stop); ``False`` uses the first waypoint only,
    as a stepping agent's target.
    """

    controller: ControllerName = "smc"
    min_clearance: float = 0.005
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
    # when an agent keeps pushing and the arm makes no progress: "detour" (a verified way around,
    # cadp_gym.safety.detour) or "hold" (stay where the barriers stop it); see the class docstring
    deadlock: DeadlockMode | Literal["auto"] = "auto"
    # an agent that hands whole plans (the "chunk" action mode): its own plan, ending at rest, is
    # verified before the shaped step and executed as planned where it is safe (False: the first
    # waypoint only, shaped and stopped along its tangent)
    agent_plans: bool = True
    detour: DetourConfig = field(default_factory=DetourConfig)
    # what the shield assumes the obstacles do between observations (constant velocity, or any
    # motion up to a speed bound), and the observations' latency, noise and drop-outs it allows for
    obstacles: ObstacleModel = field(default_factory=ObstacleModel)
    # rad: when the measured arm is this far from its reference (an obstacle has pushed it; the
    # tracking error is under 2 mm without such a push, faults included), the reference is put at
    # rest where the arm is and the committed plan restarts there (None: never)
    reanchor_tolerance: float | None = 0.05
    # the nested zones the plans keep round each speed zone (zone_ladder; 1: one zone at the zone's
    # speed grown by the most the controller can grow it, the layer of 2026-12-24)
    zone_steps: int = 4

    def __post_init__(self) -> None:
        if not isinstance(self.obstacles, ObstacleModel):
            raise TypeError(f"WrapperConfig.obstacles must be an ObstacleModel, got {type(self.obstacles).__name__}")
        if self.verifier not in get_args(VerifierName):
            raise ValueError(f"WrapperConfig.verifier must be one of {get_args(VerifierName)}, got {self.verifier!r}")
        if self.deadlock not in ("auto", *get_args(DeadlockMode)):
            raise ValueError(
                f"WrapperConfig.deadlock must be 'auto' or one of {get_args(DeadlockMode)}, got {self.deadlock!r}"
            )
        if self.controller not in CONTROLLERS:
            raise ValueError(f"WrapperConfig.controller must be one of {CONTROLLERS}, got {self.controller!r}")
        if not (0 < self.torque_headroom <= 1 and 0 < self.velocity_headroom <= 1):
            raise ValueError("WrapperConfig.torque_headroom and velocity_headroom must lie in (0, 1]")
        if self.reanchor_tolerance is not None and not self.reanchor_tolerance > 0:
            raise ValueError(f"WrapperConfig.reanchor_tolerance must be None or > 0, got {self.reanchor_tolerance!r}")
        if self.min_clearance < 0 or self.joint_margin < 0 or self.substeps < 1:
            raise ValueError("WrapperConfig: min_clearance, joint_margin >= 0 and substeps >= 1")
        if isinstance(self.zone_steps, bool) or not isinstance(self.zone_steps, int) or self.zone_steps < 1:
            raise ValueError(f"WrapperConfig.zone_steps must be an int >= 1, got {self.zone_steps!r}")
        if not self.disturbance_bound >= 0:
            raise ValueError(f"WrapperConfig.disturbance_bound must be >= 0, got {self.disturbance_bound!r}")

    def resolved_deadlock(self, action_mode: str) -> DeadlockMode:
        """The deadlock mode for an env in ``action_mode`` (``"auto"`` resolved; class docstring)."""
        if self.deadlock == "auto":
            return "hold" if action_mode == "chunk" else "detour"
        return self.deadlock

    def planned_limits(self, base: SafetyLimits, dt_control: float) -> SafetyLimits:
        """``base`` with the velocity and torque limits the plans are verified against, and each
        speed zone replaced by its :meth:`zone_ladder`; the margins as ``base``'s otherwise."""
        kick = self._kick(dt_control)
        h = self.velocity_headroom
        return base.replace(
            v_max=self._planned_speed(base.v_max, kick),
            qd_max=np.maximum(h * (base.qd_max - kick), _V_FLOOR),
            tau_max=np.maximum(self.torque_headroom * base.tau_max - self.disturbance_bound, 1e-3),
            speed_zones=tuple(
                SpeedLimitZone(z.center, tuple(float(e) + grow for e in z.half_extents), v)  # type: ignore[arg-type]
                for z in base.speed_zones
                for grow, v in self.zone_ladder(base, z, dt_control)
            ),
        )

    def zone_ladder(self, base: SafetyLimits, zone: SpeedLimitZone, dt_control: float) -> list[tuple[float, float]]:
        r"""The nested zones the plans keep round ``zone`` of ``base``: ``(grow, v)`` pairs, the
        zone's box grown by ``grow`` (m) with the speed limit ``v`` (rad/s), innermost first.

        The ``"smc"`` controller holds the measured arm to a zone's speed wherever its tool centre
        point lies within :math:`2\,dt\,L\,\lVert\dot q\rVert_1` of the zone
        (:meth:`~cadp_gym.safety.smc.SlidingModeController.speed_limit`: a zone entered during the
        next tick already counts), and the measured arm lies within the tracking tube ``tube`` (the
        collision margin, ``max(delta_safe, min_clearance)``) of its reference. With the planned
        speeds :math:`v_0 < v_1 < \dots < v_K` (:math:`v_0` the zone's planned speed, :math:`v_K`
        the planned ``v_max``, evenly spaced, :math:`K` = ``zone_steps``), zone :math:`k < K` keeps
        :math:`v_k` out to ``tube`` + :func:`~cadp_gym.safety.smc.zone_growth_bound` at
        :math:`v_{k+1} / h + \kappa` (the reference's speed there with the slack of the velocity
        headroom ``h`` and the disturbance's kick :math:`\kappa`: the measured arm's speed). A
        reference that runs faster than :math:`v_0`, at :math:`s \in (v_k, v_{k+1}]`, is outside
        zone :math:`k`, so the measured arm is farther from the zone than the controller's growth
        at that speed: it is never held below its reference's speed. ``zone_steps = 1`` is the
        single zone at :math:`v_0` grown as far as the controller can grow it at ``v_max``; more
        steps let a plan that runs beside a zone keep its speed nearer to it. Without the margin a plan running
        at full speed just outside a zone met a controller that held the arm to the zone's speed:
        the arm fell up to 0.12 rad behind its verified reference (the narrow passage, PPO, seed 3).
        """
        kick = self._kick(dt_control)
        top = self._planned_speed(base.v_max, kick)
        v0 = min(self._planned_speed(zone.v_max, kick), top)
        k = self.zone_steps
        levels = [v0 + (top - v0) * i / k for i in range(k + 1)]
        return [(self._rung_grow(base, levels[i + 1], kick, dt_control), levels[i]) for i in range(k)]

    def zone_margin(self, base: SafetyLimits, dt_control: float) -> float:
        """m: the farthest the plans keep any part of a speed zone's ladder beyond the zone
        (:meth:`zone_ladder`'s outermost ``grow``): the tracking tube plus the most the ``"smc"``
        controller's velocity barrier grows a zone round the measured tool centre point at
        ``v_max`` (:func:`~cadp_gym.safety.smc.zone_growth_bound`; 21 mm at 1 rad/s and 250 Hz)."""
        kick = self._kick(dt_control)
        return self._rung_grow(base, self._planned_speed(base.v_max, kick), kick, dt_control)

    def _kick(self, dt_control: float) -> float:
        """rad/s: the most the designed disturbance changes the velocity within one control tick."""
        return fr3_velocity_kick(float(self.disturbance_bound), float(dt_control))

    def _planned_speed(self, v: float, kick: float) -> float:
        """A speed limit ``v`` (rad/s) as the plans keep it: ``headroom (v - kick)``, at least the floor."""
        return max(self.velocity_headroom * (float(v) - kick), _V_FLOOR)

    def _rung_grow(self, base: SafetyLimits, v_next: float, kick: float, dt_control: float) -> float:
        """m: how far beyond a zone a ladder's rung reaches whose next rung runs at ``v_next``: the
        tracking tube plus the controller's look-ahead at the measured arm's speed there
        (:meth:`zone_ladder`)."""
        tube = max(float(base.delta_safe), float(self.min_clearance))
        speed = min(v_next / self.velocity_headroom + kick, float(base.v_max))
        return tube + zone_growth_bound(speed, float(dt_control))


def make_controller(config: WrapperConfig, dt: float) -> Controller:
    """The controller ``config.controller`` names, with ``config.controller_kwargs``, for the
    control period ``dt`` (s)."""
    kw = config.controller_kwargs
    name = config.controller
    if name == "smc":
        smc = dict(kw)
        smc.setdefault("config", SMCConfig(disturbance_bound=config.disturbance_bound, dt=dt))
        return SlidingModeController(**smc)
    if name == "nominal":
        return ComputedTorque(**kw)
    if name == "unified_smc":
        return UnifiedSlidingMode(**{"control_period": dt, **kw})
    return CLFCBFQP(**kw)
