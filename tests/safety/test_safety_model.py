"""The safety core's robot model and obstacle field against independent references."""

from __future__ import annotations

import numpy as np
import pytest
from safety_testlib import random_obstacle, random_scene

from cadp_gym.robot import fr3
from cadp_gym.robot.collision import sphere_cover
from cadp_gym.robot.dynamics import RobotDynamics
from cadp_gym.safety import ObstacleField, RobotModel
from cadp_gym.safety.field import TABLE
from cadp_gym.scene import Obstacle, Scene


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel.fr3()


def test_inverse_dynamics_equals_pinocchio(model: RobotModel) -> None:
    rng = np.random.default_rng(0)
    q = rng.uniform(fr3.Q_MIN, fr3.Q_MAX, (4, 25, 7))
    qd = rng.normal(size=q.shape)
    qdd = rng.normal(scale=3.0, size=q.shape)
    dyn = RobotDynamics()
    ref = np.array(
        [dyn.rnea(a, b, c) for a, b, c in zip(q.reshape(-1, 7), qd.reshape(-1, 7), qdd.reshape(-1, 7), strict=True)]
    )
    batched = model.inverse_dynamics(q, qd, qdd)
    assert batched.shape == (4, 25, 7)
    np.testing.assert_allclose(batched.reshape(-1, 7), ref, atol=1e-9, rtol=0)
    np.testing.assert_allclose(model.rnea(q.reshape(-1, 7), qd.reshape(-1, 7), qdd.reshape(-1, 7)), ref, atol=1e-9)
    np.testing.assert_allclose(
        model.rnea_pinocchio(q.reshape(-1, 7), qd.reshape(-1, 7), qdd.reshape(-1, 7)), ref, atol=1e-12
    )


def test_inverse_dynamics_at_rest_is_gravity(model: RobotModel) -> None:
    rng = np.random.default_rng(1)
    q = rng.uniform(fr3.Q_MIN, fr3.Q_MAX, (10, 7))
    z = np.zeros_like(q)
    dyn = RobotDynamics()
    np.testing.assert_allclose(model.inverse_dynamics(q, z, z), [dyn.gravity(x) for x in q], atol=1e-9)


def test_sphere_centers_match_cover(model: RobotModel) -> None:
    rng = np.random.default_rng(2)
    q = rng.uniform(fr3.Q_MIN, fr3.Q_MAX, (3, 5, 7))
    np.testing.assert_allclose(model.sphere_centers(model.frames(q)), sphere_cover().world_centers(q), atol=1e-12)


def test_point_jacobians_match_finite_differences(model: RobotModel) -> None:
    rng = np.random.default_rng(3)
    q = rng.uniform(fr3.Q_MIN, fr3.Q_MAX, (6, 7))
    s = rng.integers(0, model.n_spheres, 6)
    frames = model.frames(q)
    c = model.sphere_centers(frames)[np.arange(6), s]
    J = model.point_jacobians(frames, c, s)
    eps = 1e-6
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = eps
        plus = model.sphere_centers(model.frames(q + dq))[np.arange(6), s]
        minus = model.sphere_centers(model.frames(q - dq))[np.arange(6), s]
        np.testing.assert_allclose(J[:, :, j], (plus - minus) / (2 * eps), atol=1e-8)


def test_field_matches_packed_scene_for_static_obstacles() -> None:
    rng = np.random.default_rng(4)
    scene = random_scene(rng, n=8)
    p = rng.uniform(-1, 1, (200, 3))
    np.testing.assert_allclose(ObstacleField(scene).signed_distances(p), scene.signed_distances(p), atol=1e-12)


def test_field_places_moving_obstacles_at_each_points_time() -> None:
    rng = np.random.default_rng(5)
    scene = Scene([random_obstacle(rng, k, moving=True) for k in ("box", "sphere", "cylinder", "capsule")])
    field = ObstacleField(scene)
    p = rng.uniform(-1, 1, (50, 3))
    t = rng.uniform(0, 3, 50)
    d = field.signed_distances(p, t)
    ref = np.array([scene.signed_distances(p[i : i + 1], float(t[i]))[0] for i in range(50)])
    np.testing.assert_allclose(d, ref, atol=1e-12)


def test_field_ignores_obstacles_until_they_appear() -> None:
    scene = Scene([Obstacle("sphere", (0.5, 0, 0.5), (0.1, 0, 0), appear_time=2.0)])
    d = ObstacleField(scene).signed_distances(np.array([[0.5, 0, 0.5]] * 2), np.array([1.9, 2.0]))
    assert np.isinf(d[0, 0]) and d[1, 0] == pytest.approx(-0.1)


@pytest.mark.parametrize("kind", ["box", "sphere", "cylinder", "capsule"])
def test_field_gradients_match_finite_differences(kind: str) -> None:
    rng = np.random.default_rng(6)
    scene = Scene([random_obstacle(rng, kind, moving=True)])
    field = ObstacleField(scene)
    p = scene.obstacles[0].pos + rng.uniform(-0.3, 0.3, (300, 3))
    t = rng.uniform(0, 1, 300)
    g = field.gradients(p, t, np.zeros(300, int))
    eps = 1e-6
    fd = np.stack(
        [
            (field.signed_distances(p + eps * e, t)[:, 0] - field.signed_distances(p - eps * e, t)[:, 0]) / (2 * eps)
            for e in np.eye(3)
        ],
        axis=1,
    )
    # Away from the kinks (edges, medial axis) the SDF is differentiable: most points agree.
    close = np.all(np.abs(g - fd) < 1e-5, axis=1)
    assert close.mean() > 0.95
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-9)


def test_table_gradient_is_up() -> None:
    field = ObstacleField(Scene([], table_height=0.1))
    g = field.gradients(np.zeros((2, 3)), np.zeros(2), np.array([TABLE, TABLE]))
    np.testing.assert_array_equal(g, [[0, 0, 1], [0, 0, 1]])


def test_compiled_frames_equal_the_numpy_chain(model: RobotModel) -> None:
    from cadp_gym.robot.kinematics import link_frames

    rng = np.random.default_rng(9)
    q = rng.uniform(fr3.Q_MIN, fr3.Q_MAX, (3, 11, 7))
    np.testing.assert_allclose(model.frames(q), link_frames(q), atol=1e-12)
    assert model.frames(q[0, 0]).shape == (8, 4, 4)
    with pytest.raises(ValueError):
        model.frames(np.zeros((2, 6)))
