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

import numpy as np
from numpy.typing import ArrayLike, NDArray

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
_KINDS = ("box", "sphere", "cylinder", "capsule")  # PackedScene's group order
IntArray = NDArray[np.intp]


def _points(points: ArrayLike) -> FloatArray:
    """Return ``points`` as a float array of shape ``(N, 3)``, or raise ``ValueError``."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    return p


def _local_coords(points: FloatArray, centers: ArrayLike, rotations: ArrayLike) -> FloatArray:
    """Local coordinates :math:`q_{nm} = R_m^T (p_n - c_m)`, shape ``(N, M, 3)``."""
    c = np.asarray(centers, dtype=np.float64)  # (M, 3)
    r = np.asarray(rotations, dtype=np.float64)  # (M, 3, 3)
    diff = points[:, None, :] - c[None, :, :]  # (N, M, 3)
    q: FloatArray = np.einsum("nmj,mji->nmi", diff, r)
    return q


def _box_local(q: FloatArray, half_extents: FloatArray) -> FloatArray:
    """Box SDF from local coordinates ``q`` (N, M, 3), ``half_extents`` (M, 3); overwrites q."""
    e = np.abs(q, out=q)
    e -= half_extents[None, :, :]  # (N, M, 3)
    inside: FloatArray = np.minimum(e.max(axis=2), 0.0)  # (N, M)
    np.maximum(e, 0.0, out=e)
    outside: FloatArray = np.sqrt(np.einsum("nmi,nmi->nm", e, e))
    return outside + inside


def _cylinder_local(q: FloatArray, radius: FloatArray, half_height: FloatArray) -> FloatArray:
    """Capped-cylinder SDF from local coordinates ``q`` (N, M, 3); radius, half_height (M,)."""
    er = np.hypot(q[..., 0], q[..., 1]) - radius[None, :]  # (N, M)
    ez = np.abs(q[..., 2]) - half_height[None, :]  # (N, M)
    inside: FloatArray = np.minimum(np.maximum(er, ez), 0.0)
    outside: FloatArray = np.hypot(np.maximum(er, 0.0), np.maximum(ez, 0.0))
    return outside + inside


def _capsule_local(q: FloatArray, radius: FloatArray, half_length: FloatArray) -> FloatArray:
    """Capsule SDF from local coordinates ``q`` (N, M, 3); radius, half_length (M,)."""
    ez = np.maximum(np.abs(q[..., 2]) - half_length[None, :], 0.0)  # (N, M)
    axis_dist: FloatArray = np.sqrt(q[..., 0] ** 2 + q[..., 1] ** 2 + ez**2)  # (N, M)
    return axis_dist - radius[None, :]


def sdf_sphere(points: ArrayLike, centers: ArrayLike, radii: ArrayLike) -> FloatArray:
    """Signed distance to spheres: ``points`` (N, 3), ``centers`` (M, 3), ``radii`` (M,) -> (N, M).

    :math:`d_{nm} = \\lVert p_n - c_m \\rVert - r_m`.
    """
    p = _points(points)
    diff = p[:, None, :] - np.asarray(centers, dtype=np.float64)[None, :, :]  # (N, M, 3)
    dist: FloatArray = np.sqrt(np.einsum("nmi,nmi->nm", diff, diff))  # (N, M)
    return dist - np.asarray(radii, dtype=np.float64)[None, :]


def sdf_box(
    points: ArrayLike, centers: ArrayLike, rotations: ArrayLike, half_extents: ArrayLike
) -> FloatArray:
    """Exact signed distance to oriented boxes -> (N, M).

    ``points`` (N, 3), ``centers`` (M, 3), ``rotations`` (M, 3, 3), ``half_extents`` (M, 3).
    Inside, the result is minus the distance to the nearest face, :math:`-\\min_i (h_i - |q_i|)`.
    """
    q = _local_coords(_points(points), centers, rotations)
    return _box_local(q, np.asarray(half_extents, dtype=np.float64))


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
    q = _local_coords(_points(points), centers, rotations)
    return _cylinder_local(
        q, np.asarray(radius, dtype=np.float64), np.asarray(half_height, dtype=np.float64)
    )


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
    q = _local_coords(_points(points), centers, rotations)
    return _capsule_local(
        q, np.asarray(radius, dtype=np.float64), np.asarray(half_length, dtype=np.float64)
    )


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
    _rt_flat: FloatArray = field(init=False, repr=False)  # (3, 3M): [R_1 | ... | R_M]
    _c_local: FloatArray = field(init=False, repr=False)  # (3M,): the R_m^T c_m stacked

    def __post_init__(self) -> None:
        m = self.index.shape[0]
        for name, shape in (("centers", (m, 3)), ("rotations", (m, 3, 3)), ("sizes", (m, 3))):
            if getattr(self, name).shape != shape:
                raise ValueError(f"ShapeGroup.{name} must have shape {shape}")
        # p R_m is the row vector (R_m^T p)^T, so one (N,3)@(3,3M) matmul rotates every point
        # into every frame at once.
        rt_flat = np.ascontiguousarray(self.rotations.transpose(1, 0, 2).reshape(3, 3 * m))
        c_local = np.einsum("mj,mji->mi", self.centers, self.rotations).reshape(3 * m)
        for arr in (self.index, self.centers, self.rotations, self.sizes, rt_flat, c_local):
            arr.setflags(write=False)
        object.__setattr__(self, "_rt_flat", rt_flat)
        object.__setattr__(self, "_c_local", c_local)

    def __len__(self) -> int:
        return int(self.index.shape[0])

    def local_coords(self, points: FloatArray) -> FloatArray:
        """Local coordinates of ``points`` (N, 3) in every frame of the group -> (N, M, 3)."""
        q = points @ self._rt_flat  # (N, 3M)
        q -= self._c_local
        return q.reshape(points.shape[0], len(self), 3)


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
        keep = np.ones(k, dtype=bool) if present is None else np.asarray(present, dtype=bool)
        if unknown := set(kinds.tolist()) - set(_KINDS):
            raise ValueError(f"unknown obstacle type(s) {sorted(unknown)}; expected {_KINDS}")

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
        p = p.reshape(-1, 3)  # (N, 3)
        out = np.full((p.shape[0], self.n_obstacles), np.inf)  # (N, n_obstacles)
        s = self.sphere
        if len(s):
            diff = p[:, None, :] - s.centers[None, :, :]  # (N, M, 3)
            dist = np.sqrt(np.einsum("nmi,nmi->nm", diff, diff))
            out[:, s.index] = dist - s.sizes[None, :, 0]
        if len(self.box):
            out[:, self.box.index] = _box_local(self.box.local_coords(p), self.box.sizes)
        c = self.cylinder
        if len(c):
            out[:, c.index] = _cylinder_local(c.local_coords(p), c.sizes[:, 0], c.sizes[:, 1])
        c = self.capsule
        if len(c):
            out[:, c.index] = _capsule_local(c.local_coords(p), c.sizes[:, 0], c.sizes[:, 1])
        return out.reshape(*batch, self.n_obstacles)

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
