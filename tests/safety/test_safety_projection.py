"""The projection QP's matrices against a reference assembled block by block with scipy.

The reference is the first, straightforward construction (``kron``/``vstack``/``block_diag`` of
each block); the library now assembles the same matrices from cached index triplets.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp

from cadp_gym.safety.barriers import CollisionPairs
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.projection import ProjectionQP, ProjectionSettings, build_projection_qp

FloatArray = np.ndarray


def _ref_smoothness(T: int) -> sp.csr_matrix:
    """Second differences over ``T`` waypoints of 7 joints: ``((T - 2) 7, T 7)``."""
    if T < 3:
        return sp.csr_matrix((0, 7 * T))
    D = sp.diags([np.ones(T - 2), -2 * np.ones(T - 2), np.ones(T - 2)], [0, 1, 2], shape=(T - 2, T))
    return sp.kron(D, sp.eye(7), format="csr")


def _ref_dynamics_rows(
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


def reference_build(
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
    D = _ref_smoothness(T)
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
        Ad, ld, ud = _ref_dynamics_rows(q_lin, dt, limits, qd0, v_lim)
        A = sp.vstack([A, sp.hstack([Ad, sp.csc_matrix((Ad.shape[0], m))])], format="csc")
        l = np.concatenate([l, ld])
        u = np.concatenate([u, ud])
    return ProjectionQP(P=P, c=c, A=A, l=l, u=u, shape=(B, T, J), n_collision=m)


@pytest.mark.parametrize("B,T", [(1, 50), (3, 7), (2, 3), (1, 2)])
@pytest.mark.parametrize("dynamics", [False, True])
@pytest.mark.parametrize("with_qd0", [False, True])
@pytest.mark.parametrize("with_vlim", [False, True])
def test_build_equals_the_blockwise_reference(B: int, T: int, dynamics: bool, with_qd0: bool, with_vlim: bool) -> None:
    rng = np.random.default_rng(B * 100 + T)
    limits = SafetyLimits()
    q_ref = rng.uniform(limits.q_min, limits.q_max, (B, T, 7))
    q_lin = q_ref + rng.normal(0, 0.05, q_ref.shape)
    q_lin[0, min(1, T - 1), 2] = limits.q_max[2] + 0.5  # an empty trust region: clamped to the limit
    m = 9
    pairs = CollisionPairs(
        waypoint=rng.integers(0, B * T, m),
        sphere=rng.integers(0, 30, m),
        obstacle=rng.integers(0, 3, m),
        distance=rng.uniform(-0.02, 0.06, m),
        gradient=rng.normal(size=(m, 7)),
    )
    st = ProjectionSettings(dynamics=dynamics, smoothness_weight=0.7, deviation_weight=1.3)
    dt = rng.uniform(0.05, 0.2, B)
    qd0 = rng.normal(size=(B, 7)) if with_qd0 else None
    v_lim = rng.uniform(0.2, 1.0, (B, T)) if with_vlim else None
    new = build_projection_qp(q_ref, q_lin, pairs, limits, st, dt=dt, qd0=qd0, v_lim=v_lim)
    ref = reference_build(q_ref, q_lin, pairs, limits, st, dt=dt, qd0=qd0, v_lim=v_lim)
    assert new.shape == ref.shape and new.n_collision == ref.n_collision
    for a, b in ((new.P, ref.P), (new.A, ref.A)):
        assert a.shape == b.shape
        assert abs(a - b).max() == 0.0 if a.nnz or b.nnz else True
    np.testing.assert_array_equal(new.c, ref.c)
    np.testing.assert_array_equal(new.l, ref.l)
    np.testing.assert_array_equal(new.u, ref.u)


def test_the_cached_objective_is_not_shared_mutably() -> None:
    limits = SafetyLimits()
    q = np.zeros((1, 5, 7))
    none = CollisionPairs(np.zeros(0, int), np.zeros(0, int), np.zeros(0, int), np.zeros(0), np.zeros((0, 7)))
    a = build_projection_qp(q, q, none, limits, ProjectionSettings())
    with pytest.raises(ValueError):
        a.P.data[0] = 1e9  # read-only: the next build would see it otherwise


def _one_pair_qp(demand: float, settings: ProjectionSettings) -> tuple[ProjectionQP, FloatArray]:
    """Six waypoints at rest at the home pose, one collision row on waypoint 3 asking for
    ``demand`` metres more distance along joint 1's gradient (unit), with dynamics rows."""
    limits = SafetyLimits()
    q = np.tile(np.array([0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8]), (1, 6, 1))
    g = np.zeros((1, 7))
    g[0, 0] = 1.0
    pairs = CollisionPairs(np.array([3]), np.array([5]), np.array([0]), np.array([limits.delta_safe - demand]), g)
    qp = build_projection_qp(q, q, pairs, limits, settings, dt=np.array([0.1]), qd0=np.zeros((1, 7)))
    return qp, q


def test_the_qp_without_slacks_is_the_slack_qp_with_its_slacks_removed() -> None:
    from cadp_gym.safety.projection import _without_slacks

    qp, _ = _one_pair_qp(0.05, ProjectionSettings(dynamics=True))
    n, m = 6 * 7, qp.n_collision
    Pc, c, Ac, lo, hi = _without_slacks(qp)
    P, A = (sp.csc_matrix((x.data, x.indices, x.indptr), shape=x.shape) for x in (Pc, Ac))
    assert Pc.nnz == P.nnz and Ac.nnz == A.nnz and P.has_sorted_indices and A.has_sorted_indices
    rows = np.r_[0:n, n + m : qp.A.shape[0]]
    assert abs(P - qp.P[:n, :n]).max() == 0.0
    assert abs(A - qp.A.tocsr()[rows][:, :n]).max() == 0.0 and A.shape == (qp.A.shape[0] - m, n)
    np.testing.assert_array_equal(c, qp.c[:n])
    np.testing.assert_array_equal(lo, qp.l[rows])
    np.testing.assert_array_equal(hi, qp.u[rows])


@pytest.mark.parametrize("demand", [0.01, 0.05])
def test_hard_first_finds_the_slack_qps_solution_where_the_safe_set_is_in_reach(demand: float) -> None:
    from cadp_gym.safety.projection import solve_projection

    st = ProjectionSettings(dynamics=True, osqp_eps=1e-6)
    qp, q = _one_pair_qp(demand, st)
    a, sa = solve_projection(qp, q, st)
    b, sb = solve_projection(qp, q, ProjectionSettings(dynamics=True, osqp_eps=1e-6, hard_first=False))
    assert sa == sb == "solved"
    np.testing.assert_allclose(a, b, atol=1e-4)
    assert a[0, 3, 0] - q[0, 3, 0] >= demand - 1e-4  # the row holds: joint 1 moved by the demand


def test_hard_first_falls_back_to_the_slacks_out_of_reach_and_below_the_penalty() -> None:
    from cadp_gym.safety.projection import solve_projection

    # 2 m more distance along a unit gradient cannot be had within a 0.25 rad trust region: the
    # hard QP is infeasible and the slack QP moves as far as it may.
    st = ProjectionSettings(dynamics=True, osqp_eps=1e-6)
    qp, q = _one_pair_qp(2.0, st)
    a, status = solve_projection(qp, q, st)
    assert status == "solved"
    b, _ = solve_projection(qp, q, ProjectionSettings(dynamics=True, osqp_eps=1e-6, hard_first=False))
    np.testing.assert_allclose(a, b, atol=1e-4)
    assert 0.0 < a[0, 3, 0] - q[0, 3, 0] <= st.trust_region + 1e-6
    # A penalty too small to pay for the motion: the L1 solution leaves the row violated, which
    # the hard QP cannot; its multiplier exceeds the penalty, so the slack QP is solved.
    cheap = ProjectionSettings(dynamics=True, osqp_eps=1e-6, slack_penalty=1e-3)
    qp, q = _one_pair_qp(0.05, cheap)
    a, _ = solve_projection(qp, q, cheap)
    b, _ = solve_projection(qp, q, replace(cheap, hard_first=False))
    np.testing.assert_allclose(a, b, atol=1e-4)
    assert a[0, 3, 0] - q[0, 3, 0] < 0.01


@pytest.mark.parametrize("demand", [0.05, 2.0])
def test_the_compiled_solver_object_gives_the_interfaces_iterates(
    demand: float, monkeypatch: pytest.MonkeyPatch
) -> None:
    """solve_projection through OSQP's solver object (the default) and through osqp.OSQP: the
    same waypoints and status, bit for bit (in reach: the hard QP; out of reach: the slack QP)."""
    import cadp_gym.safety.projection as projection

    assert projection._EXT is not None  # this OSQP has the compiled solver object
    st = ProjectionSettings(dynamics=True)
    qp, q = _one_pair_qp(demand, st)
    fast = projection.solve_projection(qp, q, st)
    monkeypatch.setattr(projection, "_EXT", None)
    public = projection.solve_projection(qp, q, st)
    assert fast[1] == public[1] == "solved"
    np.testing.assert_array_equal(fast[0], public[0])


@pytest.mark.parametrize("demand,penalty", [(2.0, 1000.0), (0.05, 1e-3), (0.05, 1000.0)])
def test_piqp_solves_the_slack_qp_that_osqp_solves(demand: float, penalty: float) -> None:
    """The slack QP through PIQP's interior point (``slack_solver="piqp"``) against OSQP's ADMM at
    a tight tolerance: the same waypoints, and every row of ``l <= A x <= u`` held to PIQP's own
    tolerance (ADMM's 1e-6 leaves 1e-6). Out of reach, below the penalty, and in reach with the
    hard QP skipped."""
    from cadp_gym.safety.projection import _piqp, solve_projection

    admm = ProjectionSettings(dynamics=True, osqp_eps=1e-7, slack_penalty=penalty, hard_first=False)
    ip = replace(admm, slack_solver="piqp")
    qp, q = _one_pair_qp(demand, admm)
    a, sa = solve_projection(qp, q, admm)
    b, sb = solve_projection(qp, q, ip)
    assert sa == sb == "solved"
    np.testing.assert_allclose(b, a, atol=1e-4)
    x = _piqp(qp).x
    assert x is not None
    Ax = qp.A @ x
    assert np.all(Ax >= qp.l - 1e-7) and np.all(Ax <= qp.u + 1e-7)


def test_the_slack_solver_is_checked() -> None:
    with pytest.raises(ValueError, match="slack_solver"):
        ProjectionSettings(slack_solver="cvxopt")  # type: ignore[arg-type]
