"""The path diffusion policy: the representation pins both ends, sampled paths start and end at the
given configurations, retimed plans respect the limits and end at rest, training resumes to the
same state as an uninterrupted run, checkpoints round-trip with typed errors, and the agent reads
the obstacles from the observation only."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import cadp_gym  # noqa: F401  (registers the ids)
from cadp_gym.envs.fr3_env import FR3Env
from cadp_gym.planning import RetimeConfig, retime_path
from cadp_gym.safety.barriers import Barriers, finite_differences
from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.limits import SafetyLimits
from policies.base import Planner
from policies.diffusion.errors import CheckpointCorruptError, CheckpointError
from policies.expert.dataset import BUNDLED_ROOT, load_demonstrations
from policies.path_diffusion import (
    AgentConfig,
    PathDiffusionAgent,
    PathDiffusionConfig,
    StraightLinePaths,
    load_checkpoint,
    save_checkpoint,
)
from policies.path_diffusion.agent import _in_joint_box, clip_to_joint_box, densify_paths
from policies.path_diffusion.data import build_samples, motion_end
from policies.path_diffusion.representation import from_residual, resample_path, straight_line, to_residual
from policies.path_diffusion.train import main as train_main

from .conftest import tiny_policy


@pytest.fixture(scope="module")
def demos():  # type: ignore[no-untyped-def]
    return load_demonstrations("cadp/cluttered-expert-small-v0", root=BUNDLED_ROOT)


# ------------------------------------------------------------------ representation
def test_resample_keeps_the_ends_and_spaces_evenly() -> None:
    # a straight path with uneven, repeated points -> even spacing along it
    w = np.array([0.0, 0.05, 0.05, 0.5, 0.9, 1.0, 1.0, 1.0])
    a, b = np.zeros(7), np.linspace(-1, 1, 7)
    p = resample_path(a + w[:, None] * (b - a), 50)
    assert p.shape == (50, 7)
    np.testing.assert_array_equal(p[0], a)
    np.testing.assert_array_equal(p[-1], b)
    np.testing.assert_allclose(p, straight_line(a, b, 50), atol=1e-12)
    # an L: every point on one of the two legs, equally far apart along them
    c = b.copy()
    c[0] += 2.0
    corner = resample_path(np.stack([a, b, c]), 21)
    u = (b - a) / np.linalg.norm(b - a)
    rel = corner - a
    on_first = np.linalg.norm(rel - (rel @ u)[:, None] * u, axis=1) < 1e-12
    on_second = np.all(np.abs(corner[:, 1:] - b[1:]) < 1e-12, axis=1)
    assert np.all(on_first | on_second)
    arc = np.where(on_second, np.linalg.norm(b - a) + np.abs(corner[:, 0] - b[0]), np.linalg.norm(corner - a, axis=1))
    np.testing.assert_allclose(np.diff(arc), arc[-1] / 20, atol=1e-12)
    np.testing.assert_array_equal(resample_path(np.stack([a, a]), 4), np.stack([a] * 4))


def test_residual_round_trip_pins_both_ends() -> None:
    rng = np.random.default_rng(1)
    qs, qg = rng.normal(size=7), rng.normal(size=7)
    r = rng.normal(size=(4, 48, 7))
    p = from_residual(r, qs, qg)
    assert p.shape == (4, 50, 7)
    np.testing.assert_array_equal(p[:, 0], np.broadcast_to(qs, (4, 7)))
    np.testing.assert_allclose(p[:, -1], np.broadcast_to(qg, (4, 7)), atol=1e-15)
    np.testing.assert_allclose(to_residual(p, qs, qg), r, atol=1e-12)
    np.testing.assert_allclose(from_residual(np.zeros((48, 7)), qs, qg), straight_line(qs, qg, 50))


def test_smoothing_keeps_the_ends_and_the_low_modes_and_removes_noise() -> None:
    from policies.path_diffusion.representation import smooth_paths

    rng = np.random.default_rng(2)
    qs, qg = rng.normal(size=7), rng.normal(size=7)
    s = np.linspace(0, 1, 50)[1:-1, None]
    low = 0.3 * np.sin(np.pi * s) + 0.1 * np.sin(3 * np.pi * s)  # (48, 1): two of the kept modes
    smooth = from_residual(np.repeat(low, 7, axis=1), qs, qg)
    noisy = smooth.copy()
    noisy[1:-1] += rng.normal(0, 0.01, (48, 7))
    out = smooth_paths(np.stack([smooth, noisy]), 10)
    np.testing.assert_allclose(out[0], smooth, atol=1e-12)  # in the span: unchanged
    np.testing.assert_array_equal(out[:, 0], np.stack([qs, qs]))
    np.testing.assert_allclose(out[:, -1], np.stack([qg, qg]), atol=1e-12)
    # white noise keeps about sqrt(10 / 48) of its RMS in 10 of 48 modes
    rms = lambda x: float(np.sqrt(np.mean(x**2)))  # noqa: E731
    assert rms(out[1] - smooth) < 0.6 * rms(noisy - smooth)
    with pytest.raises(ValueError):
        smooth_paths(smooth, 0)


def test_samples_from_demonstrations(demos) -> None:  # type: ignore[no-untyped-def]
    d = demos[0]
    end = motion_end(d.plan, d.goal_q)
    assert np.allclose(d.plan[end], d.goal_q, atol=1e-6) and not np.allclose(d.plan[end - 1], d.goal_q, atol=1e-6)
    s = build_samples([d], 50, None, "x", stride=2, progress=False)
    assert len(s) >= 2 and s.residual.shape[1:] == (48, 7)
    np.testing.assert_allclose(s.q_start[0], d.plan[0])
    # the first sample's path, rebuilt, is the demonstration's path resampled
    full = from_residual(s.residual[0].astype(np.float64), s.q_start[0], s.q_goal[0])
    ref = resample_path(np.concatenate([d.plan[: end + 1], d.goal_q[None]]), 50)
    np.testing.assert_allclose(full, ref, atol=1e-5)


# ------------------------------------------------------------------ sampling
def test_sampled_paths_start_and_end_at_the_given_configurations(demos) -> None:  # type: ignore[no-untyped-def]
    pol = tiny_policy(demos)
    d = demos[1]
    obs = d.observations
    kwargs = {"key_sdf": np.zeros(8), "obstacles": obs["obstacles"][0], "mask": obs["obstacle_mask"][0]}
    paths = pol.sample_paths(d.plan[0], d.goal_q, d.goal, 5, generator=torch.Generator().manual_seed(3), **kwargs)
    assert paths.shape == (5, 50, 7) and np.all(np.isfinite(paths))
    np.testing.assert_array_equal(paths[:, 0], np.broadcast_to(d.plan[0], (5, 7)))
    np.testing.assert_allclose(paths[:, -1], np.broadcast_to(d.goal_q, (5, 7)), atol=1e-12)
    noise = np.random.default_rng(0).normal(size=(5, 48 * 7))
    a = pol.sample_paths(d.plan[0], d.goal_q, d.goal, 5, noise=noise, **kwargs)
    b = pol.sample_paths(d.plan[0], d.goal_q, d.goal, 5, noise=noise, **kwargs)
    np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="key-configuration"):
        pol.sample_paths(d.plan[0], d.goal_q, d.goal, 2, obstacles=kwargs["obstacles"], mask=kwargs["mask"])
    with pytest.raises(ValueError, match="noise"):
        pol.sample_paths(d.plan[0], d.goal_q, d.goal, 2, noise=np.zeros((3, 4)), **kwargs)


def test_a_warm_start_runs_only_the_last_steps_from_the_given_path(demos) -> None:  # type: ignore[no-untyped-def]
    pol = tiny_policy(demos)
    d = demos[1]
    obs = d.observations
    kwargs = {"key_sdf": np.zeros(8), "obstacles": obs["obstacles"][0], "mask": obs["obstacle_mask"][0]}
    init = d.plan[: motion_end(d.plan, d.goal_q) + 1]
    calls: list[int] = []
    net = pol.sampler
    forward = net.forward
    net.forward = lambda *a, **k: calls.append(1) or forward(*a, **k)  # type: ignore[method-assign]
    paths = pol.sample_paths(d.plan[0], d.goal_q, d.goal, 4, init=init, init_steps=3, **kwargs)
    assert len(calls) == 3  # the last three DDIM steps, not all ten
    np.testing.assert_array_equal(paths[:, 0], np.broadcast_to(d.plan[0], (4, 7)))
    np.testing.assert_allclose(paths[:, -1], np.broadcast_to(d.goal_q, (4, 7)), atol=1e-12)
    # x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) z, x0 the init's own-line residual, normalised
    z = torch.zeros(1, 48 * 7)
    start, xt = pol.warm_start(init, z, 3)
    assert start == 7
    abar = float(pol.ddim.alphas_cumprod[int(pol.ddim.timesteps[7])])
    ref = resample_path(init, 50)
    x0 = pol.normalizers["residual"].normalize(to_residual(ref, ref[0], ref[-1])).reshape(1, -1)
    np.testing.assert_allclose(xt.numpy(), np.sqrt(abar) * x0, rtol=1e-5, atol=1e-6)
    for bad, match in (({"init_steps": 0}, "init_steps"), ({"init_steps": 11}, "init_steps"),
                       ({"init": init[:, :3]}, "init"), ({"init": np.full((5, 7), np.nan)}, "init")):  # fmt: skip
        with pytest.raises(ValueError, match=match):
            pol.sample_paths(d.plan[0], d.goal_q, d.goal, 2, **{"init": init, **bad}, **kwargs)


def test_a_warm_start_keeps_the_kept_policys_samples_near_the_given_path() -> None:
    """On the kept ``cadp`` weights, Cluttered seed 0: three warm-started steps from one of its own
    samples stay near it (the mode a re-plan keeps); ten steps from fresh noise spread wider."""
    from cadp_gym.safety.keyconfig import encode_scene
    from policies.path_diffusion.pretrained import load_policy

    from .conftest import cluttered_goal_problems

    pol = load_policy("cadp")
    (p,) = cluttered_goal_problems([0])
    assert pol.keys is not None
    kw = {"key_sdf": encode_scene(pol.keys, p.barriers, 0.0).sdf, "obstacles": p.obs["obstacles"],
          "mask": p.obs["obstacle_mask"]}  # fmt: skip
    g = torch.Generator().manual_seed(0)
    init = pol.sample_paths(p.q, p.qg, p.obs["goal"], 1, generator=g, **kw)[0]
    warm = pol.sample_paths(p.q, p.qg, p.obs["goal"], 16, init=init, init_steps=3, generator=g, **kw)
    cold = pol.sample_paths(p.q, p.qg, p.obs["goal"], 16, generator=g, **kw)
    dev_warm = np.median(np.abs(warm - init).max(axis=(1, 2)))
    dev_cold = np.median(np.abs(cold - init).max(axis=(1, 2)))
    assert dev_warm < 0.5 * dev_cold, (dev_warm, dev_cold)


def test_retimed_plans_respect_the_limits_and_end_at_rest(demos) -> None:  # type: ignore[no-untyped-def]
    lim = SafetyLimits()
    d = demos[2]
    path = resample_path(np.concatenate([d.plan, d.goal_q[None]]), 50)
    plan, duration = retime_path(path, lim, RetimeConfig())
    assert plan is not None and duration > 0
    np.testing.assert_array_equal(plan[0], path[0])
    np.testing.assert_array_equal(plan[-1], d.goal_q)
    held = np.concatenate([plan, plan[-1:]])
    qd, qdd = finite_differences(held[None], 0.1)
    assert np.linalg.norm(qd[0], axis=-1).max() <= lim.v_max + 1e-6
    assert np.all(np.abs(qd[0]) <= lim.qd_max + 1e-6)
    assert np.abs(qdd[0]).max() <= lim.a_max * 1.05  # the 10 Hz samples of a continuous bound
    # from a moving start: the first period moves at the velocity's component along the path
    u = (path[1] - path[0]) / np.linalg.norm(path[1] - path[0])
    moving, _ = retime_path(path, lim, RetimeConfig(), qd0=0.4 * u + 0.1 * np.roll(u, 1))
    assert moving is not None
    v_first = np.linalg.norm(moving[1] - moving[0]) / 0.1
    assert v_first > 2 * np.linalg.norm(plan[1] - plan[0]) / 0.1 and v_first < lim.v_max
    np.testing.assert_array_equal(moving[-1], d.goal_q)
    one, zero = retime_path(path[:1], lim)
    assert zero == 0.0 and one is not None and one.shape == (1, 7)
    with pytest.raises(ValueError):
        retime_path(np.full((3, 7), np.nan), lim)


@pytest.mark.parametrize("grid", [0.01, 0.02])  # the expert's TOPP-RA grid and the path agent's
@pytest.mark.parametrize("zone", [False, True])
def test_retimed_plans_are_within_their_speeds_as_the_env_executes_them(demos, zone: bool, grid: float) -> None:  # type: ignore[no-untyped-def]
    """TOPP-RA's trajectory sampled every period breaks its own speed bound by a few per cent in
    the env's cubic segments (central-difference velocities); the retimed plan does not, and
    costs little time for it (with a slow zone around the middle of the path as well)."""
    from cadp_gym.planning import retime as planner
    from cadp_gym.robot.kinematics import tcp_position
    from cadp_gym.safety.limits import SpeedLimitZone

    d = demos[2]
    path = resample_path(np.concatenate([d.plan, d.goal_q[None]]), 50)
    zones = (SpeedLimitZone(tuple(tcp_position(path[25])), (0.08, 0.08, 0.08), 0.3),) if zone else ()
    lim, cfg = SafetyLimits(speed_zones=zones), RetimeConfig(topp_grid_step=grid)
    raw, _ = planner.time_segments([path], lim, cfg)
    assert raw is not None
    before = planner.executed_speed_ratio(planner.sample_timed(raw, path, cfg.dt), lim, cfg)
    plan, duration = retime_path(path, lim, cfg)
    assert plan is not None
    assert before > 1.0  # what the check is for
    assert planner.executed_speed_ratio(plan, lim, cfg) <= 1.0
    assert len(plan) <= 1.05 * (raw.duration / cfg.dt + 1) + 1 and duration <= 1.05 * raw.duration
    np.testing.assert_array_equal(plan[-1], d.goal_q)
    # an arm moving far faster than the bound (a collision's kick, measured): no timing makes the
    # first sample slower, and the plan is not slowed for it (it once was, without end)
    kick = 14.0 * (path[1] - path[0]) / np.linalg.norm(path[1] - path[0])
    fast, _ = retime_path(path, lim, cfg, qd0=kick)
    plain, _ = retime_path(path, lim, cfg, qd0=0.5 * kick / 14.0)
    assert fast is not None and plain is not None and len(fast) <= 1.15 * len(plain) + 2


def test_densify_bounds_the_step() -> None:
    p = np.stack([straight_line(np.zeros(7), np.full(7, 0.3), 5)] * 2)
    dense = densify_paths(p, 0.05)
    assert np.linalg.norm(np.diff(dense, axis=1), axis=-1).max() <= 0.05 + 1e-12
    np.testing.assert_array_equal(dense[:, 0], p[:, 0])
    np.testing.assert_array_equal(dense[:, -1], p[:, -1])


# ------------------------------------------------------------------ training and checkpoints
def _train(out: Path, *extra: str) -> None:
    args = ["--out", str(out), "--minari", "cadp/cluttered-expert-small-v0", "--minari-root", str(BUNDLED_ROOT),
            "--steps", "6", "--batch-size", "16", "--warmup", "2", "--width", "32", "--depth", "1",
            "--log-every", "2", "--no-progress", "--no-key-configurations", *extra]  # fmt: skip
    assert train_main(args) == 0


def test_training_resumes_to_the_same_state(tmp_path: Path) -> None:
    _train(tmp_path / "a")
    _train(tmp_path / "b", "--stop-at", "3")
    assert json.loads((tmp_path / "b" / "policy.json").read_text())["training"]["step"] == 3
    _train(tmp_path / "b")
    a, ta, _ = load_checkpoint(tmp_path / "a")
    b, tb, _ = load_checkpoint(tmp_path / "b")
    assert ta["step"] == tb["step"] == 6
    for (k, x), (_, y) in zip(a.net.state_dict().items(), b.net.state_dict().items(), strict=True):
        assert torch.equal(x, y), k
    for (k, x), (_, y) in zip(a.ema.state_dict().items(), b.ema.state_dict().items(), strict=True):
        assert torch.equal(x, y), k
    assert ta["losses"] == tb["losses"]
    # from kept (inference-only) weights: the step count goes on, and the run resumes itself
    save_checkpoint(tmp_path / "kept", a, ta, inference_only=True)
    _train(tmp_path / "c", "--init-from", str(tmp_path / "kept"), "--steps", "8", "--stop-at", "7")
    _train(tmp_path / "c", "--steps", "8")
    assert load_checkpoint(tmp_path / "c")[1]["step"] == 8


def test_checkpoint_round_trip_and_errors(tmp_path: Path, demos) -> None:  # type: ignore[no-untyped-def]
    pol = tiny_policy(demos)
    save_checkpoint(tmp_path / "full", pol, {"step": 1})
    save_checkpoint(tmp_path / "small", pol, {"step": 1}, inference_only=True)
    full, tr, _ = load_checkpoint(tmp_path / "full")
    small, _, _ = load_checkpoint(tmp_path / "small")
    assert tr["step"] == 1 and not (tmp_path / "small" / "model.safetensors").exists()
    for (k, x), (_, y) in zip(pol.ema.state_dict().items(), full.ema.state_dict().items(), strict=True):
        assert torch.equal(x, y), k
    for (k, x), (_, y) in zip(pol.ema.state_dict().items(), small.ema.state_dict().items(), strict=True):
        assert torch.allclose(x.float(), y.float(), atol=1e-2, rtol=1e-3), k  # float16
    np.testing.assert_array_equal(small.keys.q, pol.keys.q)  # type: ignore[union-attr]
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path / "nothing")
    f = tmp_path / "small" / "ema.safetensors"
    f.write_bytes(f.read_bytes()[:-3] + b"xyz")
    with pytest.raises(CheckpointCorruptError):
        load_checkpoint(tmp_path / "small")


# ------------------------------------------------------------------ the agent
class _NoGroundTruth:
    """Makes ``FR3Env.scene`` raise while active: the agent must build its scene from the observation."""

    def __enter__(self) -> None:
        self.prop = FR3Env.scene
        FR3Env.scene = property(lambda self: (_ for _ in ()).throw(AssertionError("read env.scene")))  # type: ignore[assignment,method-assign]

    def __exit__(self, *exc: object) -> None:
        FR3Env.scene = self.prop  # type: ignore[method-assign]


def test_agent_plans_from_the_observation_to_the_goal_configuration_at_rest(demos) -> None:  # type: ignore[no-untyped-def]
    env = gym.make("CADP-Cluttered-v0", action_mode="chunk")
    obs, info = env.reset(seed=3)
    obs0 = dict(obs)
    agent = PathDiffusionAgent(tiny_policy(demos), env, AgentConfig(n_samples=4, batches=3))
    assert isinstance(agent, Planner)
    with _NoGroundTruth():
        agent.reset(obs, info)
        plan = agent.plan(obs)
        qg = agent.goal_configuration
        assert qg is not None
        np.testing.assert_array_equal(plan[0], obs["qpos"])
        for _ in range(3):
            obs, *_ = env.step(agent.act(obs))
    rec = agent.records[0]
    assert rec.reason == "reset" and 0 <= rec.valid <= 4
    if rec.executed == "candidate":
        np.testing.assert_allclose(plan[-1], qg, atol=1e-9)
        np.testing.assert_array_equal(plan[-1], plan[-2])  # held: at rest at the end
    else:  # an untrained network: nothing inside the limits, the agent holds still
        assert rec.executed == "hold" and np.all(plan == obs0["qpos"])
    env.close()


def test_straight_line_floor_through_the_agent() -> None:
    env = gym.make("CADP-Cluttered-v0", action_mode="chunk")
    obs, info = env.reset(seed=0)
    agent = PathDiffusionAgent(StraightLinePaths(), env, AgentConfig(n_samples=2, path_projection=0))
    agent.reset(obs, info)
    plan = agent.plan(obs)
    qg = agent.goal_configuration
    assert qg is not None
    np.testing.assert_allclose(plan[-1], qg, atol=1e-9)
    # the straight line's waypoints lie on the segment from the start to the goal configuration
    d = qg - plan[0]
    w = (plan - plan[0]) @ d / (d @ d)
    np.testing.assert_allclose(plan, plan[0] + w[:, None] * d, atol=1e-6)
    with pytest.raises(TypeError):
        PathDiffusionAgent(object(), env)  # type: ignore[arg-type]
    env.close()


def test_a_blocked_line_is_projected_as_a_path_and_still_ends_at_the_goal_configuration() -> None:
    """Cluttered seed 1: the straight line to the goal configuration hits an obstacle, so no
    candidate passes the screening; the path projection makes it pass (ends held), and its plan
    verifies and ends at rest at the goal configuration."""
    env = gym.make("CADP-Cluttered-v0", action_mode="chunk")
    obs, info = env.reset(seed=1)
    raw = PathDiffusionAgent(StraightLinePaths(), env, AgentConfig(n_samples=2, path_projection=0))
    raw.reset(obs, info)
    assert raw.records[0].valid == 0 and raw.records[0].path_projected == 0  # the premise
    agent = PathDiffusionAgent(StraightLinePaths(), env, AgentConfig(n_samples=2))
    agent.reset(obs, info)
    rec, plan, qg = agent.records[0], agent.plan(obs), agent.goal_configuration
    assert qg is not None
    assert rec.valid == 0 and rec.path_projected >= 1 and rec.chosen_path_projected
    assert rec.verified and rec.executed == "candidate" and rec.margin >= 0
    np.testing.assert_array_equal(plan[0], obs["qpos"])
    np.testing.assert_allclose(plan[-1], qg, atol=1e-9)
    np.testing.assert_array_equal(plan[-1], plan[-2])
    assert "project_paths" in rec.timings_ms
    env.close()


def test_a_projected_path_that_cuts_an_obstacle_between_its_points_is_not_taken() -> None:
    """Cluttered seed 0: the projection clears every point of the straight line, but a stretched
    segment still cuts an obstacle between two points; the agent's dense re-screen rejects it."""
    from cadp_gym.safety import BatchVerifier
    from policies.path_diffusion.agent import _PATH_PROJECTION

    env = gym.make("CADP-Cluttered-v0", action_mode="chunk")
    obs, info = env.reset(seed=0)
    agent = PathDiffusionAgent(StraightLinePaths(), env, AgentConfig(n_samples=2))
    agent.reset(obs, info)
    qg, lim = agent.goal_configuration, agent.limits
    assert qg is not None
    verifier = BatchVerifier(env.unwrapped.scene, limits=lim, model=agent.model)
    res = verifier.project_paths(densify_paths(np.linspace(obs["qpos"], qg, 50)[None], 0.02), settings=_PATH_PROJECTION)
    dense = densify_paths(res.q, 0.02)[0]
    assert res.ok[0] and float(verifier.barriers.sdf(dense, 0.0)[0].min()) < lim.delta_safe  # the premise
    assert agent.records[0].valid == 0 and agent.records[0].path_projected == 0
    env.close()


class _Bulged:
    """A sampler of the straight joint line bulged by ``amplitudes`` (rad, joint 1): one candidate
    each, in that order, each longer the larger its bulge."""

    keys = None

    def __init__(self, amplitudes: list[float]) -> None:
        self.amplitudes = amplitudes

    def sample_paths(self, q_start, q_goal, goal, n, *args, **kwargs):  # type: ignore[no-untyped-def]
        line = np.linspace(np.asarray(q_start, np.float64), np.asarray(q_goal, np.float64), 50)
        bump = np.sin(np.linspace(0.0, np.pi, 50))
        out = np.repeat(line[None], len(self.amplitudes), axis=0)
        out[:, :, 1] += np.asarray(self.amplitudes)[:, None] * bump[None]
        return out


def test_the_path_projection_skips_candidates_longer_than_a_projected_one_that_passed(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """Where no candidate passes the screening, the best by margin are projected one QP each,
    the shortest first; one at least as long as a projected path that passed is not projected (a
    projection does not shorten a path). Cluttered seed 1: the line and its bulges all hit an
    obstacle; the projection is replaced by one that passes every path as it is, or refuses the
    line."""
    env = gym.make("CADP-Cluttered-v0", action_mode="chunk")
    obs, info = env.reset(seed=1)
    amplitudes = [0.1, 0.0, 0.05]
    for refused, expected in ((False, [0.0]), (True, [0.0, 0.05])):
        config = AgentConfig(n_samples=3, batches=1, path_projection=3)
        agent = PathDiffusionAgent(_Bulged(amplitudes), env, config)  # type: ignore[arg-type]
        calls: list[float] = []

        def fake(path, verifier, barriers, _calls=calls, _refused=refused):  # type: ignore[no-untyped-def]
            amp = float(np.max(np.abs(path[:, 1] - np.linspace(path[0, 1], path[-1, 1], len(path)))))
            _calls.append(round(amp, 3))
            return None if (_refused and amp < 1e-9) else (path, 0.01)

        monkeypatch.setattr(agent, "_project_path", fake)
        agent.reset(obs, info)
        rec = agent.records[0]
        assert rec.valid == 0, "the premise: no bulge clears the obstacle"
        assert calls == expected, refused
        assert rec.path_projected == 1 and rec.chosen_path_projected
        assert amplitudes[rec.chosen] == expected[-1]
    env.close()


def test_only_screened_candidates_are_retimed_where_there_are_any() -> None:
    """Step 3 retimes the valid candidates (up to ``retime_tries``) and never an invalid one
    beside them; where none is valid, only the best one (for step 4's projection)."""
    env = gym.make("CADP-Cluttered-v0", action_mode="chunk")
    obs, info = env.reset(seed=3)
    agent = PathDiffusionAgent(StraightLinePaths(), env, AgentConfig(n_samples=1, retime_tries=3))
    agent.reset(obs, info)
    qg = agent.goal_configuration
    assert qg is not None
    line = np.linspace(obs["qpos"], qg, 50)
    paths = [line, line.copy(), line.copy(), line.copy()]
    inside = np.ones(4, bool)
    pcfg = RetimeConfig(dt=float(env.unwrapped.config.dt))
    some = np.array([False, True, False, True])
    assert [i for i, _ in agent._timed(paths, [0, 1, 2, 3], inside, some, obs, pcfg)] == [1, 3]
    none = np.zeros(4, bool)
    assert [i for i, _ in agent._timed(paths, [2, 0, 1, 3], inside, none, obs, pcfg)] == [2]
    env.close()


def test_a_warm_up_plan_leaves_the_agent_as_constructed() -> None:
    env = gym.make("CADP-Cluttered-v0", action_mode="chunk")
    obs, info = env.reset(seed=2)
    fresh = PathDiffusionAgent(StraightLinePaths(), env, AgentConfig(n_samples=2))
    fresh.reset(obs, info)
    warmed = PathDiffusionAgent(StraightLinePaths(), env, AgentConfig(n_samples=2))
    other, _ = env.reset(seed=5)
    assert warmed.warm_up(other) > 0
    assert warmed.records == [] and warmed.goal_configuration is None
    with pytest.raises(RuntimeError, match="reset"):
        warmed.act(other)
    warmed.reset(obs, info)
    np.testing.assert_array_equal(warmed.plan(obs), fresh.plan(obs))
    assert len(warmed.records) == 1 and warmed.records[0].chosen == fresh.records[0].chosen
    env.close()


def test_time_selection_ranks_a_path_through_a_speed_zone_behind() -> None:
    """``selection="time"``: a path's time at the velocity-norm limits counts its segments in a
    speed zone at the zone's limit; without a zone it is the joint-space length over ``v_max``."""
    env = gym.make("CADP-NarrowPassage-v0", action_mode="chunk")
    obs, info = env.reset(seed=0)
    agent = PathDiffusionAgent(StraightLinePaths(), env, AgentConfig(n_samples=1, selection="time"))
    agent.reset(obs, info)
    qg = agent.goal_configuration
    assert qg is not None
    lim = agent.limits
    path = np.linspace(obs["qpos"], qg, 50)  # ends at the goal behind the wall, inside the slot's zone
    length = agent._path_time(path, None)
    assert length == pytest.approx(float(np.linalg.norm(qg - obs["qpos"])))
    assert agent._path_time(path, lim.replace(speed_zones=())) == pytest.approx(length / lim.v_max)
    assert agent._path_time(path, lim) > length / lim.v_max * 1.05  # its last part at 0.3 rad/s
    assert agent.records[0].chosen == 0
    env.close()


def test_a_long_shortest_path_asks_for_another_batch() -> None:
    """``long_path``: while the shortest valid candidate is longer than it, and than ``long_ratio``
    times the straight distance to the goal configuration, another batch (up to ``batches``)."""
    env = gym.make("CADP-Cluttered-v0", action_mode="chunk")
    obs, info = env.reset(seed=3)
    short = PathDiffusionAgent(StraightLinePaths(), env, AgentConfig(n_samples=2, batches=3))
    short.reset(obs, info)
    assert short.records[0].valid > 0 and short.records[0].sampled == 2  # the premise: the line is valid
    for ratio, sampled in ((None, 6), (0.5, 6), (1.5, 2)):  # the line is as long as the distance (ratio 1)
        eager = PathDiffusionAgent(
            StraightLinePaths(), env, AgentConfig(n_samples=2, batches=3, long_path=0.0, long_ratio=ratio)
        )
        eager.reset(obs, info)
        assert eager.records[0].sampled == sampled, ratio
    env.close()


def test_duration_selection_verifies_the_fastest_retimed_candidate_first() -> None:
    env = gym.make("CADP-Cluttered-v0", action_mode="chunk")
    obs, info = env.reset(seed=3)
    agent = PathDiffusionAgent(StraightLinePaths(), env, AgentConfig(n_samples=1, selection="duration"))
    agent.reset(obs, info)
    qg = agent.goal_configuration
    assert qg is not None
    line = np.linspace(obs["qpos"], qg, 50)
    zigzag = line + 0.05 * np.sin(np.linspace(0, 20 * np.pi, 50))[:, None]  # ends kept: sin(0) = sin(20 pi) = 0
    zigzag[-1] = qg
    ok = np.ones(2, bool)
    pcfg = RetimeConfig(dt=float(env.unwrapped.config.dt))
    got = list(agent._timed([zigzag, line], [0, 1], ok, ok, obs, pcfg))
    assert [i for i, _ in got] == [1, 0] and len(got[0][1]) < len(got[1][1])
    lazy = PathDiffusionAgent(StraightLinePaths(), env, AgentConfig(n_samples=1))
    assert [i for i, _ in lazy._timed([zigzag, line], [0, 1], ok, ok, obs, pcfg)] == [0, 1]
    env.close()


def test_the_joint_margin_keeps_the_goal_configuration_and_the_plans_off_the_limits() -> None:
    env = gym.make("CADP-NarrowPassage-v0", action_mode="chunk")
    obs, info = env.reset(seed=0)
    assert env.unwrapped.safety_limits.joint_margin < 0.03  # the premise
    agent = PathDiffusionAgent(StraightLinePaths(), env, AgentConfig(n_samples=1, joint_margin=0.03))
    agent.reset(obs, info)
    lim, qg = agent.limits, agent.goal_configuration
    assert lim.joint_margin == 0.03 and qg is not None
    assert np.all(qg >= lim.q_min + 0.03) and np.all(qg <= lim.q_max - 0.03)
    near = np.linspace(obs["qpos"], qg, 50)
    near[20, 0] = lim.q_max[0] - 0.02  # 2 cm of joint 1 from its limit: inside the env's margin, not the agent's
    _, inside, _ = agent._screen(near[None], Barriers(agent.model, ObstacleField(agent._scene), lim))
    assert not inside[0]
    env.close()


def test_clipping_to_the_joint_box_moves_only_the_inner_waypoints_outside_it() -> None:
    lim = SafetyLimits()
    rng = np.random.default_rng(1)
    mid = 0.5 * (lim.q_min + lim.q_max)
    paths = mid + rng.normal(scale=0.6, size=(20, 30, 7)) * (lim.q_max - lim.q_min)
    paths[:, [0, -1]] = mid  # the ends inside, as the start and the goal configuration are
    paths[0, -1, 3] = lim.q_max[3] + 0.1  # an end outside stays where it is
    out = clip_to_joint_box(paths, lim)
    assert np.all(
        _in_joint_box(
            clip_to_joint_box(paths, lim, 0.01)[:, 1:-1], dataclasses.replace(lim, joint_margin=lim.joint_margin + 0.01)
        )
    )
    assert np.all(_in_joint_box(out[:, 1:-1], lim))  # every inner waypoint inside
    np.testing.assert_array_equal(out[:, [0, -1]], paths[:, [0, -1]])
    was_in = _in_joint_box(paths, lim)
    np.testing.assert_array_equal(out[was_in], paths[was_in])  # a coordinate inside is not moved
    assert np.all(_in_joint_box(densify_paths(out[1:], 0.02), lim))  # the box is convex: so are the segments
    # the nearest point of the box: no configuration inside it is closer
    near = np.clip(paths[:, 1:-1], lim.q_min + lim.joint_margin, lim.q_max - lim.joint_margin)
    np.testing.assert_array_equal(out[:, 1:-1], near)
    assert not np.shares_memory(out, paths)


class _OverJointFour(StraightLinePaths):
    """The straight line with a bump that takes joint 4 ``over`` rad past its upper limit less
    the 0.03 rad margin, mid-path."""

    def __init__(self, over: float) -> None:
        super().__init__()
        self.over = over

    def sample_paths(self, q_start, q_goal, goal, n, *args, **kwargs):  # type: ignore[no-untyped-def]
        paths = super().sample_paths(q_start, q_goal, goal, n)
        top = SafetyLimits().q_max[3] - 0.03 + self.over
        bump = np.sin(np.linspace(0.0, np.pi, paths.shape[1]))
        paths[:, :, 3] = np.maximum(paths[:, :, 3], top * bump + paths[:, :, 3] * (1.0 - bump))
        return paths


@pytest.mark.parametrize("clip", [0.005, None])
def test_a_sample_over_a_joint_limit_is_clipped_into_the_box_before_the_screening(clip: float | None) -> None:
    """The narrow passage's samples leave joint 4's box near its goal configuration; the agent
    clips them into it (``joint_clip``), so the screening judges them on their clearance."""
    env = gym.make("CADP-Cluttered-v0", action_mode="chunk")
    obs, info = env.reset(seed=0)
    agent = PathDiffusionAgent(_OverJointFour(0.05), env, AgentConfig(n_samples=2, batches=1, joint_clip=clip))
    agent.reset(obs, info)
    assert StraightLinePaths().sample_paths(obs["qpos"], agent.goal_configuration, obs["goal"], 1)[0, :, 3].max() < (
        agent.limits.q_max[3] - 0.1
    )  # the premise: the line itself is well inside joint 4's box
    rec = agent.records[-1]
    plan = agent.plan(obs)
    if clip is not None:
        assert rec.valid == 2 and rec.verified and not rec.projected  # the retimed plan verified as it is
        assert np.all(_in_joint_box(plan, agent.limits))
        bound = agent.limits.q_max[3] - agent.limits.joint_margin
        assert bound - clip - 2e-3 < plan[:, 3].max() < bound  # it runs along the bound, inside
    else:
        assert rec.valid == 0  # it fails the screening on the joint limit alone
    env.close()


def test_a_start_inside_the_agents_joint_margin_plans_under_the_envs() -> None:
    """A tracking error (or the wrapper) can leave the arm inside the agent's 0.03 rad margin but
    outside the env's: the re-plan then keeps the env's margin, instead of finding every candidate
    outside the limits and holding the arm for the rest of the episode."""
    env = gym.make("CADP-Cluttered-v0", action_mode="chunk")
    obs, info = env.reset(seed=0)
    agent = PathDiffusionAgent(StraightLinePaths(), env, AgentConfig(n_samples=1, joint_margin=0.03))
    agent.reset(obs, info)
    assert not agent.records[0].env_margin
    lim, env_lim = agent.limits, env.unwrapped.safety_limits
    q = np.array(obs["qpos"], dtype=np.float64)
    q[3] = lim.q_max[3] - 0.025  # 2.5 cm off joint 4's limit: inside the agent's margin, outside the env's
    assert lim.q_max[3] - env_lim.joint_margin > q[3] > lim.q_max[3] - lim.joint_margin  # the premise
    agent._make_plan({**obs, "qpos": q.astype(np.float32)}, "tracking")
    rec = agent.records[-1]
    assert rec.env_margin and rec.executed != "hold"
    np.testing.assert_allclose(agent.plan(obs)[-1], agent.goal_configuration, atol=1e-9)
    env.close()


def test_a_hold_is_retried_with_fresh_noise(monkeypatch) -> None:
    import policies.path_diffusion.agent as agent_module

    env = gym.make("CADP-Cluttered-v0", action_mode="chunk")
    obs, info = env.reset(seed=0)
    for retry, plans in ((3, 2), (None, 1)):
        agent = PathDiffusionAgent(StraightLinePaths(), env, AgentConfig(n_samples=1, hold_retry=retry))
        with monkeypatch.context() as m:
            m.setattr(agent_module, "retime_path", lambda *a, **k: (None, float("nan")))  # no timing found
            agent.reset(obs, info)
        assert agent.records[-1].executed == "hold"
        for _ in range(5):
            agent.act(obs)
        assert len(agent.records) == plans
        if retry is not None:
            assert agent.records[1].reason == "retry" and agent.records[1].decision == retry
            assert agent.records[1].executed != "hold"
    with pytest.raises(ValueError, match="hold_retry"):
        AgentConfig(hold_retry=0)
    env.close()


def test_a_replan_is_warm_started_from_the_rest_of_the_plan() -> None:
    env = gym.make("CADP-Cluttered-v0", action_mode="chunk")
    obs, info = env.reset(seed=0)

    class Recording(StraightLinePaths):
        def __init__(self) -> None:
            super().__init__()
            self.calls: list[dict] = []  # type: ignore[type-arg]

        def sample_paths(self, *a, **k):  # type: ignore[no-untyped-def]
            self.calls.append(k)
            return super().sample_paths(*a, **k)

    for warm in (3, None):
        sampler = Recording()
        agent = PathDiffusionAgent(sampler, env, AgentConfig(n_samples=2, warm_steps=warm))
        agent.reset(obs, info)
        for _ in range(4):
            agent.act(obs)
        rest = agent.plan(obs)
        n_reset = len(sampler.calls)
        agent._make_plan(obs, "tracking")
        reset_call, replan_call = sampler.calls[0], sampler.calls[n_reset]  # the re-plan's first batch
        assert all(k["init"] is None for k in sampler.calls[n_reset + 1 :])  # its later batches: from noise
        assert reset_call["init"] is None and not agent.records[0].warm
        assert agent.records[-1].warm == (warm is not None) and agent.records[-1].cpu_ms > 0
        if warm is None:
            assert replan_call["init"] is None
            continue
        assert replan_call["init_steps"] == 3
        init = replan_call["init"]
        np.testing.assert_allclose(init[0], obs["qpos"], atol=1e-6)  # from where the arm is
        np.testing.assert_array_equal(init[1:], rest)  # along the rest of the plan
    with pytest.raises(ValueError, match="warm_steps"):
        AgentConfig(warm_steps=0)
    env.close()


def test_an_obstacle_on_the_goal_configuration_makes_the_agent_solve_the_goal_again() -> None:
    """An obstacle that appears on the kept goal configuration's elbow (the dynamic scenario's
    appearing obstacles can): the re-plan solves the goal IK again, clear of it, same goal."""
    env = gym.make("CADP-Cluttered-v0", action_mode="chunk")
    obs, info = env.reset(seed=3)
    agent = PathDiffusionAgent(StraightLinePaths(), env, AgentConfig(n_samples=1))
    agent.reset(obs, info)
    qg = agent.goal_configuration
    assert qg is not None
    elbow = agent.model.frames(qg[None])[0, 4, :3, 3]  # the origin of link 4
    free = int(np.flatnonzero(~obs["obstacle_mask"].astype(bool))[0])
    rows, mask = np.array(obs["obstacles"]), np.array(obs["obstacle_mask"])
    rows[free] = 0.0
    rows[free, 1], rows[free, 4:7], rows[free, 7], rows[free, 11:14] = 1.0, elbow, 1.0, 0.06  # a sphere, r 6 cm
    mask[free] = 1
    seen = {**obs, "obstacles": rows, "obstacle_mask": mask}
    assert agent._replan_reason(seen) == "goal"
    new = agent.goal_configuration
    assert new is not None and not np.allclose(new, qg)
    np.testing.assert_allclose(agent.model.tcp(agent.model.frames(new[None]))[0], obs["goal"], atol=0.01)
    assert agent._scene is not None
    assert not agent._goal_blocked(Barriers(agent.model, ObstacleField(agent._scene), agent.limits))
    env.close()


def test_config_validation() -> None:
    with pytest.raises(ValueError):
        PathDiffusionConfig(support_points=2)
    with pytest.raises(ValueError):
        PathDiffusionConfig(num_inference_steps=0)
    with pytest.raises(ValueError):
        AgentConfig(n_samples=0)
    with pytest.raises(ValueError):
        AgentConfig(selection="best")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        AgentConfig(batches=0)
    with pytest.raises(ValueError):
        AgentConfig(path_projection=-1)
    with pytest.raises(ValueError, match="long_path"):
        AgentConfig(long_path=float("nan"))
    with pytest.raises(ValueError, match="joint_margin"):
        AgentConfig(joint_margin=-0.1)
    with pytest.raises(ValueError, match="long_ratio"):
        AgentConfig(long_ratio=-1.0)
    with pytest.raises(ValueError, match="topp_grid_step"):
        AgentConfig(topp_grid_step=0.0)
    for bad in (-0.001, float("nan"), True, 0.2):
        with pytest.raises(ValueError, match="joint_clip"):
            AgentConfig(joint_clip=bad)
    c = PathDiffusionConfig(width=64)
    assert PathDiffusionConfig.from_dict(c.to_dict()) == c


# ------------------------------------------------------------------ stage 2
def test_path_barrier_is_negative_through_an_obstacle_and_its_gradient_pushes_out() -> None:
    from cadp_gym.robot.kinematics import tcp_position
    from cadp_gym.scene import Obstacle, Scene
    from policies.path_diffusion.cbf_loss import PathBarriers

    q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
    p = tcp_position(q[None])[0]
    scene = Scene([Obstacle("sphere", p, [0.05, 0.0, 0.0])], table_height=None)
    line = torch.as_tensor(straight_line(q - 0.2, q + 0.2, 9), dtype=torch.float32)[None].requires_grad_(True)
    far = torch.as_tensor(straight_line(q - 0.2, q - 0.1, 9), dtype=torch.float32)[None]
    pb = PathBarriers([Scene([Obstacle("sphere", p + np.array([0.0, 0.0, 2.0]), [0.05, 0, 0])], None), scene])
    b = pb.path_barrier(line, torch.tensor([1]))
    assert float(b.detach()) < 0
    assert float(pb.path_barrier(far, torch.tensor([0]))) > 0
    (torch.relu(-b) ** 2).sum().backward()
    assert line.grad is not None and float(line.grad[0, 1:-1].abs().sum()) > 0
    assert float(line.grad[0, [0, -1]].abs().sum()) == 0  # the pinned ends do not count


def test_stage_two_trains_with_the_cbf_loss(tmp_path: Path) -> None:
    _train(tmp_path / "s2", "--stage2-from", "2")
    tr = json.loads((tmp_path / "s2" / "policy.json").read_text())["training"]
    assert tr["step"] == 6 and tr["stage2_from"] == 2 and tr["cbf_loss"]
    assert [k for k, _ in tr["violations"]] == [4, 6]  # the masked samples' violation rate, logged
    assert all(0.0 <= v <= 1.0 for _, v in tr["violations"])


def test_benchmark_runs_the_floor(tmp_path: Path) -> None:
    from benchmarks.path_policy import main as bench

    assert (
        bench(["straight", "--env", "CADP-Cluttered-v0", "--episodes", "2", "--chunk", "1", "--out", str(tmp_path)])
        == 0
    )
    rows = json.loads((tmp_path / "results.json").read_text())["rows"]
    assert [(r["env"], r["mode"], r["episodes"]) for r in rows] == [
        ("CADP-Cluttered-v0", "nominal", 2),
        ("CADP-Cluttered-v0", "wrapped", 2),
    ]
    assert rows[1]["safety"] == 1.0  # wrapped: no violation
    assert all(0 <= r["success"] <= 1 and r["plans_per_episode"] >= 1 for r in rows)
    assert "| straight | CADP-Cluttered-v0 | wrapped | 2 |" in (tmp_path / "results.md").read_text()
    # resumed: a chunk recorded is not run again (its records kept), one missing is
    log = tmp_path / "episodes.jsonl"
    lines = log.read_text().splitlines()
    assert len(lines) == 4
    log.write_text("\n".join(lines[:3]) + "\n")
    args = ["straight", "--env", "CADP-Cluttered-v0", "--episodes", "2", "--chunk", "1", "--out", str(tmp_path)]
    assert bench(args) == 0
    again = log.read_text().splitlines()
    assert again[:3] == lines[:3] and len(again) == 4
    assert json.loads((tmp_path / "results.json").read_text())["rows"][0]["episodes"] == 2
    assert bench([*args, "--n-samples", "3"]) == 0  # other settings: their own episodes
    assert len(log.read_text().splitlines()) == 8


def test_benchmark_runs_the_obstacle_fault_rows(tmp_path: Path) -> None:
    """``--obstacle-faults``: one wrapped row per matching fault of ``benchmarks.wrapper_safety``
    in the dynamic scenario, each keyed by its env settings and obstacle model, and the contacts
    table; it sets those itself, so ``--env-kwargs`` beside it is refused."""
    from benchmarks.path_policy import main as bench

    out = str(tmp_path)
    args = ["straight", "--obstacle-faults", "--fault-match", "decisions late", "--episodes", "1", "--out", out]
    assert bench(args) == 0
    rows = json.loads((tmp_path / "results.json").read_text())["rows"]
    assert [(r["env"], r["mode"], r["fault"]) for r in rows] == [
        ("CADP-DynamicObstacle-v0", "wrapped", "observations 2 decisions late (allowed for: latency 0.2)")
    ]
    records = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    settings = json.loads(records[0]["settings"])
    assert settings["env_kwargs"] == {"fault_obstacle_latency": 2} and settings["obstacles"] == {"latency": 0.2}
    md = (tmp_path / "results.md").read_text()
    assert "Contacts judged (obstacle faults)" in md and "| straight | observations 2 decisions late" in md
    with pytest.raises(SystemExit):
        bench([*args, "--env-kwargs", '{"mover_behavior": "turn"}'])
    with pytest.raises(SystemExit):
        bench(["straight", "--obstacle-faults", "--fault-match", "no such fault", "--out", str(tmp_path)])


def test_the_lazy_screening_decides_as_the_dense_one() -> None:
    """Step 2 with the dense SDF only where it can matter: every margin an upper bound of the
    dense one, exact for the paths that pass (the same valid set), and after the refinement the
    best ``path_projection`` failing paths and the best one inside the joint limits exact, in the
    dense order (what steps 2-3 project and retime)."""
    env = gym.make("CADP-Cluttered-v0", action_mode="chunk")
    obs, info = env.reset(seed=3)
    agent = PathDiffusionAgent(StraightLinePaths(), env, AgentConfig(n_samples=1))
    agent.reset(obs, info)
    bar = Barriers(agent.model, ObstacleField(agent._scene), agent.limits)
    rng = np.random.default_rng(0)
    qg = agent.goal_configuration
    base = np.linspace(obs["qpos"], qg, 30)
    bump = np.sin(np.linspace(0.0, np.pi, 30))[None, :, None]
    paths = base[None] + bump * rng.normal(scale=0.2, size=(40, 1, 7))  # some clear, most not
    paths[0] = base
    paths[1, 12, 0] = agent.limits.q_max[0]  # one outside the joint box
    m0, in0, _ = agent._screen(paths, bar)
    m1, in1, exact = agent._screen(paths, bar, lazy=True)
    ok0, ok1 = (m0 >= 0) & in0, (m1 >= 0) & in1
    assert np.array_equal(in0, in1) and np.array_equal(ok0, ok1) and np.all(m1 >= m0)
    np.testing.assert_array_equal(m1[exact], m0[exact])
    m1[ok1] = -1.0  # as where no path passes: refine over all
    m0[ok0] = -1.0
    exact[ok1] = True
    agent._refine(list(densify_paths(paths, agent.config.densify)), m1, in1, exact, bar)
    o0 = agent._order(-m0, m0, np.zeros(40, bool))
    o1 = agent._order(-m1, m1, np.zeros(40, bool))
    k = agent.config.path_projection
    assert o1[:k] == o0[:k] and np.array_equal(m1[o1[:k]], m0[o0[:k]])
    assert next(j for j in o1 if in1[j]) == next(j for j in o0 if in0[j])
    assert 0 < ok0.sum() < 40 and exact.sum() < 40, (ok0.sum(), exact.sum())  # some pass; some bounds enough
    env.close()


def test_the_budget_benchmark_runs_each_budget_and_draws_the_figure(tmp_path: Path) -> None:
    """``benchmarks.budget``: one path_policy run per budget N (N candidates, one batch a plan), a
    table row per policy, execution and N, and the figure; run again, nothing is run twice."""
    from benchmarks import budget

    args = ["straight", "--budgets", "1", "2", "--episodes", "1", "--env", "CADP-Cluttered-v0", "--modes", "wrapped",
            "--out", str(tmp_path)]  # fmt: skip
    assert budget.main(args) == 0
    md = (tmp_path / "budget.md").read_text()
    assert md.count("| straight | wrapped |") == 2 and "| straight | wrapped | 1 | 1 |" in md
    assert (tmp_path / "budget.png").stat().st_size > 0
    rows = json.loads((tmp_path / "n2" / "results.json").read_text())["rows"]
    assert json.loads((tmp_path / "n2" / "results.json").read_text())["agent"]["n_samples"] == 2 and len(rows) == 1
    budget.main(args)  # resumed: the episodes are recorded
    assert len((tmp_path / "n1" / "episodes.jsonl").read_text().splitlines()) == 1
