"""Sampling (shapes, determinism with injected noise), the losses (a few steps lower the loss;
Eq. 7 = Eq. 3 with the barrier terms off; the differentiable barrier = the numpy one), training
and its resume, checkpoints (round trip, typed errors), the env adapter and the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import cadp_gym  # noqa: F401  (registers the ids)
from benchmarks import diffusion_quality
from cadp_gym.safety.barriers import Barriers
from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel
from cadp_gym.scene import Obstacle, Scene
from policies.base import Planner, Policy
from policies.diffusion import (
    CheckpointCorruptError,
    CheckpointError,
    CheckpointMismatchError,
    DiffusionAgent,
    DiffusionPolicy,
    TrainingWindows,
    load_checkpoint,
    save_checkpoint,
)
from policies.diffusion.losses import BarrierBank, adapt_weights, cadp_loss
from policies.diffusion.processing import observation_of
from policies.diffusion.train import Trainer, TrainState, compute_loss, main, prepare, to_batch

from .conftest import TINY


def _obs(policy: DiffusionPolicy, windows: TrainingWindows, i: int = 0) -> dict[str, np.ndarray]:
    return observation_of(windows.conditions[i])  # type: ignore[return-value]


def test_predict_shapes_and_determinism_with_fixed_noise(policy: DiffusionPolicy, windows: TrainingWindows) -> None:
    noise = torch.randn(TINY.sequence_length, 7, generator=torch.Generator().manual_seed(1))
    a = policy.predict_action_chunk(_obs(policy, windows), noise=noise)
    b = policy.predict_action_chunk(_obs(policy, windows), noise=noise.clone())
    assert a.shape == (50, 7) and a.dtype == np.float64 and np.all(np.isfinite(a))
    np.testing.assert_array_equal(a, b)
    c = policy.predict_action_chunk(_obs(policy, windows), noise=noise + 1.0)
    assert not np.array_equal(a, c)
    np.testing.assert_array_equal(a[0], windows.conditions[0, :7])  # anchor_start: the plan starts at q
    raw = policy.copy()
    raw.config = policy.config.replace(anchor_start=False)
    r = raw.predict_action_chunk(_obs(policy, windows), noise=noise)
    np.testing.assert_allclose(a - a[0], r - r[0], atol=1e-12)  # anchoring shifts the plan, nothing else
    # the ranges per joint (pooled: (1, 7)) or per joint and waypoint ((H, 7))
    # (a feature constant in training, as waypoint 0 of a relative plan, spans [low, low + 2])
    lo, span = (v.reshape(-1, 7) for v in (policy.processor.trajectory.low, policy.processor.trajectory.scale))
    hi = lo + span
    x = r - windows.conditions[0, :7]  # the relative plan frame: offsets from the start
    assert np.all(x >= lo - 1e-6 * span - 1e-9) and np.all(x <= hi + 1e-6 * span + 1e-9)  # DDIM clips to [-1, 1]
    with pytest.raises(ValueError, match="noise"):
        policy.predict_action_chunk(_obs(policy, windows), noise=torch.zeros(TINY.sequence_length + 2, 7))
    with pytest.raises(ValueError, match="key_sdf"):
        policy.predict_action_chunk({k: v for k, v in _obs(policy, windows).items() if k != "key_sdf"})


def test_generator_seed_reproduces_plans(policy: DiffusionPolicy, windows: TrainingWindows) -> None:
    policy.generator.manual_seed(5)
    a = policy.predict_action_chunk(_obs(policy, windows, 3))
    policy.generator.manual_seed(5)
    np.testing.assert_array_equal(a, policy.predict_action_chunk(_obs(policy, windows, 3)))


def test_a_few_steps_lower_the_loss(policy: DiffusionPolicy, windows: TrainingWindows) -> None:
    data = to_batch(windows, policy.processor, TINY)
    fixed = data.select(torch.arange(0, len(data), 3))

    def loss() -> float:
        with torch.no_grad():
            return float(compute_loss(policy, fixed, 1, (0.0, 0.0), None, torch.Generator().manual_seed(0)).loss)

    before = loss()
    tr = Trainer(policy, data, None, seed=0)
    for _ in range(3):
        tr.epoch()
    assert loss() < 0.7 * before
    assert tr.state.step == 3 * tr.steps_per_epoch and len(tr.state.history) == 3


def test_cadp_loss_is_the_standard_loss_with_the_barrier_terms_off(
    policy: DiffusionPolicy, windows: TrainingWindows
) -> None:
    data = to_batch(windows, policy.processor, TINY)
    batch = data.select(torch.arange(16))
    bank = BarrierBank(windows.scenes, TINY)
    std = compute_loss(policy, batch, 1, (0.1, 0.05), bank, torch.Generator().manual_seed(3))
    off = compute_loss(policy, batch, 2, (0.0, 0.0), bank, torch.Generator().manual_seed(3))
    torch.testing.assert_close(std.loss, off.loss, rtol=0, atol=0)
    on = compute_loss(policy, batch, 2, (0.1, 0.05), bank, torch.Generator().manual_seed(3))
    torch.testing.assert_close(on.standard, std.standard, rtol=0, atol=0)
    assert on.loss.item() > std.loss.item()  # e^{-B/gamma} > 0 on the masked samples
    assert bool(on.mask.any()) and torch.isfinite(on.barrier[on.mask]).all()
    on.loss.backward()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in policy.net.parameters())
    ablated = compute_loss(
        DiffusionPolicy(
            TINY.replace(use_cbf_loss=False), policy.processor, policy.keys, "x", policy.net, policy.ema
        ),
        batch, 2, (0.1, 0.05), bank, torch.Generator().manual_seed(3),
    )  # fmt: skip
    torch.testing.assert_close(ablated.loss, std.loss, rtol=0, atol=0)
    mse = torch.rand(5)
    terms = cadp_loss(mse, torch.randn(5), torch.ones(5, dtype=torch.bool), 0.0, 0.0, 0.05, 100.0)
    torch.testing.assert_close(terms.loss, mse.mean())


def test_weighting_and_penalty_follow_eq7() -> None:
    mse = torch.tensor([1.0, 1.0, 1.0])
    b = torch.tensor([0.5, 0.0, -0.1])
    t = cadp_loss(mse, b, torch.ones(3, dtype=torch.bool), 0.1, 0.05, 0.05, 1e9)
    w = torch.exp(-b / 0.05)
    torch.testing.assert_close(t.weighted, w.mean())
    torch.testing.assert_close(t.penalty, torch.tensor(0.01 / 3))
    assert float(cadp_loss(mse, b, torch.ones(3, dtype=torch.bool), 0.1, 0.0, 0.05, 2.0).weighted) <= 2.0
    up = adapt_weights((0.1, 0.05), (0.5, 0.0), 0.05, 0.5, (1e-3, 1.0))
    assert up[0] > 0.1 and up[1] < 0.05  # Eq. 20: above the target grows, below shrinks
    assert adapt_weights((0.0, 0.05), (1.0, 1.0), 0.05, 0.5, (1e-3, 1.0))[0] == 0.0


def test_differentiable_barrier_equals_the_numpy_barriers() -> None:
    scene = Scene([Obstacle("sphere", [0.45, 0.1, 0.4], [0.06, 0, 0], velocity=[0.0, -0.1, 0.0])])
    cfg = TINY.replace(cbf_barriers=("collision", "joint", "velocity"))  # Eq. 6's composite
    rng = np.random.default_rng(0)
    q = (
        np.array([0.0, 0.0, 0.0, -1.57, 0.0, 1.57, 0.78])
        + rng.normal(scale=0.2, size=(3, 1, 7)) * np.linspace(0, 1, cfg.horizon)[None, :, None]
    )
    t0 = np.array([0.0, 0.7, 2.0])
    bank = BarrierBank([scene], cfg, dtype=torch.float64)
    got = bank.composite(torch.tensor(q), np.zeros(3, dtype=np.intp), torch.tensor(t0), torch.zeros(3, 7))
    bar = Barriers(RobotModel.fr3(), ObstacleField(scene), SafetyLimits())
    want = []
    for i in range(3):
        vals = bar.evaluate(q[i : i + 1], cfg.dt, t0=float(t0[i]), qd0=np.zeros((1, 7))).values
        want.append(min(vals[n].min() for n in cfg.cbf_barriers))
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-9, atol=1e-9)


def test_checkpoint_round_trip(policy: DiffusionPolicy, windows: TrainingWindows, tmp_path: Path) -> None:
    data = to_batch(windows, policy.processor, TINY)
    tr = Trainer(policy, data, None, seed=0)
    tr.epoch()
    save_checkpoint(tmp_path / "ck", policy, tr.state.to_dict(), tr.optimizer_state())
    back, training, opt = load_checkpoint(tmp_path / "ck", with_optimizer=True)
    assert back.config == policy.config and back.dataset_id == policy.dataset_id
    assert back.keys is not None and policy.keys is not None
    np.testing.assert_array_equal(back.keys.q, policy.keys.q)
    assert TrainState.from_dict(training).step == tr.state.step and opt is not None
    noise = torch.randn(TINY.sequence_length, 7)
    np.testing.assert_array_equal(
        back.predict_action_chunk(_obs(policy, windows), noise),
        policy.predict_action_chunk(_obs(policy, windows), noise),
    )


def test_corrupted_or_mismatched_checkpoints_raise_typed_errors(policy: DiffusionPolicy, tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path / "nothing")
    d = save_checkpoint(tmp_path / "a", policy)
    raw = bytearray((d / "model.safetensors").read_bytes())
    raw[-5] ^= 0xFF
    (d / "model.safetensors").write_bytes(bytes(raw))
    with pytest.raises(CheckpointCorruptError, match="hash"):
        load_checkpoint(d)
    d = save_checkpoint(tmp_path / "b", policy)
    (d / "policy.json").write_text("{truncated")
    with pytest.raises(CheckpointCorruptError, match="JSON"):
        load_checkpoint(d)
    d = save_checkpoint(tmp_path / "c", policy)
    meta = json.loads((d / "policy.json").read_text())
    meta["config"]["hidden_dims"] = [8, 24]
    (d / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointMismatchError, match=r"shapes|fit"):
        load_checkpoint(d)
    meta["config"]["hidden_dims"] = [8, 16]
    meta["version"] = 99
    (d / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointMismatchError, match="version"):
        load_checkpoint(d)
    d = save_checkpoint(tmp_path / "e", policy)
    (d / "ema.safetensors").unlink()
    with pytest.raises(CheckpointError, match="missing"):
        load_checkpoint(d)


def test_resume_continues_the_same_run(demos: list, dataset_id: str) -> None:
    cfg = TINY.replace(stage1_epochs=1, stage2_epochs=1)
    p1, w = prepare(demos[:3], cfg, dataset_id, seed=0)
    p2 = p1.copy()
    data = to_batch(w, p1.processor, cfg)
    bank = BarrierBank(w.scenes, cfg)
    Trainer(p1, data, bank, seed=4).run(progress=False)
    t2 = Trainer(p2, data, bank, seed=4)
    t2.epoch()  # the whole of stage 1, then "stop"
    t3 = Trainer(
        p2, data, bank, seed=4, state=TrainState.from_dict(t2.state.to_dict()), optimizer_state=t2.optimizer_state()
    )
    t3.run(progress=False)
    for a, b in zip(p1.net.parameters(), p2.net.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert t3.state.stage == 2 and len(t3.state.history) == 2
    assert "violation_rate" in t3.state.history[-1]


def test_agent_acts_in_the_env(policy: DiffusionPolicy) -> None:
    env = gym.make("CADP-Cluttered-v0", action_mode="chunk")
    try:
        agent = DiffusionAgent(policy, env, seed=0)
        assert isinstance(agent, Policy) and isinstance(agent, Planner)
        obs, info = env.reset(seed=0)
        agent.reset(obs, info)
        a = agent.act(obs)
        assert a.shape == env.action_space.shape and env.action_space.contains(a)
        obs, *_ = env.step(a)
        assert agent.plan(obs).shape == (50, 7)
        agent.reset(obs, info)
        first = agent.plan(obs)
        agent.reset(obs, info)
        np.testing.assert_array_equal(first, agent.plan(obs))  # reseeded at reset
    finally:
        env.close()


# The CLI's overrides for a network small enough to train in a test.
_TINY_CLI = [
    "--set=hidden_dims=[8,16]", "--set=n_groups=4", "--set=kernel_size=3", "--set=step_embed_dim=8",
    "--set=cond_embed_dim=16", "--set=n_key_configurations=4", "--set=num_train_timesteps=20",
    "--set=num_inference_steps=4", "--set=batch_size=32",
]  # fmt: skip


def test_cli_trains_resumes_and_refuses_other_data(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    base = ["--out", str(out), "--demos", "2", "--no-progress"]
    assert main([*base, *_TINY_CLI, "--stage1-epochs", "1", "--stage2-epochs", "1"]) == 0
    rec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rec["epochs"] == 2
    assert main([*base, "--resume"]) == 0  # already done: nothing more, same checkpoint
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["epochs"] == 2
    with pytest.raises(CheckpointMismatchError, match="trained on"):
        main(["--out", str(out), "--demos", "3", "--no-progress", "--resume"])
    assert diffusion_quality.main([str(out), "--demos", "2", "--windows", "3"]) == 0
    q = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert q["windows"] == 3 and 0.0 <= q["safe_fraction"] <= 1.0 and q["rms_to_demo_rad"] > 0
    with pytest.raises(SystemExit):
        main(["--help"])


def test_cli_adds_stage2_to_a_stage1_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    base = ["--out", str(out), "--demos", "2", "--no-progress"]
    assert main([*base, *_TINY_CLI, "--stage1-epochs", "2", "--stage2-epochs", "0"]) == 0
    capsys.readouterr()
    vanilla, training, _ = load_checkpoint(out)
    assert [h["stage"] for h in training["history"]] == [1, 1] and vanilla.config.stage2_epochs == 0
    assert all(h["wall_s"] > 0 and h["cpu_s"] > 0 for h in training["history"])
    with pytest.raises(SystemExit, match="stage 1 has run 2"):
        main([*base, "--resume", "--stage1-epochs", "1"])
    out2 = tmp_path / "cadp"
    tail = ["--demos", "2", "--no-progress", "--stage2-epochs", "1"]
    with pytest.raises(SystemExit, match="stage-2 loss fields"):
        main(["--out", str(out2), "--resume-from", str(out), *tail, "--set=hidden_dims=[4,8]"])
    tail.append('--set=cbf_barriers=["collision"]')
    assert main(["--out", str(out2), "--resume-from", str(out), *tail]) == 0
    rec = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rec["epochs"] == 3 and rec["last"]["stage"] == 2
    assert len(load_checkpoint(out)[1]["history"]) == 2  # the stage-1 checkpoint is left as it was
    cadp, training, _ = load_checkpoint(out2)
    assert cadp.config.stage2_epochs == 1 and cadp.config.stage1_epochs == 2
    assert cadp.config.cbf_barriers == ("collision",) and cadp.config.hidden_dims == vanilla.config.hidden_dims
    assert len(training["commands"]) == 2 and "--resume-from" in training["commands"][1]["argv"]  # both runs recorded
    assert rec["last"]["weighted"] > 0  # the CBF loss was on
    # the kept weights cannot be resumed; lambdas set on resume are the ones that train
    from policies.diffusion import pretrained

    kept = pretrained.export(out2, "tiny", "", root=tmp_path / "weights")
    with pytest.raises(CheckpointMismatchError, match="cannot be resumed"):
        main(["--out", str(tmp_path / "x"), "--resume-from", str(kept), *tail])
    out3 = tmp_path / "lam"
    assert main(["--out", str(out3), "--resume-from", str(out), *tail, "--set=lambda1=0.7"]) == 0
    assert load_checkpoint(out3)[1]["history"][-1]["lambda1"] == pytest.approx(0.7)
    more = ["--demos", "2", "--no-progress", "--stage2-epochs", "2", "--set=lambda1=0.2"]
    with pytest.raises(SystemExit, match="adapted"):
        main(["--out", str(tmp_path / "y"), "--resume-from", str(out3), *more])


def test_exported_weights_load_by_name_and_sample_like_the_checkpoint(
    policy: DiffusionPolicy, windows: TrainingWindows, tmp_path: Path
) -> None:
    from policies.diffusion import pretrained

    ck = save_checkpoint(tmp_path / "ck", policy, {"history": [{"stage": 1, "standard": 0.5, "wall_s": 2.0}]})
    root = tmp_path / "weights"
    d = pretrained.export(ck, "tiny", "a test policy", root=root)
    assert not (d / "model.safetensors").exists() and (d / "ema.safetensors").is_file()
    assert pretrained.pretrained_names(root) == ["tiny"]
    c = pretrained.card("tiny", root)
    assert c["dataset_id"] == policy.dataset_id and c["epochs"] == {"stage1": 1, "stage2": 0}
    back = pretrained.load_pretrained("tiny", root=root)
    noise = torch.randn(TINY.sequence_length, 7, generator=torch.Generator().manual_seed(3))
    np.testing.assert_array_equal(
        back.predict_action_chunk(_obs(policy, windows), noise),
        policy.predict_action_chunk(_obs(policy, windows), noise),
    )
    g = pretrained.golden_outputs(back)
    assert g["plans"].shape == (6, 50, 7) and g["obs_key_sdf"].shape == (6, TINY.n_key_configurations)
    np.testing.assert_array_equal(g["plans"], pretrained.golden_outputs(back)["plans"])  # fixed noise
    with pytest.raises(CheckpointError, match="no pretrained"):
        pretrained.load_pretrained("nope", root=root)
    with pytest.raises(ValueError, match="inference-only"):
        save_checkpoint(tmp_path / "x", policy, None, {"optimizer": {}}, inference_only=True)
    (d / "ema.safetensors").write_bytes(b"0" * 10)
    with pytest.raises(CheckpointCorruptError):
        pretrained.load_pretrained("tiny", root=root)


def test_stage2_without_the_cbf_loss_logs_rates_and_keeps_the_weights(demos: list, dataset_id: str) -> None:
    cfg = TINY.replace(stage1_epochs=0, stage2_epochs=1, use_cbf_loss=False)
    p, w = prepare(demos[:2], cfg, dataset_id, seed=0)
    tr = Trainer(p, to_batch(w, p.processor, cfg), BarrierBank(w.scenes, cfg), seed=0)
    st = tr.run(progress=False)
    rec = st.history[-1]
    assert rec["loss"] == rec["standard"]  # the terms are evaluated (logged) but weigh 0
    assert 0.0 <= rec["violation_rate"] <= 1.0
    assert st.lambdas == (cfg.lambda1, cfg.lambda2)


def test_cli_trains_on_a_minari_expert_dataset(
    expert_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = expert_root
    out = tmp_path / "run"
    args = ["--out", str(out), "--dataset", "minari", "--minari", "cadp/cluttered-expert-v0"]
    args += [
        "--minari-root",
        str(root),
        "--demos",
        "0",
        "--no-progress",
        "--stage1-epochs",
        "1",
        "--stage2-epochs",
        "0",
    ]
    assert main([*args, *_TINY_CLI]) == 0
    policy, _, _ = load_checkpoint(out)
    assert policy.dataset_id.startswith("cadp/cluttered-expert-v0@") and policy.dataset_id.endswith("[:2]")
    capsys.readouterr()

    from benchmarks import diffusion_policy

    bench = tmp_path / "bench"
    argv = [str(out), "--env", "CADP-Cluttered-v0", "--episodes", "1", "--max-steps", "3", "--out", str(bench)]
    assert diffusion_policy.main(argv) == 0
    rows = json.loads((bench / "results.json").read_text())
    assert [r["mode"] for r in rows] == ["nominal", "wrapped"]
    assert all(r["raw_plans"] >= 1 and 0.0 <= r["raw_plans_unsafe"] <= 1.0 for r in rows)
    for r in rows:  # a plan unsafe in its executed part or by any one barrier is unsafe
        assert r["raw_plans_head_unsafe"] <= r["raw_plans_unsafe"]
        assert set(r["raw_plans_unsafe_by_barrier"]) >= {"collision", "joint", "velocity"}
        assert max(r["raw_plans_unsafe_by_barrier"].values()) <= r["raw_plans_unsafe"]
    assert "executed part" in (bench / "results.md").read_text()


def test_demonstration_limits_are_those_of_the_env_that_made_each_demo() -> None:
    from policies.diffusion.data import demonstration_limits
    from policies.diffusion.demos import Demonstration
    from policies.expert.dataset import BUNDLED_ROOT, load_demonstrations

    narrow = load_demonstrations("cadp/narrowpassage-expert-small-v0", root=BUNDLED_ROOT, split="train")[0]
    clutter = load_demonstrations("cadp/cluttered-expert-small-v0", root=BUNDLED_ROOT, split="train")[0]
    other_scene = Demonstration(clutter.plan, Scene(()), clutter.goal, clutter.seed, clutter.env_id)
    synthetic = Demonstration(clutter.plan, clutter.scene, clutter.goal, 0, "synthetic")
    lim = demonstration_limits([narrow, clutter, other_scene, synthetic])
    assert lim[0].delta_safe == 0.0 and len(lim[0].speed_zones) == 1  # the slot: contact is the limit, 0.3 rad/s
    assert lim[0].speed_zones[0].v_max == pytest.approx(0.3)
    assert lim[1].delta_safe == 0.05 and lim[1].speed_zones == ()
    assert lim[2].delta_safe == 0.05 and lim[2].speed_zones == ()  # scene not reproduced: the config's margins
    assert lim[3].delta_safe == SafetyLimits().delta_safe and lim[3].speed_zones == ()
    # Judged by its own limits, the narrow-passage demonstration is safe; by the default 5 cm margin it is not.
    cfg = TINY.replace(cbf_barriers=("collision",))
    q = torch.as_tensor(narrow.plan[None, : cfg.horizon])
    t0, qd0 = torch.zeros(1), torch.zeros(1, 7)
    own = BarrierBank([narrow.scene], cfg, limits=lim[:1], dtype=torch.float64).composite(
        q, np.zeros(1, np.intp), t0, qd0
    )
    default = BarrierBank([narrow.scene], cfg, dtype=torch.float64).composite(q, np.zeros(1, np.intp), t0, qd0)
    assert float(own[0]) >= 0.0 > float(default[0])
    with pytest.raises(ValueError, match="limits for"):
        BarrierBank([narrow.scene], cfg, limits=lim)


@pytest.mark.parametrize(("frame", "norm"), [("relative", "per_waypoint"), ("absolute", "pooled")])
def test_plan_frames_and_normalisations_train_and_sample(demos: list, dataset_id: str, frame: str, norm: str) -> None:
    cfg = TINY.replace(plan_frame=frame, trajectory_normalization=norm, stage1_epochs=1, stage2_epochs=1)
    p, w = prepare(demos[:2], cfg, dataset_id, seed=0)
    assert p.processor.trajectory.dim == (7 * cfg.horizon if norm == "per_waypoint" else 7)
    st = Trainer(p, to_batch(w, p.processor, cfg), BarrierBank(w.scenes, cfg), seed=0).run(progress=False)
    assert [h["stage"] for h in st.history] == [1, 2] and np.isfinite(st.history[-1]["loss"])
    plan = p.predict_action_chunk(_obs(p, w), torch.zeros(cfg.sequence_length, 7))
    assert plan.shape == (cfg.horizon, 7) and np.all(np.isfinite(plan))
    other = "pooled" if norm == "per_waypoint" else "per_waypoint"
    with pytest.raises(ValueError, match="plan features"):
        DiffusionPolicy(cfg.replace(trajectory_normalization=other), p.processor, p.keys, dataset_id)


def test_traced_sampling_equals_eager_and_follows_weight_changes(
    policy: DiffusionPolicy, windows: TrainingWindows
) -> None:
    p = policy.copy()
    noise = torch.randn(TINY.sequence_length, 7, generator=torch.Generator().manual_seed(5))
    p.jit = False
    eager = p.predict_action_chunk(_obs(p, windows), noise)
    p.jit = True
    traced = p.predict_action_chunk(_obs(p, windows), noise)
    np.testing.assert_allclose(traced, eager, atol=1e-5)
    assert len(p._traced) == 1
    with torch.no_grad():  # an in-place weight change (as an EMA update) must not reuse the old trace
        for q in p.ema.module.parameters():
            q.mul_(1.01)
    changed = p.predict_action_chunk(_obs(p, windows), noise)
    p.jit = False
    np.testing.assert_allclose(changed, p.predict_action_chunk(_obs(p, windows), noise), atol=1e-5)
    assert not np.allclose(changed, traced, atol=1e-6)
    # replaced parameter objects (load_state_dict(assign=True)) must not reuse the old trace either
    p.jit = True
    state = {k: v.clone() * 0.98 for k, v in p.ema.module.state_dict().items()}
    p.ema.module.load_state_dict(state, assign=True)
    replaced = p.predict_action_chunk(_obs(p, windows), noise)
    p.jit = False
    np.testing.assert_allclose(replaced, p.predict_action_chunk(_obs(p, windows), noise), atol=1e-5)
