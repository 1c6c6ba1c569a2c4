r"""The paper's unified sliding-mode controller (Eq. 9-13), as faithfully as its text allows.

Kept for the ablations; the wrapper's default is :class:`cadp_gym.safety.smc.SlidingModeController`
(see ``docs/paper-notes.md`` for which of the paper's claims hold for which).

With :math:`e = q - q_r`, the CLF :math:`V = \tfrac12 \dot e^T \dot e + \tfrac12 e^T P e`
(:math:`P = P_0 = 10 I`, Table I) and a barrier :math:`B`, the scalar sliding variable is (Eq. 9)

.. math:: s = V + \beta B - c .

Relative degree. Under torque input, position barriers (collision, joint limits) have relative
degree two: :math:`\dot B = \nabla B^T \dot q` does not contain :math:`\tau`. We use the exponential
barrier :math:`B_e = \dot B + \alpha B` (Nguyen and Sreenath), which has relative degree one and
whose non-negativity implies :math:`B \ge 0` from a safe start; ``B`` in ``s`` is the smallest of
the collision and joint-limit :math:`B_e`.

Lie derivatives (Eq. 12) with :math:`\ddot q = M^{-1}(\tau - h)`:

.. math::
    L_g s = (\dot e + \beta \nabla B)^T M^{-1}, \qquad
    L_f s = -L_g s\, h - \dot e^T \ddot q_r + e^T P \dot e + \beta(\dot q^T \nabla^2 B\, \dot q
    + \alpha \nabla B^T \dot q) .

Control (Eq. 11). :math:`L_g s` is a 1 x 7 row, so "[L_g s]^{-1}" does not exist; we use its
minimum-norm right inverse, regularised where it vanishes,
:math:`u = -L_g s^T (L_f s + K\,\mathrm{sat}(s/\Phi)) / (\lVert L_g s \rVert^2 + \epsilon)`, which
gives :math:`\dot s = -K\,\mathrm{sat}(s/\Phi)` wherever :math:`\lVert L_g s\rVert^2 \gg \epsilon`.

Parameters (Eq. 10, 13). :math:`\beta = \mathrm{Var}[V] / \mathrm{Var}[B]` and
:math:`c = E[V] + \beta E[B]` over the statistics of "the learned trajectory": the paper does not
say over which samples; we take a sliding window of the controller's own recent ticks, starting
from Table I's ``beta0`` = 0.1 and moving towards Eq. 10 at the rate ``gamma_beta`` = 0.3 1/s.
``K`` = ``K0`` = 50, ``Phi`` = 0.01 (Table I); Eq. 13's adaptation is optional. Table I's
``gamma_P`` has no adaptation law in the text, so ``P`` stays ``P0``.

Key configurations (Section IV-A: "we rely on key configurations as waypoints for sliding manifold
design"). :meth:`set_key_configurations` takes the critical key configurations
:math:`\bar q^k` ``(n, 7)`` of the current scene (the wrapper hands them over,
:meth:`cadp_gym.wrappers.CADPSafetyWrapper.set_key_configurations`); their barriers at rest,
:math:`B_e(\bar q^k, 0) = \alpha B(\bar q^k)`, join the window's barrier samples in Eq. 10's
:math:`\mathrm{Var}[B]` and :math:`E[B]`, so that the manifold's offset and slope account for the
states where the learned motions meet the obstacles, not only the states the robot has been in.
:math:`V` has no value at a key configuration without a reference there, so its statistics stay
the window's.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cadp_gym.robot import fr3
from cadp_gym.safety.barriers import Barriers
from cadp_gym.safety.control import RobotTerms

__all__ = ["UnifiedSlidingMode"]

FloatArray = NDArray[np.float64]


class UnifiedSlidingMode:
    """Eq. 9-13 with the readings of the module docstring; a ``Controller``.

    ``set_scene(barriers, t0)`` as :class:`~cadp_gym.safety.clf_cbf_qp.CLFCBFQP`; without a scene
    the barrier is the joint-limit one only.
    """

    def __init__(
        self,
        P0: float = 10.0,
        beta0: float = 0.1,
        K0: float = 50.0,
        gamma_beta: float = 0.3,
        Phi: float = 0.01,
        alpha: float = 5.0,
        eps: float = 1e-6,
        window: int = 100,
        control_period: float = 0.004,
    ) -> None:
        self.P, self.beta0, self.K = P0, beta0, K0
        self.gamma_beta, self.Phi, self.alpha, self.eps = gamma_beta, Phi, alpha, eps
        self.h = control_period
        self.terms = RobotTerms()
        self.barriers: Barriers | None = None
        self.t0 = 0.0
        self._key_time = 0.0  # the env time of key_barriers
        self.key_configurations: FloatArray | None = None  # (n, 7), see set_key_configurations
        self.key_barriers = np.zeros(0)  # (n,) their B_e at rest in the current scene
        self._V: deque[float] = deque(maxlen=window)
        self._B: deque[float] = deque(maxlen=window)
        self.reset()

    def set_scene(self, barriers: Barriers | None, t0: float, now: float | None = None) -> None:
        """The obstacles from now on (``t0``: the env time of the scene's ``t = 0``). The key
        configurations' barriers at rest are those at env time ``now`` (default ``t0``):
        recomputed for a new scene, and for a moving one whenever ``now`` changes (the wrapper
        passes the same scene at every decision while its obstacles move as observed)."""
        new_scene = barriers is not self.barriers
        self.barriers = barriers
        self.t0 = float(t0)
        at = self.t0 if now is None else float(now)
        moved = barriers is not None and barriers.field.moving and at != self._key_time
        if new_scene or moved:
            self._key_time = at
            self._key_barriers()

    def set_key_configurations(self, q: ArrayLike | None) -> None:
        """Key configurations ``(n, 7)`` whose barriers at rest join Eq. 10's barrier statistics
        (see the module docstring); None or ``(0, 7)`` removes them."""
        if q is None:
            self.key_configurations = None
        else:
            k = np.asarray(q, dtype=np.float64)
            if k.ndim != 2 or k.shape[1] != 7 or not np.all(np.isfinite(k)):
                raise ValueError(f"key configurations must be finite (n, 7), got shape {k.shape}")
            self.key_configurations = k.copy() if len(k) else None
        self._key_barriers()

    def _key_barriers(self) -> None:
        k = self.key_configurations
        zero = np.zeros(7)
        at = self._key_time
        self.key_barriers = np.zeros(0) if k is None else np.array([self._barrier(q, zero, at)[0] for q in k])

    def reset(self) -> None:
        self.beta = self.beta0
        self.c = 0.0
        self.s = 0.0
        self.B = np.inf
        self.V = 0.0
        self._V.clear()
        self._B.clear()

    def _barrier(self, q: FloatArray, qd: FloatArray, t: float) -> tuple[float, FloatArray, float]:
        """The smallest exponential barrier ``B_e = dB/dt + alpha B``: value, gradient of ``B``
        ``(7,)`` and the curvature term ``qd^T H qd``."""
        lim_lo, lim_hi = fr3.Q_MIN, fr3.Q_MAX
        if self.barriers is not None:
            lim_lo, lim_hi = self.barriers.limits.q_min, self.barriers.limits.q_max
        dist = np.concatenate([q - lim_lo, lim_hi - q])
        j = int(np.argmin(dist))
        grad = np.zeros(7)
        grad[j % 7] = 1.0 if j < 7 else -1.0
        best = (float(grad @ qd + self.alpha * dist[j]), grad, 0.0)
        if self.barriers is not None and (self.barriers.field.n or self.barriers.field.table_height is not None):
            tt = np.array([t - self.t0])
            b, g = self.barriers.collision_gradient(q[None], tt)
            eps = 1e-4
            _, g2 = self.barriers.collision_gradient((q + eps * qd)[None], tt)
            be = float(g[0] @ qd + self.alpha * b[0])
            if be < best[0]:
                best = (be, g[0], float((g2[0] - g[0]) @ qd / eps))
        return best

    def __call__(
        self, t: float, q: FloatArray, qd: FloatArray, q_ref: FloatArray, qd_ref: FloatArray, qdd_ref: FloatArray
    ) -> FloatArray:
        e, ed = q - q_ref, qd - qd_ref
        V = 0.5 * float(ed @ ed) + 0.5 * self.P * float(e @ e)
        B, gB, curv = self._barrier(q, qd, t)
        self._V.append(V)
        self._B.append(B)
        if len(self._V) > 2:
            b_samples = np.concatenate([np.fromiter(self._B, float, len(self._B)), self.key_barriers])
            var_b = float(np.var(b_samples))
            target = float(np.var(self._V)) / var_b if var_b > 1e-12 else self.beta
            self.beta += self.gamma_beta * self.h * (target - self.beta)
            self.c = float(np.mean(self._V)) + self.beta * float(np.mean(b_samples))
        self.s = V + self.beta * B - self.c
        self.B, self.V = B, V
        M = self.terms.mass(q)
        h = self.terms.bias(q, qd)
        Minv = np.linalg.inv(M)
        Lg = (ed + self.beta * gB) @ Minv
        Lf = -Lg @ h - ed @ qdd_ref + self.P * e @ ed + self.beta * (curv + self.alpha * gB @ qd)
        sat = float(np.clip(self.s / self.Phi, -1.0, 1.0))
        tau = -Lg * (Lf + self.K * sat) / (float(Lg @ Lg) + self.eps)
        return np.clip(tau, -fr3.TAU_MAX, fr3.TAU_MAX)
