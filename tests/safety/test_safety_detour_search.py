"""The planned detour (:mod:`cadp_gym.safety.detour_search`): arrays only, no MuJoCo.

* :func:`time_polyline`: on the path, inside the limits, from rest to rest.
* :func:`search_detour`: a path round a wall the push meets head-on, every state on it clear,
  by AORRTC and by RRT-Connect, the same path for the same state (the budget counts checks); the
  straight motion, unsearched, where it is free; refused where no clear configuration reaches the
  intent.
* Through the shield: a planned detour is taken only verified; one that does not verify, or
  without OMPL, is refused and the shield holds.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from cadp_gym.robot import fr3
from cadp_gym.robot.kinematics import tcp_jacobian, tcp_position
from cadp_gym.safety import detour_search
from cadp_gym.safety.detour import DetourConfig
from cadp_gym.safety.detour_search import SearchConfig, search_available, search_detour, time_polyline
from cadp_gym.safety.limits import SafetyLimits, SpeedLimitZone
from cadp_gym.safety.shield import Shield, ShieldConfig
from cadp_gym.safety.verify import BatchVerifier
from cadp_gym.scene import Obstacle, Scene

DT = 0.1
LIM = SafetyLimits(delta_safe=0.02, joint_margin=0.02)
Q = fr3.Q_HOME.copy()
needs_ompl = pytest.mark.skipif(not search_available(), reason="OMPL (the expert extra) is not installed")


def _shield(scene: Scene, detour: DetourConfig | None = None) -> Shield:
    config = ShieldConfig(dt=DT, deadlock="detour", detour=detour or DetourConfig(search_first=True))
    return Shield(BatchVerifier(scene, LIM, t0=0.0), LIM, config)


def _wall(half_width: float = 0.1) -> tuple[np.ndarray, Scene]:
    """A wall across the tool's way sideways (+y), the goal 0.3 m on behind it."""
    p = tcp_position(Q)
    wall = Obstacle("box", p + np.array([0.0, 0.15, 0.0]), (half_width, 0.03, half_width), name="wall")
    return p + np.array([0.0, 0.3, 0.0]), Scene([wall])


def _distance_to_polyline(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    best = np.full(len(points), np.inf)
    for a, b in itertools.pairwise(path):
        ab = b - a
        t = np.clip((points - a) @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(points - (a + t[:, None] * ab), axis=1))
    return best


# ---------------------------------------------------------------------------------------- the timing
@pytest.mark.parametrize("zones", [False, True])
def test_a_timed_polyline_stays_on_the_path_inside_the_limits_and_ends_at_rest(zones: bool) -> None:
    rng = np.random.default_rng(3)
    path = Q[None] + np.cumsum(np.concatenate([np.zeros((1, 7)), rng.normal(0, 0.3, (4, 7))]), axis=0)
    lim = LIM
    if zones:  # a slow zone round the TCP's start: the first segment crawls
        zone = SpeedLimitZone(tuple(float(x) for x in tcp_position(path[0])), (0.1, 0.1, 0.1), 0.2)
        lim = LIM.replace(speed_zones=(zone,))
    w = time_polyline(path, lim, DT)
    q, v = w[:, 0], w[:, 1]
    np.testing.assert_allclose(q[-1], path[-1])
    assert np.all(v[-1] == 0)
    assert np.max(_distance_to_polyline(q, path)) < 1e-9  # on the segments, corners included
    assert np.all(np.linalg.norm(v, axis=1) <= lim.v_max + 1e-9)
    assert np.all(np.abs(v) <= lim.qd_max + 1e-9)
    dv = np.diff(np.concatenate([np.zeros((1, 7)), v]), axis=0) / DT
    assert np.max(np.abs(dv)) <= lim.a_max * 1.5  # a corner turns with half a period's a_max
    # the positions advance as the velocities say (a coarse check of the profile's timing)
    steps = np.diff(np.concatenate([path[:1], q]), axis=0)
    mean_v = 0.5 * (np.concatenate([np.zeros((1, 7)), v[:-1]]) + v)
    assert np.max(np.abs(steps - mean_v * DT)) < 0.02
    if zones:
        inside = zone.contains(np.stack([tcp_position(x) for x in q]))
        assert inside.any() and np.all(np.linalg.norm(v[inside], axis=1) <= 0.2 + 1e-9)
        fast = time_polyline(path, LIM, DT)
        assert len(w) > len(fast)


def test_a_timed_polyline_of_one_point_is_a_rest() -> None:
    w = time_polyline(np.stack([Q, Q]), LIM, DT)
    assert w.shape == (1, 2, 7) and np.all(w[0, 0] == Q) and np.all(w[0, 1] == 0)


# ---------------------------------------------------------------------------------------- the search
def test_the_search_config_is_checked() -> None:
    bads = [dict(fractions=()), dict(ik_seeds=0), dict(attempts=0), dict(resolution=1.5), dict(time_budget_s=0.0)]
    bads += [dict(planner="bit_star"), dict(search_checks=0), dict(simplify_checks=-1), dict(simplify_checks=1.5)]
    for bad in [*bads, dict(clearance=-1), dict(goal_clearance=-1), dict(max_distance=-1)]:
        with pytest.raises(ValueError):
            SearchConfig(**bad)  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        DetourConfig(search="rrt")  # type: ignore[arg-type]


# wall-clock caps far above the check budgets: the tests see the count-bounded search only
_GENEROUS = dict(fractions=(1.0,), time_budget_s=10.0, simplify_s=10.0)


def _clear_path(shield: Shield, path: np.ndarray, goal: np.ndarray) -> None:
    """The search's promise: every state on the path, at OMPL's motion-check step (the
    resolution times the joint box's extent), clears the search's clearance and the joint margin
    (between those states the shield's verification of the timed detour decides)."""
    np.testing.assert_allclose(path[0], Q)
    assert np.linalg.norm(tcp_position(path[-1]) - goal) <= 0.01
    lim, c = shield.limits, SearchConfig()
    step = c.resolution * float(np.linalg.norm((lim.q_max - lim.q_min) - 2 * lim.joint_margin))
    n = [max(1, math.ceil(float(np.linalg.norm(b - a)) / step)) for a, b in itertools.pairwise(path)]
    dense = np.concatenate([np.linspace(a, b, k + 1) for (a, b), k in zip(itertools.pairwise(path), n, strict=True)])
    hc, hj = shield.configuration_barriers(dense)
    assert hc.min() >= min(c.clearance, hc[0], hc[-1]) - 1e-6 and hj.min() >= 0.0


def _length(path: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())


@needs_ompl
def test_the_search_goes_round_a_wall_met_head_on_with_every_state_clear() -> None:
    goal, scene = _wall()
    shield = _shield(scene)
    paths = {}
    for planner in ("aorrtc", "rrt_connect"):
        path, why = search_detour(shield, Q, goal, SearchConfig(planner=planner, **_GENEROUS))  # type: ignore[arg-type]
        assert path is not None, why
        assert why.startswith("a path of"), why
        _clear_path(shield, path, goal)
        paths[planner] = path
    # the straight line would have gone through the wall
    line = np.linspace(Q, paths["aorrtc"][-1], 50)
    assert shield.configuration_barriers(line)[0].min() < 0
    # the optimising search spends its budget shortening the way round; RRT-Connect stops at its
    # first paths (three of them, each shortcut)
    assert _length(paths["aorrtc"]) <= _length(paths["rrt_connect"]) + 1e-9


@needs_ompl
def test_the_same_state_gets_the_same_path() -> None:
    goal, scene = _wall()
    shield = _shield(scene)
    config = SearchConfig(**_GENEROUS)  # type: ignore[arg-type]
    first, _ = search_detour(shield, Q, goal, config)
    again, _ = search_detour(shield, Q, goal, config)
    assert first is not None and again is not None
    np.testing.assert_array_equal(first, again)


@needs_ompl
def test_a_free_straight_motion_is_taken_without_a_search() -> None:
    p = tcp_position(Q)
    far = Obstacle("box", p + np.array([0.0, -0.5, 0.0]), (0.05, 0.05, 0.05), name="far")
    shield = _shield(Scene([far]))
    goal = p + np.array([0.0, 0.15, 0.0])
    path, why = search_detour(shield, Q, goal, SearchConfig(**_GENEROUS))  # type: ignore[arg-type]
    assert path is not None and len(path) == 2 and why.startswith("the straight motion"), why
    _clear_path(shield, path, goal)


@needs_ompl
def test_the_search_refuses_an_intent_that_no_clear_configuration_reaches() -> None:
    p = tcp_position(Q)
    block = Obstacle("box", p + np.array([0.3, 0.0, 0.0]), (0.1, 0.1, 0.1), name="block")
    shield = _shield(Scene([block]))
    path, why = search_detour(shield, Q, p + np.array([0.3, 0.0, 0.0]), SearchConfig(fractions=(1.0,)))
    assert path is None and "no clear configuration" in why


# ---------------------------------------------------------------------------------------- the shield
def _push(shield: Shield, goal: np.ndarray, n: int) -> tuple[np.ndarray, list[str]]:
    """A straight-to-the-goal agent through the shield; every executed plan checked verified."""
    q, v = Q.copy(), np.zeros(7)
    notes = []
    for _ in range(n):
        J = tcp_jacobian(q)
        dq = J.T @ np.linalg.solve(J @ J.T + 0.05**2 * np.eye(3), goal - tcp_position(q))
        d = shield.decide(q, v, q + dq * min(1.0, 0.1 / np.abs(dq).max()))
        assert shield.verify_plans(q, v, [d.plan]).safe[0]
        if d.detour is not None:
            notes.append(d.detour)
        q, v = d.segment
    return q, notes


@needs_ompl
def test_a_planned_detour_takes_the_arm_past_a_wall() -> None:
    """A wall across the way, the planned detour tried first: it is taken, verified, and the tool
    ends nearer the goal than the hold leaves it."""
    goal, scene = _wall()
    hold = Shield(BatchVerifier(scene, LIM, t0=0.0), LIM, ShieldConfig(dt=DT))
    q_hold, _ = _push(hold, goal, 80)
    q, notes = _push(_shield(scene), goal, 80)
    assert any(n.startswith("taken") and "planned" in n for n in notes)
    assert np.linalg.norm(tcp_position(q) - goal) < np.linalg.norm(tcp_position(q_hold) - goal) - 0.05


@needs_ompl
def test_a_planned_detour_that_does_not_verify_is_refused() -> None:
    """The verifier answers "unsafe" to every plan the search makes: nothing planned is taken, the
    refusal says so, and the shield keeps every decision verified."""
    goal, scene = _wall()
    shield = _shield(scene, DetourConfig(search_first=True, lengths=(1e-6,), min_gain=10.0))
    real = shield.verify_plans

    def planned_unsafe(q0: np.ndarray, v0: np.ndarray, plans: list[np.ndarray]) -> object:
        rep = real(q0, v0, plans)
        rep.safe[[len(p) > 8 for p in plans]] = False  # the search's plans are long, the shield's short
        return rep

    shield.verify_plans = planned_unsafe  # type: ignore[method-assign]
    _, notes = _push(shield, goal, 40)
    assert notes and not any(n.startswith("taken") for n in notes)
    assert any("did not verify" in n for n in notes)


def test_without_ompl_the_planned_detour_is_refused_with_the_reason(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("cadp_gym.safety.detour.search_available", lambda: False)
    goal, scene = _wall()
    shield = _shield(scene, DetourConfig(search_first=True, min_gain=10.0))
    _, notes = _push(shield, goal, 30)
    assert notes and all("OMPL does not import" in n for n in notes if n.startswith("refused"))
    assert detour_search.search_available() in (True, False)


@needs_ompl
def test_a_search_that_found_nothing_is_not_repeated_from_the_same_place(monkeypatch: pytest.MonkeyPatch) -> None:
    """A push into a block whose inside no configuration reaches: the first stall searches and
    finds nothing; the stalls after it, from the same place and pushing the same way, are refused
    without searching again (an agent that keeps pushing costs one search)."""
    p = tcp_position(Q)
    block = Obstacle("box", p + np.array([0.25, 0.0, 0.0]), (0.1, 0.1, 0.1), name="block")
    shield = _shield(Scene([block]), DetourConfig(search_first=True, min_gain=10.0))
    calls = []
    real = detour_search.search_detour

    def counted(*args: object, **kw: object) -> object:
        calls.append(1)
        return real(*args, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr("cadp_gym.safety.detour.search_detour", counted)
    _, notes = _push(shield, p + np.array([0.25, 0.0, 0.0]), 60)
    refused = [n for n in notes if n.startswith("refused")]
    assert len(refused) >= 2, notes
    assert "no clear configuration" in refused[0]
    assert all("found none before" in n for n in refused[1:])
    assert len(calls) == 1
