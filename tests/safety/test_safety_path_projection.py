"""Stage 3 on geometric paths (``Verifier.project_paths``): both ends held, barriers restored."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import cadp_gym  # noqa: F401  (registers the ids)
from cadp_gym.planning import goal_configuration
from cadp_gym.safety import BatchVerifier
from cadp_gym.safety.barriers import Barriers, CollisionPairs
from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel
from cadp_gym.safety.projection import ProjectionSettings, build_projection_qp
from cadp_gym.safety.sequential import SequentialVerifier
from policies.path_diffusion.agent import densify_paths


@pytest.fixture(scope="module")
def blocked() -> tuple[object, SafetyLimits, np.ndarray]:
    """A Cluttered layout whose straight joint line to the goal configuration hits an obstacle:
    the scene, the limits and that line densified ``(1, M, 7)``."""
    env = gym.make("CADP-Cluttered-v0")
    obs, _ = env.reset(seed=0)
    u = env.unwrapped
    q = obs["qpos"].astype(np.float64)
    qg = goal_configuration(u.scene, u.safety_limits, q, obs["goal"], rng=0)
    assert qg is not None
    scene, limits = u.scene, u.safety_limits
    env.close()
    return scene, limits, densify_paths(np.linspace(q, qg, 50)[None], 0.02)


def _sdf(scene: object, limits: SafetyLimits, q: np.ndarray) -> np.ndarray:
    return Barriers(RobotModel.fr3(), ObstacleField(scene), limits).sdf(q.reshape(-1, 7), 0.0)[0]


@pytest.mark.parametrize("verifier", [BatchVerifier, SequentialVerifier])
def test_a_blocked_line_is_moved_clear_with_its_ends_held(blocked, verifier) -> None:  # type: ignore[no-untyped-def]
    scene, limits, line = blocked
    assert _sdf(scene, limits, line).min() < limits.delta_safe  # the premise: the line collides
    res = verifier(scene, limits=limits).project_paths(line)
    assert res.ok.tolist() == [True] and res.projected.tolist() == [True]
    assert res.q.shape == line.shape
    np.testing.assert_array_equal(res.q[:, 0], line[:, 0])
    np.testing.assert_array_equal(res.q[:, -1], line[:, -1])
    if verifier is BatchVerifier:  # every point, checked independently (the sequential one: exact capsules)
        sdf = _sdf(scene, limits, res.q)
        assert sdf.min() >= limits.delta_safe
        assert res.margin[0] == pytest.approx(sdf.min() - limits.delta_safe, abs=1e-9)
    else:
        assert res.margin[0] >= 0
    assert np.all(res.q >= limits.q_min + limits.joint_margin) and np.all(res.q <= limits.q_max - limits.joint_margin)


def test_a_clear_path_is_returned_unchanged_and_a_batch_is_projected_per_path(blocked) -> None:  # type: ignore[no-untyped-def]
    scene, limits, line = blocked
    v = BatchVerifier(scene, limits=limits)
    clear = v.project_paths(line).q
    both = v.project_paths(np.concatenate([clear, line]))
    assert both.projected.tolist() == [False, True] and both.ok.all()
    np.testing.assert_array_equal(both.q[0], clear[0])
    assert v.project_paths(clear).iterations == 0


def test_no_iterations_leaves_the_path_and_says_it_is_unsafe(blocked) -> None:  # type: ignore[no-untyped-def]
    scene, limits, line = blocked
    res = BatchVerifier(scene, limits=limits).project_paths(line, iterations=0)
    assert res.ok.tolist() == [False] and res.margin[0] < 0
    np.testing.assert_array_equal(res.q, line)


def test_pin_end_holds_the_last_waypoint_in_the_qp() -> None:
    rng = np.random.default_rng(0)
    lim = SafetyLimits()
    q = (lim.q_min + lim.q_max) / 2 + rng.uniform(-0.1, 0.1, (2, 6, 7))  # well inside the joint box
    none = CollisionPairs(np.zeros(0, int), np.zeros(0, int), np.zeros(0, int), np.zeros(0), np.zeros((0, 7)))
    qp = build_projection_qp(q, q, none, SafetyLimits(), ProjectionSettings(), pin_end=True)
    free = build_projection_qp(q, q, none, SafetyLimits(), ProjectionSettings())
    for b in range(2):
        for k, held in ((5, True), (3, False)):
            rows = (b * 6 + k) * 7 + np.arange(7)
            assert np.array_equal(qp.l[rows] == qp.u[rows], np.full(7, held))
            if held:
                np.testing.assert_array_equal(qp.l[rows], q[b, k])
    k3 = (0 * 6 + 3) * 7 + np.arange(7)
    np.testing.assert_array_equal(qp.l[k3], free.l[k3])


@pytest.mark.parametrize("bad", [np.zeros((1, 1, 7)), np.zeros((2, 5, 6)), np.full((5, 7), np.nan), np.zeros(7)])
def test_bad_paths_raise(bad: np.ndarray) -> None:
    from cadp_gym.scene import Scene

    with pytest.raises(ValueError, match="paths must be"):
        BatchVerifier(Scene([], 0.0)).project_paths(bad)
