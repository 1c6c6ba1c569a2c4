"""The batched TCP inverse kinematics: the compiled kernel against the numpy iteration it stands for."""

from __future__ import annotations

import numpy as np
import pytest

from cadp_gym.planning.insertion import track_point
from cadp_gym.robot import fr3
from cadp_gym.robot.ik import solve_ik
from cadp_gym.robot.kinematics import link_frames, tcp_position

LO, HI = fr3.Q_MIN + 0.03, fr3.Q_MAX - 0.03


def _seeds(n: int, seed: int = 0) -> np.ndarray:
    return np.clip(np.random.default_rng(seed).uniform(fr3.Q_MIN, fr3.Q_MAX, (n, 7)), LO, HI)


@pytest.mark.parametrize("axis", [None, (0.0, 0.0, -1.0), (0.6, 0.0, -0.8)])
@pytest.mark.parametrize("iterations", [1, 30])
def test_solve_ik_kernel_equals_the_numpy_iteration(axis: tuple[float, ...] | None, iterations: int) -> None:
    # random seeds far from the target: the 0.5 rad step cap and the box clip are both active
    q0, target = _seeds(64), np.array([0.45, -0.2, 0.35])
    qa, ea = solve_ik(target, q0, axis, iterations=iterations, q_min=LO, q_max=HI, compiled=False)
    qb, eb = solve_ik(target, q0, axis, iterations=iterations, q_min=LO, q_max=HI)
    np.testing.assert_allclose(qb, qa, atol=1e-10)
    np.testing.assert_allclose(eb, ea, atol=1e-10)
    assert np.all(qb >= LO) and np.all(qb <= HI)


def test_solve_ik_kernel_converges_where_the_target_is_reachable() -> None:
    q_true = np.array([0.1, 0.3, -0.1, -1.9, 0.1, 2.1, 0.6])
    target, axis = tcp_position(q_true), link_frames(q_true)[-1, :3, 2]
    q, err = solve_ik(target, q_true[None] + 0.2, axis, iterations=100, q_min=LO, q_max=HI)
    assert err[0] < 1e-6
    np.testing.assert_allclose(tcp_position(q[0]), target, atol=1e-6)


def test_track_point_kernel_equals_the_numpy_iteration_with_a_joint_at_its_limit() -> None:
    q0 = np.array([[0.0, 0.2, 0.0, -2.0, 0.0, 2.2, 0.785], [0.3, -0.2, 0.1, -2.4, 0.2, 2.0, 0.5]])
    z0 = link_frames(q0)[0, -1, :3, 2]
    target = tcp_position(q0)[0] + np.array([0.05, 0.02, -0.04])
    lo, hi = LO.copy(), HI.copy()
    lo[3] = hi[3] = q0[0, 3]  # joint 4 pinned: the limit pass drops its column
    hi[5] = q0[1, 5]  # joint 6 of row 1 at its upper limit
    a = track_point(q0, target, z0, lo, hi, iterations=40, compiled=False)
    b = track_point(q0, target, z0, lo, hi, iterations=40)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(y, x, atol=1e-10)
    assert np.all(b[0][:, 3] == q0[0, 3]) and np.all(b[0][:, 5] <= q0[1, 5])
    assert np.all(b[1] < np.linalg.norm(tcp_position(q0) - target, axis=1))  # both moved towards it
