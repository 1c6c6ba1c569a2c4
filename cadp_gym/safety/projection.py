r"""Algorithm 1, stage 3: project unsafe trajectories onto the linearised safe set, one sparse QP.

For ``B`` trajectories of ``T`` waypoints, the variables are all waypoints
:math:`x = (q_{b,k})` (``B T 7`` of them) and the QP is

.. math::
    \min_x \; w \sum_{b,k} \lVert q_{b,k} - \hat q_{b,k} \rVert^2
      + \lambda \sum_{b,k} \lVert q_{b,k+1} - 2 q_{b,k} + q_{b,k-1} \rVert^2

.. math::
    \text{s.t.}\quad q_{b,0} = \hat q_{b,0}, \qquad
    \max(q^{min} + m_q, \bar q - \rho) \le q_{b,k} \le \min(q^{max} - m_q, \bar q + \rho),

.. math::
    d_i(\bar q) + \nabla d_i(\bar q)^T (q_{b(i),k(i)} - \bar q_{b(i),k(i)}) + s_i \ge
    \delta_{safe} + \epsilon, \qquad s_i \ge 0, \qquad \text{cost } + \mu \textstyle\sum_i s_i

for every near (sphere, obstacle) pair ``i`` of the linearisation point :math:`\bar q`: the plan
:math:`\hat q` is moved as little as possible and stays smooth (second differences), the start
never moves, the trust region :math:`\rho` keeps the linearisation honest, and :math:`\epsilon`
covers the error of one linearisation. The slacks :math:`s_i` (an exact L1 penalty, as in
sequential convex programming) keep every QP feasible when one trust-region step cannot clear a
deep penetration; the next re-linearisation goes on from there. :func:`build_projection_qp`
returns the matrices (testable without a solver), :func:`solve_projection` solves them with
OSQP. The caller re-linearises at the solution and repeats until the barriers hold (see
:class:`cadp_gym.safety.verify.BatchVerifier`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray

from cadp_gym.safety.barriers import CollisionPairs
from cadp_gym.safety.limits import SafetyLimits

__all__ = ["ProjectionQP", "ProjectionSettings", "build_projection_qp", "osqp_settings", "solve_projection"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ProjectionSettings:
    """Weights and tolerances of the projection QP (units: rad, m)."""

    deviation_weight: float = 1.0  # w
    smoothness_weight: float = 1.0  # lambda
    trust_region: float = 0.25  # rho, rad per joint and iteration
    collision_margin: float = 0.003  # epsilon, m above delta_safe
    slack_penalty: float = 1000.0  # mu, per metre of remaining violation
    joint_tolerance: float = 1e-4  # rad inside the joint limits
    activation: float = 0.05  # m: pairs closer than delta_safe + activation become rows
    pairs_per_waypoint: int = 8
    max_iterations: int = 8  # re-linearisations
    # Velocity and acceleration rows, so that no time scaling is needed afterwards (which would move
    # the waypoints in time against moving obstacles); off by default: the paper's stage 4 scales
    # time instead, and the rows make the QP slower and harder for OSQP. The wrapper turns them on.
    dynamics: bool = False
    osqp_eps: float = 1e-6
    osqp_max_iter: int = 10000


@dataclass(frozen=True, eq=False)
class ProjectionQP:
    """``min 1/2 x^T P x + c^T x  s.t.  l <= A x <= u`` over ``x`` = the ``(B, T, 7)`` waypoints
    followed by ``n_collision`` slacks.

    ``P`` upper triangle (CSC), ``A`` (CSC): the first ``n + n_collision`` rows are the identity
    (start, joint limits, trust region; slacks >= 0), the next ``n_collision`` the collision rows.
    """

    P: sp.csc_matrix
    c: FloatArray
    A: sp.csc_matrix
    l: FloatArray
    u: FloatArray
    shape: tuple[int, int, int]
    n_collision: int


def _smoothness(T: int) -> sp.csr_matrix:
    """Second differences over ``T`` waypoints of 7 joints: ``((T - 2) 7, T 7)``."""
    if T < 3:
        return sp.csr_matrix((0, 7 * T))
    D = sp.diags([np.ones(T - 2), -2 * np.ones(T - 2), np.ones(T - 2)], [0, 1, 2], shape=(T - 2, T))
    return sp.kron(D, sp.eye(7), format="csr")


def _dynamics_rows(
    q_lin: FloatArray,
    dt: FloatArray,
    limits: SafetyLimits,
    qd0: FloatArray | None,
    v_lim: FloatArray | None,
) -> tuple[sp.csc_matrix, FloatArray, FloatArray]:
    r"""Velocity and acceleration rows ``(A, l, u)`` over the ``(B, T, 7)`` waypoints.

    Per joint and segment :math:`|q_{k+1} - q_k| \le \dot q^{max} dt`; per segment the norm,
    linearised along the current segment direction :math:`u_k`,
    :math:`u_k^T (q_{k+1} - q_k) \le v_{max} dt`; per joint the finite-difference accelerations of
    :func:`~cadp_gym.safety.barriers.finite_differences` within :math:`\pm a_{max}`."""
    B, T, J = q_lin.shape
    blocks, lows, highs = [], [], []
    eye = sp.eye(J, format="csr")
    for b in range(B):
        h = float(dt[b])
        rows, lo, hi = [], [], []
        if T >= 2:
            D1 = sp.diags([-np.ones(T - 1), np.ones(T - 1)], [0, 1], shape=(T - 1, T), format="csr")
            rows.append(sp.kron(D1, eye))
            v_seg = np.full(T - 1, limits.v_max) if v_lim is None else np.minimum(v_lim[b, :-1], v_lim[b, 1:])
            bound = (np.minimum(limits.qd_max[None, :], v_seg[:, None]) * h).reshape(-1)  # |v|_2 bounds each joint
            lo.append(-bound)
            hi.append(bound)
            diff = np.diff(q_lin[b], axis=0)  # (T-1, 7)
            norm = np.linalg.norm(diff, axis=1, keepdims=True)
            u = np.where(norm > 1e-9, diff / np.maximum(norm, 1e-12), 0.0)
            r_idx = np.repeat(np.arange(T - 1), 2 * J)
            c_idx = (np.arange(T - 1)[:, None] * J + np.arange(2 * J)[None, :]).reshape(-1)
            vals = np.concatenate([-u, u], axis=1).reshape(-1)
            rows.append(sp.csr_matrix((vals, (r_idx, c_idx)), shape=(T - 1, T * J)))
            vl = np.full(T - 1, limits.v_max) if v_lim is None else np.minimum(v_lim[b, :-1], v_lim[b, 1:])
            lo.append(np.full(T - 1, -np.inf))
            hi.append(vl * h)
        if T >= 3:
            D2 = sp.diags(
                [np.ones(T - 2), -2 * np.ones(T - 2), np.ones(T - 2)], [0, 1, 2], shape=(T - 2, T), format="csr"
            )
            end = sp.csr_matrix(([0.5, -1.0, 0.5], ([0, 0, 0], [T - 3, T - 2, T - 1])), shape=(1, T))
            rows.append(sp.kron(sp.vstack([D2, end]), eye))
            acc = np.full((T - 1) * J, limits.a_max * h * h)
            lo.append(-acc)
            hi.append(acc)
            if qd0 is not None:  # qdd_0 = ((q_2 - q_0) / (2 dt) - qd0) / dt
                S = sp.csr_matrix(([-0.5, 0.5], ([0, 0], [0, 2])), shape=(1, T))
                rows.append(sp.kron(S, eye))
                lo.append(qd0[b] * h - limits.a_max * h * h)
                hi.append(qd0[b] * h + limits.a_max * h * h)
        if rows:
            blocks.append(sp.vstack(rows, format="csr"))
            lows.append(np.concatenate(lo))
            highs.append(np.concatenate(hi))
    if not blocks:
        return sp.csc_matrix((0, B * T * J)), np.zeros(0), np.zeros(0)
    return sp.block_diag(blocks, format="csc"), np.concatenate(lows), np.concatenate(highs)


def build_projection_qp(
    q_ref: FloatArray,
    q_lin: FloatArray,
    pairs: CollisionPairs,
    limits: SafetyLimits,
    settings: ProjectionSettings,
    dt: FloatArray | None = None,
    qd0: FloatArray | None = None,
    v_lim: FloatArray | None = None,
) -> ProjectionQP:
    """The QP of the module docstring for plans ``q_ref`` ``(B, T, 7)`` linearised at ``q_lin``
    (same shape), with the collision rows of ``pairs`` (``waypoint`` flat in ``B * T``; pairs on
    a start waypoint are dropped, since the start cannot move). With ``settings.dynamics`` and the
    periods ``dt`` ``(B,)``, also the velocity and acceleration rows of :func:`_dynamics_rows`
    (``qd0`` ``(B, 7)`` the start velocities, ``v_lim`` ``(B, T)`` the norm bound per waypoint)."""
    B, T, J = q_ref.shape
    n = B * T * J
    w, lam = settings.deviation_weight, settings.smoothness_weight
    D = _smoothness(T)
    H = 2.0 * (w * sp.eye(T * J) + lam * (D.T @ D))
    P = sp.triu(sp.kron(sp.eye(B), H, format="csc"), format="csc")
    c = -2.0 * w * q_ref.reshape(-1)

    lo = np.maximum(limits.q_min + limits.joint_margin + settings.joint_tolerance, q_lin - settings.trust_region)
    hi = np.minimum(limits.q_max - limits.joint_margin - settings.joint_tolerance, q_lin + settings.trust_region)
    empty = lo > hi  # the linearisation point is further than rho outside a limit: go to the limit
    q_lo = limits.q_min + limits.joint_margin + settings.joint_tolerance
    q_hi = limits.q_max - limits.joint_margin - settings.joint_tolerance
    to_limit = np.clip(q_lin, q_lo, q_hi)
    lo = np.where(empty, to_limit, lo)
    hi = np.where(empty, to_limit, hi)
    lo[:, 0] = q_ref[:, 0]
    hi[:, 0] = q_ref[:, 0]

    keep = pairs.waypoint % T != 0
    wp, g, d = pairs.waypoint[keep], pairs.gradient[keep], pairs.distance[keep]
    m = wp.shape[0]
    rows = np.repeat(np.arange(m), J)
    cols = (wp[:, None] * J + np.arange(J)[None, :]).reshape(-1)
    G = sp.csc_matrix((g.reshape(-1), (rows, cols)), shape=(m, n))
    ql = q_lin.reshape(-1, J)[wp]  # (m, 7)
    lo_c = limits.delta_safe + settings.collision_margin - d + np.einsum("ij,ij->i", g, ql)
    P = sp.block_diag([P, sp.csc_matrix((m, m))], format="csc")
    c = np.concatenate([c, np.full(m, settings.slack_penalty)])
    A = sp.vstack([sp.eye(n + m, format="csc"), sp.hstack([G, sp.eye(m)])], format="csc")
    l = np.concatenate([lo.reshape(-1), np.zeros(m), lo_c])
    u = np.concatenate([hi.reshape(-1), np.full(2 * m, np.inf)])
    if settings.dynamics and dt is not None:
        Ad, ld, ud = _dynamics_rows(q_lin, dt, limits, qd0, v_lim)
        A = sp.vstack([A, sp.hstack([Ad, sp.csc_matrix((Ad.shape[0], m))])], format="csc")
        l = np.concatenate([l, ld])
        u = np.concatenate([u, ud])
    return ProjectionQP(P=P, c=c, A=A, l=l, u=u, shape=(B, T, J), n_collision=m)


def osqp_settings(settings: ProjectionSettings) -> dict[str, Any]:
    """OSQP 1.1's settings for the projection QPs (quiet, tolerances, polishing, warm starts)."""
    return {
        "verbose": False,
        "eps_abs": settings.osqp_eps,
        "eps_rel": settings.osqp_eps,
        "max_iter": settings.osqp_max_iter,
        "polishing": True,
        "warm_starting": True,
    }


def solve_projection(qp: ProjectionQP, x0: FloatArray, settings: ProjectionSettings) -> tuple[FloatArray, str]:
    """Solve with OSQP, warm-started at ``x0`` ``(B, T, 7)``: the waypoints (same shape) and
    OSQP's status text (``"solved"`` on success; anything else means the result is unusable)."""
    solver = osqp.OSQP()
    solver.setup(qp.P, qp.c, qp.A, qp.l, qp.u, **osqp_settings(settings))
    n = int(np.prod(qp.shape))
    solver.warm_start(x=np.concatenate([x0.reshape(-1), np.zeros(qp.n_collision)]))
    res = solver.solve(raise_error=False)
    status = str(res.info.status)
    if res.x is None or not np.all(np.isfinite(res.x)):
        return x0.copy(), status if status != "solved" else "non-finite solution"
    return np.asarray(res.x[:n]).reshape(qp.shape), status
