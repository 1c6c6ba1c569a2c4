"""The FR3 models agree: DH kinematics = MuJoCo, MuJoCo dynamics = Pinocchio."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from cadp_gym.robot import RobotDynamics, fr3, robot_only_mjcf
from cadp_gym.robot.kinematics import flange_pose, link_frames, tcp_jacobian, tcp_position


@pytest.fixture(scope="module")
def mj() -> tuple[mujoco.MjModel, mujoco.MjData]:
    m = mujoco.MjModel.from_xml_string(robot_only_mjcf())
    return m, mujoco.MjData(m)


def _random_q(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(fr3.Q_MIN, fr3.Q_MAX, size=(n, 7))


def test_home_flange_matches_franka_documentation() -> None:
    # Franka's documentation: flange at (0.5545, 0, 0.6245) m for q = [0, 0, 0, -pi/2, 0, pi/2, -pi/4].
    q = np.array([0, 0, 0, -np.pi / 2, 0, np.pi / 2, -np.pi / 4])
    np.testing.assert_allclose(flange_pose(q)[:3, 3], [0.5545, 0.0, 0.6245], atol=1e-12)


def test_mjcf_kinematics_equals_dh(mj: tuple[mujoco.MjModel, mujoco.MjData]) -> None:
    m, d = mj
    bodies = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"link{i}") for i in range(1, 8)]
    flange = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "flange")
    ee = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "ee")
    qs = _random_q(200)
    frames = link_frames(qs)
    for q, F in zip(qs, frames, strict=True):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        for i, b in enumerate(bodies, start=1):
            np.testing.assert_allclose(d.xpos[b], F[i, :3, 3], atol=1e-9)
            np.testing.assert_allclose(d.xmat[b].reshape(3, 3), F[i, :3, :3], atol=1e-9)
        Fl = flange_pose(q)
        np.testing.assert_allclose(d.site_xpos[flange], Fl[:3, 3], atol=1e-9)
        np.testing.assert_allclose(d.site_xmat[flange].reshape(3, 3), Fl[:3, :3], atol=1e-9)
        np.testing.assert_allclose(d.site_xpos[ee], tcp_position(q), atol=1e-9)


def test_tcp_jacobian_matches_finite_differences() -> None:
    q = _random_q(5, seed=1)
    J = tcp_jacobian(q)
    h = 1e-6
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = h
        fd = (tcp_position(q + dq) - tcp_position(q - dq)) / (2 * h)
        np.testing.assert_allclose(J[:, :, j], fd, atol=1e-8)


def test_mujoco_and_pinocchio_dynamics_agree(mj: tuple[mujoco.MjModel, mujoco.MjData]) -> None:
    m, d = mj
    dyn = RobotDynamics()
    rng = np.random.default_rng(2)
    M = np.zeros((7, 7))
    for q in _random_q(100, seed=3):
        qd = rng.normal(scale=1.5, size=7)
        qdd = rng.normal(scale=3.0, size=7)
        d.qpos[:], d.qvel[:] = q, qd
        mujoco.mj_forward(m, d)
        mujoco.mj_fullM(m, d, M)
        np.testing.assert_allclose(dyn.mass_matrix(q), M, atol=1e-9)
        np.testing.assert_allclose(dyn.bias(q, qd), d.qfrc_bias, atol=1e-9)
        # Gravity alone: the bias at zero velocity.
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(dyn.gravity(q), d.qfrc_bias, atol=1e-9)
        # Inverse dynamics: MuJoCo's mj_rne with accelerations = M qdd + bias.
        d.qvel[:], d.qacc[:] = qd, qdd
        mujoco.mj_forward(m, d)
        mujoco.mj_fullM(m, d, M)
        np.testing.assert_allclose(dyn.rnea(q, qd, qdd), M @ qdd + d.qfrc_bias, atol=1e-9)


def test_model_limits_come_from_the_facts(mj: tuple[mujoco.MjModel, mujoco.MjData]) -> None:
    m, _ = mj
    np.testing.assert_allclose(m.actuator_ctrlrange[:, 1], fr3.TAU_MAX)
    np.testing.assert_allclose(m.dof_damping, fr3.JOINT_DAMPING)
    np.testing.assert_allclose(m.dof_armature, fr3.JOINT_ARMATURE)
    # The simulated stops lie outside franka_description's limits (which the costs judge).
    assert np.all(m.jnt_range[:, 0] < fr3.Q_MIN) and np.all(m.jnt_range[:, 1] > fr3.Q_MAX)
    total = sum(li.mass for li in fr3.LINK_INERTIALS[1:]) + fr3.EE_MASS
    assert m.body_subtreemass[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "link1")] == pytest.approx(total)
