r"""Compiled (numba) kernels for the verifier's hot loop: the closest sphere-obstacle pair.

The same formulas as :mod:`cadp_gym.scene._kernels` (tested equal to them), written as scalar
loops that numba compiles once (cached on disk): for each configuration ``n`` and each of its
spheres ``s``, the signed distance to every obstacle present at the configuration's time, minus
the sphere's radius, and to the table for the spheres above the base; the smallest of them and the
pair that attains it. A pair whose bounding balls are no nearer than the best pair so far is
skipped (its distance cannot be smaller), so most pairs cost one squared norm. Numpy needs one
temporary array per operation over all ``N S K`` pairs, which is memory traffic this loop does not
make.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

__all__ = ["closest_pairs", "link_frames_batch"]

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
                # broad phase: the ball that holds the obstacle is no nearer than the best so far
                lb = bound[k] + r + best[n]
                if lb > 0.0 and qx * qx + qy * qy + qz * qz >= lb * lb:
                    continue
                x = rot[k, 0, 0] * qx + rot[k, 1, 0] * qy + rot[k, 2, 0] * qz  # R^T q
                y = rot[k, 0, 1] * qx + rot[k, 1, 1] * qy + rot[k, 2, 1] * qz
                z = rot[k, 0, 2] * qx + rot[k, 1, 2] * qy + rot[k, 2, 2] * qz
                d = _local_distance(kinds[k], x, y, z, sizes[k, 0], sizes[k, 1], sizes[k, 2]) - r
                if d < best[n]:
                    best[n], best_s[n], best_o[n] = d, s, k
    return best, best_s, best_o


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
