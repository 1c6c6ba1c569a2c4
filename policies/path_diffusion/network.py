r"""The noise network: an MLP denoiser with FiLM conditioning and a set encoder of the obstacles.

.. math::
    \epsilon_\theta(x^{(t)}, t, c):\ \mathbb{R}^{(M-2)\cdot 7} \to \mathbb{R}^{(M-2)\cdot 7}, \qquad
    h_{l+1} = h_l + W_l\,\mathrm{Mish}\big(\gamma_l(e) \odot \mathrm{LN}(U_l\,\mathrm{Mish}(\mathrm{LN}(h_l)))
    + \beta_l(e)\big),

with the embedding :math:`e = \mathrm{Mish}(E_t(t) + E_c(c) + E_k(k) + E_o(O))`: a sinusoidal
embedding of the diffusion step, the normalised condition features, the normalised
key-configuration SDFs ``(K,)`` (Eq. 4-5) and a DeepSets encoding of the observed obstacles
(per-obstacle MLP, masked mean and max pooling). The obstacle encoder stands in for the paper's
image encoder (Sec. V-A): the env's observation has the obstacles as rows, not pixels.

On this project's 2-core CPU an MLP step costs about a tenth of the 1-D U-Net's per sample
(``docs/performance.md``), which is what makes training at the references' scale feasible here.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from policies.path_diffusion.config import CONDITION_DIM, OBSTACLE_FEATURES, PathDiffusionConfig
from policies.path_diffusion.representation import obstacle_features

__all__ = ["PathDenoiser", "SceneInputs"]


class SceneInputs:
    """What the network sees of a sample besides the noisy path (all ``float32`` tensors).

    Attributes:
        condition: ``(B, 27)`` normalised :func:`~policies.path_diffusion.representation.condition_features`.
        key_sdf: ``(B, K)`` normalised key SDFs, or ``None``.
        obstacles: ``(B, n, 17)`` raw observation rows, or ``None``.
        mask: ``(B, n)`` which rows are obstacles (bool), with ``obstacles``.
        start_tcp: ``(B, 3)`` and ``goal`` ``(B, 3)``, raw (m), with ``obstacles``.
    """

    __slots__ = ("condition", "goal", "key_sdf", "mask", "obstacles", "start_tcp")

    def __init__(
        self,
        condition: Tensor,
        key_sdf: Tensor | None = None,
        obstacles: Tensor | None = None,
        mask: Tensor | None = None,
        start_tcp: Tensor | None = None,
        goal: Tensor | None = None,
    ) -> None:
        self.condition = condition
        self.key_sdf = key_sdf
        self.obstacles = obstacles
        self.mask = mask
        self.start_tcp = start_tcp
        self.goal = goal

    def select(self, index: Tensor) -> SceneInputs:
        """The rows ``index`` of every tensor (a sub-batch or a repeat)."""

        def pick(x: Tensor | None) -> Tensor | None:
            return None if x is None else x[index]

        return SceneInputs(
            self.condition[index], pick(self.key_sdf), pick(self.obstacles), pick(self.mask),
            pick(self.start_tcp), pick(self.goal),
        )  # fmt: skip


def _timestep_embedding(t: Tensor, dim: int) -> Tensor:
    """Sinusoidal embedding ``(B,)`` -> ``(B, dim)``."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    a = t.float()[:, None] * freqs[None]
    return torch.cat([a.sin(), a.cos()], dim=-1)


class _SetEncoder(nn.Module):
    """DeepSets over the obstacle rows: ``phi`` per obstacle, masked mean and max, ``rho``."""

    def __init__(self, out_dim: int, hidden: int = 128) -> None:
        super().__init__()
        self.phi = nn.Sequential(nn.Linear(OBSTACLE_FEATURES, hidden), nn.Mish(), nn.Linear(hidden, hidden), nn.Mish())
        self.rho = nn.Linear(2 * hidden, out_dim)

    def forward(self, feats: Tensor, mask: Tensor) -> Tensor:
        h = self.phi(feats)  # (B, n, H)
        m = mask[..., None].to(h.dtype)  # (B, n, 1)
        n = m.sum(dim=1)  # (B, 1)
        mean = (h * m).sum(dim=1) / n.clamp_min(1.0)
        mx = torch.where(m > 0, h, torch.full_like(h, -1e4)).amax(dim=1) * (n > 0).to(h.dtype)  # 0 if none
        return self.rho(torch.cat([mean, mx], dim=-1))


class _FiLMBlock(nn.Module):
    def __init__(self, width: int, embed: int, dropout: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(width)
        self.lin1 = nn.Linear(width, width)
        self.norm2 = nn.LayerNorm(width)
        self.film = nn.Linear(embed, 2 * width)
        self.lin2 = nn.Linear(width, width)
        self.drop = nn.Dropout(dropout)
        nn.init.zeros_(self.lin2.weight)  # each block starts as the identity
        nn.init.zeros_(self.lin2.bias)

    def forward(self, h: Tensor, e: Tensor) -> Tensor:
        gamma, beta = self.film(e).chunk(2, dim=-1)
        y = self.norm2(self.lin1(nn.functional.mish(self.norm1(h))))
        y = nn.functional.mish(y * (1.0 + gamma) + beta)
        return h + self.lin2(self.drop(y))


class PathDenoiser(nn.Module):
    """:math:`\\epsilon_\\theta` (module docstring): ``forward(x, t, scene_embedding(inputs))``."""

    def __init__(self, config: PathDiffusionConfig) -> None:
        super().__init__()
        self.config = config
        e, w = config.embed_dim, config.width
        self.time = nn.Sequential(nn.Linear(e, e), nn.Mish(), nn.Linear(e, e))
        self.cond = nn.Sequential(nn.Linear(CONDITION_DIM, e), nn.Mish(), nn.Linear(e, e))
        self.keys = (
            nn.Sequential(nn.Linear(config.n_key_configurations, e), nn.Mish(), nn.Linear(e, e))
            if config.use_key_configurations
            else None
        )
        self.obstacles = _SetEncoder(e) if config.use_obstacle_encoder else None
        self.inp = nn.Linear(config.interior_dim, w)
        self.blocks = nn.ModuleList(_FiLMBlock(w, e, config.dropout) for _ in range(config.depth))
        self.out_norm = nn.LayerNorm(w)
        self.out = nn.Linear(w, config.interior_dim)

    def scene_embedding(self, inputs: SceneInputs) -> Tensor:
        """The part of the conditioning embedding that does not depend on the diffusion step,
        ``(B, embed_dim)`` (computed once per sampling, not once per DDIM step)."""
        e = self.cond(inputs.condition)
        if self.keys is not None:
            if inputs.key_sdf is None:
                raise ValueError("this network conditions on key_sdf (B, K)")
            e = e + self.keys(inputs.key_sdf)
        if self.obstacles is not None:
            if inputs.obstacles is None or inputs.mask is None or inputs.start_tcp is None or inputs.goal is None:
                raise ValueError("this network conditions on the obstacle rows, their mask, start_tcp and goal")
            feats = obstacle_features(inputs.obstacles, inputs.start_tcp, inputs.goal)
            e = e + self.obstacles(feats, inputs.mask)
        return e

    def forward(self, x: Tensor, t: Tensor, scene: Tensor) -> Tensor:
        """``x`` ``(B, (M-2)*7)``, ``t`` ``(B,)``, ``scene`` ``(B, embed_dim)`` from
        :meth:`scene_embedding` -> the predicted noise ``(B, (M-2)*7)``."""
        e = nn.functional.mish(self.time(_timestep_embedding(t, self.config.embed_dim)) + scene)
        h = self.inp(x)
        for block in self.blocks:
            h = block(h, e)
        out: Tensor = self.out(nn.functional.mish(self.out_norm(h)))
        return out
