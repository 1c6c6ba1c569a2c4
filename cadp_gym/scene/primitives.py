r"""Obstacle primitives: validated, immutable, serialisable descriptions of shapes in the scene.

An :class:`Obstacle` is a box, sphere, cylinder or capsule with MuJoCo's geom conventions, in
local coordinates :math:`q`:

* box, ``size`` :math:`= (h_x, h_y, h_z)` half-extents: :math:`|q_i| \le h_i`;
* sphere, ``size`` :math:`= (r, \cdot, \cdot)`: :math:`\lVert q \rVert \le r`;
* cylinder, ``size`` :math:`= (r, a, \cdot)`, ``a`` the half-height:
  :math:`q_x^2 + q_y^2 \le r^2,\ |q_z| \le a`;
* capsule, ``size`` :math:`= (r, a, \cdot)`, ``a`` the segment's half-length:
  :math:`q_x^2 + q_y^2 + (|q_z| - a)_+^2 \le r^2`.

Entries shown as :math:`\cdot` are unused (they must be finite and :math:`\ge 0`; they are kept
but ignored). The local coordinates of a world point :math:`p` at time :math:`t` are
:math:`q = R^T (p - c(t))` with :math:`c(t) = \text{pos} + t\,\text{velocity}` and ``R`` the
rotation of the unit quaternion ``quat`` :math:`(w, x, y, z)`. An obstacle exists only for
:math:`t \ge` ``appear_time``; before that its distance is :math:`+\infty`.

A :class:`Scene` is a tuple of obstacles plus an optional table half-space
:math:`z \le` ``table_height``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cadp_gym.exceptions import InvalidObstacleError, InvalidSceneError
from cadp_gym.scene._validation import (
    check_keys,
    check_real,
    check_vector,
    quat_normalize,
    quat_to_matrix,
)
from cadp_gym.scene.obstacle_types import OBSTACLE_TYPES, ObstacleType
from cadp_gym.scene.sdf import PackedScene, sdf_box, sdf_capsule, sdf_cylinder, sdf_sphere

__all__ = ["OBSTACLE_TYPES", "Obstacle", "ObstacleType", "Scene"]

#: Per type: how many leading ``size`` entries are used (these must be > 0), and their meaning.
_SIZES: Final[dict[str, tuple[int, str]]] = {
    "box": (3, "half-extents (hx, hy, hz)"),
    "sphere": (1, "(radius, unused, unused)"),
    "cylinder": (2, "(radius, half-height, unused)"),
    "capsule": (2, "(radius, half-length, unused)"),
}
_REQUIRED_KEYS: Final = frozenset({"type", "pos", "size"})
_OPTIONAL_KEYS: Final = frozenset({"quat", "velocity", "appear_time", "name"})
_SCENE_REQUIRED: Final = frozenset({"obstacles"})
_SCENE_OPTIONAL: Final = frozenset({"table_height"})

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


@dataclass(frozen=True, init=False)
class Obstacle:
    """One primitive obstacle; see the module docstring for the conventions.

    Vectors may be given as any sequence or 1-D array; they are stored as tuples of ``float``,
    ``quat`` normalised. Any malformed field raises
    :class:`~cadp_gym.exceptions.InvalidObstacleError`.
    """

    type: ObstacleType
    pos: Vec3
    size: Vec3
    quat: Quat
    velocity: Vec3
    appear_time: float
    name: str

    def __init__(
        self,
        type: ObstacleType,
        pos: ArrayLike,
        size: ArrayLike,
        quat: ArrayLike = (1.0, 0.0, 0.0, 0.0),
        velocity: ArrayLike = (0.0, 0.0, 0.0),
        appear_time: float = 0.0,
        name: str = "",
    ) -> None:
        err = InvalidObstacleError
        if not isinstance(type, str) or type not in _SIZES:
            raise err(f"Obstacle.type must be one of {list(OBSTACLE_TYPES)}, got {type!r}")
        if not isinstance(name, str):
            raise err(f"Obstacle.name must be a str, got {name!r}")
        where = f"Obstacle {name!r}" if name else "Obstacle"
        p = check_vector(pos, 3, f"{where}.pos", err)
        v = check_vector(velocity, 3, f"{where}.velocity", err)
        sz = check_vector(size, 3, f"{where}.size", err)
        used, meaning = _SIZES[type]
        for i, x in enumerate(sz):
            if (i < used and x <= 0.0) or x < 0.0:
                need = "> 0" if i < used else ">= 0 (unused)"
                raise err(f"{where}.size[{i}] must be {need} for a {type} whose size is {meaning}, got {sz!r}")
        q = quat_normalize(check_vector(quat, 4, f"{where}.quat", err), f"{where}.quat", err)
        t0 = check_real(appear_time, f"{where}.appear_time", err)
        if t0 < 0.0:
            raise err(f"{where}.appear_time must be >= 0 (seconds), got {t0!r}")
        fields = {"type": str(type), "pos": p, "size": sz, "quat": q, "velocity": v}
        for key, value in (*fields.items(), ("appear_time", t0), ("name", str(name))):
            object.__setattr__(self, key, value)

    def position_at(self, t: float | ArrayLike) -> NDArray[np.float64]:
        """Centre :math:`c(t) = pos + t \\cdot velocity`: scalar -> (3,), (T,) -> (T, 3)."""
        tt = np.asarray(t, dtype=np.float64)
        if tt.ndim > 1:
            raise ValueError(f"t must be a scalar or 1-D, got shape {tt.shape}")
        out: NDArray[np.float64] = np.asarray(self.pos) + tt[..., None] * np.asarray(self.velocity)
        return out

    def rotation_matrix(self) -> NDArray[np.float64]:
        """Rotation matrix ``R`` (3, 3) of ``quat``; local -> world is ``p = R q + c``."""
        return quat_to_matrix(self.quat)

    def bounding_radius(self) -> float:
        """Radius of the smallest sphere about the centre that contains the shape."""
        r, a = self.size[0], self.size[1]
        if self.type == "box":
            return math.sqrt(sum(h * h for h in self.size))
        if self.type == "sphere":
            return r
        if self.type == "cylinder":
            return math.hypot(r, a)
        return r + a

    def exists_at(self, t: float) -> bool:
        """Whether the obstacle has appeared by time ``t``."""
        return bool(t >= self.appear_time)

    def signed_distance(self, points: ArrayLike, t: float = 0.0) -> NDArray[np.float64]:
        """Signed distance (negative inside) at time ``t``: (..., 3) -> (...); ``+inf`` before
        ``appear_time``."""
        p = np.asarray(points, dtype=np.float64)
        if p.ndim == 0 or p.shape[-1] != 3:
            raise ValueError(f"points must have shape (..., 3), got {p.shape}")
        if not self.exists_at(t):
            return np.full(p.shape[:-1], np.inf)
        flat = p.reshape(-1, 3)  # (N, 3)
        c = self.position_at(t)[None, :]  # (1, 3)
        rot = self.rotation_matrix()[None]  # (1, 3, 3)
        r, a = np.array([self.size[0]]), np.array([self.size[1]])
        if self.type == "sphere":
            d = sdf_sphere(flat, c, r)
        elif self.type == "box":
            d = sdf_box(flat, c, rot, np.array([self.size]))
        elif self.type == "cylinder":
            d = sdf_cylinder(flat, c, rot, r, a)
        else:
            d = sdf_capsule(flat, c, rot, r, a)
        return d.reshape(p.shape[:-1])

    def to_dict(self) -> dict[str, Any]:
        """A plain JSON-able dict (lists and floats) that :meth:`from_dict` reads back."""
        fields = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in fields.items()}

    @classmethod
    def from_dict(cls, d: object) -> Obstacle:
        """Build an obstacle from a mapping with keys ``type``, ``pos``, ``size`` and optionally
        ``quat``, ``velocity``, ``appear_time``, ``name``; anything else raises
        :class:`~cadp_gym.exceptions.InvalidObstacleError`."""
        m = check_keys(d, _REQUIRED_KEYS, _OPTIONAL_KEYS, "an obstacle", InvalidObstacleError)
        return cls(**m)  # type: ignore[arg-type]  # the values are checked by __init__


@dataclass(frozen=True)
class Scene:
    """An ordered, immutable collection of obstacles above an optional table.

    The table is the half-space :math:`z \\le` ``table_height`` (``None``: no table). Non-empty
    obstacle names must be unique. Column ``j`` of :meth:`signed_distances` is ``obstacles[j]``.
    """

    obstacles: tuple[Obstacle, ...]
    table_height: float | None

    def __init__(self, obstacles: Iterable[Obstacle] = (), table_height: float | None = 0.0) -> None:
        if isinstance(obstacles, (str, bytes, Mapping)) or not isinstance(obstacles, Iterable):
            raise InvalidSceneError(f"Scene.obstacles must be a sequence of Obstacle, got {obstacles!r}")
        obs = tuple(obstacles)
        seen: set[str] = set()
        for i, o in enumerate(obs):
            if not isinstance(o, Obstacle):
                raise InvalidSceneError(f"Scene.obstacles[{i}] must be an Obstacle, got {type(o).__name__}: {o!r}")
            if o.name in seen:
                raise InvalidSceneError(f"Scene.obstacles: duplicate obstacle name {o.name!r}")
            if o.name:
                seen.add(o.name)
        object.__setattr__(self, "obstacles", obs)
        if table_height is not None:
            table_height = check_real(table_height, "Scene.table_height", InvalidSceneError)
        object.__setattr__(self, "table_height", table_height)

    def __len__(self) -> int:
        return len(self.obstacles)

    def __iter__(self) -> Iterator[Obstacle]:
        return iter(self.obstacles)

    def __getitem__(self, key: int | str) -> Obstacle:
        """The obstacle at index ``key``, or the one named ``key``."""
        if isinstance(key, str):
            for o in self.obstacles:
                if o.name and o.name == key:
                    return o
            raise KeyError(key)
        return self.obstacles[key]

    def replace(self, **changes: Any) -> Scene:
        """A copy with some fields changed (``obstacles``, ``table_height``), re-validated."""
        return dataclasses.replace(self, **changes)

    def with_obstacles(self, *obstacles: Obstacle) -> Scene:
        """A copy with ``obstacles`` appended."""
        return self.replace(obstacles=self.obstacles + obstacles)

    @functools.cached_property
    def _arrays(self) -> tuple[NDArray[np.float64], ...]:
        """Stacked pos, velocity (K, 3), rotations (K, 3, 3), sizes (K, 3), appear times (K,)."""
        obs = self.obstacles
        return (
            np.array([o.pos for o in obs]).reshape(-1, 3),
            np.array([o.velocity for o in obs]).reshape(-1, 3),
            np.array([o.rotation_matrix() for o in obs]).reshape(-1, 3, 3),
            np.array([o.size for o in obs]).reshape(-1, 3),
            np.array([o.appear_time for o in obs]),
        )

    def pack(self, t: float = 0.0) -> PackedScene:
        """Group the obstacles present at time ``t`` by type, posed at ``t``, for batch queries."""
        pos, vel, rot, sizes, appear = self._arrays
        types = [o.type for o in self.obstacles]
        return PackedScene.from_arrays(
            types, pos + t * vel, rot, sizes, appear <= t, t=t, table_height=self.table_height
        )

    def signed_distances(self, points: ArrayLike, t: float = 0.0) -> NDArray[np.float64]:
        """Signed distances to every obstacle at time ``t``: (..., 3) -> (..., n_obstacles);
        ``+inf`` for obstacles not yet appeared. For repeated queries, :meth:`pack` once."""
        return self.pack(t).signed_distances(points)

    def table_distance(self, points: ArrayLike) -> NDArray[np.float64]:
        """Signed distance ``z - table_height`` to the table: (..., 3) -> (...); inf if none."""
        p = np.asarray(points, dtype=np.float64)
        if self.table_height is None:
            return np.full(p.shape[:-1], np.inf)
        return p[..., 2] - self.table_height

    def to_dict(self) -> dict[str, Any]:
        """``{"obstacles": [obstacle dicts], "table_height": float | None}``, JSON-able."""
        return {
            "obstacles": [o.to_dict() for o in self.obstacles],
            "table_height": self.table_height,
        }

    @classmethod
    def from_dict(cls, d: object) -> Scene:
        """Read :meth:`to_dict`'s format; ``table_height`` is optional (default 0.0).

        A malformed scene raises :class:`~cadp_gym.exceptions.InvalidSceneError`, a malformed
        obstacle :class:`~cadp_gym.exceptions.InvalidObstacleError` prefixed with its index.
        """
        m = check_keys(d, _SCENE_REQUIRED, _SCENE_OPTIONAL, "a scene", InvalidSceneError)
        raw = m["obstacles"]
        if not isinstance(raw, (list, tuple)):
            raise InvalidSceneError(f"scene 'obstacles' must be a list of obstacle mappings, got {type(raw).__name__}")
        obstacles = []
        for i, od in enumerate(raw):
            try:
                obstacles.append(Obstacle.from_dict(od))
            except InvalidObstacleError as e:
                raise InvalidObstacleError(f"obstacles[{i}]: {e}") from e
        return cls(obstacles, m.get("table_height", 0.0))  # type: ignore[arg-type]

    def to_json(self, **kwargs: Any) -> str:
        """JSON text of :meth:`to_dict` (``kwargs`` go to :func:`json.dumps`, e.g. ``indent``)."""
        return json.dumps(self.to_dict(), allow_nan=False, **kwargs)

    @classmethod
    def from_json(cls, s: str | bytes) -> Scene:
        """Parse :meth:`to_json`'s output; invalid JSON raises InvalidSceneError."""
        try:
            d = json.loads(s)
        except (json.JSONDecodeError, UnicodeDecodeError, TypeError) as e:
            raise InvalidSceneError(f"scene JSON could not be parsed: {e}") from e
        return cls.from_dict(d)
