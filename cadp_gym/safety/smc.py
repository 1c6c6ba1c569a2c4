r"""Sliding-mode tracking of a verified reference: the default controller, whose guarantee holds.

With the tracking error :math:`e = q - q_r` and a gain :math:`\Lambda = \lambda I`, the sliding
variable is the vector :math:`\sigma = \dot e + \Lambda e` (one per joint). The law

.. math::
    \ddot q_{cmd} = \ddot q_r - \Lambda \dot e - k_\sigma \sigma - K \circ \mathrm{sat}(\sigma / \Phi),
    \qquad \tau = \hat M(q)\,\ddot q_{cmd} + \hat h(q, \dot q),
    \qquad \mathrm{sat}(x) = \min(1, \max(-1, x))

(element-wise, ``K`` and ``Phi`` per joint, below) with the nominal model's :math:`\hat M, \hat h`
(Pinocchio; :math:`h = C\dot q + g + D\dot q`) gives, for the true plant :math:`M \ddot q + h = \tau
+ d`, the closed loop :math:`\dot\sigma = -k_\sigma\sigma - K \circ \mathrm{sat}(\sigma/\Phi) +
\Delta`, where :math:`\Delta = M^{-1}(d + (\hat M - M)\ddot q_{cmd} + \hat h - h)` gathers
disturbance and model error. If :math:`|\Delta_i| \le \Delta_{max,i} < K_i`:

1. *finite-time reaching*: outside the boundary layer, :math:`\sigma_i\dot\sigma_i \le
   -(K_i - \Delta_{max,i})|\sigma_i|`, so each :math:`|\sigma_i|` reaches :math:`\Phi_i` within
   :math:`t_r \le (|\sigma_i(0)| - \Phi_i) / (K_i - \Delta_{max,i})`;
2. *exponential tracking*: once :math:`|\sigma_i| \le \Phi_i`, :math:`\dot e = -\lambda e + \sigma`
   gives :math:`|e_i(t)| \le |e_i(t_0)| e^{-\lambda (t - t_0)} + \Phi_i / \lambda`;
3. *safety*: the robot stays within that tube around its reference, and the reference was verified
   with the margin ``delta_safe`` (the wrapper's), so every barrier stays non-negative as long as the
   tube's task-space radius (at most the sum over joints of the lever arm times
   :math:`\Phi_i/\lambda` plus the decaying term) is below the margin;
4. *robustness*: items 1-3 hold for every disturbance with :math:`\Delta_{max,i} < K_i`.

**The gain from the disturbance bound.** A torque disturbance with :math:`|d_j| \le d_{max}`
(N m, ``disturbance_bound``) accelerates joint :math:`i` by at most :math:`(|M^{-1}|\,d_{max}
\mathbf 1)_i` (rad/s^2; :math:`|M^{-1}|` element-wise), so the switching gain is, per joint and
tick,

.. math:: K_i = K + (|\hat M^{-1}(q)|\, d_{max} \mathbf 1)_i ,

and the robustness condition :math:`\Delta_{max,i} < K_i` holds for every such disturbance plus a
model error below ``K`` (rad/s^2). On the FR3 the wrist's small inertia (armature 0.074 kg m^2)
makes the second term large: 30-40 rad/s^2 on joints 5-7 at 3 N m. The boundary layer is widened
where needed, :math:`\Phi_i = \max(\Phi, K_i\,\Delta t)`, so that the layer's velocity gain
:math:`K_i/\Phi_i` stays at most :math:`1/\Delta t` (at most dead-beat at the control period
:math:`\Delta t`: the sampled loop stays stable).

**The velocity barrier** (last line; ``velocity_barrier``). Over one tick the torque is held, so
the velocity at the next tick is :math:`\dot q^+ = \dot q + \Delta t\,(\ddot q_{cmd} + M^{-1}d)`,
and the disturbance moves it by at most :math:`\kappa_i = \Delta t\,(|M^{-1}| d_{max}\mathbf 1)_i`
per joint, :math:`\lVert\kappa\rVert_2` in norm (the *velocity kick*; up to 0.29 rad/s on the FR3 at
3 N m and 250 Hz). The commanded velocity :math:`v = \dot q + \Delta t\,\ddot q_{cmd}` is therefore
clipped to :math:`|v_i| \le \dot q_{max,i} - \kappa_i` and scaled into :math:`\lVert v\rVert \le
v_{max}(p) - \lVert\kappa\rVert` (``v_max`` lowered in the speed zone that holds the tool centre
point :math:`p`, each zone grown by the distance :math:`p` can travel in two ticks), and
:math:`\ddot q_{cmd} = (v - \dot q)/\Delta t`. With an exact model and an
unsaturated torque, every disturbance within the bound then leaves :math:`\lVert\dot q^+\rVert \le
v_{max}` and :math:`|\dot q^+_i| \le \dot q_{max,i}`, and, the velocity being affine in time within
the tick, so does every instant in between. Sensor noise on the joint positions only enters
:math:`\ddot q_{cmd}`, which the barrier bounds, so it cannot push the velocity out either. The
limits are :class:`~cadp_gym.safety.limits.SafetyLimits` (``set_limits``; the env's, with its
zones); :attr:`SlidingModeController.barrier_active` counts the ticks where the barrier changed the
command.

Defaults (ours): ``K`` = 10 rad/s^2 (it covers the model error of a +-20 % mass mismatch, about
6 rad/s^2 at the FR3's gravity torques), ``Phi`` = 0.2 rad/s, ``lambda`` = 20 1/s, ``k_sigma`` =
10 1/s: ultimate bound :math:`\Phi/\lambda` = 10 mrad per joint; ``disturbance_bound`` = 0 (the
wrapper passes its own). Table I's ``K0`` = 50 and ``Phi`` = 0.01 belong to the paper's scalar
manifold (:mod:`cadp_gym.safety.unified_smc`); on this vector surface, in rad/s, they make the
switching term chatter between +-50 rad/s^2, several times the torque limits. The output is
saturated at the torque limits, as the FR3's controller requires (libfranka rejects larger
commands); :attr:`SlidingModeController.saturated` counts the ticks where the saturation bound,
which the guarantees above do not cover.

``adapt_gain`` (Eq. 13): :math:`K = K_{base}(1 + K_{adapt} \mathrm{Var}[\tau_{ref}] /
\mathrm{Var}[\tau_{nominal}])`, the reference's torque variance over a window relative to the
nominal (gravity) torque's; off by default, since a larger ``K`` only widens the robustness margin.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from cadp_gym.robot import fr3
from cadp_gym.safety._jit import position_estimate, smc_tick, zone_speed_limit
from cadp_gym.safety.control import RobotTerms
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import _CA, _SA

__all__ = [
    "SMCConfig",
    "SlidingModeController",
    "disturbance_acceleration",
    "fr3_velocity_kick",
    "zone_growth_bound",
]

FloatArray = NDArray[np.float64]
_TCP_REACH = fr3.FLANGE_D + fr3.TCP_OFFSET  # m, the tool centre point along frame 7's z
# m: bounds each column norm of the tool centre point's Jacobian (0.94 m, the largest over 2000
# random configurations), so the point moves at most _LEVER ||qdot||_1 m/s
_LEVER = 1.0


def zone_growth_bound(v_max: float, dt: float) -> float:
    r"""m: the most :meth:`SlidingModeController.speed_limit` grows a speed zone at a speed within
    ``v_max`` (rad/s, the 2-norm) and the control period ``dt`` (s): :math:`2\,dt\,L\,\lVert
    \dot q\rVert_1 \le 2\,dt\,L\sqrt 7\,v_{max}` (:math:`L` the lever bound, 1 m). A plan that
    keeps a zone's speed this far outside the zone (and the tracking tube farther) is never
    slowed by the velocity barrier while the plan runs outside it; 21 mm at 1 rad/s and 250 Hz."""
    return 2.0 * float(dt) * _LEVER * math.sqrt(7.0) * float(v_max)


@dataclass(frozen=True)
class SMCConfig:
    """Gains of :class:`SlidingModeController` (see the module docstring)."""

    K: float = 10.0  # rad/s^2, switching gain (its part for the model error)
    Phi: float = 0.2  # rad/s, boundary layer
    lam: float = 20.0  # 1/s, sliding-surface slope Lambda
    k_sigma: float = 10.0  # 1/s, linear term on sigma
    adapt_gain: bool = False
    K_adapt: float = 0.5
    window: int = 50  # control ticks of torque statistics for the adaptive gain
    # N m, per joint and tick: the torque disturbance the switching gain and the velocity barrier
    # are sized for (0: none; the wrapper passes WrapperConfig.disturbance_bound)
    disturbance_bound: float = 0.0
    dt: float = 0.004  # s, the control period (the env's 1 / control_freq)
    velocity_barrier: bool = True  # the per-tick clamp of the commanded velocity
    # the barrier keeps (1 - barrier_margin) of the limits: the one-tick prediction error of the
    # nominal model (Coriolis and inertia changing within the tick, the integrator)
    barrier_margin: float = 0.02
    # weight of the predicted position in the position estimate (0: the measurement as is; see
    # SlidingModeController.estimate)
    position_filter: float = 0.9

    def __post_init__(self) -> None:
        for name in ("K", "Phi", "lam", "window", "dt"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SMCConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if self.k_sigma < 0 or self.K_adapt < 0:
            raise ValueError("SMCConfig.k_sigma and K_adapt must be >= 0")
        if not (0 <= self.barrier_margin < 1 and 0 <= self.position_filter < 1):
            raise ValueError("SMCConfig.barrier_margin and position_filter must lie in [0, 1)")
        if not self.disturbance_bound >= 0:
            raise ValueError(f"SMCConfig.disturbance_bound must be >= 0, got {self.disturbance_bound!r}")


def disturbance_acceleration(M_inv: NDArray[np.floating[Any]], d_max: float) -> FloatArray:
    r"""The most a torque disturbance :math:`|d_j| \le d_{max}` accelerates each joint:
    :math:`(|M^{-1}|\, d_{max}\mathbf 1)_i = \max_{|d| \le d_{max}} |(M^{-1} d)_i|` (rad/s^2),
    ``(7, 7)`` -> ``(7,)``. Its Euclidean norm bounds :math:`\lVert M^{-1} d\rVert_2`."""
    return np.asarray(d_max * np.abs(M_inv).sum(axis=1), dtype=np.float64)


@lru_cache(maxsize=16)
def fr3_velocity_kick(d_max: float, dt: float, samples: int = 64) -> float:
    r"""The FR3's velocity kick :math:`\Delta t\,\lVert |\hat M^{-1}(q)|\, d_{max}\mathbf 1\rVert_2`
    (rad/s), its largest over ``Q_HOME`` and ``samples`` configurations drawn uniformly in the
    joint limits (seed 0): the velocity margin a plan needs so that the controller's per-tick
    barrier, which uses the exact figure at the current ``q``, rarely binds. 0.28 rad/s at 3 N m
    and 4 ms (the wrist's inertia varies little with ``q``)."""
    if d_max == 0.0:
        return 0.0
    terms = RobotTerms()
    rng = np.random.default_rng(0)
    qs = np.vstack([np.asarray(fr3.Q_HOME)[None], rng.uniform(fr3.Q_MIN, fr3.Q_MAX, (samples, 7))])
    return max(dt * float(np.linalg.norm(disturbance_acceleration(np.linalg.inv(terms.mass(q)), d_max))) for q in qs)


class SlidingModeController:
    """The vector sliding-mode tracker of the module docstring; a ``Controller``.

    ``limits`` (default ``SafetyLimits()``, no zones) are what the velocity barrier keeps;
    :meth:`set_limits` replaces them (the wrapper passes the env's at each reset).
    """

    def __init__(self, config: SMCConfig | None = None, limits: SafetyLimits | None = None) -> None:
        self.config = SMCConfig() if config is None else config
        self.terms = RobotTerms()
        self._tau_ref: deque[FloatArray] = deque(maxlen=self.config.window)
        self._tau_g: deque[FloatArray] = deque(maxlen=self.config.window)
        self.sigma = np.zeros(7)
        self.gain = np.full(7, self.config.K)  # (7,) rad/s^2, the switching gain of the last tick
        self.saturated = 0
        self.barrier_active = 0
        self._q_hat: FloatArray | None = None  # the position estimate of the last tick
        self._qd_prev = np.zeros(7)
        c = self.config
        barrier = 1.0 if c.velocity_barrier else 0.0
        self._prm = np.array([c.lam, c.k_sigma, c.K, c.Phi, c.dt, c.disturbance_bound, 1.0 - c.barrier_margin, barrier])
        self.set_limits(SafetyLimits() if limits is None else limits)

    def set_limits(self, limits: SafetyLimits) -> None:
        """The velocity limits (``v_max``, ``qd_max``, ``speed_zones``) the barrier keeps."""
        self.limits = limits
        self._robot = np.ascontiguousarray(np.stack([self.terms.damping, limits.qd_max, fr3.TAU_MAX]), np.float64)
        z = limits.speed_zones
        self._zone_c = np.array([zz.center for zz in z], dtype=np.float64).reshape(-1, 3)
        self._zone_h = np.array([zz.half_extents for zz in z], dtype=np.float64).reshape(-1, 3)
        self._zone_v = np.array([zz.v_max for zz in z], dtype=np.float64)

    def reset(self) -> None:
        self._q_hat = None
        self._qd_prev = np.zeros(7)
        self.saturated = 0
        self.barrier_active = 0
        self._tau_ref.clear()
        self._tau_g.clear()
        self.sigma = np.zeros(7)
        self.gain = np.full(7, self.config.K)

    def speed_limit(self, q: FloatArray, qd: FloatArray | None = None) -> float:
        """``v_max`` (rad/s) at the tool centre point of ``q`` ``(7,)``, with the speed zones; with
        ``qd`` ``(7,)``, each zone grown by the distance the point can travel in two ticks,
        ``2 dt _LEVER ||qd||_1``, so that a zone entered during the coming tick already counts."""
        if not len(self._zone_v):
            return self.limits.v_max
        grow = 0.0 if qd is None else 2.0 * self.config.dt * _LEVER * float(np.abs(qd).sum())
        q = np.asarray(q, dtype=np.float64)
        zones = (self._zone_c, self._zone_h, self._zone_v, self.limits.v_max)
        return float(zone_speed_limit(q, grow, *zones, _CA, _SA, fr3.DH_A, fr3.DH_D, _TCP_REACH))

    def __call__(
        self, t: float, q: FloatArray, qd: FloatArray, q_ref: FloatArray, qd_ref: FloatArray, qdd_ref: FloatArray
    ) -> FloatArray:
        """The torque ``(7,)`` for the measured state and the reference at this tick (N m).

        Without the adaptive gain, the law runs as one compiled kernel
        (:func:`cadp_gym.safety._jit.smc_tick`, the formulas of :meth:`tick_reference`, tested
        equal) around Pinocchio's ``crba`` and ``nonLinearEffects``."""
        c = self.config
        if c.adapt_gain:
            return self.tick_reference(t, q, qd, q_ref, qd_ref, qdd_ref)
        if c.position_filter:
            q = self.estimate(q, qd)
        terms = self.terms
        M = pin.crba(terms.model, terms.data, q)  # upper triangle
        nle = pin.nonLinearEffects(terms.model, terms.data, q, qd)
        radius = self.speed_limit(q, qd) if c.velocity_barrier else 0.0
        out = np.empty((3, 7))  # tau, sigma, gain
        flags = smc_tick(q, q_ref, qd, qd_ref, qdd_ref, M, nle, self._robot, self._prm, radius, out)
        tau, self.sigma, self.gain = out
        self.saturated += flags & 1
        self.barrier_active += flags >> 1
        return tau

    def tick_reference(
        self, t: float, q: FloatArray, qd: FloatArray, q_ref: FloatArray, qd_ref: FloatArray, qdd_ref: FloatArray
    ) -> FloatArray:
        """The law of the module docstring in numpy, line by line: the reference of the compiled
        tick, and the path of the adaptive gain (``adapt_gain``)."""
        c = self.config
        if c.position_filter:
            q = self.estimate(q, qd)
        e, ed = q - q_ref, qd - qd_ref
        sigma = ed + c.lam * e
        self.sigma = sigma
        M = self.terms.mass(q)
        h = self.terms.bias(q, qd)
        K = c.K
        if c.adapt_gain:
            self._tau_ref.append(M @ qdd_ref + h)
            self._tau_g.append(self.terms.bias(q, np.zeros(7)))
            if len(self._tau_ref) > 2:
                v_ref = float(np.var(np.array(self._tau_ref), axis=0).sum())
                v_nom = float(np.var(np.array(self._tau_g), axis=0).sum())
                K = c.K * (1.0 + c.K_adapt * v_ref / max(v_nom, 1e-9))
        if c.disturbance_bound:
            acc_d = disturbance_acceleration(np.linalg.inv(M), c.disturbance_bound)  # (7,) rad/s^2
            gain = K + acc_d
            phi = np.maximum(c.Phi, gain * c.dt)
        else:
            acc_d = None
            gain = np.full(7, K)
            phi = np.full(7, c.Phi)
        self.gain = gain
        a = qdd_ref - c.lam * ed - c.k_sigma * sigma - gain * np.clip(sigma / phi, -1.0, 1.0)
        if c.velocity_barrier:
            a = self._velocity_barrier(q, qd, a, acc_d)
        tau = M @ a + h
        if np.any(np.abs(tau) > fr3.TAU_MAX):
            self.saturated += 1
            tau = np.clip(tau, -fr3.TAU_MAX, fr3.TAU_MAX)
        return tau

    def estimate(self, q_meas: FloatArray, qd: FloatArray) -> FloatArray:
        r"""The position estimate ``(7,)`` from the measured position and velocity, a complementary
        filter: the last estimate moved on by the trapezoidal integral of the measured velocity,
        blended with the measurement,

        .. math:: \hat q_k = \alpha\,(\hat q_{k-1} + \tfrac{\Delta t}{2}(\dot q_{k-1} + \dot q_k))
            + (1 - \alpha)\, q_k, \qquad \alpha = \texttt{position\_filter},

        so white position noise of std :math:`s` leaves :math:`s\sqrt{(1-\alpha)/(1+\alpha)}`
        (0.23 s at 0.9) while the velocity, which the env measures without that noise, carries the
        motion (no lag beyond the integration error, :math:`O(\Delta t^3)` per tick). The first
        tick after :meth:`reset` takes the measurement as is."""
        a = self.config.position_filter
        if self._q_hat is None:
            q_hat = np.array(q_meas, dtype=np.float64)
        else:  # compiled: the same operations in the same order
            q_hat = position_estimate(
                self._q_hat,
                self._qd_prev,
                np.asarray(qd, np.float64),
                np.asarray(q_meas, np.float64),
                a,
                self.config.dt,
            )
        self._q_hat = q_hat
        self._qd_prev = np.array(qd, dtype=np.float64)
        return q_hat

    def _velocity_barrier(self, q: FloatArray, qd: FloatArray, a: FloatArray, acc_d: FloatArray | None) -> FloatArray:
        """The commanded acceleration ``a`` ``(7,)`` with the next tick's velocity kept inside the
        limits less the disturbance's kick (module docstring); ``a`` itself where it already is."""
        dt = self.config.dt
        v = qd + dt * a
        keep = 1.0 - self.config.barrier_margin
        if acc_d is None:
            box, radius = keep * self.limits.qd_max, keep * self.speed_limit(q, qd)
        else:
            kick = dt * acc_d
            box = np.maximum(keep * self.limits.qd_max - kick, 0.0)
            radius = max(keep * self.speed_limit(q, qd) - float(np.sqrt(kick @ kick)), 0.0)
        changed = False
        if np.any(np.abs(v) > box):
            v = np.clip(v, -box, box)
            changed = True
        n = float(np.sqrt(v @ v))
        if n > radius:
            v = v * (radius / n)
            changed = True
        if not changed:
            return a
        self.barrier_active += 1
        return (v - qd) / dt
