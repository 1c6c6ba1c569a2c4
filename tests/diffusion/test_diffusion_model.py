"""The config, the FiLM U-Net's shapes (the CPU size and, on the meta device, the paper size),
the windows and the normalisers."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cadp_gym.robot.kinematics import tcp_position
from cadp_gym.safety.barriers import Barriers
from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.keyconfig import encode_scene
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel
from policies.diffusion.config import DiffusionConfig
from policies.diffusion.data import TrainingWindows, build_windows
from policies.diffusion.demos import Demonstration
from policies.diffusion.model import ConditionalUnet1D
from policies.diffusion.policy import DiffusionPolicy
from policies.diffusion.processing import DiffusionProcessor, RangeNormalizer

from .conftest import TINY


def test_default_config_pads_to_the_levels() -> None:
    cfg = DiffusionConfig()
    assert cfg.horizon == 50 and cfg.sequence_length == 52 and cfg.level_lengths == (52, 26, 13)
    assert cfg.condition_dim == 20 + cfg.n_key_configurations
    assert DiffusionConfig(use_key_configurations=False).condition_dim == 20
    assert cfg.replace(hidden_dims=(32, 64, 128, 256)).sequence_length == 56  # derived, not stored
    assert DiffusionConfig.from_dict(cfg.to_dict()) == cfg


def test_paper_config_and_network_shapes_on_the_meta_device() -> None:
    cfg = DiffusionConfig.paper()
    assert cfg.hidden_dims == (512, 1024, 1024, 512) and 16 in cfg.level_lengths
    assert cfg.attention_resolutions == (16,) and cfg.batch_size == 64 and cfg.learning_rate == 1e-4
    with torch.device("meta"):
        net = ConditionalUnet1D(cfg)
        out = net(
            torch.zeros(2, cfg.sequence_length, 7), torch.zeros(2, dtype=torch.long), torch.zeros(2, cfg.condition_dim)
        )
    assert out.shape == (2, 64, 7)
    assert sum(type(m).__name__ == "SelfAttention1D" for m in net.modules()) == 2  # down and up at length 16


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(hidden_dims=(12, 16), n_groups=8),
        dict(padded_horizon=51),
        dict(attention_resolutions=(20,)),
        dict(kernel_size=4),
        dict(num_inference_steps=200),
        dict(ema_decay=1.0),
        dict(cbf_barriers=("collision", "speed")),
        dict(lambda1=-0.1),
        dict(horizon=1),
    ],
)
def test_bad_config_raises(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        DiffusionConfig(**kwargs)


def test_network_shapes_and_conditioning() -> None:
    torch.manual_seed(0)
    net = ConditionalUnet1D(TINY)
    x = torch.randn(3, TINY.sequence_length, 7)
    c = torch.randn(3, TINY.condition_dim)
    y = net(x, torch.tensor([0, 5, 19]), c)
    assert y.shape == x.shape and torch.isfinite(y).all()
    y2 = net(x, torch.tensor([0, 5, 19]), c + 1.0)
    assert not torch.allclose(y, y2)  # the condition reaches the output (FiLM)
    with pytest.raises(ValueError, match="sample"):
        net(x[:, :-1], 0, c)
    with pytest.raises(ValueError, match="condition"):
        net(x, 0, c[:, :-1])


def test_windows(demos: list[Demonstration], windows: TrainingWindows, policy: DiffusionPolicy) -> None:
    cfg = TINY
    L = len(demos[0].plan)
    assert len(windows) == sum(len(d.plan) for d in demos)
    assert windows.targets.shape == (len(windows), cfg.horizon, 7)
    assert windows.conditions.shape == (len(windows), cfg.condition_dim)
    first = np.flatnonzero(windows.demo == 0)
    np.testing.assert_array_equal(windows.targets[first[0]], demos[0].plan[: cfg.horizon])
    np.testing.assert_array_equal(windows.conditions[first[0], 7:14], 0.0)  # at rest at k = 0
    last = first[-1]  # decision L - 1: the last waypoint held
    np.testing.assert_array_equal(windows.targets[last], np.repeat(demos[0].plan[-1:], cfg.horizon, axis=0))
    assert windows.decision[last] == L - 1
    k = 10
    np.testing.assert_allclose(windows.conditions[first[k], 7:14], (demos[0].plan[k + 1] - demos[0].plan[k - 1]) / 0.2)
    bar = Barriers(RobotModel.fr3(), ObstacleField(demos[0].scene), SafetyLimits())
    assert policy.keys is not None
    enc = np.minimum(encode_scene(policy.keys, bar).sdf, cfg.encoding_clip)
    np.testing.assert_allclose(windows.conditions[first[k], 20:], enc)
    goal_offset = demos[0].goal - tcp_position(demos[0].plan[k])
    np.testing.assert_allclose(windows.conditions[first[k], 14:20], np.concatenate([demos[0].goal, goal_offset]))
    no_keys = build_windows(demos[:1], cfg.replace(use_key_configurations=False), None)
    assert no_keys.conditions.shape[1] == 20
    with pytest.raises(ValueError, match="key configurations"):
        build_windows(demos[:1], cfg, None)


def test_short_or_malformed_demonstrations_raise(demos: list[Demonstration]) -> None:
    d = demos[0]
    short = Demonstration(d.plan[:10], d.scene, d.goal, d.seed, d.env_id)
    with pytest.raises(ValueError, match="L >= 50"):
        build_windows([short], TINY.replace(use_key_configurations=False), None)
    with pytest.raises(TypeError, match="attribute"):
        build_windows([object()], TINY.replace(use_key_configurations=False), None)  # type: ignore[list-item]


def test_normalisers_round_trip() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(20, 5, 7))
    x[..., 3] = 1.5  # a constant joint
    n = RangeNormalizer.fit(x)
    y = n.normalize(x)
    assert y.min() >= -1 - 1e-12 and y.max() <= 1 + 1e-12
    np.testing.assert_allclose(n.unnormalize(y), x, atol=1e-12)
    t = torch.tensor(y, requires_grad=True)
    np.testing.assert_allclose(n.unnormalize_torch(t).detach().numpy(), x, atol=1e-12)
    p = DiffusionProcessor.fit(x, rng.normal(size=(20, 9)))
    back = DiffusionProcessor.from_dict(p.to_dict())
    np.testing.assert_array_equal(back.trajectory.low, p.trajectory.low)
    np.testing.assert_array_equal(back.condition.high, p.condition.high)
    with pytest.raises(ValueError):
        n.normalize(x[..., :6])


def test_per_waypoint_normalisation_scales_each_waypoint_by_its_own_range() -> None:
    rng = np.random.default_rng(1)
    H = 6
    x = rng.normal(size=(40, H, 7)) * np.arange(H)[None, :, None]  # offsets that grow along the plan
    x[:, 0] = 0.0  # the relative frame's waypoint 0
    pooled = DiffusionProcessor.fit(x, rng.normal(size=(40, 3)))
    per = DiffusionProcessor.fit(x, rng.normal(size=(40, 3)), per_waypoint=True)
    assert not pooled.per_waypoint and per.per_waypoint and per.trajectory.dim == 7 * H
    y = per.normalize_plan(x)
    assert y.shape == x.shape and y.min() >= -1 - 1e-12 and y.max() <= 1 + 1e-12
    for k in range(1, H):  # every waypoint spans [-1, 1] per joint
        np.testing.assert_allclose(y[:, k].min(axis=0), -1.0)
        np.testing.assert_allclose(y[:, k].max(axis=0), 1.0)
    np.testing.assert_allclose(per.unnormalize_plan(y), x, atol=1e-12)
    np.testing.assert_allclose(per.unnormalize_plan_torch(torch.tensor(y)).numpy(), x, atol=1e-12)
    np.testing.assert_allclose(pooled.unnormalize_plan(pooled.normalize_plan(x)), x, atol=1e-12)
    # A normalised error of 0.1 at waypoint 1 is a tenth of what waypoint 1 moves, not of the whole motion.
    e = np.zeros((1, H, 7))
    e[0, 1] = 0.1
    assert (
        np.abs(per.unnormalize_plan(y[:1] + e) - x[:1])[0, 1].max()
        < np.abs(pooled.unnormalize_plan(pooled.normalize_plan(x[:1]) + e) - x[:1])[0, 1].max()
    )
    with pytest.raises(ValueError, match="waypoints"):
        per.normalize_plan(x[:, :3])
    back = DiffusionProcessor.from_dict(per.to_dict())
    assert back.per_waypoint
