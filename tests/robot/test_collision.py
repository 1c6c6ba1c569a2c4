"""The sphere cover contains the collision capsules (property tests), and the model uses them."""

from __future__ import annotations

import mujoco
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from cadp_gym.robot import CAPSULES, fr3, robot_only_mjcf, sphere_cover
from cadp_gym.robot.kinematics import link_frames


def _points_in_capsule(rng: np.random.Generator, k: int, n: int) -> np.ndarray:
    """``n`` points drawn in (and on the surface of) capsule ``k``, in its link frame."""
    cap = CAPSULES[k]
    p0, p1 = np.asarray(cap.p0), np.asarray(cap.p1)
    t = rng.uniform(0, 1, size=(n, 1))
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    r = cap.radius * np.where(rng.random((n, 1)) < 0.5, 1.0, rng.uniform(0, 1, size=(n, 1)) ** (1 / 3))
    return p0 + t * (p1 - p0) + r * direction


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), eps=st.sampled_from([0.002, 0.005, 0.01, 0.02]))
def test_cover_contains_every_capsule(seed: int, eps: float) -> None:
    rng = np.random.default_rng(seed)
    cover = sphere_cover(eps)
    for k in range(len(CAPSULES)):
        pts = _points_in_capsule(rng, k, 400)
        mine = cover.capsule == k
        gap = np.linalg.norm(pts[:, None, :] - cover.centers[mine][None], axis=2) - cover.radii[mine]
        assert np.all(gap.min(axis=1) <= 1e-12), CAPSULES[k].name


def test_cover_spheres_stay_within_eps_of_their_capsule() -> None:
    eps = 0.01
    cover = sphere_cover(eps)
    for s in range(len(cover)):
        cap = CAPSULES[cover.capsule[s]]
        p0, p1 = np.asarray(cap.p0), np.asarray(cap.p1)
        seg = p1 - p0
        t = 0.0 if not seg.any() else np.clip((cover.centers[s] - p0) @ seg / (seg @ seg), 0, 1)
        assert np.linalg.norm(cover.centers[s] - (p0 + t * seg)) < 1e-12
        assert cover.radii[s] == cap.radius + eps
        assert cover.link[s] == cap.link


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_world_cover_contains_mujoco_geoms(seed: int) -> None:
    """Placed by the batched FK, the spheres contain the capsules MuJoCo simulates."""
    rng = np.random.default_rng(seed)
    m = mujoco.MjModel.from_xml_string(robot_only_mjcf())
    d = mujoco.MjData(m)
    q = rng.uniform(fr3.Q_MIN, fr3.Q_MAX)
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    cover = sphere_cover(0.01)
    centers = cover.world_centers(q)
    frames = link_frames(q)
    for k, cap in enumerate(CAPSULES):
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, cap.name)
        assert m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE
        assert m.geom_size[g, 0] == cap.radius
        local = _points_in_capsule(rng, k, 200)
        F = frames[cap.link]
        world = local @ F[:3, :3].T + F[:3, 3]
        # The same points in MuJoCo's geom frame lie inside MuJoCo's capsule.
        R, c = d.geom_xmat[g].reshape(3, 3), d.geom_xpos[g]
        loc = (world - c) @ R
        axial = np.clip(loc[:, 2], -m.geom_size[g, 1], m.geom_size[g, 1])
        inside = np.linalg.norm(loc - np.stack([0 * axial, 0 * axial, axial], 1), axis=1) <= cap.radius + 1e-9
        assert inside.all()
        mine = cover.capsule == k
        gap = np.linalg.norm(world[:, None] - centers[mine][None], axis=2) - cover.radii[mine]
        assert np.all(gap.min(axis=1) <= 1e-9)
