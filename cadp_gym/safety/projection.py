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

import functools
from dataclasses import dataclass
from typing import Any, NamedTuple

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
    osqp_eps: float = 1e-6  # eps_abs = eps_rel
    osqp_max_iter: int = 10000
    osqp_rho: float = 0.1  # OSQP's initial ADMM step (its default); adapted by OSQP as it runs
    hard_first: bool = True  # try the QP without slacks first (see solve_projection)
    hard_iterations: int = 200  # ADMM iterations for that try (median 75 where it is feasible)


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


def _smoothness(T: int, J: int = 7) -> sp.csr_matrix:
    """Second differences over ``T`` waypoints of ``J`` joints: ``((T - 2) J, T J)``."""
    if T < 3:
        return sp.csr_matrix((0, J * T))
    D = sp.diags([np.ones(T - 2), -2 * np.ones(T - 2), np.ones(T - 2)], [0, 1, 2], shape=(T - 2, T))
    return sp.kron(D, sp.eye(J), format="csr")


@functools.lru_cache(maxsize=64)
def _objective(B: int, T: int, J: int, w: float, lam: float) -> sp.csc_matrix:
    """Upper triangle of the Hessian over the ``(B, T, J)`` waypoints: ``B`` copies of
    ``2 (w I + lam D^T D)`` (cached: it depends on the shape and the weights only)."""
    D = _smoothness(T, J)
    H = 2.0 * (w * sp.eye(T * J) + lam * (D.T @ D))
    P = sp.triu(sp.kron(sp.eye(B), H, format="csc"), format="csc")
    P.sort_indices()
    for a in (P.data, P.indices, P.indptr):
        a.setflags(write=False)
    return P


@functools.lru_cache(maxsize=64)
def _dynamics_pattern(T: int, J: int, with_qd0: bool) -> tuple[NDArray[np.int64], NDArray[np.int64], FloatArray, int]:
    """Triplets ``(rows, cols, vals)`` of one plan's constant velocity/acceleration rows and the
    block's row count. Row order: the ``(T - 1) J`` per-joint velocity rows, ``T - 1`` norm rows
    (their values vary: left at 0 here, see :func:`_dynamics_rows`), the ``(T - 2) J``
    second differences, ``J`` end rows ``(q_{T-3} - 2 q_{T-2} + q_{T-1}) / 2``, and with
    ``with_qd0`` ``J`` start rows ``(q_2 - q_0) / 2``."""
    rows: list[NDArray[np.int64]] = []
    cols: list[NDArray[np.int64]] = []
    vals: list[FloatArray] = []
    r0 = 0

    def add(r: NDArray[np.int64], c: NDArray[np.int64], v: FloatArray) -> None:
        rows.append(r.reshape(-1))
        cols.append(c.reshape(-1))
        vals.append(np.broadcast_to(v, r.shape).reshape(-1).astype(np.float64))

    j = np.arange(J)
    if T >= 2:
        i = np.arange(T - 1)[:, None]
        add(i * J + j, i * J + j, np.array(-1.0))
        add(i * J + j, (i + 1) * J + j, np.array(1.0))
        r0 += (T - 1) * J
        r0 += T - 1  # the norm rows
    if T >= 3:
        i = np.arange(T - 2)[:, None]
        for k, v in enumerate((1.0, -2.0, 1.0)):
            add(r0 + i * J + j, (i + k) * J + j, np.array(v))
        r0 += (T - 2) * J
        for k, v in enumerate((0.5, -1.0, 0.5)):
            add(r0 + j, (T - 3 + k) * J + j, np.array(v))
        r0 += J
        if with_qd0:
            add(r0 + j, 0 * J + j, np.array(-0.5))
            add(r0 + j, 2 * J + j, np.array(0.5))
            r0 += J
    empty_i = np.zeros(0, dtype=np.int64)
    out = (
        np.concatenate(rows) if rows else empty_i,
        np.concatenate(cols) if cols else empty_i,
        np.concatenate(vals) if vals else np.zeros(0),
        r0,
    )
    for a in out[:3]:
        a.setflags(write=False)
    return out


def _dynamics_rows(
    q_lin: FloatArray,
    dt: FloatArray,
    limits: SafetyLimits,
    qd0: FloatArray | None,
    v_lim: FloatArray | None,
) -> tuple[tuple[NDArray[np.int64], NDArray[np.int64], FloatArray], int, FloatArray, FloatArray]:
    r"""Velocity and acceleration rows over the ``(B, T, 7)`` waypoints, as triplets
    ``(rows, cols, vals)`` with the row count and the bounds ``(l, u)``.

    Per joint and segment :math:`|q_{k+1} - q_k| \le \dot q^{max} dt`; per segment the norm,
    linearised along the current segment direction :math:`u_k`,
    :math:`u_k^T (q_{k+1} - q_k) \le v_{max} dt`; per joint the finite-difference accelerations of
    :func:`~cadp_gym.safety.barriers.finite_differences` within :math:`\pm a_{max}`. The constant
    part of the pattern is cached per ``(T, J)``; per call only the norm rows' directions and the
    bounds are computed (building these rows with scipy's ``kron``/``vstack`` cost more than
    solving the QP)."""
    B, T, J = q_lin.shape
    pr, pc, pv, R = _dynamics_pattern(T, J, qd0 is not None)
    if R == 0:
        z = np.zeros(0)
        return (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), z), 0, z, z
    h = np.asarray(dt, dtype=np.float64).reshape(B)
    rows, cols, vals, lows, highs = [], [], [], [], []
    n_norm = T - 1 if T >= 2 else 0
    if n_norm:
        diff = np.diff(q_lin, axis=1)  # (B, T-1, 7)
        norm = np.linalg.norm(diff, axis=2, keepdims=True)
        u = np.where(norm > 1e-9, diff / np.maximum(norm, 1e-12), 0.0)
        nr = (T - 1) * J + np.repeat(np.arange(T - 1), 2 * J)
        nc = (np.arange(T - 1)[:, None] * J + np.arange(2 * J)[None, :]).reshape(-1)
        v_seg = np.full((B, T - 1), limits.v_max) if v_lim is None else np.minimum(v_lim[:, :-1], v_lim[:, 1:])
    for b in range(B):
        r_off, c_off = b * R, b * T * J
        rows.append(pr + r_off)
        cols.append(pc + c_off)
        vals.append(pv)
        lo, hi = [], []
        if n_norm:
            rows.append(nr + r_off)
            cols.append(nc + c_off)
            vals.append(np.concatenate([-u[b], u[b]], axis=1).reshape(-1))
            bound = (np.minimum(limits.qd_max[None, :], v_seg[b][:, None]) * h[b]).reshape(-1)
            lo += [-bound, np.full(T - 1, -np.inf)]
            hi += [bound, v_seg[b] * h[b]]
        if T >= 3:
            acc = np.full((T - 1) * J, limits.a_max * h[b] ** 2)
            lo.append(-acc)
            hi.append(acc)
            if qd0 is not None:  # qdd_0 = ((q_2 - q_0) / (2 dt) - qd0) / dt
                lo.append(qd0[b] * h[b] - limits.a_max * h[b] ** 2)
                hi.append(qd0[b] * h[b] + limits.a_max * h[b] ** 2)
        lows.append(np.concatenate(lo))
        highs.append(np.concatenate(hi))
    trip = (np.concatenate(rows), np.concatenate(cols), np.concatenate(vals))
    return trip, B * R, np.concatenate(lows), np.concatenate(highs)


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
    (``qd0`` ``(B, 7)`` the start velocities, ``v_lim`` ``(B, T)`` the norm bound per waypoint).

    ``A`` is assembled once from index triplets (``[I_{n+m}; G, I_m; A_dyn, 0]``) and ``P`` from
    the cached objective, so a build costs a fraction of the solve."""
    B, T, J = q_ref.shape
    n = B * T * J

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
    ql = q_lin.reshape(-1, J)[wp]  # (m, 7)
    lo_c = limits.delta_safe + settings.collision_margin - d + np.einsum("ij,ij->i", g, ql)

    P0 = _objective(B, T, J, float(settings.deviation_weight), float(settings.smoothness_weight))
    indptr = np.concatenate([P0.indptr, np.full(m, P0.indptr[-1], dtype=P0.indptr.dtype)])
    P = sp.csc_matrix((P0.data, P0.indices, indptr), shape=(n + m, n + m))
    c = np.concatenate([-2.0 * settings.deviation_weight * q_ref.reshape(-1), np.full(m, settings.slack_penalty)])

    eye = np.arange(n + m)
    crow = n + m + np.arange(m)
    r_parts = [eye, np.repeat(crow, J), crow]
    c_parts = [eye, (wp[:, None] * J + np.arange(J)[None, :]).reshape(-1), n + np.arange(m)]
    v_parts = [np.ones(n + m), g.reshape(-1), np.ones(m)]
    l_parts = [lo.reshape(-1), np.zeros(m), lo_c]
    u_parts = [hi.reshape(-1), np.full(2 * m, np.inf)]
    n_rows = n + 2 * m
    if settings.dynamics and dt is not None:
        (dr, dc, dv), R, ld, ud = _dynamics_rows(q_lin, np.asarray(dt), limits, qd0, v_lim)
        r_parts.append(dr + n_rows)
        c_parts.append(dc)
        v_parts.append(dv)
        l_parts.append(ld)
        u_parts.append(ud)
        n_rows += R
    A = sp.csc_matrix(
        (np.concatenate(v_parts), (np.concatenate(r_parts), np.concatenate(c_parts))), shape=(n_rows, n + m)
    )
    return ProjectionQP(
        P=P, c=c, A=A, l=np.concatenate(l_parts), u=np.concatenate(u_parts), shape=(B, T, J), n_collision=m
    )


def osqp_settings(settings: ProjectionSettings) -> dict[str, Any]:
    """OSQP 1.1's settings for the projection QPs (quiet, tolerances, polishing, warm starts)."""
    return {
        "verbose": False,
        "eps_abs": settings.osqp_eps,
        "eps_rel": settings.osqp_eps,
        "max_iter": settings.osqp_max_iter,
        "rho": settings.osqp_rho,
        "polishing": True,
        "warm_starting": True,
    }


class _CSC(NamedTuple):
    """A CSC matrix as OSQP's solver object reads one (scipy's attributes, without its checks)."""

    shape: tuple[int, int]
    nnz: int
    data: FloatArray
    indices: NDArray[np.int32]
    indptr: NDArray[np.int32]


def _without_slacks(qp: ProjectionQP) -> tuple[_CSC, FloatArray, _CSC, FloatArray, FloatArray]:
    """The same QP with the collision rows hard: the slack columns and their ``s >= 0`` rows
    dropped (``P, c, A, l, u``). Cut from the CSC arrays directly: the first ``n`` columns of ``A``
    have no entry in the slack rows ``n .. n + m``, so the rows after them move up by ``m``."""
    n, m = int(np.prod(qp.shape)), qp.n_collision
    k = int(qp.P.indptr[n])
    P = _CSC((n, n), k, qp.P.data[:k], qp.P.indices[:k], qp.P.indptr[: n + 1])
    end = int(qp.A.indptr[n])
    idx = qp.A.indices[:end]
    rows = np.where(idx >= n + m, idx - m, idx).astype(qp.A.indices.dtype)
    A = _CSC((qp.A.shape[0] - m, n), end, qp.A.data[:end], rows, qp.A.indptr[: n + 1])
    keep = np.ones(qp.A.shape[0], bool)
    keep[n : n + m] = False
    return P, qp.c[:n], A, qp.l[keep], qp.u[keep]


@dataclass(frozen=True)
class _Solution:
    status: str
    x: FloatArray | None
    y: FloatArray | None


_INFTY = 1e30  # OSQP's infinity (OSQP_INFTY): its Python interface clips the bounds to it


def _osqp(
    P: sp.csc_matrix | _CSC,
    c: FloatArray,
    A: sp.csc_matrix | _CSC,
    l: FloatArray,
    u: FloatArray,
    x0: FloatArray,
    **kw: Any,
) -> _Solution:
    """One OSQP solve of ``min 1/2 x^T P x + c^T x, l <= A x <= u`` (``P`` upper triangular, both
    canonical CSC), warm-started at ``x0``, with the settings ``kw``.

    Through OSQP's compiled solver object where it is there: for these small QPs the Python
    interface's ``setup`` costs about three times the C set-up (it copies the lower triangle of
    ``P`` to check that it is empty, and factorises the KKT matrix a second time to set ``rho``,
    which the settings already hold), and its ``solve`` builds a namespace of every statistic.
    Same problem, same settings, the same iterates (tested against the interface)."""
    if _EXT is None:
        solver = osqp.OSQP(algebra="builtin")  # named: OSQP probes for its other algebras otherwise (0.1 ms)
        P, A = (
            sp.csc_matrix((x.data, x.indices, x.indptr), shape=x.shape) if isinstance(x, _CSC) else x for x in (P, A)
        )
        solver.setup(P, c, A, l, u, **kw)
        solver.warm_start(x=x0)
        res = solver.solve(raise_error=False)
        return _Solution(str(res.info.status), res.x, res.y)
    settings = _EXT.OSQPSettings()
    _EXT.osqp_set_default_settings(settings)
    for key, value in kw.items():
        setattr(settings, key, value)
    m, n = A.shape
    s = _EXT.OSQPSolver(_EXT.CSC(P), c, _EXT.CSC(A), np.maximum(l, -_INFTY), np.minimum(u, _INFTY), m, n, settings)
    s.warm_start(x0, None)
    s.solve()
    return _Solution(str(s.info.status), np.array(s.solution.x), np.array(s.solution.y))


def _compiled_osqp() -> Any:
    try:
        from osqp import ext_builtin

        for name in ("OSQPSettings", "osqp_set_default_settings", "OSQPSolver", "CSC"):
            getattr(ext_builtin, name)
    except (ImportError, AttributeError):  # another OSQP layout: its Python interface
        return None
    return ext_builtin


_EXT = _compiled_osqp()


def solve_projection(qp: ProjectionQP, x0: FloatArray, settings: ProjectionSettings) -> tuple[FloatArray, str]:
    r"""Solve with OSQP, warm-started at ``x0`` ``(B, T, 7)``: the waypoints (same shape) and
    OSQP's status text (``"solved"`` on success; anything else means the result is unusable).

    With ``settings.hard_first`` (default) the QP without slacks is tried first, for at most
    ``hard_iterations`` ADMM iterations. Its solution is the slack QP's whenever it exists and every
    collision row's multiplier is below the penalty :math:`\mu` (the exact-penalty property of the
    L1 slacks), which is checked from OSQP's duals. Only where it does not hold (the linearised safe
    set is out of reach within the trust region, or a multiplier reaches :math:`\mu`) is the slack
    QP solved. The slacks' large multipliers (:math:`\mu` on every violated row) are what makes
    ADMM slow; the hard QP takes about a quarter of the iterations."""
    n, m = int(np.prod(qp.shape)), qp.n_collision
    opts = osqp_settings(settings)
    res = None
    if settings.hard_first:
        P, c, A, lo, hi = _without_slacks(qp)
        hard = _osqp(P, c, A, lo, hi, x0.reshape(-1), **{**opts, "max_iter": settings.hard_iterations})
        # OSQP's y: negative where a lower bound is active; the collision rows follow the n identity rows
        if (
            hard.status == "solved"
            and hard.x is not None
            and hard.y is not None
            and np.all(np.isfinite(hard.x))
            and (m == 0 or float(np.max(-hard.y[n : n + m])) < settings.slack_penalty)
        ):
            res = hard
    if res is None:
        res = _osqp(qp.P, qp.c, qp.A, qp.l, qp.u, np.concatenate([x0.reshape(-1), np.zeros(m)]), **opts)
    status = res.status
    if res.x is None or not np.all(np.isfinite(res.x)):
        return x0.copy(), status if status != "solved" else "non-finite solution"
    return np.asarray(res.x[:n]).reshape(qp.shape), status
