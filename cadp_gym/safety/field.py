r"""Signed distances to a scene whose obstacles move, queried at a time per point, with gradients.

A scene's obstacle ``k`` has centre :math:`c_k + v_k t` and rotation :math:`R_k`; a query point
:math:`p` at time :math:`t` has local coordinates

.. math:: x = R_k^T (p - c_k) - (R_k^T v_k)\, t ,

so a whole trajectory (each waypoint at its own time) is checked by one call per shape kernel of
:mod:`cadp_gym.scene`. Obstacles that have not appeared by a point's time read ``+inf``.

Reach. An obstacle may also be *grown* with time: ``inflation`` :math:`\iota_k` (m) and ``rate``
:math:`\rho_k` (m/s) make its distance :math:`\mathrm{SDF}_k(p, t) - \iota_k - \rho_k t`, which
is exactly the distance to the obstacle swept by a ball of radius :math:`\iota_k + \rho_k t` (the
Minkowski sum: outside a convex set the distance to it grown by a ball of radius :math:`r` is the
distance less :math:`r`). That is the set an obstacle can reach from its observed pose moving in
any direction at up to :math:`\rho_k` (:mod:`cadp_gym.safety.obstacle_model`); the gradients are
the obstacle's own.

Gradients. :meth:`ObstacleField.gradients` returns :math:`\nabla_p \mathrm{SDF}_k(p, t)` in world
coordinates, :math:`R_k \nabla_x d(x)` with the analytic gradient of each primitive's distance
(unit length wherever the distance is differentiable; at the medial axis one of the one-sided
gradients):

* sphere: :math:`x / \lVert x \rVert`;
* box, :math:`e = |x| - h`: outside :math:`\mathrm{sign}(x) \odot e_+ / \lVert e_+ \rVert`, inside
  :math:`\mathrm{sign}(x_i) e_i` for the axis :math:`i` of the largest :math:`e_i`;
* cylinder, :math:`\rho = \lVert x_{xy} \rVert`, :math:`e = (\rho - r, |x_z| - a)`: the same with
  the radial direction :math:`x_{xy} / \rho` in place of the first axis;
* capsule: :math:`w / \lVert w \rVert`, :math:`w = (x_x, x_y, \mathrm{sign}(x_z) (|x_z| - a)_+)`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cadp_gym.scene import OBSTACLE_TYPES, Scene
from cadp_gym.scene._kernels import box_local, capsule_local, cylinder_local, frames, to_local

__all__ = ["ObstacleField", "TABLE"]

FloatArray = NDArray[np.float64]
TABLE = -1  # the obstacle index of the table's half-space in gradient queries


@dataclass(frozen=True, eq=False)
class _Group:
    index: NDArray[np.intp]  # (M,) columns in scene order
    rt: FloatArray  # (3M, 3)
    c_local: FloatArray  # (3M, 1)
    v_local: FloatArray | None  # (3, M, 1) local velocity, None when all static
    sizes: FloatArray  # (M, 3)
    appear: FloatArray  # (M,)


class ObstacleField:
    """The obstacles of a :class:`~cadp_gym.scene.Scene` as arrays, for batched distance queries.

    ``n`` obstacles; the table (half-space :math:`z \\le h`) is kept apart (:attr:`table_height`).
    ``inflation`` (m) and ``rate`` (m/s), scalars or ``(n,)``: each obstacle's reach (module
    docstring; 0: the obstacle as observed).
    """

    def __init__(self, scene: Scene, inflation: ArrayLike = 0.0, rate: ArrayLike = 0.0) -> None:
        if not isinstance(scene, Scene):
            raise TypeError(f"ObstacleField needs a cadp_gym.scene.Scene, got {type(scene).__name__}")
        self.scene = scene
        self.table_height = scene.table_height
        obs = scene.obstacles
        self.n = len(obs)
        self.kinds = np.array([OBSTACLE_TYPES.index(o.type) for o in obs], dtype=np.intp)  # (n,)
        self.pos = np.array([o.pos for o in obs], dtype=np.float64).reshape(-1, 3)
        self.vel = np.array([o.velocity for o in obs], dtype=np.float64).reshape(-1, 3)
        self.rot = np.array([o.rotation_matrix() for o in obs], dtype=np.float64).reshape(-1, 3, 3)
        self.sizes = np.array([o.size for o in obs], dtype=np.float64).reshape(-1, 3)
        self.appear = np.array([o.appear_time for o in obs], dtype=np.float64).reshape(-1)
        self.moving = bool(np.any(self.vel != 0.0))
        self.radius = np.array([o.bounding_radius() for o in obs], dtype=np.float64).reshape(-1)
        self.reach = _reach(inflation, rate, self.n)  # (n, 2): each obstacle grown by [0] + [1] t
        self.growing = bool(np.any(self.reach[:, 1] > 0.0))
        self.groups: list[tuple[int, _Group]] = []  # (kind code, arrays) per shape type present
        for code in range(len(OBSTACLE_TYPES)):
            idx = np.flatnonzero(self.kinds == code)
            if idx.size == 0:
                continue
            rt, c_local = frames(self.pos[idx], self.rot[idx])
            v = self.vel[idx]
            v_local = None
            if np.any(v != 0.0):
                v_local = np.einsum("mj,mji->im", v, self.rot[idx])[:, :, None]  # (3, M, 1)
            self.groups.append((code, _Group(idx, rt, c_local, v_local, self.sizes[idx], self.appear[idx])))

    def centers_at(self, t: float) -> FloatArray:
        """Obstacle centres at time ``t``: ``(n, 3)``."""
        return self.pos + t * self.vel

    def group_distances(self, code: int, g: _Group, pt: FloatArray, t: FloatArray) -> FloatArray:
        """One shape group's signed distances ``(M, N)`` for points ``pt`` ``(3, N)`` at times ``t``."""
        x = to_local(pt, g.rt, g.c_local)  # (3, M, N)
        if g.v_local is not None:
            x -= g.v_local * t[None, None, :]
        if code == 0:
            d = box_local(x, g.sizes[:, 0], g.sizes[:, 1], g.sizes[:, 2])
        elif code == 1:
            x *= x
            d = x[0] + x[1] + x[2]
            np.sqrt(d, out=d)
            d -= g.sizes[:, :1]
        elif code == 2:
            d = cylinder_local(x, g.sizes[:, 0], g.sizes[:, 1])
        else:
            d = capsule_local(x, g.sizes[:, 0], g.sizes[:, 1])
        grow = self.reach[g.index]
        if np.any(grow != 0.0):
            d -= grow[:, :1] + grow[:, 1:] * t[None, :]
        if np.any(g.appear > 0.0):
            d[g.appear[:, None] > t[None, :]] = np.inf
        return d

    def signed_distances(self, points: ArrayLike, times: ArrayLike | float = 0.0) -> FloatArray:
        """Signed distance of each point to each obstacle: ``points`` (N, 3), ``times`` (N,) or a
        scalar -> (N, n); ``+inf`` where the obstacle has not appeared by the point's time."""
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {p.shape}")
        t = np.broadcast_to(np.asarray(times, dtype=np.float64), (p.shape[0],))
        out = np.full((self.n, p.shape[0]), np.inf)
        if self.n == 0:
            return out.T
        pt = np.ascontiguousarray(p.T)  # (3, N)
        for code, g in self.groups:
            out[g.index] = self.group_distances(code, g, pt, t)
        return out.T

    def gradients(self, points: ArrayLike, times: ArrayLike, obstacle: ArrayLike) -> FloatArray:
        """World-frame gradient of obstacle ``obstacle[i]``'s SDF at ``points[i]``, time ``times[i]``:
        (P, 3), (P,), (P,) -> (P, 3). ``obstacle == TABLE`` gives the table's normal ``(0, 0, 1)``."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        t = np.broadcast_to(np.asarray(times, dtype=np.float64), (p.shape[0],))
        k = np.asarray(obstacle, dtype=np.intp).reshape(-1)
        g = np.zeros_like(p)
        g[k == TABLE, 2] = 1.0
        real = k != TABLE
        if not np.any(real):
            return g
        kk = k[real]
        R = self.rot[kk]  # (P, 3, 3)
        x = np.einsum("pji,pj->pi", R, p[real] - self.pos[kk] - t[real, None] * self.vel[kk])  # R^T (p - c(t))
        gl = _local_gradient(self.kinds[kk], x, self.sizes[kk])
        g[real] = np.einsum("pij,pj->pi", R, gl)
        return g


def _reach(inflation: ArrayLike, rate: ArrayLike, n: int) -> FloatArray:
    """``(n, 2)`` the per-obstacle ``[inflation (m), rate (m/s)]`` of :class:`ObstacleField`,
    broadcast from scalars or ``(n,)``; both finite and ``>= 0``."""
    try:
        out = np.stack(np.broadcast_arrays(np.asarray(inflation, np.float64), np.asarray(rate, np.float64)), -1)
        out = np.ascontiguousarray(np.broadcast_to(out, (n, 2)))
    except ValueError as e:
        raise ValueError(f"ObstacleField: inflation and rate must be scalars or ({n},), {e}") from e
    if not (np.all(np.isfinite(out)) and np.all(out >= 0.0)):
        raise ValueError("ObstacleField: inflation and rate must be finite and >= 0")
    return out


def _unit(v: FloatArray) -> FloatArray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _local_gradient(kind: NDArray[np.intp], x: FloatArray, size: FloatArray) -> FloatArray:
    """Gradient of the primitive's distance in its local frame: (P,), (P, 3), (P, 3) -> (P, 3)."""
    out = np.zeros_like(x)
    sx = np.where(x >= 0, 1.0, -1.0)
    m = kind == 1  # sphere
    if np.any(m):
        out[m] = _unit(x[m])
        out[m & ~np.any(x != 0, axis=1)] = (0.0, 0.0, 1.0)
    m = kind == 0  # box
    if np.any(m):
        e = np.abs(x[m]) - size[m]
        outside = np.any(e > 0, axis=1)
        gb = sx[m] * _unit(np.maximum(e, 0.0))
        face = np.argmax(e, axis=1)
        gi = np.zeros_like(e)
        gi[np.arange(len(e)), face] = sx[m][np.arange(len(e)), face]
        out[m] = np.where(outside[:, None], gb, gi)
    for code in (2, 3):  # cylinder, capsule: radial direction in the xy plane
        m = kind == code
        if not np.any(m):
            continue
        xm = x[m]
        rho = np.linalg.norm(xm[:, :2], axis=1)
        u = np.where(rho[:, None] > 0, xm[:, :2] / np.where(rho > 0, rho, 1.0)[:, None], np.array([1.0, 0.0]))
        ez = np.abs(xm[:, 2]) - size[m, 1]
        if code == 3:
            w = np.concatenate([xm[:, :2], (sx[m, 2] * np.maximum(ez, 0.0))[:, None]], axis=1)
            out[m] = _unit(w)
            continue
        er = rho - size[m, 0]
        outside = (er > 0) | (ez > 0)
        go = _unit(np.stack([np.maximum(er, 0.0), np.maximum(ez, 0.0)], axis=1))
        gi = np.where((er > ez)[:, None], np.array([1.0, 0.0]), np.array([0.0, 1.0]))
        g2 = np.where(outside[:, None], go, gi)  # (radial, axial)
        out[m] = np.concatenate([u * g2[:, :1], (sx[m, 2] * g2[:, 1])[:, None]], axis=1)
    return out
