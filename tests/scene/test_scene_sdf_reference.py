"""The batched SDF kernels against exact references: MuJoCo's mj_geomDistance and python-fcl.

For each shape type, ``M`` random obstacles (random unit quaternions, random sizes) are checked
against ``N`` random points in a single kernel call, i.e. on the ``(N, M)`` grid; every entry
is compared with a reference computed pair by pair.
"""

from __future__ import annotations

import numpy as np
import pytest
from scene_testlib import (
    MujocoReference,
    contains,
    fcl_distance,
    points_near,
    random_obstacle,
)

from cadp_gym.scene import (
    OBSTACLE_TYPES,
    Obstacle,
    ObstacleType,
    sdf_box,
    sdf_capsule,
    sdf_cylinder,
    sdf_halfspace_z,
    sdf_sphere,
)

M_OBSTACLES = 6
N_PER_OBSTACLE = 40  # N = M * N_PER_OBSTACLE points, so (N, M) = (240, 6) per call
TOL = 1e-9


def kernel_call(type_: ObstacleType, points: np.ndarray, obs: list[Obstacle]) -> np.ndarray:
    """Call the kernel of ``type_`` once for all ``obs`` -> (N, M)."""
    centers = np.array([o.pos for o in obs])  # (M, 3)
    rots = np.stack([o.rotation_matrix() for o in obs])  # (M, 3, 3)
    sizes = np.array([o.size for o in obs])  # (M, 3)
    if type_ == "sphere":
        return sdf_sphere(points, centers, sizes[:, 0])
    if type_ == "box":
        return sdf_box(points, centers, rots, sizes)
    if type_ == "cylinder":
        return sdf_cylinder(points, centers, rots, sizes[:, 0], sizes[:, 1])
    return sdf_capsule(points, centers, rots, sizes[:, 0], sizes[:, 1])


def draw_case(type_: ObstacleType, seed: int) -> tuple[list[Obstacle], np.ndarray, np.ndarray]:
    rng = np.random.default_rng([seed, OBSTACLE_TYPES.index(type_)])
    obs = [random_obstacle(rng, type_) for _ in range(M_OBSTACLES)]
    points = np.concatenate([points_near(rng, o, N_PER_OBSTACLE) for o in obs])  # (N, 3)
    return obs, points, kernel_call(type_, points, obs)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("type_", OBSTACLE_TYPES)
def test_kernel_matches_mujoco_inside_and_outside(type_: ObstacleType, seed: int) -> None:
    obs, points, d = draw_case(type_, seed)
    assert d.shape == (len(points), len(obs))
    n_inside = 0
    for j, o in enumerate(obs):
        ref = MujocoReference(o)(points)
        np.testing.assert_allclose(d[:, j], ref, rtol=0, atol=TOL, err_msg=f"{o}")
        n_inside += int(np.sum(ref < 0))
    assert n_inside > 20  # the draw does exercise penetration


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("type_", OBSTACLE_TYPES)
def test_kernel_matches_fcl_outside(type_: ObstacleType, seed: int) -> None:
    obs, points, d = draw_case(type_, seed)
    for j, o in enumerate(obs):
        outside = ~contains(o, points)
        assert outside.sum() > 20
        ref = fcl_distance(o, points[outside])
        np.testing.assert_allclose(d[outside, j], ref, rtol=0, atol=1e-7, err_msg=f"{o}")


def test_box_inside_is_minus_distance_to_nearest_face() -> None:
    rng = np.random.default_rng(7)
    o = random_obstacle(rng, "box")
    h = np.array(o.size)
    local = rng.uniform(-1, 1, (300, 3)) * h  # strictly inside
    points = np.asarray(o.pos) + local @ o.rotation_matrix().T
    expected = -np.min(h - np.abs(local), axis=1)
    np.testing.assert_allclose(o.signed_distance(points), expected, atol=1e-12)


def test_cylinder_and_capsule_axis_is_local_z() -> None:
    # A quarter turn about x maps local z to world -y.
    q = (np.sqrt(0.5), np.sqrt(0.5), 0.0, 0.0)
    cyl = Obstacle("cylinder", (0, 0, 0), (0.1, 0.5, 0), quat=q)
    cap = Obstacle("capsule", (0, 0, 0), (0.1, 0.5, 0), quat=q)
    p = np.array([[0.0, -0.7, 0.0], [0.0, 0.0, 0.7], [0.0, 0.4, 0.0]])
    np.testing.assert_allclose(cyl.signed_distance(p), [0.2, 0.6, -0.1], atol=1e-12)
    np.testing.assert_allclose(cap.signed_distance(p), [0.1, 0.6, -0.1], atol=1e-12)


def test_halfspace() -> None:
    p = np.array([[0.0, 0.0, 0.3], [1.0, 2.0, -0.1]])
    np.testing.assert_allclose(sdf_halfspace_z(p, 0.1), [0.2, -0.2])


def test_kernels_reject_bad_point_shapes() -> None:
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        sdf_sphere(np.zeros((4, 2)), np.zeros((1, 3)), np.ones(1))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        sdf_box(np.zeros(3), np.zeros((1, 3)), np.eye(3)[None], np.ones((1, 3)))


def test_kernels_handle_empty_batches() -> None:
    assert sdf_box(np.zeros((0, 3)), np.zeros((2, 3)), np.stack([np.eye(3)] * 2), np.ones((2, 3))).shape == (0, 2)
    assert sdf_capsule(np.zeros((5, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0), np.zeros(0)).shape == (
        5,
        0,
    )
