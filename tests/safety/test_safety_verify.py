"""Algorithm 1's public face: verify, enforce, update_scene, re-verification, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from safety_testlib import random_scene, random_trajectories, smoothstep_plan

from cadp_gym.robot import fr3
from cadp_gym.safety import BatchVerifier, ProjectionSettings, SafetyLimits
from cadp_gym.safety.barriers import CollisionPairs
from cadp_gym.safety.projection import build_projection_qp
from cadp_gym.safety.sequential import SequentialVerifier
from cadp_gym.safety.timing import braking_trajectory, resample, time_scale
from cadp_gym.scene import Obstacle, Scene

HOME = np.array(fr3.Q_HOME)
# An arm sweep in front of the robot: joint 1 turns from -1 to 1 rad with the arm in its home pose.
SWEEP = smoothstep_plan(HOME + np.array([-1.0, 0, 0, 0, 0, 0, 0]), HOME + np.array([1.0, 0, 0, 0, 0, 0, 0]), 50)


def _blocking_scene() -> Scene:
    """A box where the sweep's tool passes (the tool centre point at q1 = 0 is near (0.55, 0, 0.52))."""
    return Scene([Obstacle("box", (0.55, 0.0, 0.45), (0.05, 0.05, 0.05), name="block")])


def test_shapes_and_single_trajectory() -> None:
    v = BatchVerifier(Scene([]))
    r = v.verify(SWEEP, 0.1)
    assert r.safe.shape == (1,) and r.all_safe
    assert r.min_barrier.shape == (1, 50) and set(r.barriers) == {"collision", "joint", "velocity", "torque"}
    assert r.first_violation.tolist() == [-1] and r.reasons == ((),)
    rb = v.verify(np.stack([SWEEP, SWEEP]), 0.1)
    assert rb.safe.shape == (2,) and rb.barriers["collision"].shape == (2, 50)


def test_empty_batch_single_waypoint_and_empty_scene() -> None:
    v = BatchVerifier(Scene([], table_height=None))
    assert v.verify(np.zeros((0, 50, 7)), 0.1).safe.shape == (0,)
    r = v.verify(HOME[None], 0.1)
    assert r.all_safe and np.isinf(r.barriers["collision"]).all()
    e = v.enforce(np.zeros((0, 5, 7)), 0.1)
    assert e.ok.shape == (0,) and e.q.shape == (0, 5, 7)


def test_collision_is_found_where_it_happens() -> None:
    v = BatchVerifier(_blocking_scene())
    r = v.verify(SWEEP, 0.1)
    assert not r.all_safe
    bad = np.flatnonzero(r.barriers["collision"][0] < 0)
    assert 15 < bad[0] < 35 and r.first_violation[0] == bad[0]
    assert "collision" in r.reasons[0][0] and "block" in r.reasons[0][0]
    np.testing.assert_array_equal(r.unsafe[0], r.min_barrier[0] < 0)


def test_reasons_are_written_later_but_describe_the_scene_verified() -> None:
    v = BatchVerifier(_blocking_scene())
    r = v.verify(SWEEP, 0.1)
    v.update_scene(Scene([Obstacle("sphere", (0.55, 0.0, 0.45), (0.06, 0, 0), name="other")]))
    assert "block" in r.reasons[0][0] and "other" not in r.reasons[0][0]
    assert r.reasons is r.reasons  # written once


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_waypoints_are_never_safe(bad: float) -> None:
    v = BatchVerifier(Scene([]))
    q = np.stack([SWEEP, SWEEP])
    q[1, 7, 3] = bad
    r = v.verify(q, 0.1)
    assert r.safe.tolist() == [True, False]
    # the waypoint and its neighbours, whose finite differences it enters, are non-finite
    assert r.first_violation[1] == 6 and "non-finite waypoint(s) [6, 7, 8]" in r.reasons[1][0]
    assert (r.min_barrier[1, 6:9] == -np.inf).all() and np.isfinite(r.min_barrier[1, 9:]).all()
    e = v.enforce(q, 0.1)
    assert e.ok.tolist() == [True, False]
    assert e.fallback is not None and e.fallback_safe is not None
    assert np.isfinite(e.fallback).all() and e.fallback_safe[1]
    np.testing.assert_allclose(e.fallback[1, 0], q[1, 0])
    lean = v.enforce(q, 0.1, fallback=False)  # the same result without the braking trajectories
    assert lean.fallback is None and lean.fallback_safe is None
    np.testing.assert_array_equal(lean.ok, e.ok)
    np.testing.assert_array_equal(lean.q, e.q)


def test_non_finite_start_velocity_is_unsafe() -> None:
    r = BatchVerifier(Scene([])).verify(SWEEP, 0.1, qd0=np.full(7, np.nan))
    assert not r.all_safe and r.first_violation[0] == 0


@pytest.mark.parametrize(
    ("q", "dt", "kw"),
    [
        (np.zeros((50, 6)), 0.1, {}),
        (np.zeros((2, 3, 50, 7)), 0.1, {}),
        (np.zeros((0, 7)), 0.1, {}),
        (SWEEP, 0.0, {}),
        (SWEEP, np.nan, {}),
        (SWEEP, -0.1, {}),
        (SWEEP, np.float64(np.inf), {}),
        (SWEEP, np.array([0.1, -0.1]), {}),
        (SWEEP, np.ones(3), {}),
        (SWEEP, 0.1, {"start": 50}),
        (SWEEP, 0.1, {"start": -1}),
        (SWEEP, 0.1, {"qd0": np.zeros(6)}),
    ],
)
def test_bad_input_raises_value_error(q: np.ndarray, dt: object, kw: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        BatchVerifier(Scene([])).verify(q, dt, **kw)  # type: ignore[arg-type]


def test_update_scene_and_reverification_of_the_rest() -> None:
    v = BatchVerifier(Scene([]))
    assert v.verify(SWEEP, 0.1).all_safe
    v.update_scene(_blocking_scene())
    full = v.verify(SWEEP, 0.1)
    rest = v.verify(SWEEP, 0.1, start=10)
    assert not rest.all_safe and rest.first_violation[0] == full.first_violation[0]
    assert np.isinf(rest.min_barrier[0, :10]).all()
    np.testing.assert_allclose(rest.min_barrier[0, 10:], full.min_barrier[0, 10:])
    past = v.verify(SWEEP, 0.1, start=40)  # the block is behind the arm by then
    assert past.all_safe


def test_moving_obstacles_are_checked_at_each_waypoints_time() -> None:
    # The block arrives at the sweep's middle only at t = 2.5 s; the sweep passes there at t ~ 2.5 s.
    moving = Scene([Obstacle("box", (0.55, 0.0, 1.45), (0.05, 0.05, 0.05), velocity=(0, 0, -0.4))])
    v = BatchVerifier(moving)
    assert not v.verify(SWEEP, 0.1).all_safe
    assert v.verify(SWEEP, 0.1, t0=5.0).all_safe  # five seconds later it has passed below the tool
    appearing = Scene([Obstacle("box", (0.55, 0.0, 0.45), (0.05, 0.05, 0.05), appear_time=4.0)])
    assert BatchVerifier(appearing).verify(SWEEP, 0.1).all_safe
    assert not BatchVerifier(appearing).verify(SWEEP, 0.1, t0=2.0).all_safe


def test_enforce_projects_an_unsafe_plan_to_a_safe_one() -> None:
    scene = _blocking_scene()
    v = BatchVerifier(scene)
    e = v.enforce(SWEEP, 0.1)
    assert e.ok[0] and e.projected[0] and e.correction[0] > 0
    np.testing.assert_array_equal(e.q[0, 0], SWEEP[0])  # the start never moves
    # An independent check by the exact reference, at the new timing.
    assert SequentialVerifier(scene).verify(e.q, e.dt).all_safe
    assert e.report.max_acceleration[0] <= v.limits.a_max * (1 + 1e-6)
    assert any("projected" in r for r in e.reasons[0])


def test_enforce_with_known_configuration_barriers_skips_nothing_that_matters() -> None:
    """Handing enforce the waypoints already known to break the collision or joint barrier (as
    the wrapper does from its denser verification) gives the same projection; a wrong shape is a
    ValueError."""
    v = BatchVerifier(_blocking_scene())
    rep = v.verify(SWEEP, 0.1)
    known = (rep.barriers["collision"] < 0) | (rep.barriers["joint"] < 0)
    plain, given = v.enforce(SWEEP, 0.1), v.enforce(SWEEP, 0.1, configuration_unsafe=known)
    assert plain.ok[0] and given.ok[0] and given.projected[0]
    np.testing.assert_array_equal(given.q, plain.q)
    np.testing.assert_array_equal(given.dt, plain.dt)
    assert given.reasons == plain.reasons
    # nothing known unsafe: the plan is taken as it is at the waypoints, and still verified at the end
    blind = v.enforce(SWEEP, 0.1, configuration_unsafe=np.zeros_like(known))
    assert not blind.projected[0] and not blind.ok[0]
    with pytest.raises(ValueError, match="configuration_unsafe"):
        v.enforce(SWEEP, 0.1, configuration_unsafe=known[:, :-1])


def test_enforce_leaves_a_safe_plan_alone() -> None:
    e = BatchVerifier(Scene([])).enforce(SWEEP, 0.1)
    assert e.ok[0] and not e.projected[0] and not e.time_scaled[0]
    np.testing.assert_array_equal(e.q[0], SWEEP)
    assert e.dt[0] == 0.1 and e.reasons == ((),)


def test_enforce_slows_a_plan_that_is_too_fast() -> None:
    fast = smoothstep_plan(HOME, HOME + 0.4, 10)  # peaks near 2.2 rad/s in norm
    v = BatchVerifier(Scene([]))
    assert not v.verify(fast, 0.1).all_safe
    e = v.enforce(fast, 0.1)
    assert e.ok[0] and e.time_scaled[0] and e.dt[0] > 0.1 and not e.projected[0]
    assert (e.report.barriers["velocity"] >= 0).all()


def test_enforce_fails_loudly_when_the_start_is_in_collision() -> None:
    scene = Scene([Obstacle("sphere", fr3_tcp(SWEEP[0]), (0.05, 0, 0))])
    e = BatchVerifier(scene).enforce(SWEEP, 0.1)
    assert not e.ok[0]
    assert any("start waypoint" in r for r in e.reasons[0])


def fr3_tcp(q: np.ndarray) -> np.ndarray:
    from cadp_gym.robot.kinematics import tcp_position

    return tcp_position(q)


def test_enforce_never_calls_an_unsafe_plan_ok() -> None:
    """Random plans in random scenes: every ok plan passes the exact reference at its timing."""
    rng = np.random.default_rng(7)
    n_ok = 0
    for _ in range(12):
        scene = random_scene(rng, n=4)
        v, ref = BatchVerifier(scene), SequentialVerifier(scene)
        q = random_trajectories(rng, 3, 12, step=0.08)
        e = v.enforce(q, 0.1)
        for b in np.flatnonzero(e.ok):
            assert ref.verify(e.q[b], e.dt[b]).all_safe
            n_ok += 1
        for b in np.flatnonzero(~e.ok):
            assert e.reasons[b]
    assert n_ok > 0


def test_verifier_from_env_takes_the_envs_limits_scene_and_time() -> None:
    import gymnasium as gym

    import cadp_gym  # noqa: F401
    from cadp_gym.envs import verifier_from_env

    env = gym.make("CADP-NarrowPassage-v0")
    obs, info = env.reset(seed=0)
    v = verifier_from_env(env)
    u = env.unwrapped
    assert v.limits.delta_safe == u.config.delta_safe and len(v.limits.speed_zones) == 1
    assert v.scene is u.scene and v.t0 == u.time
    r = v.verify(obs["qpos"][None], 0.1)
    # The verifier's collision barrier is a lower bound of the env's exact one, within the cover's margin.
    b_env = info["barriers"]["collision"]
    assert b_env - u.config.sphere_eps - 1e-9 <= r.barriers["collision"][0, 0] <= b_env + 1e-9
    assert r.barriers["joint"][0, 0] == pytest.approx(info["barriers"]["joint"])
    env.close()
    with pytest.raises(TypeError):
        verifier_from_env(object())
    assert isinstance(verifier_from_env(env, SequentialVerifier), SequentialVerifier)


def test_projection_qp_rows() -> None:
    q = np.stack([SWEEP[:5]])
    pairs = CollisionPairs(
        waypoint=np.array([0, 2]),
        sphere=np.array([0, 0]),
        obstacle=np.array([0, 0]),
        distance=np.array([0.01, 0.02]),
        gradient=np.ones((2, 7)),
    )
    limits = SafetyLimits()
    qp = build_projection_qp(q, q, pairs, limits, ProjectionSettings())
    n = 5 * 7
    assert qp.n_collision == 1  # the pair on the start waypoint is dropped
    assert qp.A.shape == (n + 2, n + 1)
    np.testing.assert_array_equal(qp.l[:7], q[0, 0])
    np.testing.assert_array_equal(qp.u[:7], q[0, 0])
    # the collision row: d + g (x - x_lin) + s >= delta + margin
    row = qp.A[-1].toarray()[0]
    np.testing.assert_array_equal(row[14:21], 1.0)
    assert row[-1] == 1.0
    assert qp.l[-1] == pytest.approx(limits.delta_safe + 0.003 - 0.02 + q[0, 2].sum())
    P = qp.P.toarray()
    eig = np.linalg.eigvalsh(P + P.T - np.diag(np.diag(P)))
    assert eig.min() >= -1e-9  # convex


def test_time_scale_braking_and_resample() -> None:
    from cadp_gym.safety import RobotModel

    model, limits = RobotModel.fr3(), SafetyLimits()
    fast = smoothstep_plan(HOME, HOME + 0.4, 10)
    k, why = time_scale(model, limits, fast, 0.1)
    assert k > 1 and why in ("velocity", "acceleration")
    r = BatchVerifier(Scene([])).verify(fast, 0.1 * k)
    assert r.all_safe and r.max_acceleration[0] <= limits.a_max * (1 + 1e-9)
    qd0 = np.full(7, 0.3)
    stop = braking_trajectory(HOME, qd0, 0.1, 20, 2.0, fr3.Q_MIN, fr3.Q_MAX)
    np.testing.assert_allclose(stop[-1], stop[-2])  # at rest at the end
    np.testing.assert_allclose(stop[0], HOME)
    acc = np.diff(stop, 2, axis=0) / 0.01
    assert np.abs(acc).max() <= 2.0 + 1e-9
    dense = resample(SWEEP, 0.1, 0.04)
    np.testing.assert_allclose(dense[0], SWEEP[0])
    np.testing.assert_allclose(dense[-1], SWEEP[-1])
    assert len(dense) == 124


def test_verifier_from_env_needs_a_reset_env() -> None:
    import gymnasium as gym

    import cadp_gym  # noqa: F401
    from cadp_gym.envs import verifier_from_env

    env = gym.make("CADP-Cluttered-v0")
    with pytest.raises(RuntimeError, match="reset"):
        verifier_from_env(env)
    env.close()


def test_verification_benchmark_short_run(tmp_path: Path) -> None:
    from benchmarks.verification import main

    args = ["--scenes", "1", "--reps", "2", "--seq-reps", "1", "--enforce-plans", "1", "--plans", "8"]
    args += ["--out", str(tmp_path)]
    assert main(args) == 0
    r = json.loads((tmp_path / "verification.json").read_text())
    assert r["verify_1_ms"] > 0 and r["speedup_single"] > 0
    assert 0.0 <= r["agreement_64"] <= 1.0
    assert "Table VII" in (tmp_path / "verification.md").read_text()


def test_hermite_path_interpolates_the_waypoints_with_their_velocities() -> None:
    from cadp_gym.safety.timing import hermite_path

    rng = np.random.default_rng(3)
    q, v = rng.normal(size=(4, 7)), rng.normal(size=(4, 7))
    dt, n = 0.1, 8
    path = hermite_path(q, v, dt, n)
    assert path.shape == (1 + 3 * n, 7)
    np.testing.assert_allclose(path[::n], q, atol=1e-12)  # through every waypoint
    h = 1e-6 * dt  # the slope at a waypoint is its velocity (one-sided, inside the next segment)
    fine = hermite_path(q[1:3], v[1:3], dt, 10**6)
    np.testing.assert_allclose((fine[1] - fine[0]) / h, v[1], rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError):
        hermite_path(q, v[:3], dt, n)
    # a batch of paths is each path on its own
    qb, vb = rng.normal(size=(3, 4, 7)), rng.normal(size=(3, 4, 7))
    batch = hermite_path(qb, vb, dt, n)
    assert batch.shape == (3, 1 + 3 * n, 7)
    for i in range(3):
        np.testing.assert_array_equal(batch[i], hermite_path(qb[i], vb[i], dt, n))


def test_hermite_path_keeps_its_leading_axes_and_checks_its_input() -> None:
    from cadp_gym.safety.timing import hermite_path

    rng = np.random.default_rng(3)
    q, v = rng.normal(size=(2, 3, 5, 7)), rng.normal(size=(2, 3, 5, 7))
    batch = hermite_path(q, v, 0.04, 4)
    assert batch.shape == (2, 3, 1 + 4 * 4, 7)
    np.testing.assert_array_equal(batch[1, 2], hermite_path(q[1, 2], v[1, 2], 0.04, 4))
    np.testing.assert_array_equal(batch[..., ::4, :], q)  # every n-th sample is a waypoint, exactly
    assert hermite_path(q[0, 0, :1], v[0, 0, :1], 0.04, 4).shape == (1, 7)
    with pytest.raises(ValueError):
        hermite_path(q, v[..., :6], 0.04, 4)
