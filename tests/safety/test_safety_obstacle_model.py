"""The shield's obstacle models: the model scene they make of an observation, a late observation,
and an obstacle that chases the arm (arrays only, no MuJoCo)."""

from __future__ import annotations

import numpy as np
import pytest

from cadp_gym.robot import fr3
from cadp_gym.robot.kinematics import tcp_position
from cadp_gym.safety import segments
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel
from cadp_gym.safety.obstacle_model import ObstacleMemory, ObstacleModel, protective_lead
from cadp_gym.safety.sequential import SequentialVerifier
from cadp_gym.safety.shield import Shield, ShieldConfig
from cadp_gym.safety.verify import BatchVerifier
from cadp_gym.scene import Obstacle, Scene

DT = 0.1
LIM = SafetyLimits(delta_safe=0.05, joint_margin=0.02)
Q = fr3.Q_HOME.copy()
R = 0.05  # the obstacles' radius


def _ball(c: np.ndarray, v: np.ndarray, name: str = "obstacle0") -> Obstacle:
    return Obstacle("sphere", c, (R, 0, 0), velocity=v, name=name)


def _shield(scene: Scene, model: ObstacleModel) -> Shield:
    return Shield(BatchVerifier(scene, LIM, t0=0.0), LIM, ShieldConfig(dt=DT, obstacles=model), t=0.0)


def test_the_model_scene_of_each_model() -> None:
    """Constant velocity with latency: placed half the latency ahead, grown by the other half;
    bounded speed: held where observed, grown by the bound over the latency and then with time,
    at the observed speed where that is faster; the static obstacle stays as it is; noise grows
    every obstacle; a dropped obstacle is remembered, aged, then forgotten."""
    mover = _ball(np.array([0.5, 0.0, 0.4]), np.array([0.0, 0.4, 0.0]))
    still = Obstacle("box", (0.3, 0.3, 0.3), (0.05, 0.05, 0.05), name="obstacle1")
    scene = Scene([mover, still])
    cv = ObstacleMemory(ObstacleModel(latency=0.2, noise=0.01)).model_scene(scene, 1.0)
    np.testing.assert_allclose(cv.scene.obstacles[0].pos, (0.5, 0.04, 0.4))
    np.testing.assert_allclose(cv.scene.obstacles[0].velocity, mover.velocity)
    np.testing.assert_allclose(cv.inflation, [0.01 + 0.4 * 0.1, 0.01])
    np.testing.assert_array_equal(cv.rate, [0.0, 0.0])
    bounded = ObstacleMemory(ObstacleModel("bounded_speed", speed=0.3, latency=0.2)).model_scene(scene, 1.0)
    np.testing.assert_array_equal(bounded.scene.obstacles[0].velocity, (0.0, 0.0, 0.0))
    np.testing.assert_allclose(bounded.scene.obstacles[0].pos, mover.pos)
    np.testing.assert_allclose(bounded.rate, [0.4, 0.0])  # observed faster than the bound
    np.testing.assert_allclose(bounded.inflation, [0.4 * 0.2, 0.0])
    every = ObstacleMemory(ObstacleModel("bounded_speed", speed=0.3, moving_only=False)).model_scene(scene, 1.0)
    np.testing.assert_allclose(every.rate, [0.4, 0.3])
    memory = ObstacleMemory(ObstacleModel("bounded_speed", speed=0.3, memory=0.5))
    memory.model_scene(scene, 1.0)
    later = memory.model_scene(Scene([still]), 1.3)  # the mover missing from this observation
    assert [o.name for o in later.scene.obstacles] == ["obstacle1", "obstacle0"]
    np.testing.assert_allclose(later.inflation, [0.0, 0.4 * 0.3])
    assert [o.name for o in memory.model_scene(Scene([still]), 1.6).scene.obstacles] == ["obstacle1"]
    assert ObstacleModel().trivial and not ObstacleModel(memory=0.1).trivial


@pytest.mark.parametrize(
    "bad",
    [{"kind": "teleport"}, {"kind": "bounded_speed"}, {"speed": -1.0}, {"latency": float("nan")}, {"noise": True}],
)
def test_a_malformed_model_is_refused(bad: dict) -> None:
    with pytest.raises(ValueError, match="ObstacleModel"):
        ObstacleModel(**bad)


def test_the_sequential_verifier_refuses_a_grown_scene() -> None:
    v = SequentialVerifier(Scene([_ball(np.array([0.5, 0.3, 0.4]), np.zeros(3))]), LIM)
    with pytest.raises(ValueError, match="batch verifier"):
        v.update_scene(v.scene, inflation=0.01)


def test_a_late_observation_is_allowed_for_with_the_latency() -> None:
    """The observation shows an oncoming obstacle where it was 0.3 s ago. Taken as current, the
    shield commits a plan that the true obstacle runs into; told the latency, it commits one
    that stays clear of where the obstacle really is."""
    p0 = tcp_position(Q)
    target = Q.copy()
    target[0] += 0.1  # the tool moves towards +y
    way = (tcp_position(target) - p0) / np.linalg.norm(tcp_position(target) - p0)
    latency, v = 0.3, -0.4 * way  # coming at the tool along its way
    true = p0 + 0.43 * way
    observed = Scene([_ball(true - v * latency, v)])
    truth = _shield(Scene([_ball(true, v)]), ObstacleModel())
    safe = {}
    for lat in (0.0, latency):
        d = _shield(observed, ObstacleModel(latency=lat)).decide(Q, np.zeros(7), target)
        safe[lat] = truth.verify_plan(Q, np.zeros(7), d.plan)[0]
    assert safe == {0.0: False, latency: True}


def _chase(model: ObstacleModel, speed: float, decisions: int = 30) -> dict[str, float]:
    """An obstacle that re-aims at the tool every decision at ``speed`` (the shield sees each new
    velocity one decision late), the agent's target beyond it: the contacts of the executed
    segments, densely, and how fast the arm's nearest sphere moved towards the obstacle at each."""
    model_fr3 = RobotModel.fr3()
    c, v = tcp_position(Q) + np.array([0.0, 0.45, 0.0]), np.zeros(3)
    target = Q.copy()
    target[0] += 0.6  # towards the chaser
    shield = _shield(Scene([_ball(c, v)]), model)
    q, qd = Q.copy(), np.zeros(7)
    out = {"contacts": 0, "approach": -np.inf, "unavoidable": 0}
    for k in range(decisions):
        shield.observe(Scene([_ball(c, v)]), k * DT)
        d = shield.decide(q, qd, target)
        out["unavoidable"] += d.contact_unavoidable
        to = tcp_position(q) - c
        v = speed * to / np.linalg.norm(to)  # re-aimed now, observed at the next decision
        dense = segments.dense_plans(q, qd, [d.plan[:1]], np.array([1]), DT, 5)[0]  # (6, 7)
        centers = model_fr3.sphere_centers(model_fr3.frames(dense))  # (6, S, 3)
        at = c[None] + v[None] * (np.arange(len(dense)) * DT / 5)[:, None]
        gap = np.linalg.norm(centers - at[:, None], axis=2) - model_fr3.cover.radii[None] - R
        for i in range(len(dense) - 1):
            s = int(np.argmin(gap[i]))
            if gap[i, s] < 0:  # in contact: the sphere's velocity along the normal to the obstacle
                out["contacts"] += 1
                n = (at[i] - centers[i, s]) / np.linalg.norm(at[i] - centers[i, s])
                out["approach"] = max(out["approach"], float((centers[i + 1, s] - centers[i, s]) @ n / (DT / 5)))
        q, qd = d.segment
        c = c + v * DT
    return out


def test_an_obstacle_that_chases_the_arm_finds_it_at_rest_under_the_bounded_model() -> None:
    """A chaser at 1 m/s, faster than the arm can flee. Bounded at its speed, the shield says that
    contact became unavoidable and the arm is at rest or moving away (evading) at every contact,
    never moving towards the chaser; predicted at constant velocity, the arm moves into it."""
    bounded = _chase(ObstacleModel("bounded_speed", speed=1.0), 1.0)
    assert bounded["contacts"] > 0 and bounded["unavoidable"] > 0
    assert bounded["approach"] <= 0.01  # m/s: at rest or moving away at every contact
    constant = _chase(ObstacleModel(), 1.0)
    assert constant["contacts"] > 0 and constant["approach"] > 0.01


def test_a_chaser_the_arm_can_outrun_never_touches_it() -> None:
    """At 0.3 m/s, bounded at that speed, the shield keeps the arm clear throughout."""
    assert _chase(ObstacleModel("bounded_speed", speed=0.3), 0.3)["contacts"] == 0


def test_the_protective_lead_covers_every_stop_inside_the_limits() -> None:
    """A stop at ``a_max`` from any joint speed inside ``v_max`` is at rest within
    ``protective_lead - dt`` (to the period's grid), the joint along the speed vector included."""
    lim, dt = SafetyLimits(), 0.1
    lead = protective_lead(lim, dt)
    assert lead == pytest.approx(0.6)
    rng = np.random.default_rng(0)
    v = rng.normal(size=(64, 7))
    v[0] = np.eye(7)[0]  # all the speed in one joint: the longest stop
    v *= lim.v_max / np.linalg.norm(v, axis=1, keepdims=True)
    q = np.zeros((64, 7))
    stops, n = segments.stop_segments(q, v, lim.a_max, dt, fr3.Q_MIN - 10, fr3.Q_MAX + 10)
    rest = [_at_rest(stops[b], n[b], dt) for b in range(64)]
    assert max(rest) <= lead - dt + 1e-9
    assert rest[0] == pytest.approx(lead - dt)
    with pytest.raises(ValueError, match="dt"):
        protective_lead(lim, 0.0)


def _at_rest(stop: np.ndarray, n: int, dt: float) -> float:
    """The time (s) at which the stop's waypoints ``(n, 2, 7)`` are first at rest."""
    return dt * (1 + int(np.argmax(np.all(stop[:n, 1] == 0.0, axis=1))))
