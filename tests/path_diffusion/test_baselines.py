"""The paper's diffusion baselines on the path diffusion backbone: the vanilla agent executes one
retimed sample to the goal configuration at rest, the sequential CBF filter never lowers the
configuration barrier of the plan it is given, CoDiG's guidance raises the smallest barrier of the
kept policy's paths from the same noise (and is exactly the classifier-guidance gradient), and the
configs reject bad values."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from numpy.typing import ArrayLike

import cadp_gym  # noqa: F401  (registers the ids)
from cadp_gym.safety.barriers import Barriers
from cadp_gym.safety.keyconfig import encode_scene
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.sequential import SequentialVerifier
from policies.base import Planner
from policies.path_diffusion import PathDiffusionPolicy, StraightLinePaths
from policies.path_diffusion.baselines import BaselineConfig, BaselinePathAgent, GuidanceConfig, PathGuidance
from policies.path_diffusion.policy import SamplingGuidance

from .conftest import cluttered_goal_problems


class _Spy:
    """A :class:`~policies.path_diffusion.policy.PathSampler` that records each call's ``n`` and
    ``guidance`` and hands it to ``inner``."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.keys = inner.keys
        self.calls: list[tuple[int, object]] = []

    def sample_paths(self, q_start: ArrayLike, q_goal: ArrayLike, goal: ArrayLike, n: int, *a: Any, **kw: Any) -> Any:
        self.calls.append((n, kw.get("guidance")))
        return self.inner.sample_paths(q_start, q_goal, goal, n, *a, **kw)


def _config_barrier(verifier: SequentialVerifier, plan: np.ndarray, qd0: np.ndarray) -> float:
    """The smallest collision or joint barrier of ``plan`` ``(T, 7)`` at the env's period."""
    b = verifier.verify(plan, 0.1, qd0=qd0).barriers
    return float(np.minimum(b["collision"], b["joint"]).min())


# ------------------------------------------------------------------ (a) Vanilla Diffusion
def test_vanilla_plans_one_sample_to_the_goal_configuration_at_rest(cadp: PathDiffusionPolicy) -> None:
    env = gym.make("CADP-Cluttered-v0", action_mode="chunk")
    obs, info = env.reset(seed=0)
    spy = _Spy(cadp)
    agent = BaselinePathAgent(spy, env, BaselineConfig())
    assert isinstance(agent, Planner) and agent.baseline.label == "Vanilla Diffusion"
    agent.reset(obs, info)
    plan, qg = agent.plan(obs), agent.goal_configuration
    assert qg is not None
    assert spy.calls == [(1, None)]  # one sample, unguided
    rec = agent.records[0]
    assert (rec.reason, rec.chosen, rec.executed) == ("reset", 0, "candidate")
    assert not rec.verified and not rec.projected
    assert set(rec.timings_ms) == {"sample", "retime"} and rec.waypoints == len(plan)
    np.testing.assert_array_equal(plan[0], obs["qpos"])
    np.testing.assert_allclose(plan[-1], qg, atol=1e-9)
    np.testing.assert_array_equal(plan[-1], plan[-2])  # held: at rest at the goal configuration
    for _ in range(2):  # the parent's act and re-planning triggers, unchanged
        obs, *_ = env.step(agent.act(obs))
    assert len(spy.calls) == len(agent.records)
    env.close()


def test_codig_agent_samples_with_the_scene_guidance(cadp: PathDiffusionPolicy) -> None:
    env = gym.make("CADP-Cluttered-v0", action_mode="chunk")
    obs, info = env.reset(seed=1)
    spy = _Spy(cadp)
    agent = BaselinePathAgent(spy, env, BaselineConfig.preset("codig"))
    agent.reset(obs, info)
    ((n, guidance),) = spy.calls
    assert n == 1 and isinstance(guidance, PathGuidance) and isinstance(guidance, SamplingGuidance)
    assert guidance.config == GuidanceConfig() and agent.baseline.label == "CoDiG"
    assert agent.records[0].executed == "candidate" and set(agent.records[0].timings_ms) == {"sample", "retime"}
    env.close()


# ------------------------------------------------------------------ (b) Diffusion+CBF
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sequential_filter_does_not_lower_the_barrier_of_a_line_through_an_obstacle(seed: int) -> None:
    """Cluttered seeds 0-2: the straight line to the goal configuration cuts an obstacle; the
    filter's plan (projected per waypoint, time-scaled, re-sampled at the env's period) has a
    collision/joint barrier no lower, in the filter's own exact distances; with ``resample=False``
    the stretched output is not executed and the plan is the unfiltered one."""
    env = gym.make("CADP-Cluttered-v0", action_mode="chunk")
    obs, info = env.reset(seed=seed)
    raw = BaselinePathAgent(StraightLinePaths(), env, BaselineConfig())
    raw.reset(obs, info)
    filt = BaselinePathAgent(StraightLinePaths(), env, BaselineConfig.preset("diffusion_cbf"))
    filt.reset(obs, info)
    verifier = SequentialVerifier(env.unwrapped.scene, limits=raw.limits, model=raw.model)  # type: ignore[attr-defined]
    before = _config_barrier(verifier, raw.plan(obs), obs["qvel"])
    after = _config_barrier(verifier, filt.plan(obs), obs["qvel"])
    assert before < 0  # the premise: the unfiltered plan cuts an obstacle
    assert after >= before
    rec, qg = filt.records[0], filt.goal_configuration
    assert qg is not None and filt.baseline.label == "Diffusion+CBF"
    assert rec.executed == "filtered" and rec.projected and set(rec.timings_ms) == {"sample", "retime", "filter"}
    assert rec.verified == (after >= 0)
    plan = filt.plan(obs)
    np.testing.assert_array_equal(plan[0], obs["qpos"])
    np.testing.assert_allclose(plan[-1], qg, atol=1e-9)
    np.testing.assert_array_equal(plan[-1], plan[-2])
    kept = BaselinePathAgent(StraightLinePaths(), env, BaselineConfig(filter="sequential", resample=False))
    kept.reset(obs, info)
    assert kept._scene is not None
    dt = float(env.unwrapped.config.dt)  # type: ignore[attr-defined]
    own = SequentialVerifier(kept._scene, limits=kept.limits, model=kept.model)
    stretched = abs(float(own.enforce(raw.plan(obs), dt, qd0=obs["qvel"], fallback=False).dt[0]) - dt) >= 1e-12
    if stretched:  # not executed without re-sampling: the plan is the unfiltered one
        assert kept.records[0].executed == "candidate" and not kept.records[0].verified
        np.testing.assert_array_equal(kept.plan(obs), raw.plan(obs))
    else:
        assert kept.records[0].executed == "filtered"
    env.close()


# ------------------------------------------------------------------ (c) CoDiG's guidance
@dataclass
class Problem:
    """One sampling problem: start and goal configuration ``(7,)``, goal ``(3,)``, key SDFs
    ``(K,)``, obstacle rows and mask, four paths' noise ``(4, (M-2)*7)``, the scene's guidance and
    numpy barriers."""

    q: np.ndarray
    qg: np.ndarray
    goal: np.ndarray
    key_sdf: np.ndarray
    obstacles: np.ndarray
    mask: np.ndarray
    noise: np.ndarray
    guidance: PathGuidance
    barriers: Barriers
    limits: SafetyLimits

    def sample(self, policy: PathDiffusionPolicy, guidance: SamplingGuidance | None = None) -> np.ndarray:
        """``(4, M, 7)`` from the problem's noise."""
        return policy.sample_paths(
            self.q, self.qg, self.goal, 4, self.key_sdf, self.obstacles, self.mask, noise=self.noise, guidance=guidance
        )


@pytest.fixture(scope="module")
def problems(cadp: PathDiffusionPolicy) -> list[Problem]:
    """Cluttered seeds 0-5, the goal configuration by the agent's IK."""
    assert cadp.keys is not None
    return [
        Problem(
            p.q,
            p.qg,
            p.obs["goal"],
            encode_scene(cadp.keys, p.barriers, 0.0).sdf,
            p.obs["obstacles"],
            p.obs["obstacle_mask"],
            np.random.default_rng(seed).normal(size=(4, cadp.config.interior_dim)),
            PathGuidance(p.scene, p.limits, GuidanceConfig(), p.model),
            p.barriers,
            p.limits,
        )
        for seed, p in enumerate(cluttered_goal_problems(range(6)))
    ]


def _point_barriers(paths: np.ndarray, bar: Barriers, lim: SafetyLimits) -> np.ndarray:
    """``(N, M, 7)`` -> ``min(SDF - delta_safe, joint barrier)`` at each path's interior points
    ``(N, M - 2)``, by the numpy barriers (the torch twin's independent reference)."""
    inner = paths[:, 1:-1]
    sdf = bar.sdf(inner.reshape(-1, 7), 0.0)[0].reshape(inner.shape[:2]) - lim.delta_safe
    joint = np.minimum(inner - lim.q_min, lim.q_max - inner).min(axis=-1) - lim.joint_margin
    return np.minimum(sdf, joint)


def test_guidance_raises_the_smallest_barrier(cadp: PathDiffusionPolicy, problems: list[Problem]) -> None:
    gains, moves = [], []
    for p in problems:
        plain = p.sample(cadp)
        bare = cadp.sample_paths(p.q, p.qg, p.goal, 4, p.key_sdf, p.obstacles, p.mask, noise=p.noise)
        np.testing.assert_array_equal(bare, plain)  # guidance=None: as without the argument
        guided = p.sample(cadp, guidance=p.guidance)
        np.testing.assert_array_equal(guided[:, 0], plain[:, 0])  # both ends stay pinned
        np.testing.assert_allclose(guided[:, -1], plain[:, -1], atol=1e-12)
        b0 = _point_barriers(plain, p.barriers, p.limits).min(axis=1)
        b1 = _point_barriers(guided, p.barriers, p.limits).min(axis=1)
        gains.append(float(b1.mean() - b0.mean()))
        moves.append(float(np.abs(guided - plain).max(axis=(1, 2)).mean()))
    assert np.mean(gains) > 0.005  # m: measurably higher on average
    assert np.mean(moves) < 0.5  # rad: the path is steered, not thrown away


class _ZeroCost:
    """A guidance whose cost is 0 everywhere (its gradient exactly 0)."""

    scale = 1.0
    last_steps = 10

    def cost(self, paths: torch.Tensor) -> torch.Tensor:
        return 0.0 * paths.sum(dim=(1, 2))


def test_zero_gradient_guidance_is_the_unguided_sampler(cadp: PathDiffusionPolicy, problems: list[Problem]) -> None:
    p = problems[0]
    np.testing.assert_array_equal(p.sample(cadp, guidance=_ZeroCost()), p.sample(cadp))


def test_guidance_term_is_the_classifier_gradient(cadp: PathDiffusionPolicy, problems: list[Problem]) -> None:
    r"""``guidance_term`` = :math:`s \sqrt{1 - \bar\alpha_t}\,\nabla_{x_t} c` with :math:`\epsilon`
    held: against central differences of :math:`c(\hat P(\hat x_0(x_t)))` along random directions."""
    p = problems[1]
    g, q, qg = p.guidance, p.q, p.qg
    qs_t, qg_t = torch.as_tensor(q[None]).repeat(2, 1), torch.as_tensor(qg[None]).repeat(2, 1)
    gen = torch.Generator().manual_seed(0)
    x = 0.5 * torch.randn(2, cadp.config.interior_dim, generator=gen, dtype=torch.float64)
    eps = 0.5 * torch.randn(2, cadp.config.interior_dim, generator=gen, dtype=torch.float64)
    t = cadp.ddim.timesteps[-2]
    abar = float(cadp.ddim.alphas_cumprod[int(t)])

    def cost(xt: torch.Tensor) -> float:
        x0 = (xt - (1 - abar) ** 0.5 * eps) / abar**0.5
        return float(g.cost(cadp.residual_paths(x0, qs_t, qg_t)).sum())

    term = cadp.guidance_term(x, eps, t, qs_t, qg_t, g)
    assert float(cost(x)) > 0  # the premise: some point below the margin
    for _ in range(3):
        v = torch.randn(x.shape, generator=gen, dtype=torch.float64)
        h = 1e-6
        fd = (cost(x + h * v) - cost(x - h * v)) / (2 * h)
        expected = g.scale * (1 - abar) ** 0.5 * fd
        assert float((term * v).sum()) == pytest.approx(expected, rel=1e-4, abs=1e-9)


def test_path_guidance_cost_is_the_squared_shortfall_below_the_margin(problems: list[Problem]) -> None:
    p = problems[0]
    g = p.guidance
    paths = np.linspace(p.q, p.qg, 50)[None]  # (1, 50, 7): the straight line
    b = g.barrier(torch.as_tensor(paths)).numpy()
    assert b.min() < g.config.margin  # the premise: the line comes close to an obstacle
    np.testing.assert_allclose(b, _point_barriers(paths, p.barriers, p.limits), atol=1e-6)
    expected = (np.maximum(0.0, g.config.margin - b[0]) ** 2).sum()
    assert float(g.cost(torch.as_tensor(paths))[0]) == pytest.approx(expected, rel=1e-12)


# ------------------------------------------------------------------ (d) configs
@pytest.mark.parametrize(
    "kwargs",
    [
        {"filter": "batch"},
        {"filter": "Sequential"},
        {"guidance": 1.0},
        {"guidance": {"scale": 1.0}},
        {"resample": 1},
        {"n_samples": 0},
        {"n_samples": 1.0},
        {"n_samples": True},
        {"smoothing": 0},
        {"tracking_tolerance": 0.0},
        {"tracking_tolerance": float("nan")},
        {"replan_every": 0},
        {"seed": 0.5},
    ],
)
def test_baseline_config_rejects_bad_values(kwargs: dict[str, Any]) -> None:
    with pytest.raises(ValueError, match="BaselineConfig"):
        BaselineConfig(**kwargs)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"scale": 0.0},
        {"scale": -1.0},
        {"scale": float("inf")},
        {"scale": True},
        {"last_steps": 0},
        {"last_steps": 2.0},
        {"margin": -0.01},
        {"margin": float("nan")},
    ],
)
def test_guidance_config_rejects_bad_values(kwargs: dict[str, Any]) -> None:
    with pytest.raises(ValueError, match="GuidanceConfig"):
        GuidanceConfig(**kwargs)


def test_presets_and_labels() -> None:
    assert BaselineConfig.preset("vanilla") == BaselineConfig()
    assert BaselineConfig.preset("diffusion_cbf").filter == "sequential"
    assert BaselineConfig.preset("codig").guidance == GuidanceConfig()
    assert BaselineConfig(filter="sequential", guidance=GuidanceConfig()).label == "CoDiG+CBF"
    a = BaselineConfig(replan_every=5, seed=3).agent_config()
    assert (a.n_samples, a.replan_every, a.seed, a.smoothing) == (1, 5, 3, 10)
    with pytest.raises(ValueError, match="unknown baseline"):
        BaselineConfig.preset("cadp")  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        BaselinePathAgent(StraightLinePaths(), None, object())  # type: ignore[arg-type]
