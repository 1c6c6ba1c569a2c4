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
from typing import Any, Literal, NamedTuple

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray

from cadp_gym.safety._jit import projection_rows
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
    osqp_scaling: int = 10  # OSQP's Ruiz equilibration iterations (its default)
    osqp_polishing: bool = True  # OSQP's active-set refinement of the ADMM solution
    hard_first: bool = True  # try the QP without slacks first (see solve_projection)
    hard_iterations: int = 200  # ADMM iterations for that try (a feasible one needs far fewer)
    # The solver of the QP with slacks: "osqp" (ADMM, warm-started; the default) or "piqp" (PIQP's
    # proximal interior point, to its own 1e-8 tolerance). ADMM is slow where violated rows'
    # multipliers must climb to mu, an interior point is not (see solve_projection; the iteration
    # counts: docs/performance.md, "Tuning notes").
    slack_solver: Literal["osqp", "piqp"] = "osqp"

    def __post_init__(self) -> None:
        if self.slack_solver not in ("osqp", "piqp"):
            raise ValueError(f"ProjectionSettings.slack_solver must be 'osqp' or 'piqp', got {self.slack_solver!r}")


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


def build_projection_qp(
    q_ref: FloatArray,
    q_lin: FloatArray,
    pairs: CollisionPairs,
    limits: SafetyLimits,
    settings: ProjectionSettings,
    dt: FloatArray | None = None,
    qd0: FloatArray | None = None,
    v_lim: FloatArray | None = None,
    pin_end: bool = False,
) -> ProjectionQP:
    r"""The QP of the module docstring for plans ``q_ref`` ``(B, T, 7)`` linearised at ``q_lin``
    (same shape), with the collision rows of ``pairs`` (``waypoint`` flat in ``B * T``; pairs on
    a start waypoint are dropped, since the start cannot move).

    With ``settings.dynamics`` and the periods ``dt`` ``(B,)``, also velocity and acceleration
    rows: per joint and segment :math:`|q_{k+1} - q_k| \le \min(\dot q^{max}, v_k)\, dt`; per
    segment the norm, linearised along the current segment direction :math:`u_k`,
    :math:`u_k^T (q_{k+1} - q_k) \le v_k\, dt` (``v_k``: ``v_max``, or the smaller of ``v_lim``
    ``(B, T)`` at its two ends); per joint the finite-difference accelerations of
    :func:`~cadp_gym.safety.barriers.finite_differences` (and, with ``qd0`` ``(B, 7)`` the start
    velocities, the start's :math:`((q_2 - q_0) / (2 dt) - \dot q_0) / dt`) within
    :math:`\pm a_{max}`.

    ``pin_end``: the last waypoint is held at ``q_ref[:, -1]`` as the start is (a geometric path
    to a goal configuration; its pairs are dropped too).

    ``A`` (``[I_{n+m}; G, I_m; A_dyn, 0]``) and the bounds are written column by column by one
    compiled pass (:func:`cadp_gym.safety._jit.projection_rows`), ``P`` is the cached objective:
    a build costs a small fraction of the solve."""
    B, T, J = q_ref.shape
    n = B * T * J
    keep = pairs.waypoint % T != 0
    if pin_end:
        keep &= pairs.waypoint % T != T - 1
    wp, g, d = pairs.waypoint[keep], pairs.gradient[keep], pairs.distance[keep]
    m = wp.shape[0]
    ql = q_lin.reshape(-1, J)[wp]  # (m, 7)
    lo_c = limits.delta_safe + settings.collision_margin - d + np.einsum("ij,ij->i", g, ql)

    P0 = _objective(B, T, J, float(settings.deviation_weight), float(settings.smoothness_weight))
    indptr = np.concatenate([P0.indptr, np.full(m, P0.indptr[-1], dtype=P0.indptr.dtype)])
    P = sp.csc_matrix((P0.data, P0.indices, indptr), shape=(n + m, n + m))
    c = np.concatenate([-2.0 * settings.deviation_weight * q_ref.reshape(-1), np.full(m, settings.slack_penalty)])

    dynamics = bool(settings.dynamics and dt is not None)
    h = np.ones(B) if dt is None else np.array(np.broadcast_to(np.asarray(dt, np.float64).reshape(-1), (B,)))
    if v_lim is None:
        v_seg = np.full((B, max(T - 1, 0)), limits.v_max)
    else:
        v_seg = np.minimum(v_lim[:, :-1], v_lim[:, 1:])
    c64 = np.ascontiguousarray
    data, indices, a_ptr, l, u = projection_rows(
        c64(q_ref, np.float64),
        c64(q_lin, np.float64),
        c64(wp, np.int64),
        c64(g, np.float64).reshape(m, J),
        c64(lo_c, np.float64),
        limits.q_min + limits.joint_margin + settings.joint_tolerance,
        limits.q_max - limits.joint_margin - settings.joint_tolerance,
        float(settings.trust_region),
        dynamics,
        h,
        c64(limits.qd_max, np.float64),
        c64(v_seg, np.float64),
        float(limits.a_max),
        np.zeros((B, J)) if qd0 is None else c64(np.broadcast_to(qd0, (B, J)), np.float64),
        qd0 is not None,
    )
    A = sp.csc_matrix((data, indices, a_ptr), shape=(len(l), n + m))
    if pin_end and T > 1:  # the first n rows are the identity on the waypoints
        rows = ((np.arange(B) * T + T - 1)[:, None] * J + np.arange(J)[None, :]).reshape(-1)
        l[rows] = u[rows] = q_ref[:, -1].reshape(-1)
    return ProjectionQP(P=P, c=c, A=A, l=l, u=u, shape=(B, T, J), n_collision=m)


def osqp_settings(settings: ProjectionSettings) -> dict[str, Any]:
    """OSQP 1.1's settings for the projection QPs (quiet, tolerances, polishing, warm starts)."""
    return {
        "verbose": False,
        "eps_abs": settings.osqp_eps,
        "eps_rel": settings.osqp_eps,
        "max_iter": settings.osqp_max_iter,
        "rho": settings.osqp_rho,
        "scaling": settings.osqp_scaling,
        "polishing": settings.osqp_polishing,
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
        solver = osqp.OSQP(algebra="builtin")  # named: OSQP probes for its other algebras otherwise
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


def _piqp(qp: ProjectionQP) -> _Solution:
    """The slack QP solved by PIQP's sparse proximal interior-point method (Schwan et al., 2023).

    OSQP's form ``l <= A x <= u`` becomes PIQP's: the first ``n + m`` rows of ``A`` are the
    identity (module docstring), so they are the bounds ``x_l <= x <= x_u``; the rest are the
    general rows ``h_l <= G x <= h_u`` (infinite bounds are PIQP's "no bound"), cut from the CSC
    arrays without scipy's row slicing. An interior point converges in a few tens of iterations
    whatever the multipliers, where ADMM takes thousands to raise the violated rows' to ``mu``."""
    import piqp  # on first use (a dependency, but only this path needs it loaded)

    k = qp.A.shape[1]  # n + m columns, and as many identity rows first
    idx = qp.A.indices
    keep = idx >= k
    counts = np.diff(qp.A.indptr) - 1  # one identity entry per column
    indptr = np.concatenate([[0], np.cumsum(counts)]).astype(qp.A.indptr.dtype)
    G = sp.csc_matrix((qp.A.data[keep], idx[keep] - k, indptr), shape=(qp.A.shape[0] - k, k))
    # PIQP's binding takes writeable arrays only; P shares the cached objective's read-only ones
    P = sp.csc_matrix((qp.P.data.copy(), qp.P.indices.copy(), qp.P.indptr.copy()), shape=qp.P.shape)
    solver = piqp.SparseSolver()
    solver.settings.verbose = False
    solver.setup(P, qp.c, None, None, G, qp.l[k:], qp.u[k:], qp.l[:k], qp.u[:k])
    status = solver.solve()
    name = "solved" if status == piqp.PIQP_SOLVED else f"piqp: {status.name}"
    return _Solution(name, np.array(solver.result.x), None)


def solve_projection(qp: ProjectionQP, x0: FloatArray, settings: ProjectionSettings) -> tuple[FloatArray, str]:
    r"""Solve with OSQP (the slack QP optionally with PIQP, below), warm-started at ``x0``
    ``(B, T, 7)``: the waypoints (same shape) and the solver's status text (``"solved"`` on
    success; anything else means the result is unusable).

    With ``settings.hard_first`` (default) the QP without slacks is tried first, for at most
    ``hard_iterations`` ADMM iterations. Its solution is the slack QP's whenever it exists and every
    collision row's multiplier is below the penalty :math:`\mu` (the exact-penalty property of the
    L1 slacks), which is checked from OSQP's duals. Only where it does not hold (the linearised safe
    set is out of reach within the trust region, or a multiplier reaches :math:`\mu`) is the slack
    QP solved. The slacks' large multipliers (:math:`\mu` on every violated row) are what makes
    ADMM slow; the hard QP takes about a quarter of the iterations. The slack QP goes to OSQP too,
    or with ``settings.slack_solver="piqp"`` to PIQP's interior point (:func:`_piqp`): on 53 slack
    QPs of the wrapper in the dynamic scene 2.2 ms against ADMM's 13.1 ms (means) and 19 iterations
    against 1,475 (medians), the largest row violation 1e-11 against ADMM's 3e-4. PIQP's status reads
    ``"solved"`` on success, ``"piqp: <its status>"`` otherwise."""
    n, m = int(np.prod(qp.shape)), qp.n_collision
    opts = osqp_settings(settings)
    res: _Solution | None = None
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
        if settings.slack_solver == "piqp":
            res = _piqp(qp)
        else:
            res = _osqp(qp.P, qp.c, qp.A, qp.l, qp.u, np.concatenate([x0.reshape(-1), np.zeros(m)]), **opts)
    status = res.status
    if res.x is None or not np.all(np.isfinite(res.x)):
        return x0.copy(), status if status != "solved" else "non-finite solution"
    return np.asarray(res.x[:n]).reshape(qp.shape), status
