"""Barrier values, their soundness and tightness, and their gradients."""

from __future__ import annotations

import numpy as np
import pytest
from safety_testlib import random_scene, random_trajectories

from cadp_gym.robot import fr3
from cadp_gym.safety import Barriers, ObstacleField, RobotModel, SafetyLimits, SpeedLimitZone, finite_differences
from cadp_gym.safety.barriers import CollisionPairs
from cadp_gym.safety.sequential import SequentialVerifier
from cadp_gym.scene import Obstacle, Scene


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel.fr3()


def test_finite_differences_are_exact_for_quadratics() -> None:
    t = 0.1 * np.arange(6)
    a = np.linspace(-1, 1, 7)
    q = (0.5 * a * t[:, None] ** 2 + 0.3 * t[:, None])[None]  # q = a t^2 / 2 + 0.3 t
    qd, qdd = finite_differences(q, 0.1)
    np.testing.assert_allclose(qd[0, 1:-1], a * t[1:-1, None] + 0.3, atol=1e-12)
    np.testing.assert_allclose(qdd[0, 1:-1], np.broadcast_to(a, (4, 7)), atol=1e-10)
    qd1, qdd1 = finite_differences(q[:, :1], 0.1)
    assert not qd1.any() and not qdd1.any()


def test_finite_differences_take_the_measured_start_velocity() -> None:
    q = np.zeros((2, 4, 7))
    v0 = np.ones((2, 7))
    qd, qdd = finite_differences(q, np.array([0.1, 0.2]), v0)
    np.testing.assert_array_equal(qd[:, 0], v0)
    np.testing.assert_allclose(qdd[:, 0], -v0 / np.array([[0.1], [0.2]]))


def test_sphere_sdf_is_sound_and_tight_against_exact_capsule_distances(model: RobotModel) -> None:
    """The cover never overestimates the exact (coal) capsule distance and is at most eps under."""
    rng = np.random.default_rng(0)
    gaps = []
    for _ in range(8):
        scene = random_scene(rng)
        bar = Barriers(model, ObstacleField(scene), SafetyLimits())
        ref = SequentialVerifier(scene)
        q = random_trajectories(rng, 1, 15)[0]
        sdf, _, _ = bar.sdf(q)
        exact = ref.verify(q, 0.1).details.sdf[0]
        gaps.append((exact - sdf)[exact >= 0])  # in penetration only the sign is comparable
    gap = np.concatenate(gaps)
    # within the tolerance of coal's GJK (1e-6) the cover is
    assert gap.min() >= -1e-5  # sound, and
    assert gap.max() <= 0.01 + 1e-5  # tight: within the cover's margin eps = 1 cm


def test_collision_barrier_subtracts_delta_safe(model: RobotModel) -> None:
    scene = Scene([Obstacle("sphere", (0.5, 0.0, 0.5), (0.05, 0, 0))])
    q = np.array(fr3.Q_HOME)[None, None]
    a = Barriers(model, ObstacleField(scene), SafetyLimits(delta_safe=0.0)).evaluate(q, 0.1).values["collision"]
    b = Barriers(model, ObstacleField(scene), SafetyLimits(delta_safe=0.05)).evaluate(q, 0.1).values["collision"]
    assert a[0, 0] - b[0, 0] == pytest.approx(0.05)


def test_table_only_counts_for_links_above_the_base(model: RobotModel) -> None:
    bar = Barriers(model, ObstacleField(Scene([], table_height=0.0)), SafetyLimits())
    sdf, sphere, obstacle = bar.sdf(np.array(fr3.Q_HOME)[None])
    assert obstacle[0] == -1 and model.table_spheres[sphere[0]]
    assert sdf[0] > 0.1  # the base sits on the table; the arm in its home pose is well above it
    off = Barriers(model, ObstacleField(Scene([], table_height=0.0)), SafetyLimits(check_table=False))
    assert np.isinf(off.sdf(np.array(fr3.Q_HOME)[None])[0][0])


def test_barrier_signs_follow_the_limits(model: RobotModel) -> None:
    bar = Barriers(model, ObstacleField(Scene([])), SafetyLimits())
    q = np.repeat(np.array(fr3.Q_HOME)[None, None], 3, axis=1)
    v = bar.evaluate(q, 0.1).values
    assert (v["joint"] > 0).all() and (v["velocity"] > 0).all() and (v["torque"] > 0).all()
    q_out = q.copy()
    q_out[0, 1, 0] = fr3.Q_MAX[0] + 0.01
    assert bar.evaluate(q_out, 0.1).values["joint"][0, 1] == pytest.approx(-0.01)
    fast = np.linspace(fr3.Q_HOME, fr3.Q_HOME + 0.3, 3)[None]  # 3 rad/s on each joint
    assert (bar.evaluate(fast, 0.1).values["velocity"] < 0).all()
    jerk = np.array([fr3.Q_HOME, fr3.Q_HOME + 0.5, fr3.Q_HOME])[None]  # 100 rad/s^2
    assert bar.evaluate(jerk, 0.1).values["torque"][0, 1] < 0


def test_velocity_barrier_per_joint_limit_and_speed_zone(model: RobotModel) -> None:
    q = np.linspace(fr3.Q_HOME, fr3.Q_HOME + np.array([0.1, 0, 0, 0, 0, 0, 0]), 3)[None]  # 0.5 rad/s
    tcp = model.tcp(model.frames(q[0, 1]))
    zone = SpeedLimitZone(tuple(tcp), (0.05, 0.05, 0.05), 0.3)
    fast_ok = Barriers(model, ObstacleField(Scene([])), SafetyLimits()).evaluate(q, 0.1).values["velocity"]
    slow = Barriers(model, ObstacleField(Scene([])), SafetyLimits(speed_zones=(zone,))).evaluate(q, 0.1)
    assert fast_ok[0, 1] == pytest.approx(1.0 - 0.25)
    assert slow.values["velocity"][0, 1] == pytest.approx(0.09 - 0.25)


def test_start_leaves_earlier_waypoints_unchecked(model: RobotModel) -> None:
    rng = np.random.default_rng(1)
    bar = Barriers(model, ObstacleField(random_scene(rng, moving=True)), SafetyLimits())
    q = random_trajectories(rng, 2, 10)
    full = bar.evaluate(q, 0.1, t0=0.5)
    tail = bar.evaluate(q, 0.1, t0=0.5, start=4)
    for name, v in tail.values.items():
        assert np.isinf(v[:, :4]).all()
        np.testing.assert_allclose(v[:, 4:], full.values[name][:, 4:], atol=1e-12)


def test_collision_gradient_matches_finite_differences(model: RobotModel) -> None:
    rng = np.random.default_rng(2)
    bar = Barriers(model, ObstacleField(random_scene(rng, n=6, moving=True)), SafetyLimits())
    q = random_trajectories(rng, 40, 1)[:, 0]
    t = rng.uniform(0, 2, 40)
    _, g = bar.collision_gradient(q, t)
    eps = 1e-7
    fd = np.stack(
        [
            (bar.collision_gradient(q + eps * e, t)[0] - bar.collision_gradient(q - eps * e, t)[0]) / (2 * eps)
            for e in np.eye(7)
        ],
        axis=1,
    )
    close = np.all(np.abs(g - fd) < 1e-5, axis=1)  # a few points sit where the closest pair switches
    assert close.mean() > 0.9


def test_joint_gradient_matches_finite_differences(model: RobotModel) -> None:
    rng = np.random.default_rng(3)
    bar = Barriers(model, ObstacleField(Scene([])), SafetyLimits())
    q = rng.uniform(fr3.Q_MIN, fr3.Q_MAX, (30, 7))
    v, g = bar.joint_gradient(q)
    eps = 1e-7
    fd = np.stack(
        [(bar.joint_gradient(q + eps * e)[0] - bar.joint_gradient(q - eps * e)[0]) / (2 * eps) for e in np.eye(7)], 1
    )
    np.testing.assert_allclose(g, fd, atol=1e-6)
    np.testing.assert_allclose(v, np.minimum(q - fr3.Q_MIN, fr3.Q_MAX - q).min(axis=1))


def test_compiled_closest_pair_equals_the_numpy_kernels(model: RobotModel) -> None:
    rng = np.random.default_rng(21)
    for i in range(20):
        scene = random_scene(rng, n=int(rng.integers(0, 7)), moving=bool(i % 2))
        bar = Barriers(model, ObstacleField(scene), SafetyLimits(check_table=bool(i % 3)))
        q = random_trajectories(rng, 2, 10, 0.1).reshape(-1, 7)
        centers = model.sphere_centers(model.frames(q))
        t = rng.uniform(0, 2, len(q))
        fast = bar.closest(centers, t)
        ref = bar._closest(*bar.sphere_distances(centers, t))
        np.testing.assert_allclose(fast[0], ref[0], atol=1e-12)
        np.testing.assert_array_equal(fast[2], ref[2])


@pytest.mark.parametrize("start", [0, 3])
def test_compiled_barrier_pass_equals_the_numpy_evaluation(model: RobotModel, start: int) -> None:
    """Barriers.evaluate's compiled pass against its numpy reference: every barrier, the closest
    pair, the finite differences and the torques, with moving obstacles, a table, speed zones,
    per-trajectory periods, a measured start velocity, and unchecked waypoints before ``start``."""
    rng = np.random.default_rng(5)
    zone = SpeedLimitZone(center=(0.45, 0.0, 0.4), half_extents=(0.2, 0.3, 0.3), v_max=0.4)
    for i in range(12):
        scene = random_scene(rng, n=int(rng.integers(0, 7)), moving=bool(i % 2))
        limits = SafetyLimits(check_table=bool(i % 3), speed_zones=(zone,) if i % 4 < 2 else (), joint_margin=0.02)
        n = len(scene.obstacles)  # every third scene grown with time (ObstacleField's reach)
        rr = np.random.default_rng(i)
        reach = (rr.uniform(0, 0.02, n), rr.uniform(0, 0.3, n)) if i % 3 == 1 else (0.0, 0.0)
        compiled = Barriers(model, ObstacleField(scene, *reach), limits)
        numpy_ = Barriers(model, ObstacleField(scene, *reach), limits)
        numpy_.compiled = False
        B, T = 3, 12
        q = random_trajectories(rng, B, T, 0.08)
        dt = rng.uniform(0.02, 0.1, B) if i % 2 else 0.05
        qd0 = rng.normal(0.0, 0.5, (B, 7)) if i % 3 == 0 else None
        a = compiled.evaluate(q, dt, t0=0.3, qd0=qd0, start=start)
        r = numpy_.evaluate(q, dt, t0=0.3, qd0=qd0, start=start)
        for name in a.values:
            np.testing.assert_allclose(a.values[name], r.values[name], rtol=1e-12, atol=1e-9, err_msg=name)
        np.testing.assert_allclose(a.sdf, r.sdf, atol=1e-12)
        np.testing.assert_array_equal(a.closest_obstacle, r.closest_obstacle)
        hit = a.closest_obstacle != -2
        np.testing.assert_array_equal(a.closest_sphere[hit], r.closest_sphere[hit])
        np.testing.assert_allclose(a.qd, r.qd, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(a.qdd, r.qdd, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(a.tau, r.tau, rtol=1e-12, atol=1e-9)
        assert np.all(np.isinf(a.values["collision"][:, :start]))


def _pair_table(p: CollisionPairs) -> dict[tuple[int, int, int], tuple[float, np.ndarray]]:
    """CollisionPairs as {(waypoint, sphere, obstacle): (distance, gradient)}."""
    return {
        (int(w), int(s), int(o)): (float(d), g)
        for w, s, o, d, g in zip(p.waypoint, p.sphere, p.obstacle, p.distance, p.gradient, strict=True)
    }


@pytest.mark.parametrize("per_waypoint", [1, 3, 8, 10**6])
def test_compiled_collision_pairs_are_the_numpy_pairs(model: RobotModel, per_waypoint: int) -> None:
    """The compiled near pairs against the numpy reference: the same (waypoint, sphere, obstacle)
    set, distances and gradients, closest first within a waypoint; every shape, the table on and
    off, moving and late obstacles, configurations near and in contact."""
    rng = np.random.default_rng(per_waypoint % 97)
    n_pairs = 0
    for i in range(30):
        obstacles = [*random_scene(rng, n=int(rng.integers(0, 7)), moving=bool(i % 2)).obstacles]
        if i % 5 == 0 and obstacles:  # one appears later
            o = obstacles[0]
            obstacles[0] = Obstacle(o.type, o.pos, o.size, o.quat, o.velocity, appear_time=0.5)
        scene = Scene(obstacles, table_height=0.0 if i % 4 else None)
        rr = np.random.default_rng(i)  # its own stream: the scenes and trajectories stay those without reach
        reach = (rr.uniform(0, 0.02, len(obstacles)), rr.uniform(0, 0.3, len(obstacles))) if i % 3 == 1 else (0, 0)
        bar = Barriers(model, ObstacleField(scene, *reach), SafetyLimits(check_table=bool(i % 3)))
        q = random_trajectories(rng, 2, 8, 0.1).reshape(-1, 7)
        t = rng.uniform(0, 1, len(q))
        cutoff = float(rng.uniform(0.02, 0.3))
        got = bar.collision_pairs(q, t, cutoff, per_waypoint)
        ref = bar.collision_pairs_reference(q, t, cutoff, per_waypoint)
        a, b = _pair_table(got), _pair_table(ref)
        assert a.keys() == b.keys()
        for k, (d, g) in a.items():
            assert d == pytest.approx(b[k][0], abs=1e-12)
            np.testing.assert_allclose(g, b[k][1], atol=1e-12)
        assert np.all(got.distance < cutoff)
        for w in np.unique(got.waypoint):  # closest first, at most per_waypoint of them
            d = got.distance[got.waypoint == w]
            assert len(d) <= per_waypoint and np.all(np.diff(d) >= 0)
        n_pairs += len(a)
    assert n_pairs > 50  # the scenes do come near


def test_compiled_sdf_gradients_are_the_numpy_gradients_on_faces_axes_and_centres() -> None:
    """The compiled local SDF gradient (in the pairs' linearisation) against
    ``field._local_gradient`` where the subgradient is chosen: inside a box (the nearest face,
    ties to the first axis), on a cylinder's and a capsule's axis, at a sphere's centre."""
    from cadp_gym.safety._jit import _local_gradient
    from cadp_gym.safety.field import _local_gradient as numpy_gradient

    rng = np.random.default_rng(3)
    pts = [rng.normal(0.0, 0.2, 3) for _ in range(200)]
    pts += [np.zeros(3), np.array([0.0, 0.0, 0.3]), np.array([0.0, 0.0, -0.02]), np.array([0.01, 0.01, 0.0])]
    pts += [np.array([0.05, 0.05, 0.0]), np.array([0.1, 0.0, 0.0])]  # box: a tie of two faces
    for kind in range(4):
        size = np.array([0.1, 0.1, 0.1]) if kind == 0 else np.array([0.08, 0.12, 0.0])
        for p in pts:
            want = numpy_gradient(np.array([kind]), p[None], size[None])[0]
            got = np.array(_local_gradient(kind, *p, *size))
            np.testing.assert_allclose(got, want, atol=1e-12, err_msg=f"kind {kind} at {p}")


def test_a_grown_obstacle_is_nearer_by_its_reach_everywhere_and_torch_agrees(model: RobotModel) -> None:
    """ObstacleField's reach: every obstacle's distance less ``inflation + rate t``, in the numpy
    field, the compiled closest pair and the torch barriers alike; the gradients are the
    obstacle's own; negative or malformed reaches are refused."""
    import torch

    from cadp_gym.safety.torch_barriers import TorchBarriers

    rng = np.random.default_rng(11)
    scene = random_scene(rng, n=5, moving=True)
    infl, rate = rng.uniform(0, 0.03, 5), rng.uniform(0, 0.5, 5)
    plain, grown = ObstacleField(scene), ObstacleField(scene, infl, rate)
    p = rng.uniform(-0.6, 0.6, (40, 3)) + np.array([0.4, 0.0, 0.4])
    t = rng.uniform(0, 2, 40)
    want = plain.signed_distances(p, t) - infl[None] - rate[None] * t[:, None]
    np.testing.assert_allclose(grown.signed_distances(p, t), want, atol=1e-12)
    k = rng.integers(0, 5, 40)
    np.testing.assert_allclose(grown.gradients(p, t, k), plain.gradients(p, t, k), atol=1e-12)
    tb = TorchBarriers(model, grown, SafetyLimits())
    got = tb.obstacle_distances(torch.as_tensor(p), torch.as_tensor(t)).numpy()
    np.testing.assert_allclose(got, want, atol=1e-9)
    q = random_trajectories(rng, 1, 10, 0.1)[0]
    sdf_plain = Barriers(model, plain, SafetyLimits()).sdf(q, 1.0)[0]
    sdf_grown = Barriers(model, grown, SafetyLimits()).sdf(q, 1.0)[0]
    assert np.all(sdf_grown <= sdf_plain - infl.min() - rate.min() + 1e-12)
    for bad in ((-0.1, 0.0), (0.0, np.nan), (np.zeros(3), 0.0)):
        with pytest.raises(ValueError, match="inflation and rate"):
            ObstacleField(scene, *bad)
