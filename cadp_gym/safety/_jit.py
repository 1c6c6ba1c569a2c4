r"""Compiled (numba) kernels for the verifier's hot loop: the closest sphere-obstacle pair.

The same formulas as :mod:`cadp_gym.scene._kernels` (tested equal to them), written as scalar
loops that numba compiles once (cached on disk): for each configuration ``n`` and each of its
spheres ``s``, the signed distance to every obstacle present at the configuration's time, minus
the sphere's radius, and to the table for the spheres above the base; the smallest of them and the
pair that attains it. A pair whose bounding balls are no nearer than the best pair so far is
skipped (its distance cannot be smaller), so most pairs cost one squared norm. Numpy needs one
temporary array per operation over all ``N S K`` pairs, which is memory traffic this loop does not
make.

The other kernels follow the same pattern, each tested against the numpy code it stands for: the
barrier pass, the DH chain, the sphere centres and the inverse dynamics, the projection's near pairs with their
gradients (:func:`near_pairs`) and its QP matrices (:func:`projection_rows`), the SMC tick and the
Hermite samples. (The segment shaping and stops live with their numpy twins in
:mod:`cadp_gym.safety.segments`.)
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

__all__ = [
    "barrier_pass",
    "closest_pairs",
    "hermite_batch",
    "link_frames_batch",
    "near_pairs",
    "position_estimate",
    "projection_rows",
    "report_reductions",
    "rnea_batch",
    "smc_tick",
    "sphere_centers_batch",
    "zone_speed_limit",
]

FloatArray = NDArray[np.float64]


@numba.njit(cache=True, fastmath=False)
def _local_distance(kind: int, x: float, y: float, z: float, sx: float, sy: float, sz: float) -> float:
    if kind == 1:  # sphere
        return math.sqrt(x * x + y * y + z * z) - sx
    if kind == 0:  # box, half extents (sx, sy, sz)
        ex, ey, ez = abs(x) - sx, abs(y) - sy, abs(z) - sz
        ox, oy, oz = max(ex, 0.0), max(ey, 0.0), max(ez, 0.0)
        return math.sqrt(ox * ox + oy * oy + oz * oz) + min(max(ex, max(ey, ez)), 0.0)
    if kind == 2:  # capped cylinder, radius sx, half height sy
        er = math.sqrt(x * x + y * y) - sx
        ez = abs(z) - sy
        orr, oz = max(er, 0.0), max(ez, 0.0)
        return math.sqrt(orr * orr + oz * oz) + min(max(er, ez), 0.0)
    # capsule, radius sx, half length sy
    ez = max(abs(z) - sy, 0.0)
    return math.sqrt(x * x + y * y + ez * ez) - sx


@numba.njit(cache=True, inline="always")
def _to_local(rot: FloatArray, k: int, qx: float, qy: float, qz: float) -> tuple[float, float, float]:
    """``R_k^T q``: a world offset in obstacle ``k``'s axes (``rot`` columns = local axes)."""
    return (
        rot[k, 0, 0] * qx + rot[k, 1, 0] * qy + rot[k, 2, 0] * qz,
        rot[k, 0, 1] * qx + rot[k, 1, 1] * qy + rot[k, 2, 1] * qz,
        rot[k, 0, 2] * qx + rot[k, 1, 2] * qy + rot[k, 2, 2] * qz,
    )


@numba.njit(cache=True, inline="always")
def _sphere_centers(frames: FloatArray, n: int, link: NDArray[np.int64], local: FloatArray, out: FloatArray) -> None:
    """``out[s] = T_{link[s]} (local[s], 1)`` for configuration ``n`` of ``frames``: the sphere
    centres ``(S, 3)`` in the world."""
    for s in range(link.shape[0]):
        lk = link[s]
        c0, c1, c2 = local[s, 0], local[s, 1], local[s, 2]
        for i in range(3):
            out[s, i] = (
                frames[n, lk, i, 0] * c0 + frames[n, lk, i, 1] * c1 + frames[n, lk, i, 2] * c2 + frames[n, lk, i, 3]
            )


@numba.njit(cache=True)
def sphere_centers_batch(frames: FloatArray, link: NDArray[np.int64], local: FloatArray) -> FloatArray:
    """The sphere centres ``(N, S, 3)`` in the world of frames ``(N, 8, 4, 4)``:
    ``T_{link[s]} (local[s], 1)`` (as :meth:`cadp_gym.safety.model.RobotModel.sphere_centers`'s
    matrix product, without its transposed copy of the frames)."""
    out = np.empty((frames.shape[0], link.shape[0], 3))
    for n in range(frames.shape[0]):
        _sphere_centers(frames, n, link, local, out[n])
    return out


@numba.njit(cache=True, fastmath=False)
def closest_pairs(
    centers: FloatArray,  # (N, S, 3)
    times: FloatArray,  # (N,)
    radii: FloatArray,  # (S,)
    table_spheres: NDArray[np.bool_],  # (S,)
    table_height: float,  # nan: no table
    kinds: NDArray[np.int64],  # (K,) 0 box, 1 sphere, 2 cylinder, 3 capsule
    pos: FloatArray,  # (K, 3) at t = 0
    vel: FloatArray,  # (K, 3)
    rot: FloatArray,  # (K, 3, 3), columns = local axes
    sizes: FloatArray,  # (K, 3)
    appear: FloatArray,  # (K,)
    bound: FloatArray,  # (K,) radius of a ball about pos that holds the obstacle
    reach: FloatArray,  # (K, 2) the obstacle grown by reach[k, 0] + reach[k, 1] t (m; m, m/s)
) -> tuple[FloatArray, NDArray[np.int64], NDArray[np.int64]]:
    """Smallest sphere distance per configuration ``(N,)``, its sphere ``(N,)`` and obstacle
    ``(N,)`` (-1 the table, -2 nothing)."""
    n_cfg, n_sph = centers.shape[0], centers.shape[1]
    n_obs = kinds.shape[0]
    best = np.full(n_cfg, np.inf)
    best_s = np.zeros(n_cfg, dtype=np.int64)
    best_o = np.full(n_cfg, -2, dtype=np.int64)
    has_table = not math.isnan(table_height)
    for n in range(n_cfg):
        t = times[n]
        for s in range(n_sph):
            px, py, pz = centers[n, s, 0], centers[n, s, 1], centers[n, s, 2]
            r = radii[s]
            if has_table and table_spheres[s]:
                d = pz - r - table_height
                if d < best[n]:
                    best[n], best_s[n], best_o[n] = d, s, -1
            for k in range(n_obs):
                if appear[k] > t:
                    continue
                qx = px - pos[k, 0] - vel[k, 0] * t
                qy = py - pos[k, 1] - vel[k, 1] * t
                qz = pz - pos[k, 2] - vel[k, 2] * t
                g = reach[k, 0] + reach[k, 1] * t
                # broad phase: the ball that holds the obstacle is no nearer than the best so far
                lb = bound[k] + g + r + best[n]
                if lb > 0.0 and qx * qx + qy * qy + qz * qz >= lb * lb:
                    continue
                x, y, z = _to_local(rot, k, qx, qy, qz)
                d = _local_distance(kinds[k], x, y, z, sizes[k, 0], sizes[k, 1], sizes[k, 2]) - r - g
                if d < best[n]:
                    best[n], best_s[n], best_o[n] = d, s, k
    return best, best_s, best_o


@numba.njit(cache=True, inline="always")
def _unit3(x: float, y: float, z: float) -> tuple[float, float, float]:
    n = math.sqrt(x * x + y * y + z * z)
    if n > 0.0:
        return x / n, y / n, z / n
    return x, y, z


@numba.njit(cache=True)
def _local_gradient(
    kind: int, x: float, y: float, z: float, sx: float, sy: float, sz: float
) -> tuple[float, float, float]:
    """The gradient of :func:`_local_distance` in the primitive's frame (the formulas of
    :func:`cadp_gym.safety.field._local_gradient`, tested equal; the same subgradients on edges)."""
    gx = 1.0 if x >= 0 else -1.0
    gy = 1.0 if y >= 0 else -1.0
    gz = 1.0 if z >= 0 else -1.0
    if kind == 1:  # sphere
        if x == 0.0 and y == 0.0 and z == 0.0:
            return 0.0, 0.0, 1.0
        return _unit3(x, y, z)
    if kind == 0:  # box: outside, the direction to the nearest point; inside, the nearest face
        ex, ey, ez = abs(x) - sx, abs(y) - sy, abs(z) - sz
        if ex > 0.0 or ey > 0.0 or ez > 0.0:
            ux, uy, uz = _unit3(max(ex, 0.0), max(ey, 0.0), max(ez, 0.0))
            return gx * ux, gy * uy, gz * uz
        if ex >= ey and ex >= ez:
            return gx, 0.0, 0.0
        if ey >= ez:
            return 0.0, gy, 0.0
        return 0.0, 0.0, gz
    rho = math.sqrt(x * x + y * y)
    ux, uy = (x / rho, y / rho) if rho > 0.0 else (1.0, 0.0)
    ez = abs(z) - sy
    if kind == 3:  # capsule
        return _unit3(x, y, gz * max(ez, 0.0))
    er = rho - sx  # capped cylinder: (radial, axial) components
    if er > 0.0 or ez > 0.0:
        a, b = max(er, 0.0), max(ez, 0.0)
        n = math.sqrt(a * a + b * b)
        ra, rb = (a / n, b / n) if n > 0.0 else (a, b)
    elif er > ez:
        ra, rb = 1.0, 0.0
    else:
        ra, rb = 0.0, 1.0
    return ux * ra, uy * ra, gz * rb


@numba.njit(cache=True)
def near_pairs(
    q: FloatArray,  # (N, 7)
    times: FloatArray,  # (N,)
    cutoff: float,
    per_waypoint: int,
    sphere_link: NDArray[np.int64],  # (S,)
    sphere_center: FloatArray,  # (S, 3)
    radii: FloatArray,  # (S,)
    table_spheres: NDArray[np.bool_],  # (S,)
    table_height: float,  # nan: no table
    chain: NDArray[np.bool_],  # (S, 7): joint j moves sphere s
    kinds: NDArray[np.int64],  # the obstacle field, as closest_pairs
    pos: FloatArray,
    vel: FloatArray,
    rot: FloatArray,
    sizes: FloatArray,
    appear: FloatArray,
    bound: FloatArray,
    reach: FloatArray,
    ca: FloatArray,
    sa: FloatArray,
    dh_a: FloatArray,
    dh_d: FloatArray,
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64], FloatArray, FloatArray]:
    """The up to ``per_waypoint`` closest (sphere, obstacle-or-table) pairs of each configuration
    whose signed distance is below ``cutoff``, closest first, linearised: the formulas of
    :meth:`cadp_gym.safety.barriers.Barriers.collision_pairs_reference` (tested equal) in one
    pass, with the broad phase of :func:`closest_pairs` against the current ``per_waypoint``-th
    distance. Returns ``waypoint``, ``sphere``, ``obstacle`` (-1 the table) ``(P,)``, ``distance``
    ``(P,)`` and the gradient ``(P, 7)``, :math:`\nabla_q d = J_p(q)^T n`: the obstacle's outward
    normal ``n`` at the sphere's centre ``p`` (the table's ``+z``) through the centre's positional
    Jacobian, whose column ``j`` is :math:`z_j \times (p - o_j)` where joint ``j`` moves the sphere."""
    N, S, K = q.shape[0], sphere_link.shape[0], kinds.shape[0]
    has_table = not math.isnan(table_height)
    m = min(per_waypoint, S * (K + 1))
    frames = link_frames_batch(q, ca, sa, dh_a, dh_d)
    wp = np.empty(N * m, dtype=np.int64)
    sph = np.empty(N * m, dtype=np.int64)
    obs = np.empty(N * m, dtype=np.int64)
    dist = np.empty(N * m)
    grad = np.zeros((N * m, 7))
    bd = np.empty(m)  # the waypoint's best pairs so far, ascending (a later tie stays behind)
    bs = np.empty(m, dtype=np.int64)
    bo = np.empty(m, dtype=np.int64)
    centers = np.empty((S, 3))
    count = 0
    for n in range(N):
        t = times[n]
        nb = 0
        _sphere_centers(frames, n, sphere_link, sphere_center, centers)
        for s in range(S):
            px, py, pz = centers[s, 0], centers[s, 1], centers[s, 2]
            r = radii[s]
            for k in range(K + 1):  # the obstacles, then the table (the reference's column order)
                if k < K:
                    if appear[k] > t:
                        continue
                    qx = px - pos[k, 0] - vel[k, 0] * t
                    qy = py - pos[k, 1] - vel[k, 1] * t
                    qz = pz - pos[k, 2] - vel[k, 2] * t
                    limit = cutoff if nb < m else min(cutoff, bd[m - 1])
                    g = reach[k, 0] + reach[k, 1] * t
                    lb = bound[k] + g + r + limit  # no nearer than the ball that holds the obstacle
                    if lb > 0.0 and qx * qx + qy * qy + qz * qz >= lb * lb:
                        continue
                    x, y, z = _to_local(rot, k, qx, qy, qz)
                    d = _local_distance(kinds[k], x, y, z, sizes[k, 0], sizes[k, 1], sizes[k, 2]) - r - g
                    o = k
                else:
                    if not (has_table and table_spheres[s]):
                        continue
                    d = pz - r - table_height
                    o = -1
                if not d < cutoff or (nb == m and not d < bd[m - 1]):
                    continue
                i = min(nb, m - 1)  # insert after every pair not farther
                while i > 0 and bd[i - 1] > d:
                    bd[i], bs[i], bo[i] = bd[i - 1], bs[i - 1], bo[i - 1]
                    i -= 1
                bd[i], bs[i], bo[i] = d, s, o
                nb = min(nb + 1, m)
        for j in range(nb):
            s, o = bs[j], bo[j]
            px, py, pz = centers[s, 0], centers[s, 1], centers[s, 2]
            if o < 0:
                nx, ny, nz = 0.0, 0.0, 1.0
            else:
                qx = px - pos[o, 0] - t * vel[o, 0]
                qy = py - pos[o, 1] - t * vel[o, 1]
                qz = pz - pos[o, 2] - t * vel[o, 2]
                x, y, z = _to_local(rot, o, qx, qy, qz)
                lx, ly, lz = _local_gradient(kinds[o], x, y, z, sizes[o, 0], sizes[o, 1], sizes[o, 2])
                nx = rot[o, 0, 0] * lx + rot[o, 0, 1] * ly + rot[o, 0, 2] * lz  # R g
                ny = rot[o, 1, 0] * lx + rot[o, 1, 1] * ly + rot[o, 1, 2] * lz
                nz = rot[o, 2, 0] * lx + rot[o, 2, 1] * ly + rot[o, 2, 2] * lz
            for jj in range(7):
                if chain[s, jj]:
                    zx, zy, zz = frames[n, jj + 1, 0, 2], frames[n, jj + 1, 1, 2], frames[n, jj + 1, 2, 2]
                    rx = px - frames[n, jj + 1, 0, 3]
                    ry = py - frames[n, jj + 1, 1, 3]
                    rz = pz - frames[n, jj + 1, 2, 3]
                    cx, cy, cz = _cr(zx, zy, zz, rx, ry, rz)
                    grad[count, jj] = nx * cx + ny * cy + nz * cz
            wp[count], sph[count], obs[count], dist[count] = n, s, o, bd[j]
            count += 1
    return wp[:count], sph[:count], obs[:count], dist[:count], grad[:count]


@numba.njit(cache=True)
def projection_rows(
    q_ref: FloatArray,  # (B, T, J)
    q_lin: FloatArray,  # (B, T, J)
    wp: NDArray[np.int64],  # (m,) the collision rows' waypoints, flat in B * T, none a start
    g: FloatArray,  # (m, J) their gradients
    lo_c: FloatArray,  # (m,) their lower bounds
    q_lo: FloatArray,  # (J,) the joint box, margins included
    q_hi: FloatArray,
    rho: float,  # trust region
    dynamics: bool,
    h: FloatArray,  # (B,) periods
    qd_max: FloatArray,  # (J,)
    v_seg: FloatArray,  # (B, T - 1) the norm bound of each segment
    a_max: float,
    qd0: FloatArray,  # (B, J), used if has_qd0
    has_qd0: bool,
) -> tuple[FloatArray, NDArray[np.int32], NDArray[np.int32], FloatArray, FloatArray]:
    """``A`` as CSC arrays ``(data, indices, indptr)`` with the bounds ``l, u`` of
    :func:`cadp_gym.safety.projection.build_projection_qp`: the rows ``[I_{n+m}; G, I_m; A_dyn, 0]``
    (identity, collision, then per plan the velocity, norm, acceleration, end and start rows that
    its docstring states), written column by column in ascending row order, explicit zeros kept:
    the canonical matrix of the blockwise assembly (tested against it)."""
    B, T, J = q_ref.shape
    n = B * T * J
    m = wp.shape[0]
    R = 0
    if dynamics and T >= 2:
        R = (T - 1) * J + (T - 1)
        if T >= 3:
            R += (T - 2) * J + J + (J if has_qd0 else 0)
    n_rows = n + 2 * m + B * R
    # the collision rows of each waypoint, in row order (a counting sort on wp)
    first = np.zeros(B * T + 1, dtype=np.int64)
    for i in range(m):
        first[wp[i] + 1] += 1
    for w in range(B * T):
        first[w + 1] += first[w]
    order = np.empty(m, dtype=np.int64)
    fill = first[:-1].copy()
    for i in range(m):
        order[fill[wp[i]]] = i
        fill[wp[i]] += 1
    # the unit directions of the norm rows
    u = np.zeros((B, max(T - 1, 0), J))
    if R:
        for b in range(B):
            for i in range(T - 1):
                sq = 0.0
                for j in range(J):
                    x = q_lin[b, i + 1, j] - q_lin[b, i, j]
                    sq += x * x
                nrm = math.sqrt(sq)
                if nrm > 1e-9:
                    for j in range(J):
                        u[b, i, j] = (q_lin[b, i + 1, j] - q_lin[b, i, j]) / max(nrm, 1e-12)
    cap = n + 2 * m + m * J + B * T * J * 9 + 1
    data = np.empty(cap)
    indices = np.empty(cap, dtype=np.int32)
    indptr = np.zeros(n + m + 1, dtype=np.int32)
    e = 0
    for b in range(B):
        base = n + 2 * m + b * R
        r_norm = base + (T - 1) * J
        r_acc = r_norm + (T - 1)
        r_end = r_acc + (T - 2) * J
        r_start = r_end + J
        for k in range(T):
            w = b * T + k
            for j in range(J):
                col = w * J + j
                data[e], indices[e] = 1.0, col
                e += 1
                for t in range(first[w], first[w + 1]):
                    i = order[t]
                    data[e], indices[e] = g[i, j], n + m + i
                    e += 1
                if R:
                    if k >= 1:
                        data[e], indices[e] = 1.0, base + (k - 1) * J + j
                        e += 1
                    if k <= T - 2:
                        data[e], indices[e] = -1.0, base + k * J + j
                        e += 1
                    if k >= 1:
                        data[e], indices[e] = u[b, k - 1, j], r_norm + k - 1
                        e += 1
                    if k <= T - 2:
                        data[e], indices[e] = -u[b, k, j], r_norm + k
                        e += 1
                    if T >= 3:
                        for i, v in ((k - 2, 1.0), (k - 1, -2.0), (k, 1.0)):
                            if 0 <= i <= T - 3:
                                data[e], indices[e] = v, r_acc + i * J + j
                                e += 1
                        if k >= T - 3:
                            data[e], indices[e] = (0.5, -1.0, 0.5)[k - (T - 3)], r_end + j
                            e += 1
                        if has_qd0 and (k == 0 or k == 2):
                            data[e], indices[e] = -0.5 if k == 0 else 0.5, r_start + j
                            e += 1
                indptr[col + 1] = e
    for i in range(m):  # the slack columns
        data[e], indices[e] = 1.0, n + i
        data[e + 1], indices[e + 1] = 1.0, n + m + i
        e += 2
        indptr[n + i + 1] = e
    lo = np.empty(n_rows)
    hi = np.empty(n_rows)
    for b in range(B):
        for k in range(T):
            for j in range(J):
                r = (b * T + k) * J + j
                if k == 0:
                    lo[r] = hi[r] = q_ref[b, 0, j]
                    continue
                a = max(q_lo[j], q_lin[b, k, j] - rho)
                z = min(q_hi[j], q_lin[b, k, j] + rho)
                if a > z:  # further than rho outside a limit: go to the limit
                    a = z = min(max(q_lin[b, k, j], q_lo[j]), q_hi[j])
                lo[r], hi[r] = a, z
    for i in range(m):
        lo[n + i], hi[n + i] = 0.0, np.inf
        lo[n + m + i], hi[n + m + i] = lo_c[i], np.inf
    for b in range(B):
        if not R:
            break
        base = n + 2 * m + b * R
        hb = h[b]
        for i in range(T - 1):
            for j in range(J):
                bound = min(qd_max[j], v_seg[b, i]) * hb
                lo[base + i * J + j], hi[base + i * J + j] = -bound, bound
            r = base + (T - 1) * J + i
            lo[r], hi[r] = -np.inf, v_seg[b, i] * hb
        if T >= 3:
            acc = a_max * hb**2
            r0 = base + (T - 1) * J + (T - 1)
            for r in range(r0, r0 + (T - 1) * J):
                lo[r], hi[r] = -acc, acc
            if has_qd0:
                r0 += (T - 1) * J
                for j in range(J):
                    lo[r0 + j] = qd0[b, j] * hb - acc
                    hi[r0 + j] = qd0[b, j] * hb + acc
    return data[:e].copy(), indices[:e].copy(), indptr, lo, hi


@numba.njit(cache=True)
def link_frames_batch(q: FloatArray, ca: FloatArray, sa: FloatArray, a: FloatArray, d: FloatArray) -> FloatArray:
    """DH frames 0..7 of configurations ``q`` ``(N, 7)`` -> ``(N, 8, 4, 4)`` (Craig's convention, as
    :func:`cadp_gym.robot.kinematics.link_frames`; ``ca``, ``sa`` the twists' cos and sin)."""
    n = q.shape[0]
    out = np.zeros((n, 8, 4, 4))
    T = np.zeros((4, 4))
    for b in range(n):
        for r in range(4):
            out[b, 0, r, r] = 1.0
        for i in range(7):
            c, s = math.cos(q[b, i]), math.sin(q[b, i])
            T[0, 0], T[0, 1], T[0, 2], T[0, 3] = c, -s, 0.0, a[i]
            T[1, 0], T[1, 1], T[1, 2], T[1, 3] = s * ca[i], c * ca[i], -sa[i], -sa[i] * d[i]
            T[2, 0], T[2, 1], T[2, 2], T[2, 3] = s * sa[i], c * sa[i], ca[i], ca[i] * d[i]
            for r in range(3):
                for k in range(4):
                    acc = 0.0
                    for j in range(3):
                        acc += out[b, i, r, j] * T[j, k]
                    if k == 3:
                        acc += out[b, i, r, 3]
                    out[b, i + 1, r, k] = acc
            out[b, i + 1, 3, 3] = 1.0
    return out


@numba.njit(cache=True, inline="always")
def _cr(ax: float, ay: float, az: float, bx: float, by: float, bz: float) -> tuple[float, float, float]:
    return ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx


@numba.njit(cache=True)
def rnea_batch(
    frames: FloatArray,  # (N, 8, 4, 4)
    qd: FloatArray,  # (N, 7)
    qdd: FloatArray,  # (N, 7)
    mass: FloatArray,  # (7,)
    first: FloatArray,  # (7, 3): m c in the link frame
    inertia: FloatArray,  # (7, 3, 3): about the frame origin, in link axes
    armature: FloatArray,  # (7,)
    gravity: FloatArray,  # (3,)
) -> FloatArray:
    """The cumulative-sum inverse dynamics of
    :meth:`cadp_gym.safety.model.RobotModel.inverse_dynamics`, as scalar loops: ``(N, 7)``."""
    n = qd.shape[0]
    tau = np.zeros((n, 7))
    w = np.zeros((7, 3))
    dw = np.zeros((7, 3))
    ac = np.zeros((7, 3))
    F = np.zeros((7, 3))
    Nm = np.zeros((7, 3))
    Rt = np.zeros((3, 3))
    lw = np.zeros(3)
    ld = np.zeros(3)
    iw = np.zeros(3)
    idw = np.zeros(3)
    for b in range(n):
        wx = wy = wz = 0.0
        dx = dy = dz = 0.0
        for i in range(7):
            zx, zy, zz = frames[b, i + 1, 0, 2], frames[b, i + 1, 1, 2], frames[b, i + 1, 2, 2]
            v = qd[b, i]
            cx, cy, cz = _cr(wx, wy, wz, v * zx, v * zy, v * zz)
            a = qdd[b, i]
            dx, dy, dz = dx + a * zx + cx, dy + a * zy + cy, dz + a * zz + cz
            wx, wy, wz = wx + v * zx, wy + v * zy, wz + v * zz
            w[i, 0], w[i, 1], w[i, 2] = wx, wy, wz
            dw[i, 0], dw[i, 1], dw[i, 2] = dx, dy, dz
        ac[0, 0], ac[0, 1], ac[0, 2] = -gravity[0], -gravity[1], -gravity[2]
        for i in range(6):
            rx = frames[b, i + 2, 0, 3] - frames[b, i + 1, 0, 3]
            ry = frames[b, i + 2, 1, 3] - frames[b, i + 1, 1, 3]
            rz = frames[b, i + 2, 2, 3] - frames[b, i + 1, 2, 3]
            ax1, ay1, az1 = _cr(dw[i, 0], dw[i, 1], dw[i, 2], rx, ry, rz)
            ux, uy, uz = _cr(w[i, 0], w[i, 1], w[i, 2], rx, ry, rz)
            ax2, ay2, az2 = _cr(w[i, 0], w[i, 1], w[i, 2], ux, uy, uz)
            ac[i + 1, 0] = ac[i, 0] + ax1 + ax2
            ac[i + 1, 1] = ac[i, 1] + ay1 + ay2
            ac[i + 1, 2] = ac[i, 2] + az1 + az2
        for i in range(7):
            for r in range(3):  # R^T, to take world vectors into the link's axes
                for c in range(3):
                    Rt[r, c] = frames[b, i + 1, c, r]
            # world-axis first moment h = R first
            f0, f1, f2 = first[i, 0], first[i, 1], first[i, 2]
            hx = Rt[0, 0] * f0 + Rt[1, 0] * f1 + Rt[2, 0] * f2
            hy = Rt[0, 1] * f0 + Rt[1, 1] * f1 + Rt[2, 1] * f2
            hz = Rt[0, 2] * f0 + Rt[1, 2] * f1 + Rt[2, 2] * f2
            wxi, wyi, wzi = w[i, 0], w[i, 1], w[i, 2]
            dxi, dyi, dzi = dw[i, 0], dw[i, 1], dw[i, 2]
            c1x, c1y, c1z = _cr(dxi, dyi, dzi, hx, hy, hz)
            ux, uy, uz = _cr(wxi, wyi, wzi, hx, hy, hz)
            c2x, c2y, c2z = _cr(wxi, wyi, wzi, ux, uy, uz)
            m = mass[i]
            F[i, 0] = m * ac[i, 0] + c1x + c2x
            F[i, 1] = m * ac[i, 1] + c1y + c2y
            F[i, 2] = m * ac[i, 2] + c1z + c2z
            # I_world v = R (I (R^T v)) for v = dw and v = w
            for r in range(3):
                lw[r] = Rt[r, 0] * wxi + Rt[r, 1] * wyi + Rt[r, 2] * wzi
                ld[r] = Rt[r, 0] * dxi + Rt[r, 1] * dyi + Rt[r, 2] * dzi
            for r in range(3):
                iw[r] = inertia[i, r, 0] * lw[0] + inertia[i, r, 1] * lw[1] + inertia[i, r, 2] * lw[2]
                idw[r] = inertia[i, r, 0] * ld[0] + inertia[i, r, 1] * ld[1] + inertia[i, r, 2] * ld[2]
            gwx = Rt[0, 0] * iw[0] + Rt[1, 0] * iw[1] + Rt[2, 0] * iw[2]
            gwy = Rt[0, 1] * iw[0] + Rt[1, 1] * iw[1] + Rt[2, 1] * iw[2]
            gwz = Rt[0, 2] * iw[0] + Rt[1, 2] * iw[1] + Rt[2, 2] * iw[2]
            gdx = Rt[0, 0] * idw[0] + Rt[1, 0] * idw[1] + Rt[2, 0] * idw[2]
            gdy = Rt[0, 1] * idw[0] + Rt[1, 1] * idw[1] + Rt[2, 1] * idw[2]
            gdz = Rt[0, 2] * idw[0] + Rt[1, 2] * idw[1] + Rt[2, 2] * idw[2]
            e1x, e1y, e1z = _cr(wxi, wyi, wzi, gwx, gwy, gwz)
            e2x, e2y, e2z = _cr(hx, hy, hz, ac[i, 0], ac[i, 1], ac[i, 2])
            Nm[i, 0] = gdx + e1x + e2x
            Nm[i, 1] = gdy + e1y + e2y
            Nm[i, 2] = gdz + e1z + e2z
        fx = fy = fz = 0.0
        nx = ny = nz = 0.0
        for i in range(6, -1, -1):
            ox, oy, oz = frames[b, i + 1, 0, 3], frames[b, i + 1, 1, 3], frames[b, i + 1, 2, 3]
            fx, fy, fz = fx + F[i, 0], fy + F[i, 1], fz + F[i, 2]
            px, py, pz = _cr(ox, oy, oz, F[i, 0], F[i, 1], F[i, 2])
            nx, ny, nz = nx + Nm[i, 0] + px, ny + Nm[i, 1] + py, nz + Nm[i, 2] + pz
            qx, qy, qz = _cr(ox, oy, oz, fx, fy, fz)
            mx, my, mz = nx - qx, ny - qy, nz - qz
            zx, zy, zz = frames[b, i + 1, 0, 2], frames[b, i + 1, 1, 2], frames[b, i + 1, 2, 2]
            tau[b, i] = zx * mx + zy * my + zz * mz + armature[i] * qdd[b, i]
    return tau


@numba.njit(cache=True)
def barrier_pass(
    q: FloatArray,  # (B, T, 7), finite
    dt: FloatArray,  # (B,)
    qd0: FloatArray,  # (B, 7), used if has_qd0
    has_qd0: bool,
    start: int,
    t0: float,
    sphere_link: NDArray[np.int64],  # (S,) the frame of each sphere
    sphere_center: FloatArray,  # (S, 3) in that frame
    radii: FloatArray,  # (S,)
    table_spheres: NDArray[np.bool_],  # (S,)
    table_height: float,  # nan: no table
    kinds: NDArray[np.int64],  # the obstacle field, as closest_pairs
    pos: FloatArray,
    vel: FloatArray,
    rot: FloatArray,
    sizes: FloatArray,
    appear: FloatArray,
    bound: FloatArray,
    reach: FloatArray,
    ca: FloatArray,  # DH twists' cos, sin, a, d (7,)
    sa: FloatArray,
    dh_a: FloatArray,
    dh_d: FloatArray,
    mass: FloatArray,  # dynamics, as rnea_batch
    first: FloatArray,
    inertia: FloatArray,
    armature: FloatArray,
    gravity: FloatArray,
    damping: FloatArray,  # (7,)
    q_min: FloatArray,  # (7,) limits
    q_max: FloatArray,
    joint_margin: float,
    v_max: float,
    qd_max: FloatArray,
    tau_max: FloatArray,
    delta_safe: float,
    zone_c: FloatArray,  # (Z, 3) speed zones: centres, half extents, speed limits
    zone_h: FloatArray,
    zone_v: FloatArray,
    tcp_reach: float,  # the TCP on the flange's z axis, m from frame 7
) -> tuple[
    FloatArray,
    FloatArray,
    FloatArray,
    FloatArray,
    FloatArray,
    NDArray[np.int64],
    NDArray[np.int64],
    FloatArray,
    FloatArray,
    FloatArray,
]:
    """Every barrier of every waypoint in one compiled pass, the formulas of
    :meth:`cadp_gym.safety.barriers.Barriers.evaluate` (tested equal to it): the finite
    differences, the frames, the sphere centres, the closest pair, the joint, velocity (with the
    speed zones at the TCP) and torque barriers. Returns ``collision``, ``joint``, ``velocity``,
    ``torque``, ``sdf`` ``(B, T)``, closest sphere and obstacle ``(B, T)`` and ``qd``, ``qdd``,
    ``tau`` ``(B, T, 7)``; waypoints before ``start`` read ``+inf`` (sphere -1, obstacle -2, tau 0)."""
    B, T = q.shape[0], q.shape[1]
    qd = np.zeros((B, T, 7))
    qdd = np.zeros((B, T, 7))
    for b in range(B):
        d = dt[b]
        if T >= 2:
            for k in range(1, T - 1):
                for j in range(7):
                    qd[b, k, j] = (q[b, k + 1, j] - q[b, k - 1, j]) / (2 * d)
            for j in range(7):
                qd[b, 0, j] = (q[b, 1, j] - q[b, 0, j]) / d
                qd[b, T - 1, j] = (q[b, T - 1, j] - q[b, T - 2, j]) / d
        if has_qd0:
            for j in range(7):
                qd[b, 0, j] = qd0[b, j]
        if T >= 3:
            for k in range(1, T - 1):
                for j in range(7):
                    qdd[b, k, j] = (q[b, k + 1, j] - 2 * q[b, k, j] + q[b, k - 1, j]) / (d * d)
        if T >= 2:
            for j in range(7):
                qdd[b, 0, j] = (qd[b, 1, j] - qd[b, 0, j]) / d
                qdd[b, T - 1, j] = (qd[b, T - 1, j] - qd[b, T - 2, j]) / d
    nt = T - start
    N = B * nt
    qq = np.empty((N, 7))
    vv = np.empty((N, 7))
    aa = np.empty((N, 7))
    times = np.empty(N)
    for b in range(B):
        for k in range(nt):
            n = b * nt + k
            times[n] = t0 + dt[b] * (start + k)
            for j in range(7):
                qq[n, j] = q[b, start + k, j]
                vv[n, j] = qd[b, start + k, j]
                aa[n, j] = qdd[b, start + k, j]
    frames = link_frames_batch(qq, ca, sa, dh_a, dh_d)
    n_sph = sphere_link.shape[0]
    centers = np.empty((N, n_sph, 3))
    for n in range(N):
        _sphere_centers(frames, n, sphere_link, sphere_center, centers[n])
    sdf, sph, obs = closest_pairs(
        centers, times, radii, table_spheres, table_height, kinds, pos, vel, rot, sizes, appear, bound, reach
    )
    tau = rnea_batch(frames, vv, aa, mass, first, inertia, armature, gravity)
    collision = np.full((B, T), np.inf)
    joint = np.full((B, T), np.inf)
    velocity = np.full((B, T), np.inf)
    torque = np.full((B, T), np.inf)
    sdf_out = np.full((B, T), np.inf)
    sph_out = np.full((B, T), -1, dtype=np.int64)
    obs_out = np.full((B, T), -2, dtype=np.int64)
    tau_out = np.zeros((B, T, 7))
    n_zones = zone_v.shape[0]
    for b in range(B):
        for k in range(nt):
            n = b * nt + k
            t = start + k
            jb = np.inf
            for j in range(7):
                x = min(qq[n, j] - q_min[j], q_max[j] - qq[n, j])
                jb = min(jb, x)
            v_lim = v_max
            if n_zones:
                px = frames[n, 7, 0, 3] + tcp_reach * frames[n, 7, 0, 2]
                py = frames[n, 7, 1, 3] + tcp_reach * frames[n, 7, 1, 2]
                pz = frames[n, 7, 2, 3] + tcp_reach * frames[n, 7, 2, 2]
                for z in range(n_zones):
                    if (
                        abs(px - zone_c[z, 0]) <= zone_h[z, 0]
                        and abs(py - zone_c[z, 1]) <= zone_h[z, 1]
                        and abs(pz - zone_c[z, 2]) <= zone_h[z, 2]
                    ):
                        v_lim = min(v_lim, zone_v[z])
            sq = 0.0
            vj = np.inf
            tb = np.inf
            for j in range(7):
                v = vv[n, j]
                sq += v * v
                vj = min(vj, qd_max[j] * qd_max[j] - v * v)
                tj = tau[n, j] + damping[j] * v
                tau_out[b, t, j] = tj
                tb = min(tb, tau_max[j] * tau_max[j] - tj * tj)
            collision[b, t] = sdf[n] - delta_safe
            joint[b, t] = jb - joint_margin
            velocity[b, t] = min(v_lim * v_lim - sq, vj)
            torque[b, t] = tb
            sdf_out[b, t] = sdf[n]
            sph_out[b, t] = sph[n]
            obs_out[b, t] = obs[n]
    return collision, joint, velocity, torque, sdf_out, sph_out, obs_out, qd, qdd, tau_out


@numba.njit(cache=True)
def smc_tick(
    q: FloatArray,
    q_ref: FloatArray,
    qd: FloatArray,
    qd_ref: FloatArray,
    qdd_ref: FloatArray,
    M: FloatArray,
    nle: FloatArray,
    robot: FloatArray,
    prm: FloatArray,
    radius: float,
    out: FloatArray,
) -> int:
    """One tick of :class:`cadp_gym.safety.smc.SlidingModeController` without the adaptive gain
    (the same formulas as its ``tick_reference``, tested equal): ``e = q - q_ref``,
    ``ed = qd - qd_ref``, ``M`` ``(7, 7)`` with its upper triangle filled (Pinocchio's ``crba``; the
    lower one is mirrored here), the bias ``h = nle + damping qd`` (``nle = C qd + g``, Pinocchio's
    ``nonLinearEffects``), ``robot`` ``(3, 7)`` the rows ``damping``, ``qd_max``, ``tau_max``,
    ``prm`` = ``(lam, k_sigma, K, Phi, dt, d_max, keep, barrier)``, ``radius`` the speed limit at
    the tool (rad/s, zones applied). Writes ``tau``, ``sigma`` and ``gain`` into the rows of ``out``
    ``(3, 7)``; returns ``1`` if the torque saturated plus ``2`` if the velocity barrier changed the
    command. (Few arguments: numba checks the type of each at every call.)"""
    lam, k_sigma, K, phi0, dt, d_max, keep, barrier = prm[0], prm[1], prm[2], prm[3], prm[4], prm[5], prm[6], prm[7]
    damping, qd_max, tau_max = robot[0], robot[1], robot[2]
    tau, sigma, gain = out[0], out[1], out[2]
    e, ed, h = np.empty(7), np.empty(7), np.empty(7)
    for i in range(7):
        e[i] = q[i] - q_ref[i]
        ed[i] = qd[i] - qd_ref[i]
        h[i] = nle[i] + damping[i] * qd[i]
    Mf = np.empty((7, 7))
    for i in range(7):
        for j in range(7):
            Mf[i, j] = M[i, j] if j >= i else M[j, i]
    acc_d = np.zeros(7)
    if d_max > 0.0:
        Minv = np.linalg.inv(Mf)
        for i in range(7):
            s = 0.0
            for j in range(7):
                s += abs(Minv[i, j])
            acc_d[i] = d_max * s
    a = np.empty(7)
    for i in range(7):
        sigma[i] = ed[i] + lam * e[i]
        g = K + acc_d[i]
        phi = max(phi0, g * dt) if d_max > 0.0 else phi0
        gain[i] = g
        a[i] = qdd_ref[i] - lam * ed[i] - k_sigma * sigma[i] - g * min(1.0, max(-1.0, sigma[i] / phi))
    flags = 0
    if barrier > 0.0:
        v = np.empty(7)
        changed = False
        kick2 = 0.0
        for i in range(7):
            kick = dt * acc_d[i]
            kick2 += kick * kick
            box = max(keep * qd_max[i] - kick, 0.0)
            v[i] = qd[i] + dt * a[i]
            if abs(v[i]) > box:
                v[i] = min(box, max(-box, v[i]))
                changed = True
        r = max(keep * radius - math.sqrt(kick2), 0.0)
        n = 0.0
        for i in range(7):
            n += v[i] * v[i]
        n = math.sqrt(n)
        if n > r:
            for i in range(7):
                v[i] *= r / n
            changed = True
        if changed:
            flags += 2
            for i in range(7):
                a[i] = (v[i] - qd[i]) / dt
    sat = False
    for i in range(7):
        t = h[i]
        for j in range(7):
            t += Mf[i, j] * a[j]
        if abs(t) > tau_max[i]:
            sat = True
        tau[i] = t
    if sat:
        flags += 1
        for i in range(7):
            tau[i] = min(tau_max[i], max(-tau_max[i], tau[i]))
    return flags


@numba.njit(cache=True)
def position_estimate(
    q_hat: FloatArray, qd_prev: FloatArray, qd: FloatArray, q_meas: FloatArray, alpha: float, dt: float
) -> FloatArray:
    """:meth:`cadp_gym.safety.smc.SlidingModeController.estimate`'s update, in its order of
    operations: ``alpha (q_hat + dt/2 (qd_prev + qd)) + (1 - alpha) q_meas`` ``(7,)``."""
    out = np.empty(q_hat.shape[0])
    half = 0.5 * dt
    for i in range(q_hat.shape[0]):
        out[i] = alpha * (q_hat[i] + half * (qd_prev[i] + qd[i])) + (1.0 - alpha) * q_meas[i]
    return out


@numba.njit(cache=True)
def zone_speed_limit(
    q: FloatArray,
    grow: float,
    zone_c: FloatArray,
    zone_h: FloatArray,
    zone_v: FloatArray,
    v_max: float,
    ca: FloatArray,
    sa: FloatArray,
    a: FloatArray,
    d: FloatArray,
    reach: float,
) -> float:
    """``v_max`` lowered to the smallest ``zone_v`` of the zones (centres ``zone_c`` ``(Z, 3)``,
    half extents ``zone_h`` ``(Z, 3)``, each grown by ``grow`` m) that hold the tool centre point
    of ``q`` ``(7,)``: ``reach`` m along frame 7's z (:func:`link_frames_batch` for the frames)."""
    f = link_frames_batch(q.reshape(1, 7), ca, sa, a, d)[0, 7]
    out = v_max
    for z in range(zone_v.shape[0]):
        inside = True
        for r in range(3):
            if abs(f[r, 3] + reach * f[r, 2] - zone_c[z, r]) > zone_h[z, r] + grow:
                inside = False
        if inside and zone_v[z] < out:
            out = zone_v[z]
    return out


@numba.njit(cache=True)
def hermite_batch(
    q: FloatArray,  # (B, K, J)
    v: FloatArray,  # (B, K, J)
    h00: FloatArray,  # (n,) the Hermite basis at s = 1/n .. 1
    c10: FloatArray,  # (n,) h10 dt
    h01: FloatArray,  # (n,)
    c11: FloatArray,  # (n,) h11 dt
) -> FloatArray:
    """:func:`cadp_gym.safety.timing.hermite_path` of a batch, ``(B, 1 + (K - 1) n, J)``: the
    same products and sums in the same order (so the same bits), without numpy's temporaries."""
    B, K, J = q.shape
    n = h00.shape[0]
    out = np.empty((B, 1 + (K - 1) * n, J))
    for b in range(B):
        for j in range(J):
            out[b, 0, j] = q[b, 0, j]
        for k in range(K - 1):
            for i in range(n):
                r = 1 + k * n + i
                for j in range(J):
                    out[b, r, j] = (
                        h00[i] * q[b, k, j] + c10[i] * v[b, k, j] + h01[i] * q[b, k + 1, j] + c11[i] * v[b, k + 1, j]
                    )
    return out


@numba.njit(cache=True)
def report_reductions(
    collision: FloatArray,  # (B, T), the four barriers
    joint: FloatArray,
    velocity: FloatArray,
    torque: FloatArray,
    finite: NDArray[np.bool_],  # (B, T)
    qdd: FloatArray,  # (B, T, 7)
    start: int,
    floor_collision: float = 0.0,
    floor_joint: float = 0.0,
) -> tuple[FloatArray, NDArray[np.bool_], NDArray[np.bool_], NDArray[np.int64], FloatArray]:
    """What :meth:`cadp_gym.safety.verify.Verifier.verify` reports from the barriers: the composite
    ``min_i B_i`` ``(B, T)`` (NaN if any is NaN, ``-inf`` where not finite), the unsafe waypoints
    from ``start`` on (NaN counts as unsafe), safe ``(B,)``, the first unsafe waypoint or -1, and
    the largest ``|qdd|`` from ``start`` on (NaN if any is NaN; 0 if none).

    A waypoint is unsafe where a barrier is below its floor: ``floor_collision`` and
    ``floor_joint`` (<= 0) for the collision and joint barriers, 0 for the others (see
    :attr:`cadp_gym.safety.verify.Verifier.floors`)."""
    B, T = collision.shape
    mb = np.empty((B, T))
    unsafe = np.zeros((B, T), dtype=np.bool_)
    safe = np.ones(B, dtype=np.bool_)
    first = np.full(B, -1, dtype=np.int64)
    acc = np.zeros(B)
    for b in range(B):
        for t in range(T):
            x = collision[b, t]
            for y in (joint[b, t], velocity[b, t], torque[b, t]):
                if x != x or y != y:
                    x = np.nan
                elif y < x:
                    x = y
            if not finite[b, t]:
                x = -np.inf
            mb[b, t] = x
            ok = x >= 0
            if not ok and x == x and finite[b, t]:  # below 0 somewhere: each barrier against its floor
                ok = (
                    collision[b, t] >= floor_collision
                    and joint[b, t] >= floor_joint
                    and velocity[b, t] >= 0
                    and torque[b, t] >= 0
                )
            if t >= start and not ok:
                unsafe[b, t] = True
                if safe[b]:
                    safe[b] = False
                    first[b] = t
        a = 0.0
        for t in range(start, T):
            for j in range(qdd.shape[2]):
                v = abs(qdd[b, t, j])
                if v != v or a != a:
                    a = np.nan
                elif v > a:
                    a = v
        acc[b] = a
    return mb, unsafe, safe, first, acc
