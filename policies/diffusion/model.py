r"""The noise-prediction network: a temporal 1-D convolutional U-Net with FiLM conditioning.

:math:`\epsilon_\theta(\xi^{(t)}, t, c)`: a noisy plan :math:`\xi^{(t)}` ``(B, T, 7)`` (normalised
joint positions, ``T`` the padded horizon), the diffusion step ``t`` ``(B,)`` and the condition
``c`` ``(B, D)`` (normalised start configuration, velocity, goal and key-configuration encoding)
-> the predicted noise ``(B, T, 7)``.

The conditioning vector :math:`z = [\mathrm{emb}(t), \mathrm{MLP}(c)]` modulates every residual
block by FiLM (Eq. 19), per channel:

.. math::
    h_{out} = \gamma(z) \odot h_{in} + \beta(z),

after the block's first convolution (Conv1d -> GroupNorm -> Mish). The U-Net has one level per
entry of ``hidden_dims``: two residual blocks (plus a self-attention block where the sequence
length is in ``attention_resolutions``), then a stride-2 convolution down; two residual blocks in
the middle; the up path mirrors the down path with skip connections and transposed
convolutions. The network sees normalised data only: normalisation is
:mod:`policies.diffusion.processing`'s job.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from policies.diffusion.config import DiffusionConfig

__all__ = ["ConditionalUnet1D", "FiLMResidualBlock", "SelfAttention1D", "sinusoidal_embedding"]


def sinusoidal_embedding(t: Tensor, dim: int) -> Tensor:
    r"""Transformer position embedding of the steps ``t`` ``(B,)`` -> ``(B, dim)``:
    :math:`[\sin(t \omega_i), \cos(t \omega_i)]`, :math:`\omega_i = 10000^{-i / (dim/2 - 1)}`."""
    half = dim // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / max(half - 1, 1))
    arg = t.float()[:, None] * freq[None, :]
    return torch.cat([arg.sin(), arg.cos()], dim=-1)


class _ConvBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish: ``(B, C_in, T)`` -> ``(B, C_out, T)``."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int) -> None:
        super().__init__(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), nn.Mish())


class FiLMResidualBlock(nn.Module):
    r"""Two conv blocks with FiLM (Eq. 19) between them and a residual connection:
    ``x`` ``(B, C_in, T)``, ``z`` ``(B, Z)`` -> ``(B, C_out, T)``.

    :math:`h = \mathrm{conv}_2(\gamma(z) \odot \mathrm{conv}_1(x) + \beta(z)) + W x`, with
    :math:`(\gamma, \beta) = \mathrm{Linear}(\mathrm{Mish}(z))` and :math:`W` a 1x1 convolution
    (identity when ``C_in = C_out``). :math:`\gamma` is parameterised as :math:`1 + \Delta\gamma`
    so that a zero-initialised FiLM layer is the identity.
    """

    def __init__(self, c_in: int, c_out: int, z_dim: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.conv1 = _ConvBlock(c_in, c_out, kernel, groups)
        self.conv2 = _ConvBlock(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(z_dim, 2 * c_out))
        self.skip: nn.Module = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()
        self.c_out = c_out

    def forward(self, x: Tensor, z: Tensor) -> Tensor:
        h = self.conv1(x)  # (B, C_out, T)
        gb = self.film(z)[:, :, None]  # (B, 2 C_out, 1)
        gamma, beta = gb[:, : self.c_out], gb[:, self.c_out :]
        h = (1.0 + gamma) * h + beta
        return self.conv2(h) + self.skip(x)


class SelfAttention1D(nn.Module):
    """Pre-norm multi-head self-attention over time with a residual: ``(B, C, T)`` -> ``(B, C, T)``."""

    def __init__(self, channels: int, heads: int, groups: int) -> None:
        super().__init__()
        self.norm = nn.GroupNorm(groups, channels)
        self.attn = nn.MultiheadAttention(channels, heads, batch_first=True)

    def forward(self, x: Tensor) -> Tensor:
        h = self.norm(x).transpose(1, 2)  # (B, T, C)
        out, _ = self.attn(h, h, h, need_weights=False)
        return x + out.transpose(1, 2)


class _Level(nn.Module):
    def __init__(self, c_in: int, c_out: int, z_dim: int, cfg: DiffusionConfig, attention: bool) -> None:
        super().__init__()
        k, g = cfg.kernel_size, cfg.n_groups
        self.res1 = FiLMResidualBlock(c_in, c_out, z_dim, k, g)
        self.res2 = FiLMResidualBlock(c_out, c_out, z_dim, k, g)
        self.attn: nn.Module = SelfAttention1D(c_out, cfg.attention_heads, g) if attention else nn.Identity()

    def forward(self, x: Tensor, z: Tensor) -> Tensor:
        return self.attn(self.res2(self.res1(x, z), z))


class ConditionalUnet1D(nn.Module):
    r""":math:`\epsilon_\theta`: ``sample`` ``(B, T, 7)``, ``timestep`` ``(B,)`` or a scalar,
    ``condition`` ``(B, D)`` -> ``(B, T, 7)`` (``T`` = ``config.sequence_length``,
    ``D`` = ``config.condition_dim``)."""

    def __init__(self, config: DiffusionConfig, action_dim: int = 7) -> None:
        super().__init__()
        cfg = config
        self.config = cfg
        self.action_dim = action_dim
        se = cfg.step_embed_dim
        self.step_mlp = nn.Sequential(nn.Linear(se, 4 * se), nn.Mish(), nn.Linear(4 * se, se))
        d = cfg.condition_dim
        self.cond_mlp = nn.Sequential(
            nn.Linear(d, 2 * cfg.cond_embed_dim), nn.Mish(), nn.Linear(2 * cfg.cond_embed_dim, cfg.cond_embed_dim)
        )
        z = se + cfg.cond_embed_dim
        dims = cfg.hidden_dims
        lengths = cfg.level_lengths
        att = set(cfg.attention_resolutions)
        self.down = nn.ModuleList()
        self.downsample = nn.ModuleList()
        c_prev = action_dim
        for i, c in enumerate(dims):
            self.down.append(_Level(c_prev, c, z, cfg, lengths[i] in att))
            last = i == len(dims) - 1
            self.downsample.append(nn.Identity() if last else nn.Conv1d(c, c, 3, stride=2, padding=1))
            c_prev = c
        self.mid1 = FiLMResidualBlock(dims[-1], dims[-1], z, cfg.kernel_size, cfg.n_groups)
        self.mid2 = FiLMResidualBlock(dims[-1], dims[-1], z, cfg.kernel_size, cfg.n_groups)
        self.up = nn.ModuleList()
        self.upsample = nn.ModuleList()
        for i in range(len(dims) - 1, 0, -1):  # level i (length lengths[i]) back up to level i - 1
            self.upsample.append(nn.ConvTranspose1d(dims[i], dims[i], 4, stride=2, padding=1))
            self.up.append(_Level(dims[i] + dims[i - 1], dims[i - 1], z, cfg, lengths[i - 1] in att))
        self.head = nn.Sequential(
            _ConvBlock(dims[0], dims[0], cfg.kernel_size, cfg.n_groups), nn.Conv1d(dims[0], action_dim, 1)
        )

    def check_inputs(self, sample: Tensor, condition: Tensor) -> None:
        """``ValueError`` unless ``sample`` is ``(B, T, 7)`` and ``condition`` ``(B, D)``."""
        cfg = self.config
        if sample.ndim != 3 or sample.shape[1:] != (cfg.sequence_length, self.action_dim):
            raise ValueError(f"sample must be (B, {cfg.sequence_length}, {self.action_dim}), got {tuple(sample.shape)}")
        b = sample.shape[0]
        if condition.shape != (b, cfg.condition_dim):
            raise ValueError(f"condition must be ({b}, {cfg.condition_dim}), got {tuple(condition.shape)}")

    def forward(self, sample: Tensor, timestep: Tensor | int, condition: Tensor) -> Tensor:
        self.check_inputs(sample, condition)
        t = torch.as_tensor(timestep, device=sample.device).reshape(-1).expand(sample.shape[0])
        return self.denoise(sample, t, condition)

    def denoise(self, sample: Tensor, t: Tensor, condition: Tensor) -> Tensor:
        """:meth:`forward` without its checks: ``sample`` ``(B, T, 7)``, ``t`` ``(B,)`` diffusion
        steps, ``condition`` ``(B, D)`` -> ``(B, T, 7)``. Tensor operations only, so it can be
        traced (:class:`policies.diffusion.policy.DiffusionPolicy` samples through a
        ``torch.jit.trace`` of it: half the time per call on a CPU)."""
        cfg = self.config
        z = torch.cat([self.step_mlp(sinusoidal_embedding(t, cfg.step_embed_dim)), self.cond_mlp(condition)], dim=-1)
        x = sample.transpose(1, 2)  # (B, 7, T)
        skips = []
        for level, down in zip(self.down, self.downsample, strict=True):
            x = level(x, z)
            skips.append(x)
            x = down(x)
        x = self.mid2(self.mid1(x, z), z)
        skips.pop()  # the deepest level's output is the middle's input, not a skip
        for up, level in zip(self.upsample, self.up, strict=True):
            x = up(x)
            x = level(torch.cat([x, skips.pop()], dim=1), z)
        return self.head(x).transpose(1, 2)  # (B, T, 7)
