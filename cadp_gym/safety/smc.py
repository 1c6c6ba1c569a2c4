r"""Sliding-mode tracking of a verified reference: the default controller, whose guarantee holds.

With the tracking error :math:`e = q - q_r` and a gain :math:`\Lambda = \lambda I`, the sliding
variable is the vector :math:`\sigma = \dot e + \Lambda e` (one per joint). The law

.. math::
    \tau = \hat M(q)\left(\ddot q_r - \Lambda \dot e - k_\sigma \sigma
        - K\,\mathrm{sat}(\sigma / \Phi)\right) + \hat h(q, \dot q),
    \qquad \mathrm{sat}(x) = \min(1, \max(-1, x))

with the nominal model's :math:`\hat M, \hat h` (Pinocchio; :math:`h = C\dot q + g + D\dot q`)
gives, for the true plant :math:`M \ddot q + h = \tau + d`, the closed loop
:math:`\dot\sigma = -k_\sigma\sigma - K\,\mathrm{sat}(\sigma/\Phi) + \Delta`, where
:math:`\Delta = M^{-1}(d + (\hat M - M)\ddot q_{cmd} + \hat h - h)` gathers disturbance and model
error. If :math:`\lVert\Delta\rVert_\infty \le \Delta_{max} < K`:

1. *finite-time reaching*: outside the boundary layer, :math:`\sigma_i\dot\sigma_i \le
   -(K - \Delta_{max})|\sigma_i|`, so each :math:`|\sigma_i|` reaches :math:`\Phi` within
   :math:`t_r \le (|\sigma_i(0)| - \Phi) / (K - \Delta_{max})`;
2. *exponential tracking*: once :math:`|\sigma_i| \le \Phi`, :math:`\dot e = -\lambda e + \sigma`
   gives :math:`|e_i(t)| \le |e_i(t_0)| e^{-\lambda (t - t_0)} + \Phi / \lambda`;
3. *safety*: the robot stays within that tube around its reference, and the reference was verified
   with the margin ``delta_safe`` (the wrapper's), so every barrier stays non-negative as long as the
   tube's task-space radius (at most the sum over joints of the lever arm times
   :math:`\Phi/\lambda` plus the decaying term) is below the margin;
4. *robustness*: items 1-3 hold for every disturbance with :math:`\Delta_{max} < K`.

Defaults (ours): ``K`` = 10 rad/s^2 (it covers the model error of a +-20 % mass mismatch, about
6 rad/s^2 at the FR3's gravity torques), ``Phi`` = 0.2 rad/s, ``lambda`` = 20 1/s, ``k_sigma`` =
10 1/s: ultimate bound :math:`\Phi/\lambda` = 10 mrad per joint. Table I's ``K0`` = 50 and
``Phi`` = 0.01 belong to the paper's scalar manifold (:mod:`cadp_gym.safety.unified_smc`); on this
vector surface, in rad/s, they make the switching term chatter between +-50 rad/s^2, several times
the torque limits. The output is saturated at the torque limits, as the FR3's controller requires
(libfranka rejects larger commands); :attr:`SlidingModeController.saturated` counts the ticks where
the saturation bound, which the guarantee above does not cover.

``adapt_gain`` (Eq. 13): :math:`K = K_{base}(1 + K_{adapt} \mathrm{Var}[\tau_{ref}] /
\mathrm{Var}[\tau_{nominal}])`, the reference's torque variance over a window relative to the
nominal (gravity) torque's; off by default, since a larger ``K`` only widens the robustness margin.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cadp_gym.robot import fr3
from cadp_gym.safety.control import RobotTerms

__all__ = ["SMCConfig", "SlidingModeController"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SMCConfig:
    """Gains of :class:`SlidingModeController` (see the module docstring)."""

    K: float = 10.0  # rad/s^2, switching gain
    Phi: float = 0.2  # rad/s, boundary layer
    lam: float = 20.0  # 1/s, sliding-surface slope Lambda
    k_sigma: float = 10.0  # 1/s, linear term on sigma
    adapt_gain: bool = False
    K_adapt: float = 0.5
    window: int = 50  # control ticks of torque statistics for the adaptive gain

    def __post_init__(self) -> None:
        for name in ("K", "Phi", "lam", "window"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SMCConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if self.k_sigma < 0 or self.K_adapt < 0:
            raise ValueError("SMCConfig.k_sigma and K_adapt must be >= 0")


class SlidingModeController:
    """The vector sliding-mode tracker of the module docstring; a ``Controller``."""

    def __init__(self, config: SMCConfig | None = None) -> None:
        self.config = SMCConfig() if config is None else config
        self.terms = RobotTerms()
        self._tau_ref: deque[FloatArray] = deque(maxlen=self.config.window)
        self._tau_g: deque[FloatArray] = deque(maxlen=self.config.window)
        self.sigma = np.zeros(7)
        self.gain = self.config.K
        self.saturated = 0

    def reset(self) -> None:
        self.saturated = 0
        self._tau_ref.clear()
        self._tau_g.clear()
        self.sigma = np.zeros(7)
        self.gain = self.config.K

    def __call__(
        self, t: float, q: FloatArray, qd: FloatArray, q_ref: FloatArray, qd_ref: FloatArray, qdd_ref: FloatArray
    ) -> FloatArray:
        c = self.config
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
        self.gain = K
        a = qdd_ref - c.lam * ed - c.k_sigma * sigma - K * np.clip(sigma / c.Phi, -1.0, 1.0)
        tau = M @ a + h
        if np.any(np.abs(tau) > fr3.TAU_MAX):
            self.saturated += 1
            tau = np.clip(tau, -fr3.TAU_MAX, fr3.TAU_MAX)
        return tau
