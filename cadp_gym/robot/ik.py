"""Batched damped-least-squares inverse kinematics of the tool centre point.

Each iteration solves, for every one of ``B`` seeds at once,

    dq = J^T (J J^T + lambda^2 I)^-1 e,      q <- clip(q + dq, q_min, q_max)

where ``e`` stacks the position error ``p* - p(q)`` (3) and, when a tool axis ``z*`` is asked
for, the axis error ``z* - z(q)`` (3, weighted by a 0.2 m lever arm), whose Jacobian column ``i``
is ``omega_i x z`` (``omega_i`` the axis of joint ``i``). Many seeds in one batched solve make the search global
enough for sampling start and goal configurations; it is not a motion planner.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cadp_gym.robot import fr3
from cadp_gym.robot._jit import dls
from cadp_gym.robot.kinematics import cross, link_frames

__all__ = ["solve_ik"]

FloatArray = NDArray[np.float64]
_AXIS_LEVER = 0.2  # m: the weight of the tool-axis rows
_STEP_CAP = 0.5  # rad: the longest step of an iteration


def _tcp_and_jac(q: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    frames = link_frames(q)  # (B, 8, 4, 4)
    z_tool = frames[:, -1, :3, 2]
    p = frames[:, -1, :3, 3] + (fr3.FLANGE_D + fr3.TCP_OFFSET) * z_tool
    axes = frames[:, 1:, :3, 2]  # (B, 7, 3)
    origins = frames[:, 1:, :3, 3]
    jp = cross(axes, p[:, None, :] - origins)  # (B, 7, 3)
    jz = cross(axes, z_tool[:, None, :])  # (B, 7, 3): d z_tool / d q_i
    return p, z_tool, np.swapaxes(jp, 1, 2), np.swapaxes(jz, 1, 2)


def solve_ik(
    target: ArrayLike,
    seeds: ArrayLike,
    axis: ArrayLike | None = None,
    iterations: int = 100,
    damping: float = 0.05,
    q_min: ArrayLike = fr3.Q_MIN,
    q_max: ArrayLike = fr3.Q_MAX,
    compiled: bool = True,
) -> tuple[FloatArray, FloatArray]:
    """Move each seed so that the TCP reaches ``target`` (and its z axis points along ``axis``).

    Args:
        target: ``(3,)`` TCP position in the base frame (m).
        seeds: ``(B, 7)`` initial configurations.
        axis: optional ``(3,)`` direction for the tool's z axis.
        iterations: fixed number of DLS iterations.
        damping: ``lambda`` of the damped pseudo-inverse.
        q_min, q_max: ``(7,)`` box the solutions stay in.
        compiled: iterate in the numba kernel (:func:`cadp_gym.robot._jit.dls`, the same
            steps, several times faster), else in numpy.

    Returns:
        ``(q, err)``: ``(B, 7)`` solutions and ``(B,)`` residuals (position error in m, plus the
        norm of the axis error ``|z - z*|`` when ``axis`` is given).
    """
    q = np.array(seeds, dtype=np.float64, copy=True)
    if q.ndim != 2 or q.shape[1] != fr3.NUM_JOINTS:
        raise ValueError(f"seeds must have shape (B, 7), got {q.shape}")
    tgt = np.asarray(target, dtype=np.float64).reshape(3)
    lo, hi = np.asarray(q_min, dtype=np.float64), np.asarray(q_max, dtype=np.float64)
    z_star = None if axis is None else np.asarray(axis, dtype=np.float64).reshape(3)
    if z_star is not None:
        z_star = z_star / np.linalg.norm(z_star)
    if compiled:
        q, p, z = dls(q, tgt, z_star, _AXIS_LEVER, damping, lo, hi, iterations, step_cap=_STEP_CAP)
        err = np.linalg.norm(tgt - p, axis=1)
        return q, err if z_star is None else err + np.linalg.norm(z - z_star, axis=1)
    m = 3 if z_star is None else 6
    eye = (damping**2) * np.eye(m)
    for _ in range(iterations):
        p, z, jp, jz = _tcp_and_jac(q)
        if z_star is None:
            e, J = tgt - p, jp
        else:
            # Alignment residual r = z - z*, with dr/dq = dz/dq; weight it by 0.2 m (a lever arm).
            e = np.concatenate([tgt - p, _AXIS_LEVER * (z_star - z)], axis=1)
            J = np.concatenate([jp, _AXIS_LEVER * jz], axis=1)
        JJt = J @ np.swapaxes(J, 1, 2) + eye
        dq = np.einsum("bji,bj->bi", J, np.linalg.solve(JJt, e[..., None])[..., 0])
        step = np.linalg.norm(dq, axis=1, keepdims=True)
        dq *= np.minimum(1.0, _STEP_CAP / np.maximum(step, 1e-12))
        q = np.clip(q + dq, lo, hi)
    p, z, _, _ = _tcp_and_jac(q)
    err = np.linalg.norm(tgt - p, axis=1)
    if z_star is not None:
        err = err + np.linalg.norm(z - z_star, axis=1)
    return q, err
