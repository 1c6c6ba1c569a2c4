r"""CLF-CBF-QP (Ames et al. 2017, 2019) with OSQP: the classic baseline, infeasibility reported.

At each control tick, over the torque :math:`\tau` and one CLF slack :math:`\delta \ge 0`:

.. math::
    \min_{\tau, \delta}\ \tfrac12 \lVert \tau - \tau_{nom} \rVert^2 + p\,\delta^2

.. math::
    \text{CLF:}\quad \dot V \le -\gamma V + \delta, \qquad V = \tfrac12 \lVert \sigma \rVert^2,\
    \sigma = \dot e + \lambda e \quad (\text{relaxed});

.. math::
    \text{CBF (hard):}\quad \ddot B_i + (\alpha_1 + \alpha_2)\dot B_i + \alpha_1\alpha_2 B_i \ge 0

for every near sphere-obstacle distance and every joint limit (relative degree two under torque:
the exponential/high-order CBF of Nguyen and Sreenath), and for the velocity barrier
:math:`B_v = v_{max}^2 - \lVert\dot q\rVert^2` (relative degree one) :math:`\dot B_v \ge -\alpha_v
B_v`; :math:`-\tau_{max} \le \tau \le \tau_{max}`. With :math:`\ddot q = \hat M^{-1}(\tau - \hat h)`
every row is linear in :math:`\tau`; :math:`\ddot B = \nabla B^T \ddot q + \dot q^T \nabla^2 B\,\dot q`,
the curvature term by a finite difference of the analytic gradient along :math:`\dot q`. A moving
obstacle (velocity :math:`v`) adds :math:`-n^T v` to :math:`\dot B` (:math:`n` the distance's
gradient at the sphere) and :math:`-\dot n^T v` to :math:`\ddot B`.

A tick whose QP OSQP cannot solve (infeasible, or not converged) is *counted*
(:attr:`CLFCBFQP.infeasible`) and answered with a braking torque (:math:`\ddot q = -k \dot q`,
saturated): the safety rows are never relaxed to make the problem feasible.
"""

from __future__ import annotations

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray

from cadp_gym.robot import fr3
from cadp_gym.safety.barriers import Barriers
from cadp_gym.safety.control import RobotTerms

__all__ = ["CLFCBFQP"]

FloatArray = NDArray[np.float64]


class CLFCBFQP:
    """The CLF-CBF-QP controller of the module docstring; a ``Controller``.

    ``set_scene(barriers, t0)`` gives it the obstacles (a :class:`~cadp_gym.safety.barriers.Barriers`
    whose scene time 0 is the env time ``t0``). Without a scene only the joint, velocity and torque
    rows are present.
    """

    def __init__(
        self,
        lam: float = 20.0,
        gamma: float = 10.0,
        slack_penalty: float = 1e4,
        alpha1: float = 10.0,
        alpha2: float = 10.0,
        alpha_v: float = 10.0,
        kp: float = 400.0,
        kd: float = 40.0,
        activation: float = 0.15,
        max_pairs: int = 8,
    ) -> None:
        self.lam, self.gamma, self.p = lam, gamma, slack_penalty
        self.a1, self.a2, self.av = alpha1, alpha2, alpha_v
        self.kp, self.kd = kp, kd
        self.activation, self.m = activation, max_pairs
        self.terms = RobotTerms()
        self.barriers: Barriers | None = None
        self.t0 = 0.0
        self.ticks = 0
        self.infeasible = 0
        self.total_ticks = 0  # over every episode since construction
        self.total_infeasible = 0
        self.last_status = "not run"
        n_rows = 1 + max_pairs + 14 + 1  # CLF, collisions, joint limits (lower, upper), velocity
        self._n_rows = n_rows
        self._solver = osqp.OSQP()
        P = sp.diags(np.concatenate([np.ones(7), [2 * slack_penalty]]), format="csc")
        A = sp.vstack([sp.csc_matrix(np.ones((n_rows, 8))), sp.eye(8, format="csc")], format="csc")
        self._solver.setup(
            P,
            np.zeros(8),
            A,
            -np.ones(n_rows + 8),
            np.ones(n_rows + 8),
            verbose=False,
            eps_abs=1e-6,
            eps_rel=1e-6,
            max_iter=4000,
            polishing=False,
            warm_starting=True,
        )

    def set_scene(self, barriers: Barriers | None, t0: float) -> None:
        """Obstacles from now on: ``barriers`` over a scene whose time 0 is env time ``t0``."""
        self.barriers = barriers
        self.t0 = float(t0)

    def reset(self) -> None:
        """Start an episode: the per-episode counters restart, the totals go on."""
        self.ticks = 0
        self.infeasible = 0
        self.last_status = "not run"

    @property
    def infeasible_rate(self) -> float:
        """Fraction of the ticks so far whose QP had no solution."""
        return self.infeasible / self.ticks if self.ticks else 0.0

    def _pairs(self, q: FloatArray, qd: FloatArray, t: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        r"""The near pairs: barrier values ``(m,)``, gradients ``(m, 7)``, the obstacles' share of
        :math:`\dot B` (:math:`-n^T v_{obs}`, ``(m,)``) and the rest of :math:`\ddot B` beyond
        :math:`\nabla B^T \ddot q` (:math:`\dot g^T \dot q - \dot n^T v_{obs}`, ``(m,)``), the
        derivatives along the motion by a finite difference."""
        bar = self.barriers
        empty = np.zeros(0), np.zeros((0, 7)), np.zeros(0), np.zeros(0)
        if bar is None or (bar.field.n == 0 and bar.field.table_height is None):
            return empty
        cut = bar.limits.delta_safe + self.activation
        times = np.array([t])
        pairs = bar.collision_pairs(q[None], times, cut, self.m)
        k = len(pairs.distance)
        if k == 0:
            return empty
        field, model = bar.field, bar.model

        def normals(qq: FloatArray, tt: float) -> FloatArray:
            c = model.sphere_centers(model.frames(qq[None]))[0][pairs.sphere]
            return field.gradients(c, np.full(k, tt), pairs.obstacle)

        real = pairs.obstacle >= 0
        vel = np.zeros((k, 3))
        if field.n:
            vel[real] = field.vel[pairs.obstacle[real]]
        eps = 1e-4
        n0, n1 = normals(q, t), normals(q + eps * qd, t + eps)
        ahead = bar.collision_pairs((q + eps * qd)[None], times + eps, cut + 0.05, 10**6)
        lookup = {(s, o): g for s, o, g in zip(ahead.sphere, ahead.obstacle, ahead.gradient, strict=True)}
        g_dot = np.array(
            [
                (lookup.get((s, o), g) - g) @ qd / eps
                for s, o, g in zip(pairs.sphere, pairs.obstacle, pairs.gradient, strict=True)
            ]
        )
        n_v = np.einsum("ij,ij->i", n0, vel)
        n_dot_v = np.einsum("ij,ij->i", n1 - n0, vel) / eps
        return pairs.distance - bar.limits.delta_safe, pairs.gradient, -n_v, g_dot - n_dot_v

    def __call__(
        self, t: float, q: FloatArray, qd: FloatArray, q_ref: FloatArray, qd_ref: FloatArray, qdd_ref: FloatArray
    ) -> FloatArray:
        self.ticks += 1
        self.total_ticks += 1
        M = self.terms.mass(q)
        h = self.terms.bias(q, qd)
        Minv = np.linalg.inv(M)
        tau_nom = M @ (qdd_ref + self.kp * (q_ref - q) + self.kd * (qd_ref - qd)) + h
        A = np.zeros((self._n_rows, 8))
        lo = np.full(self._n_rows, -np.inf)
        hi = np.full(self._n_rows, np.inf)
        # CLF: sigma^T (Minv (tau - h) - qdd_ref + lam ed) - delta <= -gamma V
        e, ed = q - q_ref, qd - qd_ref
        sigma = ed + self.lam * e
        A[0, :7] = sigma @ Minv
        A[0, 7] = -1.0
        hi[0] = -self.gamma * 0.5 * sigma @ sigma + sigma @ (Minv @ h + qdd_ref - self.lam * ed)
        # Collision HOCBFs, with B' = g qd - n.v and B'' = g qdd + curv (moving obstacles included):
        # g Minv tau >= g Minv h - curv - (a1 + a2) B' - a1 a2 B
        b, g, bdot_obs, curv = self._pairs(q, qd, t - self.t0)
        k = len(b)
        A[1 : 1 + k, :7] = g @ Minv
        bdot = g @ qd + bdot_obs
        lo[1 : 1 + k] = g @ (Minv @ h) - curv - (self.a1 + self.a2) * bdot - self.a1 * self.a2 * b
        # Joint-limit HOCBFs: qdd_i + (a1 + a2) qd_i + a1 a2 (q_i - q_min) >= 0 and the mirror.
        r = 1 + self.m
        lim_lo, lim_hi = fr3.Q_MIN, fr3.Q_MAX
        if self.barriers is not None:
            lim_lo, lim_hi = self.barriers.limits.q_min, self.barriers.limits.q_max
        c1, c0 = self.a1 + self.a2, self.a1 * self.a2
        A[r : r + 7, :7] = Minv
        lo[r : r + 7] = Minv @ h - c1 * qd - c0 * (q - lim_lo)
        A[r + 7 : r + 14, :7] = -Minv
        lo[r + 7 : r + 14] = -(Minv @ h) + c1 * qd - c0 * (lim_hi - q)
        # Velocity: -2 qd^T qdd >= -av (v^2 - |qd|^2)
        v_max = self.barriers.limits.v_max if self.barriers is not None else 1.0
        A[r + 14, :7] = -2 * qd @ Minv
        lo[r + 14] = -2 * qd @ (Minv @ h) - self.av * (v_max**2 - qd @ qd)
        tau_max = fr3.TAU_MAX
        lo_all = np.concatenate([lo, -tau_max, [0.0]])
        hi_all = np.concatenate([hi, tau_max, [np.inf]])
        Ax = np.concatenate([np.concatenate([A[:, j], [1.0]]) for j in range(8)])
        self._solver.update(q=np.concatenate([-tau_nom, [0.0]]), l=lo_all, u=hi_all, Ax=Ax)
        res = self._solver.solve(raise_error=False)
        self.last_status = str(res.info.status)
        if self.last_status != "solved" or res.x is None or not np.all(np.isfinite(res.x)):
            self.infeasible += 1
            self.total_infeasible += 1
            return np.clip(M @ (-self.kd * qd) + h, -tau_max, tau_max)  # brake
        return np.asarray(res.x[:7])
