r"""The constraint set that the barriers encode: margins, joint, velocity and torque limits.

Defaults (one place): ``delta_safe``, ``v_max`` and ``a_max`` from the paper's Table I; joint
position and torque limits from franka_description ``robots/fr3/joint_limits.yaml`` (via
:mod:`cadp_gym.robot.fr3`). The safe set of a waypoint ``(q, qd, qdd)`` at time ``t`` is

.. math::
    B_{col} = \mathrm{SDF}(q, t) - \delta_{safe} \ge 0, \quad
    B_{joint} = \min_j \min(q_j - q^{min}_j, q^{max}_j - q_j) - m_q \ge 0,

.. math::
    B_{vel} = \min\left(v_{max}(q)^2 - \lVert \dot q \rVert^2,\
    \min_j (\dot q^{max\,2}_j - \dot q_j^2)\right) \ge 0, \quad
    B_{dyn} = \min_j \left(\tau^{max\,2}_j - \tau_j^2\right) \ge 0, \quad
    \tau = M(q)\ddot q + C(q, \dot q)\dot q + g(q) + D \dot q,

with :math:`D` the joint damping that the controller compensates, and
where :math:`v_{max}(q)` is ``v_max``, lowered inside any speed zone that contains the tool centre
point. Accelerations above ``a_max`` (infinity norm) are not unsafe by themselves: they are what
the time scaling of Algorithm 1's stage 4 removes.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cadp_gym.robot import fr3

__all__ = ["SafetyLimits", "SpeedLimitZone"]

FloatArray = NDArray[np.float64]


def _frozen_vector(value: ArrayLike, name: str) -> FloatArray:
    a = np.array(value, dtype=np.float64).reshape(-1)
    if a.shape != (fr3.NUM_JOINTS,) or not np.all(np.isfinite(a)):
        raise ValueError(f"SafetyLimits.{name} must be {fr3.NUM_JOINTS} finite numbers, got {value!r}")
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class SpeedLimitZone:
    """An axis-aligned box (centre, half extents, m) in which ``|qdot| <= v_max`` (rad/s) while the
    tool centre point is inside it (the narrow passage's slow zone)."""

    center: tuple[float, float, float]
    half_extents: tuple[float, float, float]
    v_max: float

    def contains(self, points: FloatArray) -> NDArray[np.bool_]:
        """``(..., 3)`` -> ``(...)``."""
        d = np.abs(np.asarray(points) - np.asarray(self.center))
        return np.all(d <= np.asarray(self.half_extents), axis=-1)


@dataclass(frozen=True, eq=False)
class SafetyLimits:
    """Margins and limits of the four barriers, validated on construction.

    Attributes:
        delta_safe: clearance (m) demanded from every obstacle and the table (Table I: 0.05).
        v_max: bound (rad/s) on the Euclidean norm of the joint velocity (Table I: 1.0).
        a_max: bound (rad/s^2) on the infinity norm of the joint acceleration, enforced by time
            scaling (Table I: 2.0).
        q_min, q_max: joint position limits (rad), ``(7,)``.
        tau_max: per-joint torque limits (N m), ``(7,)``.
        qd_max: per-joint velocity limits (rad/s), ``(7,)``, checked next to ``v_max``.
        joint_margin: extra distance (rad) kept from the joint limits.
        check_table: whether the table top (the scene's half-space) is an obstacle for the links
            above the base.
        speed_zones: boxes with a lower ``v_max`` while the tool centre point is inside.
    """

    delta_safe: float = 0.05
    v_max: float = 1.0
    a_max: float = 2.0
    q_min: FloatArray = field(default_factory=lambda: fr3.Q_MIN.copy())
    q_max: FloatArray = field(default_factory=lambda: fr3.Q_MAX.copy())
    tau_max: FloatArray = field(default_factory=lambda: fr3.TAU_MAX.copy())
    qd_max: FloatArray = field(default_factory=lambda: fr3.QD_MAX.copy())
    joint_margin: float = 0.0
    check_table: bool = True
    speed_zones: tuple[SpeedLimitZone, ...] = ()

    def __post_init__(self) -> None:
        for name in ("delta_safe", "v_max", "a_max", "joint_margin"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
                raise ValueError(f"SafetyLimits.{name} must be a finite number, got {v!r}")
            object.__setattr__(self, name, float(v))
        if self.delta_safe < 0 or self.joint_margin < 0:
            raise ValueError("SafetyLimits.delta_safe and joint_margin must be >= 0")
        if self.v_max <= 0 or self.a_max <= 0:
            raise ValueError("SafetyLimits.v_max and a_max must be > 0")
        for name in ("q_min", "q_max", "tau_max", "qd_max"):
            object.__setattr__(self, name, _frozen_vector(getattr(self, name), name))
        if np.any(self.q_max - self.q_min <= 2 * self.joint_margin):
            raise ValueError("SafetyLimits: q_max - q_min must exceed 2 * joint_margin for every joint")
        if np.any(self.tau_max <= 0) or np.any(self.qd_max <= 0):
            raise ValueError("SafetyLimits.tau_max and qd_max must be > 0")
        zones = tuple(self.speed_zones)
        for z in zones:
            if not isinstance(z, SpeedLimitZone) or not z.v_max > 0:
                raise ValueError(f"SafetyLimits.speed_zones must hold SpeedLimitZone with v_max > 0, got {z!r}")
        object.__setattr__(self, "speed_zones", zones)

    def replace(self, **changes: Any) -> SafetyLimits:
        """A validated copy with ``changes`` (unknown names raise ``TypeError``)."""
        return dataclasses.replace(self, **changes)

    def speed_limit(self, tcp: FloatArray) -> FloatArray:
        """``v_max`` at tool-centre-point positions ``(..., 3)`` -> ``(...)``."""
        v = np.full(np.shape(tcp)[:-1], self.v_max)
        for z in self.speed_zones:
            v = np.where(z.contains(tcp), np.minimum(v, z.v_max), v)
        return v
