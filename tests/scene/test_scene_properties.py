"""Properties of the signed distances: Lipschitz, sign = membership, packed = per-obstacle,
motion and appearance in time, rotation conventions, bounding radii."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scene_testlib import contains, obstacles, points_near, random_obstacle, scenes

from cadp_gym.scene import OBSTACLE_TYPES, Obstacle, ObstacleType, PackedScene, Scene

SETTINGS = settings(max_examples=60)
seeds = st.integers(0, 2**32 - 1)


@SETTINGS
@given(obstacles(), seeds)
def test_signed_distance_is_1_lipschitz(o: Obstacle, seed: int) -> None:
    rng = np.random.default_rng(seed)
    p = points_near(rng, o, 200, scale=2.0)
    q = np.concatenate([p[:100] + rng.normal(scale=0.05, size=(100, 3)), p[100:][::-1]])
    t = o.appear_time
    gap = np.abs(o.signed_distance(p, t) - o.signed_distance(q, t))
    assert np.all(gap <= np.linalg.norm(p - q, axis=1) * (1 + 1e-12) + 1e-12)


@SETTINGS
@given(obstacles(), seeds)
def test_negative_exactly_inside(o: Obstacle, seed: int) -> None:
    o = Obstacle(o.type, o.pos, o.size, o.quat, appear_time=o.appear_time)  # static
    p = points_near(np.random.default_rng(seed), o, 300)
    d = o.signed_distance(p, o.appear_time)
    clear = np.abs(d) > 1e-9  # leave out points on the surface, up to rounding
    assert np.array_equal((d < 0)[clear], contains(o, p, o.appear_time)[clear])


@pytest.mark.parametrize("type_", OBSTACLE_TYPES)
def test_distance_is_attained_on_the_surface(type_: ObstacleType) -> None:
    """For outside points, the closest point p - d * grad d lies on the surface (d = 0)."""
    rng = np.random.default_rng(3)
    o = random_obstacle(rng, type_)
    p = points_near(rng, o, 200, scale=2.5)
    d = o.signed_distance(p)
    p, d = p[d > 1e-3], d[d > 1e-3]
    h = 1e-7
    grad = np.stack(
        [(o.signed_distance(p + h * e) - o.signed_distance(p - h * e)) / (2 * h) for e in np.eye(3)],
        axis=1,
    )  # (N, 3)
    np.testing.assert_allclose(np.linalg.norm(grad, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(o.signed_distance(p - d[:, None] * grad), 0.0, atol=1e-6)


@SETTINGS
@given(scenes(), st.floats(0.0, 3.0), seeds)
def test_packed_equals_per_obstacle(scene: Scene, t: float, seed: int) -> None:
    pts = np.random.default_rng(seed).uniform(-2.5, 2.5, (64, 3))
    packed = scene.pack(t)
    d = packed.signed_distances(pts)
    assert d.shape == (64, len(scene))
    for j, o in enumerate(scene.obstacles):
        np.testing.assert_allclose(d[:, j], o.signed_distance(pts, t), rtol=0, atol=1e-12)
        assert np.all(np.isinf(d[:, j])) == (t < o.appear_time)
    np.testing.assert_array_equal(scene.signed_distances(pts, t), d)
    # batch shapes (..., 3) are kept
    assert packed.signed_distances(pts.reshape(4, 16, 3)).shape == (4, 16, len(scene))
    assert packed.signed_distances(pts[0]).shape == (len(scene),)


@SETTINGS
@given(obstacles(), st.floats(0.0, 5.0))
def test_moving_obstacle_is_at_pos_plus_v_t(o: Obstacle, dt: float) -> None:
    t = o.appear_time + dt
    c = np.asarray(o.pos) + t * np.asarray(o.velocity)
    np.testing.assert_allclose(o.position_at(t), c)
    static = Obstacle(o.type, c, o.size, o.quat)  # the same shape, parked at c
    pts = points_near(np.random.default_rng(0), static, 50)
    got = Scene((o,)).signed_distances(pts, t)[:, 0]
    np.testing.assert_allclose(got, static.signed_distance(pts), atol=1e-12)


def test_position_at_array_of_times() -> None:
    o = Obstacle("sphere", (1, 2, 3), (0.1, 0, 0), velocity=(1, 0, -1))
    got = o.position_at(np.array([0.0, 0.5, 2.0]))
    np.testing.assert_allclose(got, np.array([[1, 2, 3], [1.5, 2, 2.5], [3, 2, 1]]))
    assert o.position_at(1.0).shape == (3,)


def test_not_yet_appeared_is_inf() -> None:
    late = Obstacle("box", (0, 0, 0), (1, 1, 1), appear_time=2.0)
    scene = Scene((Obstacle("sphere", (5, 0, 0), (1, 0, 0)), late))
    p = np.zeros((3, 3))
    assert np.all(np.isinf(scene.signed_distances(p, t=1.999)[:, 1]))
    assert np.all(scene.signed_distances(p, t=2.0)[:, 1] == -1.0)
    assert np.all(np.isinf(late.signed_distance(p, t=0.0)))
    assert np.all(scene.signed_distances(p, t=0.0)[:, 0] == 4.0)


def test_table_and_empty_scene() -> None:
    p = np.array([[0.0, 0.0, 0.25], [0.0, 0.0, -0.5]])
    np.testing.assert_allclose(Scene(table_height=0.05).table_distance(p), [0.2, -0.55])
    assert np.all(np.isinf(Scene(table_height=None).table_distance(p)))
    packed = Scene().pack()
    assert packed.signed_distances(p).shape == (2, 0)
    np.testing.assert_allclose(packed.min_distance(p), [0.25, -0.5])
    assert np.all(np.isinf(packed.min_distance(p, include_table=False)))
    assert packed.min_distance(p[0]).shape == ()


def test_min_distance_combines_obstacles_and_table() -> None:
    scene = Scene((Obstacle("sphere", (0, 0, 1), (0.1, 0, 0)),), table_height=0.0)
    p = np.array([[0.0, 0.0, 0.8], [0.0, 0.0, 0.05]])
    np.testing.assert_allclose(scene.pack().min_distance(p), [0.1, 0.05])


def test_from_arrays_rejects_unknown_type() -> None:
    with pytest.raises(ValueError, match="unknown obstacle type"):
        PackedScene.from_arrays(["cone"], np.zeros((1, 3)), np.eye(3)[None], np.ones((1, 3)))


@SETTINGS
@given(obstacles())
def test_rotation_matrix_matches_mujoco(o: Obstacle) -> None:
    r = o.rotation_matrix()
    ref = np.zeros(9)
    mujoco.mju_quat2Mat(ref, np.asarray(o.quat))
    np.testing.assert_allclose(r, ref.reshape(3, 3), atol=1e-12)
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    assert np.linalg.norm(o.quat) == pytest.approx(1.0, abs=1e-13)


@SETTINGS
@given(obstacles(), seeds)
def test_bounding_radius_contains_the_shape(o: Obstacle, seed: int) -> None:
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(200, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    rb = o.bounding_radius()
    on_sphere = np.asarray(o.pos) + rb * (1 + 1e-9) * u
    o = Obstacle(o.type, o.pos, o.size, o.quat)  # present at t = 0
    assert np.all(o.signed_distance(on_sphere) >= -1e-12)
    # tight: the farthest point of the shape is on the sphere
    far = {
        "box": np.array(o.size),
        "sphere": np.array([o.size[0], 0, 0]),
        "cylinder": np.array([o.size[0], 0, o.size[1]]),
        "capsule": np.array([0, 0, o.size[0] + o.size[1]]),
    }[o.type]
    assert np.linalg.norm(far) == pytest.approx(rb)
    assert o.signed_distance(np.asarray(o.pos) + o.rotation_matrix() @ far) == pytest.approx(0.0, abs=1e-12)


def test_packed_scene_arrays_are_read_only() -> None:
    packed = Scene((Obstacle("box", (0, 0, 0), (1, 1, 1)),)).pack()
    with pytest.raises(ValueError):
        packed.box.centers[0, 0] = 1.0


def test_packed_scene_copies_its_inputs_and_leaves_points_alone() -> None:
    centers = np.zeros((2, 3))
    packed = PackedScene.from_arrays(
        ["sphere", "box"], centers, np.stack([np.eye(3)] * 2), np.ones((2, 3)), [True, False]
    )
    centers[0, 0] = 5.0  # the caller's array stays writable and is not aliased
    assert packed.sphere.centers[0, 0] == 0.0 and len(packed.box) == 0
    pts = np.array([[2.0, 0.0, 0.0], [0.0, 0.5, 0.0]])
    before = pts.copy()
    d = packed.signed_distances(pts)
    np.testing.assert_array_equal(pts, before)
    np.testing.assert_allclose(d, [[1.0, np.inf], [-0.5, np.inf]])
    assert packed.signed_distances(np.zeros((0, 3))).shape == (0, 2)


def test_scene_package_is_pure_numpy() -> None:
    """House rule: cadp_gym/scene never imports mujoco or gymnasium (nor fcl)."""
    from tests.imports import imported_roots

    for path, roots in imported_roots("cadp_gym/scene"):
        assert not roots & {"mujoco", "gymnasium", "fcl"}, f"{path.name} imports {roots}"
