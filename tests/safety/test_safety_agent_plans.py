"""An agent's own plan as the shield's first candidate (the ``chunk`` action mode): arrays only."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from cadp_gym.robot import fr3
from cadp_gym.robot.kinematics import damped_least_squares, tcp_jacobian, tcp_position
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.shield import Shield, ShieldConfig
from cadp_gym.safety.verify import BatchVerifier
from cadp_gym.scene import Obstacle, Scene

DT = 0.1
LIM = SafetyLimits(delta_safe=0.05, joint_margin=0.02)
Q = fr3.Q_HOME.copy()


def _shield(scene: Scene) -> Shield:
    return Shield(BatchVerifier(scene, LIM, t0=0.0), LIM, ShieldConfig(dt=DT), t=0.0)


def _lift(height: float, n: int = 15, pad: int = 10) -> np.ndarray:
    """Waypoints ``(n + pad, 7)`` that raise the tool ``height`` m from ``Q`` along a cosine
    profile (rest to rest), padded with the last one as a planner pads its chunk."""
    p0, q, out = tcp_position(Q), Q.copy(), []
    for s in np.arange(1, n + 1) / n:
        goal = p0 + np.array([0.0, 0.0, height * (1 - np.cos(np.pi * s)) / 2])
        for _ in range(20):
            q = q + damped_least_squares(tcp_jacobian(q), goal - tcp_position(q), 0.01)
        out.append(q.copy())
    return np.array(out + [out[-1]] * pad)


def test_the_agent_plan_has_the_envs_chunk_velocities_and_ends_at_rest() -> None:
    wp = _lift(0.2)
    plan = _shield(Scene()).agent_plan(Q, wp[0], wp[1:])
    assert plan.shape == (16, 2, 7)  # 15 waypoints of motion, then one at rest (the repeats go)
    np.testing.assert_array_equal(plan[:, 0], wp[:16])
    np.testing.assert_allclose(plan[0, 1], (wp[1] - Q) / (2 * DT))
    np.testing.assert_allclose(plan[5, 1], (wp[6] - wp[4]) / (2 * DT))
    assert np.all(plan[-1, 1] == 0.0)


def test_a_plan_cut_off_in_motion_is_stopped() -> None:
    wp = _lift(0.2, pad=0)[:8]  # moving at its last waypoint
    shield = _shield(Scene())
    plan = shield.agent_plan(Q, wp[0], wp[1:])
    assert len(plan) > 8 and np.all(plan[-1, 1] == 0.0)
    np.testing.assert_array_equal(plan[:8, 0], wp)
    np.testing.assert_allclose(plan[7, 1], (wp[7] - wp[6]) / DT)


def test_a_free_plan_is_executed_as_planned() -> None:
    wp = _lift(0.2)
    shield = _shield(Scene())
    d = shield.decide(Q, np.zeros(7), wp[0], wp[1:])
    assert not d.intervened and d.solver_status == "not needed"
    np.testing.assert_array_equal(d.segment[0], wp[0])  # not the shaped step: the plan's own
    np.testing.assert_allclose(d.segment[1], (wp[1] - Q) / (2 * DT))
    np.testing.assert_array_equal(shield.committed[:, 0], wp[1:16])


def test_the_plan_lets_the_arm_escape_what_a_step_and_stop_cannot() -> None:
    """An obstacle comes at the tool: one step and a stop would be hit where it stands (the
    shield has to project), the agent's plan lifts the tool out of its way and verifies."""
    p0 = tcp_position(Q)
    coming = Obstacle("sphere", p0 + np.array([0.0, 0.45, 0.0]), (0.05, 0.0, 0.0), velocity=(0.0, -0.25, 0.0))
    wp = _lift(0.3)
    alone = _shield(Scene([coming])).decide(Q, np.zeros(7), wp[0])
    assert alone.intervened
    shield = _shield(Scene([coming]))
    d = shield.decide(Q, np.zeros(7), wp[0], wp[1:])
    assert not d.intervened and d.fallback is None
    np.testing.assert_array_equal(d.segment[0], wp[0])
    assert shield.verify_plans(Q, np.zeros(7), [d.plan]).safe[0] and d.min_barrier >= 0


def test_an_unsafe_plan_leaves_the_shaped_step() -> None:
    """A plan that runs into an obstacle after its first step is not taken; the shaped step
    towards its first waypoint, which stops in time, is, and the decision says that the plan was
    refused."""
    wp = _lift(0.3)
    wall = Obstacle("sphere", tcp_position(Q) + np.array([0.0, 0.0, 0.45]), (0.05, 0.0, 0.0))  # above the lift
    shield = _shield(Scene([wall]))
    assert not shield.verify_plan(Q, np.zeros(7), shield.agent_plan(Q, wp[0], wp[1:]))[0]
    d = shield.decide(Q, np.zeros(7), wp[0], wp[1:])
    assert d.intervened and d.solver_status == "shaped" and d.fallback is None
    assert len(d.plan) < 10  # the step and its stop
    assert shield.verify_plans(Q, np.zeros(7), [d.plan]).safe[0]


def test_malformed_waypoints_are_refused_and_the_decision_stays_safe() -> None:
    shield = _shield(Scene())
    with pytest.raises(ValueError, match="ahead"):
        shield.agent_plan(Q, Q, np.zeros((3, 6)))
    with pytest.raises(ValueError, match="ahead"):
        shield.agent_plan(Q, Q, np.full((3, 7), np.nan))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        d = shield.decide(Q, np.zeros(7), Q + 0.01, np.full((3, 7), np.nan))
    assert d.intervened and d.fallback is not None and "verification error" in d.fallback
    assert np.all(d.plan[-1, 1] == 0.0)
