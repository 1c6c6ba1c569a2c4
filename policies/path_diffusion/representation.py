r"""The path representation: a time-normalised joint path pinned at both ends, as a residual.

A motion from the start configuration :math:`q_s` to the goal configuration :math:`q_g` is its
geometry alone, :math:`M` support points equally spaced in joint-space arc length
(:func:`resample_path`); its timing is computed afterwards (TOPP-RA,
:func:`cadp_gym.planning.retime_path`). The network models the deviation from the straight
joint line,

.. math::
    P_i = q_s + \tfrac{i}{M-1}\,(q_g - q_s) + r_i, \qquad r_0 = r_{M-1} = 0,

so both ends are exact by construction: only the interior ``r_1 .. r_{M-2}`` ``(M - 2, 7)`` is
diffused (:func:`to_residual`, :func:`from_residual`).

The condition of one sample is :func:`condition_features` ``(27,)``; the obstacle rows of the
observation become per-obstacle features relative to the start and goal TCP
(:func:`obstacle_features`, torch, inside the network).
"""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import Tensor

from cadp_gym.robot.kinematics import tcp_position

__all__ = [
    "condition_features",
    "from_residual",
    "obstacle_features",
    "path_length",
    "resample_path",
    "smooth_paths",
    "straight_line",
    "to_residual",
]

FloatArray = NDArray[np.float64]


def path_length(path: ArrayLike) -> float:
    r""":math:`\sum_k \lVert P_{k+1} - P_k \rVert_2` of ``(K, 7)`` (rad)."""
    p = np.asarray(path, dtype=np.float64)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def resample_path(path: ArrayLike, m: int) -> FloatArray:
    """``(K, 7)`` polyline -> ``(m, 7)`` points equally spaced in arc length (``path[0]`` and
    ``path[-1]`` kept exactly; repeated points dropped; a path of zero length gives ``m`` copies)."""
    p = np.asarray(path, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 7 or len(p) < 1:
        raise ValueError(f"path must be (K, 7) with K >= 1, got shape {p.shape}")
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-12])
    p, seg = p[keep], seg[seg > 1e-12]
    if len(p) == 1:
        return np.repeat(p, m, axis=0)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    grid = np.linspace(0.0, s[-1], m)
    out = np.stack([np.interp(grid, s, p[:, j]) for j in range(7)], axis=1)
    out[0], out[-1] = p[0], p[-1]
    return out


def straight_line(q_s: ArrayLike, q_g: ArrayLike, m: int) -> FloatArray:
    r"""``(m, 7)``: :math:`q_s + \tfrac{i}{m-1} (q_g - q_s)`; ``q_s``/``q_g`` may be batched
    ``(B, 7)``, giving ``(B, m, 7)``."""
    a = np.asarray(q_s, dtype=np.float64)
    b = np.asarray(q_g, dtype=np.float64)
    w = np.linspace(0.0, 1.0, m)[:, None]
    return a[..., None, :] + w * (b - a)[..., None, :]


def to_residual(path: ArrayLike, q_s: ArrayLike, q_g: ArrayLike) -> FloatArray:
    """``(..., M, 7)`` path -> the interior residual ``(..., M - 2, 7)`` from the straight line."""
    p = np.asarray(path, dtype=np.float64)
    return (p - straight_line(q_s, q_g, p.shape[-2]))[..., 1:-1, :]


def from_residual(residual: ArrayLike, q_s: ArrayLike, q_g: ArrayLike) -> FloatArray:
    """The inverse of :func:`to_residual`: ``(..., M - 2, 7)`` -> the path ``(..., M, 7)``, whose
    first and last points are exactly ``q_s`` and ``q_g``."""
    r = np.asarray(residual, dtype=np.float64)
    m = r.shape[-2] + 2
    line = straight_line(q_s, q_g, m)
    out = np.array(np.broadcast_to(line, np.broadcast_shapes(line.shape, (*r.shape[:-2], m, 7))))
    out[..., 1:-1, :] += r
    return out


def smooth_paths(paths: ArrayLike, terms: int) -> FloatArray:
    r"""Low-pass ``(..., M, 7)`` paths: the residual from each path's straight line projected (least
    squares) onto the first ``terms`` sine modes :math:`\sin(\pi k\,i/(M-1))`, ``k = 1..terms``,
    which vanish at both ends, so the ends stay exact. A sampled path carries a little
    point-to-point noise, and TOPP-RA must slow down for every kink: 1 cm of noise per point
    stretches a 3 s motion to 11 s; 10 modes remove it and move a demonstration by at most
    0.07 rad (``docs/paper-notes.md``)."""
    p = np.asarray(paths, dtype=np.float64)
    m = p.shape[-2]
    if not 1 <= terms <= m - 2:
        raise ValueError(f"terms must be in [1, {m - 2}], got {terms}")
    s = np.arange(1, m - 1) / (m - 1)
    basis = np.sin(np.pi * np.outer(s, np.arange(1, terms + 1)))  # (M - 2, terms)
    proj = basis @ np.linalg.pinv(basis)  # (M - 2, M - 2)
    qs, qg = p[..., 0, :], p[..., -1, :]
    r = to_residual(p, qs, qg)
    return from_residual(proj @ r, qs, qg)


def condition_features(q_s: ArrayLike, q_g: ArrayLike, goal: ArrayLike) -> FloatArray:
    """``(..., 27)``: ``[q_s, q_g, q_g - q_s, goal, goal - p(q_s)]`` (rad, m) for ``q_s``, ``q_g``
    ``(..., 7)`` and the goal TCP position ``(..., 3)``."""
    qs = np.asarray(q_s, dtype=np.float64)
    qg = np.asarray(q_g, dtype=np.float64)
    g = np.asarray(goal, dtype=np.float64)
    p = tcp_position(qs.reshape(-1, 7)).reshape(*qs.shape[:-1], 3)
    return np.concatenate([qs, qg, qg - qs, g, g - p], axis=-1)


def _quat_columns(quat: Tensor) -> Tensor:
    """MuJoCo quaternions ``(..., 4)`` (w, x, y, z) -> the first two columns of the rotation
    matrix ``(..., 6)`` (a continuous orientation code, unlike the quaternion's double cover)."""
    q = quat / quat.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    w, x, y, z = q.unbind(-1)
    c0 = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], dim=-1)
    c1 = torch.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], dim=-1)
    return torch.cat([c0, c1], dim=-1)


def obstacle_features(rows: Tensor, start_tcp: Tensor, goal: Tensor) -> Tensor:
    """The set encoder's input: observation rows ``(B, n, 17)`` (one-hot type 4, position 3,
    quaternion 4, size 3, velocity 3) -> ``(B, n, 22)``: type, position relative to the start TCP
    ``(B, 3)`` and to the goal ``(B, 3)``, position, two rotation columns, size. Velocities are
    left out: the training scenes are static."""
    pos = rows[..., 4:7]
    return torch.cat(
        [
            rows[..., 0:4],
            pos - start_tcp[:, None, :],
            pos - goal[:, None, :],
            pos,
            _quat_columns(rows[..., 7:11]),
            rows[..., 11:14],
        ],
        dim=-1,
    )
