"""The batch verifier against the exact sequential reference (FCL), and the reference's own face."""

from __future__ import annotations

import numpy as np
from safety_testlib import random_scene, random_trajectories

from cadp_gym.safety import BatchVerifier, SafetyLimits
from cadp_gym.safety.sequential import SequentialVerifier


def test_batch_flags_every_violation_the_exact_reference_finds() -> None:
    """2,000 random trajectories in 200 random scenes (moving obstacles included): wherever the
    exact reference finds a violated barrier, the batch verifier finds it at the same waypoint."""
    rng = np.random.default_rng(11)
    found = {"collision": 0, "joint": 0, "velocity": 0, "torque": 0}
    for _ in range(200):
        scene = random_scene(rng, moving=bool(rng.integers(2)))
        limits = SafetyLimits(delta_safe=float(rng.uniform(0.0, 0.08)))
        batch, ref = BatchVerifier(scene, limits), SequentialVerifier(scene, limits)
        q = random_trajectories(rng, 10, 4, step=float(rng.uniform(0.02, 0.3)))
        t0 = float(rng.uniform(0, 2))
        rb, rs = batch.verify(q, 0.1, t0=t0), ref.verify(q, 0.1, t0=t0)
        for name in found:
            ref_bad = rs.barriers[name] < 0
            found[name] += int(ref_bad.sum())
            assert not np.any(ref_bad & ~(rb.barriers[name] < 0)), name
        assert not np.any(rs.unsafe & ~rb.unsafe)
        assert not np.any(~rs.safe & rb.safe)
        # the non-geometric barriers are the same numbers
        for name in ("joint", "velocity", "torque"):
            np.testing.assert_allclose(rb.barriers[name], rs.barriers[name], rtol=1e-9, atol=1e-9)
        # the collision barrier is a lower bound within the cover's margin wherever the robot is
        # clear; in penetration both are negative (the depths differ: see
        # cadp_gym/safety/barriers.py)
        clear = rs.details.sdf >= 0
        gap = (rs.barriers["collision"] - rb.barriers["collision"])[clear]
        assert gap.min(initial=0.0) >= -1e-5 and gap.max(initial=0.0) <= 0.01 + 1e-5  # coal's GJK tolerance
        assert (rb.details.sdf[~clear] < 0).all()
    assert all(n > 0 for n in found.values()), found  # the test did exercise every barrier


def test_sequential_reports_penetration_depth() -> None:
    from cadp_gym.robot import fr3
    from cadp_gym.robot.kinematics import tcp_position
    from cadp_gym.scene import Obstacle, Scene

    tcp = tcp_position(np.array(fr3.Q_HOME))
    scene = Scene([Obstacle("sphere", tcp, (0.05, 0, 0))])
    r = SequentialVerifier(scene, SafetyLimits(delta_safe=0.0)).verify(np.array(fr3.Q_HOME)[None], 0.1)
    # the tool capsule (radius 4 cm) reaches the TCP: its surface 4 cm past the sphere's centre
    assert r.barriers["collision"][0, 0] < -0.05


def test_sequential_enforce_shares_the_face() -> None:
    rng = np.random.default_rng(12)
    scene = random_scene(rng, n=3)
    ref = SequentialVerifier(scene)
    q = random_trajectories(rng, 2, 8, step=0.05)
    e = ref.enforce(q, 0.1)
    assert e.q.shape == q.shape and e.ok.shape == (2,)
    for b in np.flatnonzero(e.ok):
        assert BatchVerifier(scene).verify(e.q[b], e.dt[b]).barriers["joint"].min() >= 0
        assert ref.verify(e.q[b], e.dt[b]).all_safe


def test_fcl_and_coal_backends_agree() -> None:
    rng = np.random.default_rng(13)
    for _ in range(10):
        scene = random_scene(rng)
        q = random_trajectories(rng, 2, 5, step=0.1)
        a = SequentialVerifier(scene, backend="coal").verify(q, 0.1)
        b = SequentialVerifier(scene, backend="fcl").verify(q, 0.1)
        clear = a.details.sdf > 0.005
        np.testing.assert_allclose(a.details.sdf[clear], b.details.sdf[clear], atol=5e-4)  # FCL's GJK error
        np.testing.assert_array_equal(a.details.sdf < 0, b.details.sdf < 0)
