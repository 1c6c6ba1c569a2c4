r"""The compiled (numba) twin of the damped-least-squares iterations of the TCP.

Two callers iterate :math:`\Delta q = J_w^\top (J_w J_w^\top + \lambda^2 I)^{-1} e_w` with
:math:`J_w = [J_p;\ w J_z]`, :math:`e_w = [p^* - p(q);\ w (z^* - z(q))]` (the position rows alone
without a tool axis) and :math:`q` clipped to a box: :func:`cadp_gym.robot.ik.solve_ik` (hundreds
of seeds, 100 iterations, each step capped in norm) and
:func:`cadp_gym.planning.insertion.track_point` (a few rows, 20 iterations per step along an
insertion corridor, the columns of joints at a limit and pushed further out removed in a second
pass). In numpy each iteration is a dozen small array operations (the DH chain, two Jacobians, a
batched solve); the goal IK of the narrow passage made thousands of them, 0.3-0.6 s a reset. This
kernel runs the same iteration as scalar loops per row, with the same formulas, and is tested
equal to the numpy code (``tests/robot/test_ik.py``).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from cadp_gym.robot import fr3

__all__ = ["DH", "TCP_OFFSET", "dls", "dls_batch"]

FloatArray = NDArray[np.float64]

# the DH table as the kernel takes it: cos and sin of the twists, the link lengths and offsets
DH = (
    np.cos(np.asarray(fr3.DH_ALPHA, np.float64)),
    np.sin(np.asarray(fr3.DH_ALPHA, np.float64)),
    np.asarray(fr3.DH_A, np.float64),
    np.asarray(fr3.DH_D, np.float64),
)
TCP_OFFSET = float(fr3.FLANGE_D + fr3.TCP_OFFSET)  # the TCP along frame 7's z (m)


@numba.njit(cache=True)
def _tcp_axis(
    q: FloatArray,
    ca: FloatArray,
    sa: FloatArray,
    a: FloatArray,
    d: FloatArray,
    tcp: float,
    J: FloatArray,
    w: float,
    F: FloatArray,
    N: FloatArray,
    axes: FloatArray,
    orig: FloatArray,
) -> tuple[float, float, float, float, float, float]:
    """TCP and tool axis of one configuration ``q`` ``(7,)``; writes ``[J_p; w J_z]`` ``(6, 7)``
    into ``J`` (``F`` ``(4, 4)``, ``N`` ``(3, 4)``, ``axes`` and ``orig`` ``(7, 3)``: scratch).
    Returns ``(p_x, p_y, p_z, z_x, z_y, z_z)``."""
    F[:, :] = 0.0
    for r in range(4):
        F[r, r] = 1.0
    for i in range(7):
        c, s = math.cos(q[i]), math.sin(q[i])
        # F <- F @ T_i (Craig DH: RotX(alpha) TransX(a) RotZ(q) TransZ(d))
        for r in range(3):
            f0, f1, f2, f3 = F[r, 0], F[r, 1], F[r, 2], F[r, 3]
            N[r, 0] = f0 * c + f1 * s * ca[i] + f2 * s * sa[i]
            N[r, 1] = -f0 * s + f1 * c * ca[i] + f2 * c * sa[i]
            N[r, 2] = -f1 * sa[i] + f2 * ca[i]
            N[r, 3] = f0 * a[i] - f1 * sa[i] * d[i] + f2 * ca[i] * d[i] + f3
        for r in range(3):
            for k in range(4):
                F[r, k] = N[r, k]
            axes[i, r] = F[r, 2]
            orig[i, r] = F[r, 3]
    zx, zy, zz = F[0, 2], F[1, 2], F[2, 2]
    px, py, pz = F[0, 3] + tcp * zx, F[1, 3] + tcp * zy, F[2, 3] + tcp * zz
    for i in range(7):
        ax, ay, az = axes[i, 0], axes[i, 1], axes[i, 2]
        rx, ry, rz = px - orig[i, 0], py - orig[i, 1], pz - orig[i, 2]
        J[0, i] = ay * rz - az * ry
        J[1, i] = az * rx - ax * rz
        J[2, i] = ax * ry - ay * rx
        J[3, i] = w * (ay * zz - az * zy)
        J[4, i] = w * (az * zx - ax * zz)
        J[5, i] = w * (ax * zy - ay * zx)
    return px, py, pz, zx, zy, zz


@numba.njit(cache=True)
def _dls_step(J: FloatArray, e: FloatArray, m: int, lam: float, A: FloatArray, y: FloatArray, dq: FloatArray) -> None:
    """``dq = J^T (J J^T + lam I)^{-1} e`` over the first ``m`` rows of ``J`` ``(6, 7)`` and ``e``
    ``(6,)``, by a Cholesky factorisation (the matrix is symmetric positive definite for
    ``lam > 0``); ``A`` ``(6, 6)`` and ``y`` ``(6,)`` are scratch."""
    for r in range(m):
        for c in range(r + 1):
            acc = 0.0
            for i in range(7):
                acc += J[r, i] * J[c, i]
            A[r, c] = acc
        A[r, r] += lam
    for r in range(m):  # A = L L^T, L in the lower triangle
        for c in range(r + 1):
            acc = A[r, c]
            for k in range(c):
                acc -= A[r, k] * A[c, k]
            A[r, c] = math.sqrt(acc) if r == c else acc / A[c, c]
    for r in range(m):  # L y = e
        acc = e[r]
        for k in range(r):
            acc -= A[r, k] * y[k]
        y[r] = acc / A[r, r]
    for r in range(m - 1, -1, -1):  # L^T x = y
        acc = y[r]
        for k in range(r + 1, m):
            acc -= A[k, r] * y[k]
        y[r] = acc / A[r, r]
    for i in range(7):
        acc = 0.0
        for r in range(m):
            acc += J[r, i] * y[r]
        dq[i] = acc


@numba.njit(cache=True)
def dls_batch(
    q0: FloatArray,
    target: FloatArray,
    axis: FloatArray,
    use_axis: bool,
    axis_weight: float,
    damping: float,
    q_min: FloatArray,
    q_max: FloatArray,
    iterations: int,
    step_cap: float,
    limit_pass: bool,
    ca: FloatArray,
    sa: FloatArray,
    a: FloatArray,
    d: FloatArray,
    tcp: float,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    r"""``iterations`` DLS steps on every row of ``q0`` ``(B, 7)`` towards the TCP ``target``
    ``(3,)`` and, with ``use_axis``, the unit tool axis ``axis`` ``(3,)`` weighted by
    ``axis_weight`` (the position rows alone otherwise). A step longer than ``step_cap`` (rad,
    Euclidean) is scaled down to it; with ``limit_pass``, where a joint sits at ``q_min`` or
    ``q_max`` and the step pushes it further out, the step is solved again without those columns.
    ``q`` is clipped to the box after every step. ``(ca, sa, a, d)``: :data:`DH`; ``tcp``:
    :data:`TCP_OFFSET`. Returns ``(q (B, 7), TCP (B, 3), tool axis (B, 3))`` at the end."""
    B = q0.shape[0]
    m = 6 if use_axis else 3
    q = q0.copy()
    p_out = np.empty((B, 3))
    z_out = np.empty((B, 3))
    J = np.empty((6, 7))
    F, N, axes, orig = np.empty((4, 4)), np.empty((3, 4)), np.empty((7, 3)), np.empty((7, 3))
    A, y = np.empty((6, 6)), np.empty(6)
    e, dq = np.empty(6), np.empty(7)
    lam = damping * damping
    for b in range(B):
        qb = q[b]
        for _ in range(iterations):
            px, py, pz, zx, zy, zz = _tcp_axis(qb, ca, sa, a, d, tcp, J, axis_weight, F, N, axes, orig)
            e[0], e[1], e[2] = target[0] - px, target[1] - py, target[2] - pz
            e[3] = axis_weight * (axis[0] - zx)
            e[4] = axis_weight * (axis[1] - zy)
            e[5] = axis_weight * (axis[2] - zz)
            for _pass in range(2):
                _dls_step(J, e, m, lam, A, y, dq)
                if not limit_pass:
                    break
                blocked = False
                for i in range(7):
                    if (qb[i] <= q_min[i] + 1e-9 and dq[i] < 0) or (qb[i] >= q_max[i] - 1e-9 and dq[i] > 0):
                        blocked = True
                        for r in range(m):
                            J[r, i] = 0.0
                if not blocked:
                    break
            n = 0.0
            for i in range(7):
                n += dq[i] * dq[i]
            k = min(1.0, step_cap / max(math.sqrt(n), 1e-12))
            for i in range(7):
                qb[i] = min(max(qb[i] + k * dq[i], q_min[i]), q_max[i])
        px, py, pz, zx, zy, zz = _tcp_axis(qb, ca, sa, a, d, tcp, J, axis_weight, F, N, axes, orig)
        p_out[b, 0], p_out[b, 1], p_out[b, 2] = px, py, pz
        z_out[b, 0], z_out[b, 1], z_out[b, 2] = zx, zy, zz
    return q, p_out, z_out


def dls(
    q0: FloatArray,
    target: FloatArray,
    axis: FloatArray | None,
    axis_weight: float,
    damping: float,
    q_min: FloatArray,
    q_max: FloatArray,
    iterations: int,
    step_cap: float = math.inf,
    limit_pass: bool = False,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """:func:`dls_batch` on ``q0`` ``(B, 7)`` with the FR3's DH table and TCP, the arrays made
    contiguous float64 and the box ``q_min``, ``q_max`` broadcast to ``(7,)``; ``axis`` ``(3,)``
    unit, or ``None`` for the position rows alone. Returns ``(q, TCP, tool axis)`` as it does."""
    lo, hi = (np.ascontiguousarray(np.broadcast_to(np.asarray(x, np.float64), (7,))) for x in (q_min, q_max))
    zs = np.zeros(3) if axis is None else np.ascontiguousarray(axis, dtype=np.float64)
    return dls_batch(
        np.ascontiguousarray(q0, dtype=np.float64), np.ascontiguousarray(target, dtype=np.float64), zs,
        axis is not None, float(axis_weight), float(damping), lo, hi, int(iterations), float(step_cap),
        bool(limit_pass), *DH, TCP_OFFSET,
    )  # fmt: skip
