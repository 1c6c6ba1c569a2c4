r"""Low-level SDF kernels on the component-major layout used by :mod:`cadp_gym.scene.sdf`.

Local coordinates of ``N`` points in ``M`` frames are stored as ``q[i, m, n]``
:math:`= (R_m^T (p_n - c_m))_i`, shape ``(3, M, N)``: each component is a contiguous ``(M, N)``
block, so numpy's inner loops run over the (usually many) points rather than over 3 components
or a handful of obstacles. The kernels overwrite their ``q`` and return ``(M, N)``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["box_local", "capsule_local", "cylinder_local", "frames", "sphere_dist", "to_local"]

FloatArray = NDArray[np.float64]


def frames(centers: ArrayLike, rotations: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Stack ``M`` frames for :func:`to_local`: ``rt`` (3M, 3), ``c_local`` (3M, 1).

    Row ``i*M + m`` of ``rt`` is the column :math:`R_m e_i` and ``c_local[i*M + m]`` is
    :math:`(R_m^T c_m)_i`, so ``rt @ p.T - c_local`` holds every :math:`(R_m^T (p_n - c_m))_i`.
    """
    c = np.asarray(centers, dtype=np.float64).reshape(-1, 3)  # (M, 3)
    r = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)  # (M, 3, 3)
    rt = np.ascontiguousarray(r.transpose(2, 0, 1).reshape(-1, 3))  # (3M, 3)
    c_local = np.einsum("mj,mji->im", c, r).reshape(-1, 1)  # (3M, 1)
    return rt, c_local


def to_local(points_t: FloatArray, rt: FloatArray, c_local: FloatArray) -> FloatArray:
    """Local coordinates ``q[i, m, n]`` :math:`= (R_m^T (p_n - c_m))_i` -> ``(3, M, N)``.

    ``points_t`` is the transposed batch, (3, N). One (3M, 3) @ (3, N) matmul rotates every
    point into every frame; the layout makes each component ``q[i]`` a contiguous (M, N) block,
    which keeps the kernels' inner loops long.
    """
    q = rt @ points_t  # (3M, N)
    q -= c_local
    return q.reshape(3, rt.shape[0] // 3, points_t.shape[1])


def box_local(q: FloatArray, hx: FloatArray, hy: FloatArray, hz: FloatArray) -> FloatArray:
    """Box SDF: :math:`\\lVert e_+ \\rVert + \\min(\\max_i e_i, 0)`, :math:`e = |q| - h`."""
    e = np.abs(q, out=q)
    ex: FloatArray = e[0]  # (M, N), and so are ey, ez
    ey: FloatArray = e[1]
    ez: FloatArray = e[2]
    ex -= hx[:, None]
    ey -= hy[:, None]
    ez -= hz[:, None]
    inside = np.maximum(ex, ey)  # (M, N)
    np.maximum(inside, ez, out=inside)
    np.minimum(inside, 0.0, out=inside)
    np.maximum(e, 0.0, out=e)
    e *= e
    ex += ey
    ex += ez
    np.sqrt(ex, out=ex)
    ex += inside
    return ex


def cylinder_local(q: FloatArray, radius: FloatArray, half_height: FloatArray) -> FloatArray:
    """Capped-cylinder SDF from the radial and axial excesses :math:`e = (\\rho - r, |q_z| - a)`."""
    qx: FloatArray = q[0]  # (M, N), and so are qy, qz
    qy: FloatArray = q[1]
    qz: FloatArray = q[2]
    qx *= qx
    qy *= qy
    qx += qy
    er = np.sqrt(qx, out=qx)
    er -= radius[:, None]
    ez = np.abs(qz, out=qz)
    ez -= half_height[:, None]
    inside = np.maximum(er, ez)  # (M, N)
    np.minimum(inside, 0.0, out=inside)
    np.maximum(er, 0.0, out=er)
    np.maximum(ez, 0.0, out=ez)
    er *= er
    ez *= ez
    er += ez
    np.sqrt(er, out=er)
    er += inside
    return er


def capsule_local(q: FloatArray, radius: FloatArray, half_length: FloatArray) -> FloatArray:
    """Capsule SDF: :math:`\\sqrt{q_x^2 + q_y^2 + (|q_z| - a)_+^2} - r`."""
    qx: FloatArray = q[0]  # (M, N), and so are qy, qz
    qy: FloatArray = q[1]
    qz: FloatArray = q[2]
    ez = np.abs(qz, out=qz)
    ez -= half_length[:, None]
    np.maximum(ez, 0.0, out=ez)  # distance beyond the segment's ends, along the axis
    q *= q
    qx += qy
    qx += ez
    np.sqrt(qx, out=qx)
    qx -= radius[:, None]
    return qx


def sphere_dist(points_t: FloatArray, centers: FloatArray, radii: FloatArray) -> FloatArray:
    """:math:`\\lVert p_n - c_m \\rVert - r_m` for ``points_t`` (3, N), ``centers`` (M, 3) -> (M, N)."""
    q = points_t[:, None, :] - centers.T[:, :, None]  # (3, M, N)
    q *= q
    d: FloatArray = q[0]  # (M, N)
    d += q[1]
    d += q[2]
    np.sqrt(d, out=d)
    d -= radii[:, None]
    return d
