"""The sliding-mode controllers in closed loop with MuJoCo (benchmarks.smc_claims' simulator)."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.smc_claims import check_claims, simulate
from cadp_gym.safety.smc import SlidingModeController, SMCConfig
from cadp_gym.safety.unified_smc import UnifiedSlidingMode


@pytest.mark.parametrize("faults", [False, True])
def test_vector_smc_claims_hold(faults: bool) -> None:
    """Reaching within the bound, the barrier non-negative after reaching, exponential tracking to
    the boundary layer, with and without a bounded disturbance and a +20 % mass mismatch."""
    r = check_claims("smc", SlidingModeController(), faults)
    assert r["reaching_holds"] and r["safety_holds"] and r["tracking_holds"], r


def test_smc_output_respects_the_torque_limits() -> None:
    ctrl = SlidingModeController(SMCConfig(K=500.0))  # a gain that would ask for too much
    r = simulate(ctrl, duration=0.2, offset=0.3)
    from cadp_gym.robot import fr3

    assert np.all(np.abs(r["tau"]) <= fr3.TAU_MAX + 1e-9) and ctrl.saturated > 0


def test_smc_config_is_validated() -> None:
    with pytest.raises(ValueError):
        SMCConfig(Phi=0.0)


def test_unified_smc_runs_and_reports_its_sliding_variable() -> None:
    ctrl = UnifiedSlidingMode()
    r = simulate(ctrl, duration=0.2)
    assert np.all(np.isfinite(r["s"])) and np.all(np.isfinite(r["tau"]))


def test_unified_smc_key_configurations_join_the_barrier_statistics() -> None:
    """Eq. 10 with key configurations: their barriers at rest (alpha B) are the joint-limit
    barrier's here (no scene), pooled with the window's samples; removing them restores the
    controller without them exactly."""
    from cadp_gym.robot import fr3

    keys = np.stack([np.asarray(fr3.Q_HOME), np.asarray(fr3.Q_MAX) - 0.05])  # the second near a limit
    ctrl = UnifiedSlidingMode()
    ctrl.set_key_configurations(keys)
    expected = [5.0 * float(np.min(np.concatenate([k - fr3.Q_MIN, fr3.Q_MAX - k]))) for k in keys]
    np.testing.assert_allclose(ctrl.key_barriers, expected, rtol=1e-12)
    with_keys = simulate(ctrl, duration=0.1)
    b_window = np.array(ctrl._B)
    pooled = np.concatenate([b_window, ctrl.key_barriers])
    v_window = np.array(ctrl._V)
    assert ctrl.c == pytest.approx(float(np.mean(v_window)) + ctrl.beta * float(np.mean(pooled)), rel=1e-9)
    plain = simulate(UnifiedSlidingMode(), duration=0.1)
    ctrl.set_key_configurations(None)
    ctrl.reset()
    again = simulate(ctrl, duration=0.1)
    np.testing.assert_array_equal(again["tau"], plain["tau"])
    assert not np.allclose(with_keys["s"], plain["s"])  # the near-limit key moved the manifold
    with pytest.raises(ValueError):
        ctrl.set_key_configurations(np.zeros((2, 6)))


# ---------------------------------------------------------------- robustness to the faults
D_MAX = 3.0  # N m, the benchmark's torque disturbance
DT = 0.004  # s, 250 Hz


def _vertices() -> np.ndarray:
    """The 128 sign patterns of a box in R^7, ``(128, 7)``."""
    return np.array(np.meshgrid(*[[-1.0, 1.0]] * 7)).T.reshape(-1, 7)


def test_disturbance_acceleration_is_the_tight_per_joint_bound() -> None:
    """``(|M^-1| d_max 1)_i`` bounds ``|(M^-1 d)_i|`` for every ``|d_j| <= d_max`` and is attained."""
    from cadp_gym.robot import fr3
    from cadp_gym.safety.control import RobotTerms
    from cadp_gym.safety.smc import disturbance_acceleration

    terms, rng = RobotTerms(), np.random.default_rng(1)
    for q in rng.uniform(fr3.Q_MIN, fr3.Q_MAX, (5, 7)):
        Mi = np.linalg.inv(terms.mass(q))
        bound = disturbance_acceleration(Mi, D_MAX)
        acc = np.abs(D_MAX * _vertices() @ Mi.T)  # (128, 7): the extreme disturbances
        inner = np.abs(rng.uniform(-D_MAX, D_MAX, (1000, 7)) @ Mi.T)
        assert np.all(acc <= bound + 1e-9) and np.all(inner <= bound + 1e-9)
        np.testing.assert_allclose(acc.max(axis=0), bound, rtol=1e-12)


def test_switching_gain_exceeds_the_disturbance_it_is_sized_for() -> None:
    """The robustness condition: with ``disturbance_bound = d_max`` the gain exceeds, per joint,
    what any such disturbance does to the sliding variable, by the model-error part ``K``; and the
    boundary layer keeps the sampled loop at most dead-beat (``K_i dt / Phi_i <= 1``)."""
    from cadp_gym.robot import fr3

    ctrl = SlidingModeController(SMCConfig(disturbance_bound=D_MAX, dt=DT))
    rng = np.random.default_rng(2)
    for q in rng.uniform(fr3.Q_MIN, fr3.Q_MAX, (5, 7)):
        ctrl.reset()
        ctrl(0.0, q, np.zeros(7), q + 0.01, np.zeros(7), np.zeros(7))
        Mi = np.linalg.inv(ctrl.terms.mass(q))
        worst = np.abs(D_MAX * _vertices() @ Mi.T).max(axis=0)
        assert np.all(ctrl.gain - worst >= ctrl.config.K - 1e-9)
        assert np.all(ctrl.gain * DT / np.maximum(ctrl.config.Phi, ctrl.gain * DT) <= 1.0 + 1e-12)
    assert SlidingModeController().gain.tolist() == [10.0] * 7  # no bound: the scalar default


def test_velocity_barrier_leaves_room_for_the_worst_kick() -> None:
    """A command that would speed the arm past ``v_max``: the predicted next velocity plus the
    worst one-tick kick of the bounded disturbance stays within the norm and per-joint limits
    (from a velocity inside them: braking harder than the torque limits allow is not claimed)."""
    from cadp_gym.robot import fr3
    from cadp_gym.safety.smc import disturbance_acceleration

    ctrl = SlidingModeController(SMCConfig(disturbance_bound=D_MAX, dt=DT, position_filter=0.0))
    q = np.array(fr3.Q_HOME)
    rng = np.random.default_rng(3)
    for _ in range(20):
        qd = rng.normal(size=7)
        qd *= 0.7 / np.linalg.norm(qd)  # near the limit, and the reference runs away from the arm
        tau = ctrl(0.0, q, qd, q + 0.3 * qd, 3.0 * qd, 20.0 * qd)
        M, h = ctrl.terms.mass(q), ctrl.terms.bias(q, qd)
        a = np.linalg.solve(M, tau - h)
        kick = DT * disturbance_acceleration(np.linalg.inv(M), D_MAX)
        v_next = qd + DT * a
        assert np.linalg.norm(v_next) + np.linalg.norm(kick) <= 1.0 + 1e-9
        assert np.all(np.abs(v_next) + kick <= fr3.QD_MAX + 1e-9)
    assert ctrl.barrier_active == 20 and ctrl.saturated == 0


def test_position_estimate_removes_noise_and_follows_motion() -> None:
    """The complementary filter: exact on a noise-free motion (trapezoidal integration error only),
    and white position noise reduced to about ``sqrt((1 - a) / (1 + a))`` of its std."""
    ctrl = SlidingModeController(SMCConfig(dt=DT))
    t = DT * np.arange(500)[:, None]
    w = np.linspace(0.5, 2.0, 7)
    q, qd = 0.3 * np.sin(w * t), 0.3 * w * np.cos(w * t)  # (500, 7)
    est = np.array([ctrl.estimate(q[k], qd[k]) for k in range(500)])
    assert np.max(np.abs(est - q)) < 1e-5
    ctrl.reset()
    noise = np.random.default_rng(4).normal(0.0, 0.002, q.shape)
    est = np.array([ctrl.estimate(q[k] + noise[k], qd[k]) for k in range(500)])
    a = ctrl.config.position_filter
    assert np.std(est[50:] - q[50:]) < 1.2 * 0.002 * np.sqrt((1 - a) / (1 + a))


def test_fr3_velocity_kick_bounds_the_sampled_kicks() -> None:
    """The plan's velocity margin: at least the exact kick at ``Q_HOME``, 0.2-0.3 rad/s at 3 N m."""
    from cadp_gym.robot import fr3
    from cadp_gym.safety.control import RobotTerms
    from cadp_gym.safety.smc import disturbance_acceleration, fr3_velocity_kick

    kick = fr3_velocity_kick(D_MAX, DT)
    at_home = DT * np.linalg.norm(disturbance_acceleration(np.linalg.inv(RobotTerms().mass(fr3.Q_HOME)), D_MAX))
    assert at_home <= kick and 0.2 < kick < 0.3
    assert fr3_velocity_kick(0.0, DT) == 0.0


def test_wrapper_plans_within_limits_less_the_kick() -> None:
    from cadp_gym.safety import SafetyLimits, SpeedLimitZone
    from cadp_gym.safety.smc import fr3_velocity_kick
    from cadp_gym.wrappers import WrapperConfig

    base = SafetyLimits(speed_zones=(SpeedLimitZone((0.5, 0, 0.3), (0.1, 0.1, 0.1), 0.3),))
    cfg = WrapperConfig(disturbance_bound=D_MAX)
    lim = cfg.planned_limits(base, DT)
    kick = fr3_velocity_kick(D_MAX, DT)
    assert lim.v_max == pytest.approx(0.9 * (1.0 - kick))
    assert lim.speed_zones[0].v_max == pytest.approx(0.9 * (0.3 - kick))
    np.testing.assert_allclose(lim.tau_max, 0.8 * base.tau_max - D_MAX)
    assert WrapperConfig().planned_limits(base, DT).v_max == pytest.approx(0.9)  # fault-free: as before
    with pytest.raises(ValueError):
        WrapperConfig(disturbance_bound=-1.0)


@pytest.mark.parametrize("steps", [1, 4])
def test_plans_keep_a_zones_speed_beyond_where_the_controller_applies_it(steps: int) -> None:
    """The planned zones are a ladder of the env's zone grown by the tracking tube plus how far the
    velocity barrier grows a zone round the measured point at the next rung's speed: a reference
    the planned limits allow, with the measured arm anywhere in its tube, is never held by the
    controller below the reference's speed."""
    from cadp_gym.robot import fr3
    from cadp_gym.robot.kinematics import tcp_position
    from cadp_gym.safety import SafetyLimits, SpeedLimitZone
    from cadp_gym.safety.smc import zone_growth_bound
    from cadp_gym.wrappers import WrapperConfig

    zone = SpeedLimitZone(tuple(float(x) for x in tcp_position(fr3.Q_HOME)), (0.05, 0.05, 0.05), 0.3)
    base = SafetyLimits(speed_zones=(zone,))
    cfg = WrapperConfig(zone_steps=steps)
    tube = max(base.delta_safe, cfg.min_clearance)
    assert zone_growth_bound(1.0, 0.004) == pytest.approx(2 * 0.004 * np.sqrt(7))
    assert cfg.zone_margin(base, DT) == pytest.approx(tube + zone_growth_bound(base.v_max, DT))
    planned = cfg.planned_limits(base, DT)
    ladder = cfg.zone_ladder(base, zone, DT)
    assert len(planned.speed_zones) == len(ladder) == steps
    grows, speeds = zip(*ladder, strict=True)
    assert speeds[0] == pytest.approx(0.9 * 0.3) and list(grows) == sorted(grows) and list(speeds) == sorted(speeds)
    outer = np.array(zone.half_extents) + cfg.zone_margin(base, DT)
    np.testing.assert_allclose(planned.speed_zones[-1].half_extents, outer)
    smc = SlidingModeController(SMCConfig(dt=DT), limits=base)
    rng = np.random.default_rng(0)
    held = 0
    for _ in range(600):
        q = fr3.Q_HOME + rng.normal(0.0, 0.1, 7)
        d = rng.normal(size=7) if rng.random() < 0.5 else np.sign(rng.normal(size=7))  # the 1-norm's worst case too
        s = rng.uniform(0.05, planned.v_max)
        qd = s * d / np.linalg.norm(d)
        limit = smc.speed_limit(q, qd)
        if limit >= s:
            continue
        held += 1  # the controller holds this measured state below its speed: no reference the
        # planned limits allow at that speed lies within the tube of it
        p = tcp_position(q)
        for u in rng.uniform(-tube, tube, (32, 3)):
            assert planned.speed_limit(p + u) < s
    assert held > 0


def _faulty_rollout(env_kwargs: dict, config, steps: int = 40, seeds: tuple[int, ...] = (0, 1)) -> dict[str, float]:
    """Costs summed over seeded wrapped greedy episodes of the narrow passage (its 0.3 rad/s zone
    is where the faults broke the velocity limit)."""
    import gymnasium as gym

    import cadp_gym  # noqa: F401
    from cadp_gym.wrappers import CADPSafetyWrapper
    from policies.agents import GreedyAgent

    env = CADPSafetyWrapper(gym.make("CADP-NarrowPassage-v0", **env_kwargs), config)
    costs = dict.fromkeys(("cost_collision", "cost_joint_limit", "cost_velocity", "cost_torque"), 0.0)
    for seed in seeds:
        agent = GreedyAgent()
        obs, info = env.reset(seed=seed)
        agent.reset(obs, info)
        for _ in range(steps):
            obs, _, term, trunc, info = env.step(agent.act(obs))
            for k in costs:
                costs[k] += info[k]
            if term or trunc:
                break
    env.close()
    return costs


def test_torque_disturbance_rollout_keeps_every_limit() -> None:
    """+-3 N m per joint and tick: safe with the wrapper designed for it; the same seeds break the
    velocity limit without the design (the test can fail)."""
    from cadp_gym.wrappers import WrapperConfig

    kw = {"fault_torque": D_MAX}
    assert not any(_faulty_rollout(kw, WrapperConfig(disturbance_bound=D_MAX)).values())
    old = WrapperConfig(controller_kwargs={"config": SMCConfig(velocity_barrier=False, position_filter=0.0)})
    assert _faulty_rollout(kw, old)["cost_velocity"] > 0


def test_sensor_noise_rollout_keeps_every_limit() -> None:
    """2 mrad joint-position noise with the default wrapper: no violation on seeded episodes."""
    from cadp_gym.wrappers import WrapperConfig

    assert not any(_faulty_rollout({"fault_sensor_noise": 0.002}, WrapperConfig()).values())


def test_wrapper_safety_fault_rows_short_run(tmp_path) -> None:
    """The benchmark's fault rows: every fault (and none) per agent, the wrapper designed for 3 N m."""
    import json

    from benchmarks.wrapper_safety import FAULTS, main

    args = ["--env", "CADP-Cluttered-v0", "--wrapped", "0", "--unwrapped", "0", "--faults", "--fault-episodes", "1"]
    args += ["--fault-agents", "greedy", "--max-steps", "2", "--no-throughput", "--out", str(tmp_path)]
    assert main(args) == 0
    runs = json.loads((tmp_path / "results.json").read_text())["runs"]
    assert len(runs) == len(FAULTS)
    assert all(r["job"]["wrapper_kwargs"] == {"disturbance_bound": 3.0} for r in runs)


def test_speed_zone_counts_from_where_the_tool_can_be_next_tick() -> None:
    """A zone just ahead of the tool centre point: its limit applies once the point can reach it
    within two ticks at the current joint speed, and not at rest."""
    from cadp_gym.robot import fr3
    from cadp_gym.robot.kinematics import tcp_position
    from cadp_gym.safety import SafetyLimits, SpeedLimitZone

    q = np.array(fr3.Q_HOME)
    p = tcp_position(q)
    half = 0.05
    zone = SpeedLimitZone(tuple(p + np.array([half + 0.002, 0.0, 0.0])), (half, half, half), 0.3)  # 2 mm away
    ctrl = SlidingModeController(limits=SafetyLimits(speed_zones=(zone,)))
    assert ctrl.speed_limit(q) == 1.0 and ctrl.speed_limit(q, np.zeros(7)) == 1.0
    assert ctrl.speed_limit(q, np.full(7, 0.05)) == 0.3  # 2 * 4 ms * 1 m * 0.35 rad/s = 2.8 mm
    inside = SlidingModeController(limits=SafetyLimits(speed_zones=(SpeedLimitZone(tuple(p), (half,) * 3, 0.3),)))
    assert inside.speed_limit(q) == 0.3


def test_narrow_passage_zone_entry_regression() -> None:
    """Seed 16 of the benchmark's greedy narrow-passage row entered the slow zone within a control
    tick at 0.305 rad/s (decision 18) before the zone counted from the next tick's reach."""
    import gymnasium as gym

    import cadp_gym  # noqa: F401
    from cadp_gym.wrappers import CADPSafetyWrapper
    from policies.agents import GreedyAgent

    env = CADPSafetyWrapper(gym.make("CADP-NarrowPassage-v0"))
    agent = GreedyAgent()
    obs, info = env.reset(seed=16)
    agent.reset(obs, info)
    for _ in range(25):
        obs, _, term, trunc, info = env.step(agent.act(obs))
        assert info["cost_velocity"] == 0.0
        if term or trunc:
            break
    env.close()


@pytest.mark.parametrize(
    "cfg",
    [SMCConfig(), SMCConfig(disturbance_bound=3.0), SMCConfig(velocity_barrier=False), SMCConfig(position_filter=0.0)],
    ids=["default", "disturbance", "no-barrier", "no-filter"],
)
def test_compiled_tick_equals_the_numpy_law(cfg: SMCConfig) -> None:
    """The compiled kernel and tick_reference: the same torque, sliding variable, gain and counters,
    tick by tick along a sequence of states (the position filter carries state across ticks), near
    the reference (unsaturated) and far from it (saturated), with a speed zone around the tool."""
    from cadp_gym.robot import fr3
    from cadp_gym.safety.limits import SafetyLimits, SpeedLimitZone

    zone = SpeedLimitZone(center=np.array([0.5, 0.0, 0.4]), half_extents=np.array([0.3, 0.4, 0.3]), v_max=0.3)
    limits = SafetyLimits(speed_zones=(zone,))
    compiled, reference = SlidingModeController(cfg, limits), SlidingModeController(cfg, limits)
    rng = np.random.default_rng(3)
    q = np.array(fr3.Q_HOME, dtype=np.float64)
    for k in range(400):
        far = k % 4 == 0
        q = np.clip(q + rng.normal(0, 0.01, 7), fr3.Q_MIN, fr3.Q_MAX)
        qd = rng.normal(0, 1.0 if far else 0.1, 7)
        q_ref = q + rng.normal(0, 0.1 if far else 0.002, 7)
        qd_ref, qdd_ref = rng.normal(0, 0.1, 7), rng.normal(0, 5.0 if far else 0.5, 7)
        t1 = compiled(0.0, q, qd, q_ref, qd_ref, qdd_ref)
        t2 = reference.tick_reference(0.0, q, qd, q_ref, qd_ref, qdd_ref)
        np.testing.assert_allclose(t1, t2, rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(compiled.sigma, reference.sigma, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(compiled.gain, reference.gain, rtol=1e-12)
    assert compiled.saturated == reference.saturated and 0 < compiled.saturated < 400
    assert compiled.barrier_active == reference.barrier_active
    if cfg.velocity_barrier:
        assert compiled.barrier_active > 0
