r"""Vectorised analytic signed distance functions, batched over points and obstacles.

Every kernel maps ``N`` query points and ``M`` obstacles of one shape type to an ``(N, M)``
matrix of signed distances :math:`d`, exact in the Euclidean sense: :math:`d > 0` is the distance
to the surface from outside, :math:`d < 0` minus the distance to the surface from inside.

Rotation convention: a world point :math:`p` has local coordinates :math:`q = R^T (p - c)`, where
``R`` is the obstacle's rotation matrix (columns are the local axes in world coordinates) and
``c`` its centre. Cylinders and capsules have their axis along local :math:`z`.

With :math:`u_+ = \max(u, 0)` the kernels are, in local coordinates :math:`q`:

* sphere, radius ``r``: :math:`d = \lVert q \rVert - r`;
* box, half-extents ``h``: with :math:`e = |q| - h`,
  :math:`d = \lVert e_+ \rVert + \min(\max_i e_i, 0)`;
* capped cylinder, radius ``r``, half-height ``a``: with
  :math:`e = (\sqrt{q_x^2 + q_y^2} - r,\ |q_z| - a)`,
  :math:`d = \lVert e_+ \rVert + \min(\max(e_0, e_1), 0)`;
* capsule, radius ``r``, segment half-length ``a``:
  :math:`d = \sqrt{q_x^2 + q_y^2 + (|q_z| - a)_+^2} - r`.

:class:`PackedScene` groups the obstacles of a scene by type at one instant, so that a batch of
points is checked against the whole scene with one call per kernel and no Python loop over
obstacles.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cadp_gym.scene._kernels import (
    box_local,
    capsule_local,
    cylinder_local,
    frames,
    sphere_dist,
    to_local,
)
from cadp_gym.scene.obstacle_types import OBSTACLE_TYPES

__all__ = [
    "PackedScene",
    "ShapeGroup",
    "sdf_box",
    "sdf_capsule",
    "sdf_cylinder",
    "sdf_halfspace_z",
    "sdf_sphere",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


def _points(points: ArrayLike) -> FloatArray:
    """Return ``points`` as a float array of shape ``(N, 3)``, or raise ``ValueError``."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    return p


def sdf_sphere(points: ArrayLike, centers: ArrayLike, radii: ArrayLike) -> FloatArray:
    """Signed distance to spheres: ``points`` (N, 3), ``centers`` (M, 3), ``radii`` (M,) -> (N, M).

    :math:`d_{nm} = \\lVert p_n - c_m \\rVert - r_m`.
    """
    c = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    r = np.asarray(radii, dtype=np.float64).reshape(-1)
    return np.ascontiguousarray(sphere_dist(_points(points).T, c, r).T)


def sdf_box(points: ArrayLike, centers: ArrayLike, rotations: ArrayLike, half_extents: ArrayLike) -> FloatArray:
    """Exact signed distance to oriented boxes -> (N, M).

    ``points`` (N, 3), ``centers`` (M, 3), ``rotations`` (M, 3, 3), ``half_extents`` (M, 3).
    Inside, the result is minus the distance to the nearest face, :math:`-\\min_i (h_i - |q_i|)`.
    """
    q = to_local(_points(points).T, *frames(centers, rotations))
    h = np.asarray(half_extents, dtype=np.float64).reshape(-1, 3)
    return np.ascontiguousarray(box_local(q, h[:, 0], h[:, 1], h[:, 2]).T)


def sdf_cylinder(
    points: ArrayLike,
    centers: ArrayLike,
    rotations: ArrayLike,
    radius: ArrayLike,
    half_height: ArrayLike,
) -> FloatArray:
    """Exact signed distance to capped cylinders (axis: local z) -> (N, M).

    ``points`` (N, 3), ``centers`` (M, 3), ``rotations`` (M, 3, 3), ``radius`` and
    ``half_height`` (M,).
    """
    q = to_local(_points(points).T, *frames(centers, rotations))
    r, a = np.asarray(radius, dtype=np.float64), np.asarray(half_height, dtype=np.float64)
    return np.ascontiguousarray(cylinder_local(q, r.reshape(-1), a.reshape(-1)).T)


def sdf_capsule(
    points: ArrayLike,
    centers: ArrayLike,
    rotations: ArrayLike,
    radius: ArrayLike,
    half_length: ArrayLike,
) -> FloatArray:
    """Exact signed distance to capsules (segment along local z, from -a to a) -> (N, M).

    ``points`` (N, 3), ``centers`` (M, 3), ``rotations`` (M, 3, 3), ``radius`` and
    ``half_length`` (M,).
    """
    q = to_local(_points(points).T, *frames(centers, rotations))
    r, a = np.asarray(radius, dtype=np.float64), np.asarray(half_length, dtype=np.float64)
    return np.ascontiguousarray(capsule_local(q, r.reshape(-1), a.reshape(-1)).T)


def sdf_halfspace_z(points: ArrayLike, height: float) -> FloatArray:
    """Signed distance to the half-space :math:`z \\le h`: ``points`` (N, 3) -> (N,), ``z - h``."""
    return _points(points)[:, 2] - float(height)


@dataclass(frozen=True, eq=False)
class ShapeGroup:
    """The obstacles of one shape type at one instant, as read-only arrays.

    ``index`` (M,) holds each row's obstacle index (column) in the scene, ``centers`` (M, 3),
    ``rotations`` (M, 3, 3) and ``sizes`` (M, 3) (MuJoCo's geom size convention).
    """

    index: IntArray  # (M,)
    centers: FloatArray  # (M, 3)
    rotations: FloatArray  # (M, 3, 3)
    sizes: FloatArray  # (M, 3)
    _rt: FloatArray = field(init=False, repr=False)  # (3M, 3), see frames
    _c_local: FloatArray = field(init=False, repr=False)  # (3M, 1)

    def __post_init__(self) -> None:
        index = np.array(self.index, dtype=np.intp).reshape(-1)  # own, read-only copies
        m = index.shape[0]
        arrays: dict[str, np.ndarray[Any, Any]] = {"index": index}
        for name, shape in (("centers", (m, 3)), ("rotations", (m, 3, 3)), ("sizes", (m, 3))):
            arrays[name] = np.array(getattr(self, name), dtype=np.float64)
            if arrays[name].shape != shape:
                raise ValueError(f"ShapeGroup.{name} must have shape {shape}")
        arrays["_rt"], arrays["_c_local"] = frames(arrays["centers"], arrays["rotations"])
        for name, arr in arrays.items():
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    def __len__(self) -> int:
        return int(self.index.shape[0])

    def local_coords(self, points_t: FloatArray) -> FloatArray:
        """Local coordinates ``q[i, m, n]`` of ``points_t`` (3, N) in the group's frames:
        (3, M, N)."""
        return to_local(points_t, self._rt, self._c_local)


@dataclass(frozen=True, eq=False)
class PackedScene:
    """A scene frozen at time ``t``, grouped by shape type for batch distance queries.

    Obstacles that have not appeared by ``t`` are in no group; their columns read ``+inf``.
    ``table_height`` is the height of the table's half-space ``z <= table_height`` (None: none).
    """

    n_obstacles: int
    box: ShapeGroup
    sphere: ShapeGroup
    cylinder: ShapeGroup
    capsule: ShapeGroup
    t: float = 0.0
    table_height: float | None = None

    @classmethod
    def from_arrays(
        cls,
        types: Sequence[str],
        centers: ArrayLike,
        rotations: ArrayLike,
        sizes: ArrayLike,
        present: ArrayLike | None = None,
        t: float = 0.0,
        table_height: float | None = None,
    ) -> PackedScene:
        """Group ``K`` obstacles by type: ``types`` (K,) in {"box", "sphere", "cylinder",
        "capsule"}, ``centers`` (K, 3) at time ``t``, ``rotations`` (K, 3, 3), ``sizes`` (K, 3),
        ``present`` (K,) bool (default: all); absent obstacles join no group."""
        kinds = np.asarray(types, dtype=str).reshape(-1)  # (K,)
        k = kinds.shape[0]
        c = np.asarray(centers, dtype=np.float64).reshape(k, 3)
        r = np.asarray(rotations, dtype=np.float64).reshape(k, 3, 3)
        sz = np.asarray(sizes, dtype=np.float64).reshape(k, 3)
        keep = np.ones(k, bool) if present is None else np.asarray(present, bool).reshape(k)
        if unknown := set(kinds.tolist()) - set(OBSTACLE_TYPES):
            raise ValueError(f"unknown obstacle type(s) {sorted(unknown)}; expected {OBSTACLE_TYPES}")

        def group(kind: str) -> ShapeGroup:
            idx = np.flatnonzero((kinds == kind) & keep)  # (M,)
            return ShapeGroup(idx.astype(np.intp), c[idx], r[idx], sz[idx])

        return cls(
            n_obstacles=k,
            box=group("box"),
            sphere=group("sphere"),
            cylinder=group("cylinder"),
            capsule=group("capsule"),
            t=float(t),
            table_height=table_height,
        )

    def signed_distances(self, points: ArrayLike) -> FloatArray:
        """Signed distance of each point to each obstacle: (..., 3) -> (..., n_obstacles).

        One call per shape kernel; columns are in scene order, absent obstacles are ``+inf``.
        """
        p = np.asarray(points, dtype=np.float64)
        if p.ndim == 0 or p.shape[-1] != 3:
            raise ValueError(f"points must have shape (..., 3), got {p.shape}")
        batch = p.shape[:-1]
        pt = np.ascontiguousarray(p.reshape(-1, 3).T)  # (3, N)
        out = np.full((self.n_obstacles, pt.shape[1]), np.inf)  # (n_obstacles, N)
        g = self.sphere
        if len(g):
            out[g.index] = sphere_dist(pt, g.centers, g.sizes[:, 0])
        g = self.box
        if len(g):
            out[g.index] = box_local(g.local_coords(pt), *g.sizes.T)
        g = self.cylinder
        if len(g):
            out[g.index] = cylinder_local(g.local_coords(pt), g.sizes[:, 0], g.sizes[:, 1])
        g = self.capsule
        if len(g):
            out[g.index] = capsule_local(g.local_coords(pt), g.sizes[:, 0], g.sizes[:, 1])
        return np.ascontiguousarray(out.T).reshape(*batch, self.n_obstacles)

    def min_distance(self, points: ArrayLike, include_table: bool = True) -> FloatArray:
        """Smallest signed distance over obstacles (and the table): (..., 3) -> (...)."""
        p = np.asarray(points, dtype=np.float64)
        d = np.asarray(self.signed_distances(p).min(axis=-1, initial=np.inf))
        if include_table and self.table_height is not None:
            d = np.minimum(d, p[..., 2] - self.table_height)
        return d

    def table_distance(self, points: ArrayLike) -> FloatArray:
        """Signed distance to the table half-space, ``z - table_height``: (..., 3) -> (...)."""
        p = np.asarray(points, dtype=np.float64)
        if self.table_height is None:
            return np.full(p.shape[:-1], np.inf)
        return p[..., 2] - self.table_height
