"""Batched forward kinematics from the DH table (numpy).

The transform of DH frame ``i`` in frame ``i-1`` is (Craig's convention)

    T_i(q_i) = RotX(alpha_i) · TransX(a_i) · RotZ(q_i) · TransZ(d_i)

    = [[ c,      -s,       0,     a     ],
       [ s·ca,    c·ca,   -sa,   -sa·d  ],
       [ s·sa,    c·sa,    ca,    ca·d  ],
       [ 0,       0,       0,     1     ]]     with c = cos q_i, s = sin q_i, ca = cos alpha_i, ...

and the frame of link ``k`` in the base is ``T_1 ··· T_k``. Every function accepts any leading
batch shape: ``q`` of shape ``(..., 7)``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cadp_gym.robot import fr3

__all__ = [
    "cross",
    "damped_least_squares",
    "dh_transforms",
    "link_frames",
    "flange_pose",
    "tcp_position",
    "tcp_jacobian",
]

FloatArray = NDArray[np.float64]


def cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """``a x b`` over the last axis (broadcasting); ``np.cross`` costs several times more here."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def dh_transforms(q: ArrayLike) -> FloatArray:
    """The seven joint transforms ``T_i(q_i)``: ``(..., 7)`` -> ``(..., 7, 4, 4)``."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != fr3.NUM_JOINTS:
        raise ValueError(f"q must have shape (..., {fr3.NUM_JOINTS}), got {q.shape}")
    c, s = np.cos(q), np.sin(q)
    ca, sa = np.cos(fr3.DH_ALPHA), np.sin(fr3.DH_ALPHA)
    a, d = fr3.DH_A, fr3.DH_D
    T = np.zeros((*q.shape, 4, 4))
    T[..., 0, 0] = c
    T[..., 0, 1] = -s
    T[..., 0, 3] = a
    T[..., 1, 0] = s * ca
    T[..., 1, 1] = c * ca
    T[..., 1, 2] = -sa
    T[..., 1, 3] = -sa * d
    T[..., 2, 0] = s * sa
    T[..., 2, 1] = c * sa
    T[..., 2, 2] = ca
    T[..., 2, 3] = ca * d
    T[..., 3, 3] = 1.0
    return T


def link_frames(q: ArrayLike) -> FloatArray:
    """Poses of the frames 0..7 in the base: ``(..., 7)`` -> ``(..., 8, 4, 4)``; frame 0 is identity."""
    T = dh_transforms(q)
    out = np.empty((*T.shape[:-3], fr3.NUM_JOINTS + 1, 4, 4))
    out[..., 0, :, :] = np.eye(4)
    acc = out[..., 0, :, :]
    for i in range(fr3.NUM_JOINTS):
        acc = acc @ T[..., i, :, :]
        out[..., i + 1, :, :] = acc
    return out


def flange_pose(q: ArrayLike) -> FloatArray:
    """Pose of the flange (frame 7 translated by ``FLANGE_D`` along its z): ``(..., 4, 4)``."""
    F = link_frames(q)[..., -1, :, :].copy()
    F[..., :3, 3] += fr3.FLANGE_D * F[..., :3, 2]
    return F


def tcp_position(q: ArrayLike) -> FloatArray:
    """Tool centre point, ``FLANGE_D + TCP_OFFSET`` along frame 7's z: ``(..., 7)`` -> ``(..., 3)``."""
    F = link_frames(q)[..., -1, :, :]
    return F[..., :3, 3] + (fr3.FLANGE_D + fr3.TCP_OFFSET) * F[..., :3, 2]


def tcp_jacobian(q: ArrayLike) -> FloatArray:
    """Positional Jacobian of the TCP, ``d p / d q``: ``(..., 7)`` -> ``(..., 3, 7)``.

    For a revolute joint ``i`` with axis ``z_i`` through ``o_i``: ``J_i = z_i x (p - o_i)``.
    """
    frames = link_frames(q)
    p = frames[..., -1, :3, 3] + (fr3.FLANGE_D + fr3.TCP_OFFSET) * frames[..., -1, :3, 2]
    z = frames[..., 1:, :3, 2]  # (..., 7, 3)
    o = frames[..., 1:, :3, 3]
    J = cross(z, p[..., None, :] - o)  # (..., 7, 3)
    return np.swapaxes(J, -1, -2)


def damped_least_squares(J: FloatArray, dx: FloatArray, damping: float) -> FloatArray:
    r"""Joint motion for a task-space motion by damped least squares,
    :math:`\Delta q = J^T (J J^T + \lambda^2 I)^{-1} \Delta x`: ``J`` ``(m, n)``, ``dx`` ``(m,)`` or
    ``(m, k)`` (``k`` motions as columns) -> ``(n,)`` or ``(n, k)``."""
    return J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(J.shape[0]), dx)
