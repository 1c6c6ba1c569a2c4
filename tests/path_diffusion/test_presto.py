"""PRESTO on the path diffusion backbone: the loss terms are what their formulas say (collision hinge
positive through an obstacle and zero far from it, the straight line the least smoothness for its
ends, the TCP distance zero for the demonstration) and differentiable; a stage-2 run with PRESTO's
loss trains and records its loss; the post-hoc optimiser keeps the ends and the joint box and
never lowers the clearance on average; the baseline config, preset and the registered method."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import cadp_gym  # noqa: F401  (registers the ids)
from cadp_gym.robot.kinematics import tcp_position
from cadp_gym.safety.barriers import Barriers
from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.keyconfig import encode_scene
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel
from cadp_gym.scene import Obstacle, Scene
from policies.diffusion.losses import BarrierBank
from policies.expert.dataset import BUNDLED_ROOT
from policies.path_diffusion import PathDiffusionPolicy
from policies.path_diffusion.baselines import BaselineConfig, GuidanceConfig
from policies.path_diffusion.presto import (
    OptimiserConfig,
    PrestoOptimiser,
    PrestoWeights,
    collision_hinge,
    fk_distance,
    presto_loss,
    scene_clearance,
    second_differences,
    smoothness,
    tcp_path,
)
from policies.path_diffusion.representation import smooth_paths, straight_line
from policies.path_diffusion.train import main as train_main

from .conftest import cluttered_goal_problems

Q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])


@pytest.fixture(scope="module", autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _blocked() -> tuple[Scene, Scene]:
    """A scene with a 5 cm sphere at the TCP of ``Q`` (no table) and one with it 2 m above."""
    p = tcp_position(Q[None])[0]
    near = Scene([Obstacle("sphere", p, [0.05, 0.0, 0.0])], table_height=None)
    far = Scene([Obstacle("sphere", p + np.array([0.0, 0.0, 2.0]), [0.05, 0.0, 0.0])], table_height=None)
    return near, far


def _line(a: np.ndarray, b: np.ndarray, m: int = 9) -> torch.Tensor:
    return torch.as_tensor(straight_line(a, b, m), dtype=torch.float32)[None]


# ------------------------------------------------------------------ (a) the loss terms
def test_collision_term_is_positive_through_an_obstacle_and_zero_far_from_it() -> None:
    near, far = _blocked()
    lim = SafetyLimits()
    bank = BarrierBank([far, near], limits=lim)
    line = _line(Q - 0.2, Q + 0.2)  # through the sphere
    s = scene_clearance(bank, line.repeat(2, 1, 1), torch.tensor([1, 0]))  # (2, M - 2)
    # the clearance is the numpy barriers' SDF less delta_safe (the independent reference)
    for k, scene in ((0, near), (1, far)):
        ref = Barriers(RobotModel.fr3(), ObstacleField(scene), lim).sdf(line[0, 1:-1].double().numpy(), 0.0)[0]
        np.testing.assert_allclose(s[k].numpy(), ref - lim.delta_safe, atol=1e-5)
    c = collision_hinge(s, 0.01)
    assert float(c[0]) > 0 and float(c[1]) == 0.0
    expected = (np.maximum(0.0, 0.01 - s[0].numpy()) ** 2).sum()
    assert float(c[0]) == pytest.approx(expected, rel=1e-6)


def test_the_straight_line_has_the_least_smoothness_for_its_ends() -> None:
    a, b, m = Q - 0.3, Q + 0.5, 50
    line = torch.as_tensor(straight_line(a, b, m))[None]
    least = float(np.sum((b - a) ** 2)) / (m - 1) ** 2  # Cauchy-Schwarz
    assert float(smoothness(line)[0]) == pytest.approx(least, rel=1e-12)  # no excess
    assert float(second_differences(line)[0]) == pytest.approx(0.0, abs=1e-24)
    g = torch.Generator().manual_seed(0)
    bent = line.repeat(8, 1, 1)
    bent[:, 1:-1] += 0.01 * torch.randn(8, m - 2, 7, generator=g, dtype=torch.float64)
    assert bool((smoothness(bent) > least).all()) and bool((second_differences(bent) > 0).all())


def test_fk_term_is_zero_for_the_demonstration_and_the_tcp_distance_otherwise() -> None:
    kin = BarrierBank([_blocked()[0]]).barriers(0)
    demo = _line(Q - 0.2, Q + 0.3)
    assert float(fk_distance(kin, demo, demo)[0]) == 0.0
    other = demo.clone()
    other[:, 1:-1] += 0.05
    ref = tcp_position(other[0, 1:-1].double().numpy()) - tcp_position(demo[0, 1:-1].double().numpy())
    assert float(fk_distance(kin, other, demo)[0]) == pytest.approx(float((ref**2).sum(-1).mean()), rel=1e-4)
    np.testing.assert_allclose(tcp_path(kin, demo)[0].numpy(), tcp_position(demo[0].double().numpy()), atol=1e-5)


def test_presto_loss_is_the_weighted_sum_of_its_terms_and_its_gradient_reaches_the_path() -> None:
    near, far = _blocked()
    bank = BarrierBank([far, near])
    demo = torch.cat([_line(Q - 0.2, Q + 0.2), _line(Q - 0.3, Q - 0.1)])  # (2, 9, 7)
    paths = (demo + 0.02 * torch.randn(demo.shape, generator=torch.Generator().manual_seed(1))).requires_grad_(True)
    mse = torch.tensor([0.3, 0.1], requires_grad=True)
    w = PrestoWeights()
    t = presto_loss(mse, paths, demo, torch.tensor([1, 0]), bank, w)
    assert t.masked == 2 and min(float(t.collision.detach()), float(t.smoothness.detach()), float(t.fk.detach())) > 0
    expected = w.denoise * t.denoise + w.collision * t.collision + w.smoothness * t.smoothness + w.fk * t.fk
    assert float(t.loss.detach()) == pytest.approx(float(expected.detach()), rel=1e-6)
    t.loss.backward()
    assert paths.grad is not None and mse.grad is not None
    assert bool(torch.isfinite(paths.grad).all()) and float(paths.grad[:, 1:-1].abs().sum()) > 0
    assert torch.equal(mse.grad, torch.full((2,), w.denoise / 2))
    # the unmasked samples count as zero in each auxiliary term's mean over the batch
    with torch.no_grad():
        none = presto_loss(mse, paths, demo, torch.tensor([1, 0]), bank, w, torch.tensor([False, False]))
        first = presto_loss(mse, paths, demo, torch.tensor([1, 0]), bank, w, torch.tensor([True, False]))
        alone = presto_loss(mse[:1], paths[:1], demo[:1], torch.tensor([1]), bank, w)
    assert none.masked == 0 and float(none.loss) == pytest.approx(float(mse.detach().mean()))
    assert float(first.collision) == pytest.approx(float(alone.collision) / 2, rel=1e-6)
    with pytest.raises(ValueError, match="paths and demo"):
        presto_loss(mse, paths, demo[:, :5], torch.tensor([1, 0]), bank, w)


@pytest.mark.parametrize(
    "kwargs",
    [{"collision": -0.1}, {"fk": float("nan")}, {"margin": True}, {"min_alpha_bar": 1.5},
     {"min_alpha_bar": -0.1}, {"episodes_per_batch": 0}, {"episodes_per_batch": 2.0}],
)  # fmt: skip
def test_presto_weights_reject_bad_values(kwargs: dict[str, Any]) -> None:
    with pytest.raises(ValueError, match="PrestoWeights"):
        PrestoWeights(**kwargs)


def test_presto_weights_are_prestos() -> None:
    w = PrestoWeights()
    assert (w.denoise, w.collision, w.smoothness, w.fk, w.margin) == (1.0, 0.05, 0.005, 0.1, 0.01)


# ------------------------------------------------------------------ (b) training
def _train(out: Path, *extra: str) -> dict[str, Any]:
    args = ["--out", str(out), "--minari", "cadp/cluttered-expert-small-v0", "--minari-root", str(BUNDLED_ROOT),
            "--steps", "6", "--batch-size", "16", "--warmup", "2", "--width", "32", "--depth", "1",
            "--log-every", "2", "--no-progress", "--no-key-configurations", "--threads", "1", *extra]  # fmt: skip
    assert train_main(args) == 0
    training: dict[str, Any] = json.loads((out / "policy.json").read_text())["training"]
    return training


def test_stage_two_trains_with_the_presto_loss_and_records_it(tmp_path: Path) -> None:
    tr = _train(tmp_path / "p", "--stage2-from", "2", "--stage2-loss", "presto")
    assert tr["step"] == 6 and tr["stage2_from"] == 2
    assert tr["stage2_loss"] == "presto" and not tr["cbf_loss"]
    assert tr["presto_weights"] == dataclasses.asdict(PrestoWeights())
    assert [row[0] for row in tr["presto_terms"]] == [4, 6]  # [step, denoise, collision, smoothness, fk]
    assert all(len(row) == 5 and all(np.isfinite(row)) and min(row[1:]) >= 0 for row in tr["presto_terms"])
    assert "violations" not in tr  # Eq. 7's statistic belongs to the CADP loss
    # the same loss goes on; another loss on a run whose stage 2 began is refused
    _train(tmp_path / "p", "--stage2-from", "2", "--stage2-loss", "presto", "--steps", "7")
    with pytest.raises(SystemExit, match="presto loss, not cadp"):
        _train(tmp_path / "p", "--stage2-from", "2", "--steps", "8")


def test_no_cbf_loss_is_the_standard_stage_two_loss(tmp_path: Path) -> None:
    tr = _train(tmp_path / "s", "--stage2-from", "4", "--no-cbf-loss", "--steps", "5")
    assert tr["stage2_loss"] == "standard" and not tr["cbf_loss"] and "presto_terms" not in tr
    assert _train(tmp_path / "c", "--steps", "2")["stage2_loss"] == "cadp"  # the default
    with pytest.raises(SystemExit):
        _train(tmp_path / "x", "--stage2-from", "2", "--no-cbf-loss", "--stage2-loss", "presto")


# ------------------------------------------------------------------ (c) the post-hoc optimiser
def test_optimiser_pushes_a_line_out_of_an_obstacle_and_keeps_the_ends_and_the_joint_box() -> None:
    near, _ = _blocked()
    lim = SafetyLimits()
    opt = PrestoOptimiser(near, lim)
    line = straight_line(Q - 0.2, Q + 0.2, 50)[None]
    out = opt.optimise(line)
    np.testing.assert_array_equal(out[:, [0, -1]], line[:, [0, -1]])
    before = opt.clearance(torch.as_tensor(line)).min()
    after = opt.clearance(torch.as_tensor(out)).min()
    assert float(before) < 0 and float(after) > float(before) + 0.01
    assert float(opt.cost(torch.as_tensor(out))[0]) < float(opt.cost(torch.as_tensor(line))[0])
    # a path outside the joint box comes back inside it; with K = 0 that is all
    wide = line.copy()
    wide[0, 10:20, 3] = lim.q_max[3] + 0.3
    clamped = PrestoOptimiser(near, lim, OptimiserConfig(iterations=0)).optimise(wide)
    assert np.all(clamped[0, 1:-1] <= lim.q_max - lim.joint_margin) and np.all(clamped[0, 1:-1] >= lim.q_min)
    assert np.array_equal(clamped[0, 20:], wide[0, 20:])
    with pytest.raises(ValueError, match=r"\(B, M, 7\)"):
        opt.optimise(line[0])


def _least_clearance(paths: np.ndarray, bar: Barriers, lim: SafetyLimits) -> np.ndarray:
    """``(N, M, 7)`` -> the smallest ``SDF - delta_safe`` of each path's interior points ``(N,)``."""
    sdf = bar.sdf(paths[:, 1:-1].reshape(-1, 7), 0.0)[0].reshape(len(paths), -1)
    return sdf.min(axis=1) - lim.delta_safe


def test_optimiser_never_lowers_the_clearance_on_average_over_seeds(cadp: PathDiffusionPolicy) -> None:
    """Cluttered seeds 0-5: the kept CADP policy's four smoothed samples and the straight line to
    the goal configuration. The smallest clearance ``SDF - delta_safe`` (the numpy barriers) of each
    path's interior rises on average, and the cost of each path does not rise."""
    gains = []
    for seed, p in enumerate(cluttered_goal_problems(range(6))):
        obs, lim, q, qg, bar = p.obs, p.limits, p.q, p.qg, p.barriers
        assert cadp.keys is not None
        paths = cadp.sample_paths(q, qg, obs["goal"], 4, encode_scene(cadp.keys, bar, 0.0).sdf, obs["obstacles"],
                                  obs["obstacle_mask"], generator=torch.Generator().manual_seed(seed))  # fmt: skip
        paths = np.concatenate([smooth_paths(paths, 10), straight_line(q, qg, 50)[None]])  # (5, M, 7)
        opt = PrestoOptimiser(p.scene, lim, model=p.model)
        out = opt.optimise(paths)
        np.testing.assert_array_equal(out[:, [0, -1]], paths[:, [0, -1]])
        assert np.all((out >= lim.q_min + lim.joint_margin) & (out <= lim.q_max - lim.joint_margin))
        start = np.concatenate([paths[:, :1], np.clip(paths[:, 1:-1], lim.q_min, lim.q_max), paths[:, -1:]], axis=1)
        assert bool((opt.cost(torch.as_tensor(out)) <= opt.cost(torch.as_tensor(start)) + 1e-12).all())

        gains.append(_least_clearance(out, bar, lim) - _least_clearance(paths, bar, lim))
    g = np.concatenate(gains)
    assert g.mean() > 0.01  # m: measurably higher on average
    assert g.min() > -0.01  # and no path much lower


@pytest.mark.parametrize(
    "kwargs",
    [{"iterations": -1}, {"iterations": 2.0}, {"step": 0.0}, {"step": float("inf")}, {"margin": -0.01},
     {"smoothness": -1.0}, {"step": 1.25, "smoothness": 0.05}],
)  # fmt: skip
def test_optimiser_config_rejects_bad_values(kwargs: dict[str, Any]) -> None:
    with pytest.raises(ValueError, match="OptimiserConfig"):
        OptimiserConfig(**kwargs)


# ------------------------------------------------------------------ (d) the baseline and the method
def test_baseline_config_presto_preset_labels_and_validation() -> None:
    c = BaselineConfig.preset("presto")
    assert c == BaselineConfig(optimise=OptimiserConfig()) and c.label == "PRESTO"
    assert c.filter is None and c.guidance is None and c.n_samples == 1
    assert BaselineConfig(optimise=OptimiserConfig(), filter="sequential").label == "PRESTO+CBF"
    assert BaselineConfig(optimise=OptimiserConfig(), guidance=GuidanceConfig()).label == "CoDiG+PRESTO"
    for bad in ({"step": 0.5}, True, OptimiserConfig):
        with pytest.raises(ValueError, match=r"BaselineConfig\.optimise"):
            BaselineConfig(optimise=bad)  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        PrestoOptimiser(_blocked()[0], SafetyLimits(), {"step": 0.5})  # type: ignore[arg-type]


def test_presto_method_runs_two_short_episodes_on_the_cadp_weights() -> None:
    from benchmarks.methods import METHODS, build, missing_weights
    from benchmarks.paper.records import run_episodes

    m = METHODS["presto"]
    assert (m.label, m.agent, m.weights, m.executor) == ("PRESTO", "baseline", "presto", "nominal")
    assert dict(m.paper) == {"II": "PRESTO [5]", "IV": "PRESTO"}
    weights = "cadp" if missing_weights(m) else None  # its own weights are not kept yet
    recs = run_episodes("presto", "CADP-Cluttered-v0", [0, 1], max_steps=2, weights=weights)
    assert [r["seed"] for r in recs] == [0, 1]
    assert all(r["steps"] == 2 and r["plans"] >= 1 and r["sample_ms"] > 0 for r in recs)
    env, agent = build("presto", "CADP-Cluttered-v0", weights="cadp")
    obs, info = env.reset(seed=0)
    agent.reset(obs, info)
    assert agent.baseline == BaselineConfig.preset("presto")
    rec = agent.records[0]
    assert set(rec.timings_ms) == {"sample", "optimise", "retime"} and rec.timings_ms["optimise"] > 0
    plan = agent.plan(obs)
    np.testing.assert_array_equal(plan[0], obs["qpos"])
    np.testing.assert_allclose(plan[-1], agent.goal_configuration, atol=1e-9)
    env.close()


def test_the_optimiser_benchmark_runs_short(tmp_path: Path) -> None:
    from benchmarks.presto_optimiser import main as bench

    out = tmp_path / "rows.json"
    args = ["--seeds", "1", "--samples", "1", "--steps", "0.5", "--smoothness", "0.05", "--iterations", "0,2"]
    assert bench([*args, "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(r["step"], r["smoothness"], r["iterations"]) for r in rows] == [(0.5, 0.05, 0), (0.5, 0.05, 2)]
    assert all(np.isfinite(r["gain_cm"]) and r["ms_per_path"] > 0 for r in rows)
