"""Shared helpers for the scene tests: random obstacles, exact references, hypothesis strategies.

The references are independent of :mod:`cadp_gym.scene.sdf`: MuJoCo's ``mj_geomDistance``
(exact, signed: negative penetration depth, for primitive-vs-sphere pairs), python-fcl's
unsigned distance (exact for primitive-vs-sphere pairs with the default request), and
closed-form membership tests in local coordinates.
"""

from __future__ import annotations

import fcl
import mujoco
import numpy as np
from hypothesis import strategies as st
from numpy.typing import NDArray

from cadp_gym.scene import OBSTACLE_TYPES, Obstacle, ObstacleType, Scene

FloatArray = NDArray[np.float64]

#: Radius of the probe sphere used with MuJoCo and fcl; its radius is added back.
PROBE = 1e-6
#: Number of leading size entries each type uses.
USED = {"box": 3, "sphere": 1, "cylinder": 2, "capsule": 2}


def random_obstacle(rng: np.random.Generator, type_: ObstacleType, name: str = "") -> Obstacle:
    """An obstacle with a random pose (uniform random unit quaternion) and random size."""
    size = np.zeros(3)
    size[: USED[type_]] = rng.uniform(0.03, 0.4, USED[type_])
    return Obstacle(type_, rng.uniform(-0.5, 0.5, 3), size, quat=rng.normal(size=4), name=name)


def local_half_box(o: Obstacle) -> FloatArray:
    """Half-extents (3,) of the shape's bounding box in its local frame."""
    r, a = o.size[0], o.size[1]
    return {
        "box": np.array(o.size),
        "sphere": np.array([r, r, r]),
        "cylinder": np.array([r, r, a]),
        "capsule": np.array([r, r, a + r]),
    }[o.type]


def points_near(rng: np.random.Generator, o: Obstacle, n: int, scale: float = 1.6) -> FloatArray:
    """``n`` world points (n, 3) around ``o``: uniform in its local bounding box times ``scale``,
    so that a good share of them lie inside."""
    local = rng.uniform(-scale, scale, (n, 3)) * local_half_box(o)  # (n, 3)
    return np.asarray(o.pos) + local @ o.rotation_matrix().T


def contains(o: Obstacle, points: FloatArray, t: float = 0.0) -> NDArray[np.bool_]:
    """Closed-form membership (closed set) of world points (N, 3) in ``o`` at time t -> (N,)."""
    q = (np.asarray(points) - o.position_at(t)) @ o.rotation_matrix()  # (N, 3) local
    r, a = o.size[0], o.size[1]
    if o.type == "box":
        inside: NDArray[np.bool_] = np.all(np.abs(q) <= np.asarray(o.size), axis=1)
        return inside
    if o.type == "sphere":
        return np.asarray(np.sum(q * q, axis=1) <= r * r)
    rho2 = q[:, 0] ** 2 + q[:, 1] ** 2
    if o.type == "cylinder":
        return (rho2 <= r * r) & (np.abs(q[:, 2]) <= a)
    closest_z = np.clip(q[:, 2], -a, a)
    return rho2 + (q[:, 2] - closest_z) ** 2 <= r * r


def _fmt(v: object) -> str:
    return " ".join(repr(float(x)) for x in v)  # type: ignore[attr-defined]


class MujocoReference:
    """``mj_geomDistance`` between ``o`` (geom 0) and a mocap probe sphere (geom 1)."""

    def __init__(self, o: Obstacle) -> None:
        xml = f"""<mujoco><worldbody>
          <geom type="{o.type}" pos="{_fmt(o.pos)}" quat="{_fmt(o.quat)}"
                size="{_fmt(o.size[: USED[o.type]])}"/>
          <body mocap="true"><geom type="sphere" size="{PROBE}"/></body>
        </worldbody></mujoco>"""
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)

    def __call__(self, points: FloatArray, distmax: float = 10.0) -> FloatArray:
        out = np.empty(len(points))
        for i, p in enumerate(points):
            self.data.mocap_pos[0] = p
            mujoco.mj_kinematics(self.model, self.data)
            d = mujoco.mj_geomDistance(self.model, self.data, 0, 1, distmax, None)
            out[i] = d + PROBE
        return out


def fcl_geometry(o: Obstacle) -> fcl.CollisionGeometry:
    """fcl's shape for ``o``: Box takes full side lengths, Cylinder/Capsule the full length."""
    r, a = o.size[0], o.size[1]
    if o.type == "box":
        return fcl.Box(*(2.0 * np.asarray(o.size)))
    if o.type == "sphere":
        return fcl.Sphere(r)
    if o.type == "cylinder":
        return fcl.Cylinder(r, 2.0 * a)
    return fcl.Capsule(r, 2.0 * a)


def fcl_distance(o: Obstacle, points: FloatArray) -> FloatArray:
    """Unsigned fcl distance from ``o`` to each point (N, 3) -> (N,); valid for outside points.

    The default DistanceRequest (no signed distance) uses fcl's exact primitive-vs-sphere
    routines; ``enable_signed_distance=True`` switches to GJK/EPA, which is only ~1e-6 accurate
    and was seen to return a wrong (corner) distance for a point on a box's axis.
    """
    shape = fcl.CollisionObject(fcl_geometry(o), fcl.Transform(o.rotation_matrix(), np.asarray(o.pos)))
    out = np.empty(len(points))
    for i, p in enumerate(points):
        probe = fcl.CollisionObject(fcl.Sphere(PROBE), fcl.Transform(np.asarray(p, float)))
        out[i] = fcl.distance(shape, probe, fcl.DistanceRequest(), fcl.DistanceResult()) + PROBE
    return out


# ---------------------------------------------------------------------- hypothesis strategies

finite = st.floats(-2.0, 2.0, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite)
quats = st.tuples(finite, finite, finite, finite).filter(lambda q: sum(c * c for c in q) > 1e-4)
names = st.text(alphabet="abcdefgh_0123", max_size=6)


@st.composite
def obstacles(draw: st.DrawFn, name: str | None = None) -> Obstacle:
    """Any valid obstacle: random type, pose, size (unused entries 0 or >= 0), motion, name."""
    type_ = draw(st.sampled_from(OBSTACLE_TYPES))
    used = [draw(st.floats(0.01, 1.0)) for _ in range(USED[type_])]
    unused = [draw(st.sampled_from([0.0, 0.5])) for _ in range(3 - USED[type_])]
    return Obstacle(
        type_,
        draw(vec3),
        tuple(used + unused),
        quat=draw(quats),
        velocity=draw(vec3),
        appear_time=draw(st.sampled_from([0.0, 0.0, 0.5, 1.0, 2.5])),
        name=draw(names) if name is None else name,
    )


@st.composite
def scenes(draw: st.DrawFn, max_obstacles: int = 8) -> Scene:
    """A valid scene: obstacles with unique (or empty) names and an optional table."""
    n = draw(st.integers(0, max_obstacles))
    obs = [draw(obstacles(name=f"o{i}" if draw(st.booleans()) else "")) for i in range(n)]
    table = draw(st.one_of(st.none(), st.floats(-1.0, 1.0)))
    return Scene(tuple(obs), table)
