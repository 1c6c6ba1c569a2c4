"""Recovery from the margins and the deadlock detour: arrays only, no MuJoCo, no gymnasium.

* The barrier floors (``Verifier.floors``): a state inside a margin but outside the hard
  constraint may move on along plans that go no deeper, never along one that goes deeper.
* The detour (:mod:`cadp_gym.safety.detour`): the stall test, a detour that must be refused
  (nothing verifies, or nothing opens the way), and a detour taken that stays verified.
"""

from __future__ import annotations

import numpy as np
import pytest

from cadp_gym.robot import fr3
from cadp_gym.robot.kinematics import tcp_jacobian, tcp_position
from cadp_gym.safety.barriers import joint_barrier
from cadp_gym.safety.detour import DetourConfig, DetourPlanner
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.shield import Shield, ShieldConfig
from cadp_gym.safety.verify import BatchVerifier
from cadp_gym.scene import Obstacle, Scene

DT = 0.1
LIM = SafetyLimits(delta_safe=0.02, joint_margin=0.02)
Q = fr3.Q_HOME.copy()


def _shield(scene: Scene, deadlock: str = "hold", detour: DetourConfig | None = None) -> Shield:
    config = ShieldConfig(dt=DT, deadlock=deadlock, detour=detour or DetourConfig())  # type: ignore[arg-type]
    return Shield(BatchVerifier(scene, LIM, t0=0.0), LIM, config)


def _in_joint_margin(inside: float) -> np.ndarray:
    q = Q.copy()
    q[1] = fr3.Q_MIN[1] + inside  # inside the 0.02 rad margin, inside the hard limit
    return q


# ---------------------------------------------------------------------------------------- the floors
def test_the_floors_are_checked() -> None:
    v = BatchVerifier(Scene(), LIM)
    assert v.floors == (0.0, 0.0)
    for bad in [(0.1, 0.0), (0.0, float("nan")), (0.0,)]:
        with pytest.raises(ValueError):
            v.floors = bad  # type: ignore[assignment]


def test_a_plan_from_inside_the_joint_margin_verifies_only_with_the_floor_and_only_going_no_deeper() -> None:
    q0 = _in_joint_margin(0.005)
    away, deeper = q0.copy(), q0.copy()
    away[1] += 0.05
    deeper[1] -= 0.003
    line = lambda q1: np.linspace(q0, q1, 11)  # noqa: E731
    v = BatchVerifier(Scene(), LIM)
    assert not v.verify(line(away), 0.05).safe[0]  # the start itself breaks the plain test
    h0 = float(joint_barrier(q0, LIM))
    assert h0 == pytest.approx(0.005 - 0.02)
    v.floors = (0.0, h0)  # the start's joint barrier
    assert v.verify(line(away), 0.05).safe[0]
    assert not v.verify(line(deeper), 0.05).safe[0]


def test_a_start_inside_the_joint_margin_moves_away_and_never_deeper() -> None:
    """The issue's new user: joint 1 at 0, 5 and 15 mrad from its lower limit, inside the margin. Asked away,
    the arm moves away; asked deeper (with another joint moving), it keeps joint 1 where it is and
    moves the other; no fallback says "failed (not needed)"."""
    for inside in (0.0, 0.005, 0.015):  # at the hard limit itself, too
        q0 = _in_joint_margin(inside)
        shield = _shield(Scene())
        target = q0.copy()
        target[1] += 0.1
        d = shield.decide(q0, np.zeros(7), target)
        assert d.fallback is None and d.segment[0][1] > q0[1] + 1e-3
        shield = _shield(Scene())
        q, v = q0, np.zeros(7)
        for _ in range(4):
            target = q.copy()
            target[1] -= 0.1
            target[0] += 0.05
            d = shield.decide(q, v, target)
            assert "not needed" not in (d.fallback or "")
            q, v = d.segment
            assert q[1] >= q0[1] - 1e-6  # never deeper into the margin
        assert q[0] > q0[0] + 0.01  # and the free joint moved


def test_the_floors_rise_as_the_arm_leaves_the_margin() -> None:
    q0 = _in_joint_margin(0.005)
    shield = _shield(Scene())
    q, v = q0, np.zeros(7)
    for _ in range(8):
        target = q.copy()
        target[1] += 0.1
        d = shield.decide(q, v, target)
        q, v = d.segment
    assert q[1] - fr3.Q_MIN[1] > LIM.joint_margin  # out of the margin
    shield.decide(q, v, q)
    assert shield.verifier.floors == (0.0, 0.0)  # the plain test again


# ---------------------------------------------------------------------------------------- the detour
def test_the_detour_config_is_checked() -> None:
    with pytest.raises(ValueError):
        DetourConfig(window=1)
    with pytest.raises(ValueError):
        DetourConfig(lengths=())
    with pytest.raises(ValueError):
        DetourConfig(stall_fraction=1.5)
    with pytest.raises(ValueError):
        ShieldConfig(dt=DT, deadlock="wiggle")  # type: ignore[arg-type]


def test_a_stall_is_a_push_without_progress() -> None:
    planner = DetourPlanner(DetourConfig(window=3))
    push = Q + 0.1 * np.array([1.0, 0, 0, 0, 0, 0, 0])
    for _ in range(3):
        planner.record(Q, push, intervened=True)
    assert planner.stalled(Q)
    assert not planner.stalled(push)  # the TCP moved: progress
    planner.record(Q, push, intervened=False)  # one decision executed as asked: no stall
    assert not planner.stalled(Q)
    planner.forget()
    for _ in range(3):
        planner.record(Q, Q, intervened=True)  # nothing asked: at rest, not a push
    assert not planner.stalled(Q)


def _greedy_pushes(shield: Shield, goal: np.ndarray, n: int) -> tuple[np.ndarray, list[str]]:
    """A straight-to-the-goal agent (damped least squares, 0.1 rad a decision) through the shield;
    every executed plan is checked verified. The final configuration and the detour notes."""
    q, v = Q.copy(), np.zeros(7)
    notes = []
    for _ in range(n):
        J = tcp_jacobian(q)
        dq = J.T @ np.linalg.solve(J @ J.T + 0.05**2 * np.eye(3), goal - tcp_position(q))
        dq *= min(1.0, 0.1 / np.abs(dq).max())
        d = shield.decide(q, v, q + dq)
        assert shield.verify_plans(q, v, [d.plan]).safe[0]
        if d.detour is not None:
            notes.append(d.detour)
        q, v = d.segment
    return q, notes


def _wall() -> tuple[np.ndarray, Scene]:
    p = tcp_position(Q)
    wall = Obstacle("box", p + np.array([0.15, 0.0, 0.0]), (0.03, 0.1, 0.1), name="wall")
    return p + np.array([0.35, 0.0, 0.0]), Scene([wall])


def test_a_push_at_an_obstacle_head_on_stalls_and_the_detour_is_taken_verified() -> None:
    """A wall straight between the tool and its goal: held, the push stalls in front of it (the
    equilibrium of a projecting filter); with the detour the stall is detected and detours are
    taken (each verified, as every plan) that move the tool out of that equilibrium."""
    goal, scene = _wall()
    q_hold, notes_hold = _greedy_pushes(_shield(scene), goal, 40)
    assert notes_hold == []
    q_det, notes = _greedy_pushes(_shield(scene, "detour"), goal, 40)
    assert any(n.startswith("taken") for n in notes)
    assert any(n.startswith("continuing") for n in notes)
    assert np.linalg.norm(tcp_position(q_det) - tcp_position(q_hold)) > 0.02


def test_a_detour_that_does_not_verify_is_refused_and_the_shield_holds() -> None:
    """Every candidate made unsafe (the verifier answers "unsafe" to every detour plan): the stall
    is refused, counted, and the decision is the hold the shield had made."""
    goal, scene = _wall()
    # the local detours (the planned one: test_safety_detour_search)
    shield = _shield(scene, "detour", DetourConfig(search=None))
    planner = shield.detours
    assert planner is not None
    real = shield.verify_plans

    def no_detour_verifies(q0: np.ndarray, v0: np.ndarray, plans: list[np.ndarray]) -> object:
        rep = real(q0, v0, plans)
        if len(plans) > 4:  # the detour's batch (the shield's own batches hold at most 3)
            rep.safe[:] = False
        return rep

    shield.verify_plans = no_detour_verifies  # type: ignore[method-assign]
    _, notes = _greedy_pushes(shield, goal, 30)
    assert notes and all(n.startswith("refused") for n in notes)
    assert planner.taken == 0 and planner.refused == len(notes)


def test_a_detour_is_refused_where_nothing_opens_the_way() -> None:
    """No candidate lowers the cost: a planner told it gains nothing unless it gains 10 m."""
    goal, scene = _wall()
    shield = _shield(scene, "detour", DetourConfig(min_gain=10.0, search=None))
    _, notes = _greedy_pushes(shield, goal, 30)
    assert notes and all("opens the way" in n for n in notes)


def test_in_a_pocket_every_detour_and_every_hold_stays_verified() -> None:
    """A pocket: a wall ahead of the tool and one on each side. The push stalls at the wall; each
    detour taken or refused is said (``Decision.detour``), and every executed plan verifies, the
    arm's whole sphere cover clear of the three walls at every decision."""
    p = tcp_position(Q)
    walls = [
        Obstacle("box", p + np.array([0.15, 0.0, 0.0]), (0.02, 0.15, 0.15), name="ahead"),
        Obstacle("box", p + np.array([0.05, 0.17, 0.0]), (0.10, 0.02, 0.15), name="left"),
        Obstacle("box", p + np.array([0.05, -0.17, 0.0]), (0.10, 0.02, 0.15), name="right"),
    ]
    shield = _shield(Scene(walls), "detour")
    assert shield.configuration_barriers(Q[None])[0][0] >= 0  # the start clear of the walls' margin
    q, notes = _greedy_pushes(shield, p + np.array([0.4, 0.0, 0.0]), 60)
    assert any(n.startswith(("taken", "refused")) for n in notes)
    hc, hj = shield.configuration_barriers(q[None])
    assert hc[0] >= 0 and hj[0] >= 0


def test_a_non_finite_target_during_a_detour_ends_it_and_is_reported() -> None:
    """NaN while a detour runs: the detour ends, the decision is the committed plan continued with
    the reason in ``fallback`` and a ``RuntimeWarning``, as at any other time."""
    goal, scene = _wall()
    shield = _shield(scene, "detour")
    planner = shield.detours
    assert planner is not None
    q, v = Q.copy(), np.zeros(7)
    for _ in range(40):
        J = tcp_jacobian(q)
        dq = J.T @ np.linalg.solve(J @ J.T + 0.05**2 * np.eye(3), goal - tcp_position(q))
        d = shield.decide(q, v, q + dq * min(1.0, 0.1 / np.abs(dq).max()))
        q, v = d.segment
        if planner.remaining > 0:
            break
    assert planner.remaining > 0  # inside a detour
    with pytest.warns(RuntimeWarning, match="non-finite"):
        d = shield.decide(q, v, np.full(7, np.nan))
    assert planner.remaining == 0 and "non-finite" in (d.fallback or "")
    assert shield.verify_plans(q, v, [d.plan]).safe[0]
