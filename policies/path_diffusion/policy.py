r"""The path diffusion policy: N candidate paths to a pinned goal configuration in one batch.

:class:`PathDiffusionPolicy` holds the noise network and its EMA copy, the normalisers (outside the
network, per feature: :math:`\tilde x = (x - \mu) / \sigma`), the key configurations and the
schedulers. :meth:`PathDiffusionPolicy.sample_paths` runs DDIM (:math:`\eta = 0`, diffusers'
``DDIMScheduler``, trailing spacing) from :math:`r^{(T)} \sim \mathcal N(0, I)` on the normalised
residual ``((M - 2) * 7,)`` and maps the result back through
:func:`~policies.path_diffusion.representation.from_residual`, so every path starts at
:math:`q_s` and ends at :math:`q_g` exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from diffusers import DDIMScheduler, DDPMScheduler
from numpy.typing import ArrayLike, NDArray
from torch import Tensor
from torch.optim.swa_utils import AveragedModel

from cadp_gym.robot.kinematics import tcp_position
from cadp_gym.safety.keyconfig import KeyConfigurations
from policies.diffusion.policy import make_ema
from policies.path_diffusion.config import PathDiffusionConfig
from policies.path_diffusion.network import PathDenoiser, SceneInputs
from policies.path_diffusion.representation import condition_features, from_residual, straight_line

__all__ = ["Normalizer", "PathDiffusionPolicy", "PathSampler", "StraightLinePaths", "make_schedulers"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Normalizer:
    """Per-feature standardisation: ``mean`` and ``std`` of one shape (``std`` floored)."""

    mean: FloatArray
    std: FloatArray

    @classmethod
    def fit(cls, x: ArrayLike, floor: float = 1e-3) -> Normalizer:
        """Fit over axis 0 of ``x`` ``(N, ...)``."""
        a = np.asarray(x, dtype=np.float64)
        return cls(a.mean(axis=0), np.maximum(a.std(axis=0), floor))

    def normalize(self, x: ArrayLike) -> FloatArray:
        return (np.asarray(x, dtype=np.float64) - self.mean) / self.std

    def unnormalize(self, x: ArrayLike) -> FloatArray:
        return np.asarray(x, dtype=np.float64) * self.std + self.mean

    def to_dict(self) -> dict[str, Any]:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalizer:
        return cls(np.asarray(d["mean"], dtype=np.float64), np.asarray(d["std"], dtype=np.float64))


def make_schedulers(config: PathDiffusionConfig) -> tuple[Any, Any]:
    """diffusers' DDPM (training) and DDIM (sampling, trailing spacing: the first step at
    ``t = T - 1``) schedulers of one beta schedule, epsilon prediction."""
    ddpm: Any = DDPMScheduler(
        num_train_timesteps=config.num_train_timesteps,
        beta_schedule=config.beta_schedule,
        prediction_type="epsilon",
        clip_sample=False,
    )
    # DDIM clips its clean estimate to +-5 normalised units (the data lie within about +-4): an
    # early step's estimate divides by sqrt(abar_t) ~ 1e-2 and must not throw the path far away.
    ddim: Any = DDIMScheduler.from_config(
        ddpm.config, timestep_spacing="trailing", clip_sample=True, clip_sample_range=5.0
    )
    ddim.set_timesteps(config.num_inference_steps)
    return ddpm, ddim


class PathDiffusionPolicy:
    """A (trained or fresh) path diffusion policy.

    Args:
        config: the :class:`PathDiffusionConfig`.
        normalizers: ``{"residual": (M-2, 7), "condition": (27,), "key_sdf": (K,)}``
            (``key_sdf`` only with key configurations).
        keys: the key configurations (``None`` iff ``config.use_key_configurations`` is False).
        dataset_id: identity of the training data.
        net, ema: the network and its EMA copy (fresh ones if ``None``; sampling uses the EMA's).
        ema_decay: the EMA's decay, for a fresh one.
    """

    def __init__(
        self,
        config: PathDiffusionConfig,
        normalizers: dict[str, Normalizer],
        keys: KeyConfigurations | None,
        dataset_id: str,
        net: PathDenoiser | None = None,
        ema: AveragedModel | None = None,
        ema_decay: float = 0.999,
    ) -> None:
        if not isinstance(config, PathDiffusionConfig):
            raise TypeError(f"config must be a PathDiffusionConfig, got {type(config).__name__}")
        need = {"residual", "condition"} | ({"key_sdf"} if config.use_key_configurations else set())
        if not need <= set(normalizers):
            raise ValueError(f"normalizers need {sorted(need)}, got {sorted(normalizers)}")
        if normalizers["residual"].mean.shape != (config.support_points - 2, 7):
            raise ValueError(
                f"residual normaliser has shape {normalizers['residual'].mean.shape}, config needs "
                f"{(config.support_points - 2, 7)}"
            )
        if config.use_key_configurations:
            if not isinstance(keys, KeyConfigurations) or len(keys) != config.n_key_configurations:
                raise ValueError(f"config needs {config.n_key_configurations} KeyConfigurations, got {keys!r}")
        self.config = config
        self.normalizers = dict(normalizers)
        self.keys = keys if config.use_key_configurations else None
        self.dataset_id = dataset_id
        self.net = PathDenoiser(config) if net is None else net
        self.ema = make_ema(self.net, ema_decay) if ema is None else ema
        self.ddpm: Any
        self.ddim: Any
        self.ddpm, self.ddim = make_schedulers(config)

    @property
    def sampler(self) -> PathDenoiser:
        """The network sampling uses (the EMA copy)."""
        m: PathDenoiser = self.ema.module  # type: ignore[assignment]
        return m

    # ------------------------------------------------------------------ inputs
    def inputs(
        self,
        q_start: ArrayLike,
        q_goal: ArrayLike,
        goal: ArrayLike,
        key_sdf: ArrayLike | None = None,
        obstacles: ArrayLike | None = None,
        mask: ArrayLike | None = None,
    ) -> SceneInputs:
        """The network's inputs for a batch: ``q_start``, ``q_goal`` ``(B, 7)``, ``goal`` ``(B, 3)``,
        ``key_sdf`` ``(B, K)`` raw SDFs (m), ``obstacles`` ``(B, n, 17)`` observation rows with
        ``mask`` ``(B, n)``; normalised here."""
        qs = np.atleast_2d(np.asarray(q_start, dtype=np.float64))
        qg = np.atleast_2d(np.asarray(q_goal, dtype=np.float64))
        g = np.atleast_2d(np.asarray(goal, dtype=np.float64))
        cond = condition_features(qs, qg, g)
        f32 = torch.float32
        c = torch.as_tensor(self.normalizers["condition"].normalize(cond), dtype=f32)
        k = None
        if self.config.use_key_configurations:
            if key_sdf is None:
                raise ValueError("this policy conditions on the key-configuration SDFs: pass key_sdf (B, K)")
            lo, hi = self.config.key_sdf_clip
            ks = np.clip(np.atleast_2d(np.asarray(key_sdf, dtype=np.float64)), lo, hi)
            k = torch.as_tensor(self.normalizers["key_sdf"].normalize(ks), dtype=f32)
        o = m = p = gt = None
        if self.config.use_obstacle_encoder:
            if obstacles is None or mask is None:
                raise ValueError("this policy conditions on the observed obstacles: pass obstacles and mask")
            o = torch.as_tensor(np.asarray(obstacles, dtype=np.float32).reshape(len(qs), -1, 17))
            m = torch.as_tensor(np.asarray(mask).reshape(len(qs), -1).astype(bool))
            p = torch.as_tensor(tcp_position(qs), dtype=f32)
            gt = torch.as_tensor(g, dtype=f32)
        return SceneInputs(c, k, o, m, p, gt)

    # ------------------------------------------------------------------ sampling
    @torch.inference_mode()
    def sample_residuals(self, inputs: SceneInputs, noise: Tensor, use_ema: bool = True) -> Tensor:
        """DDIM from ``noise`` ``(B, (M-2)*7)`` -> the normalised clean residuals ``(B, (M-2)*7)``."""
        net = self.sampler if use_ema else self.net
        was = net.training
        net.eval()
        scene = net.scene_embedding(inputs)
        x = noise
        b = x.shape[0]
        for t in self.ddim.timesteps:
            eps = net(x, t.reshape(1).expand(b), scene)
            x = self.ddim.step(eps, t, x).prev_sample
        net.train(was)
        return x

    def sample_paths(
        self,
        q_start: ArrayLike,
        q_goal: ArrayLike,
        goal: ArrayLike,
        n: int,
        key_sdf: ArrayLike | None = None,
        obstacles: ArrayLike | None = None,
        mask: ArrayLike | None = None,
        generator: torch.Generator | None = None,
        noise: ArrayLike | None = None,
    ) -> FloatArray:
        """``n`` candidate paths ``(n, M, 7)`` for one problem (``q_start``, ``q_goal`` ``(7,)``,
        ``goal`` ``(3,)``, ``key_sdf`` ``(K,)``, ``obstacles`` ``(n_obs, 17)``, ``mask``
        ``(n_obs,)``), sampled in one batch; ``path[:, 0] = q_start``, ``path[:, -1] = q_goal``.
        ``noise`` ``(n, (M-2)*7)`` replaces the generator's draw (reproducible outputs)."""
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        qs = np.asarray(q_start, dtype=np.float64).reshape(7)
        qg = np.asarray(q_goal, dtype=np.float64).reshape(7)
        g = np.asarray(goal, dtype=np.float64).reshape(3)

        def rep(a: ArrayLike | None) -> NDArray[Any] | None:
            return None if a is None else np.repeat(np.asarray(a)[None], n, axis=0)

        inputs = self.inputs(
            np.repeat(qs[None], n, 0), np.repeat(qg[None], n, 0), np.repeat(g[None], n, 0),
            rep(key_sdf), rep(obstacles), rep(mask),
        )  # fmt: skip
        shape = (n, self.config.interior_dim)
        if noise is None:
            z = torch.randn(shape, generator=generator)
        else:
            z = torch.as_tensor(np.asarray(noise, dtype=np.float32))
            if tuple(z.shape) != shape or not bool(torch.isfinite(z).all()):
                raise ValueError(f"noise must be finite {shape}, got {tuple(z.shape)}")
        x = self.sample_residuals(inputs, z).double().cpu().numpy()
        r = self.normalizers["residual"].unnormalize(x.reshape(n, self.config.support_points - 2, 7))
        out: FloatArray = from_residual(r, qs, qg)
        return out


@runtime_checkable
class PathSampler(Protocol):
    """What :class:`~policies.path_diffusion.agent.PathDiffusionAgent` samples its candidates from."""

    keys: KeyConfigurations | None

    def sample_paths(
        self,
        q_start: ArrayLike,
        q_goal: ArrayLike,
        goal: ArrayLike,
        n: int,
        key_sdf: ArrayLike | None = None,
        obstacles: ArrayLike | None = None,
        mask: ArrayLike | None = None,
        generator: torch.Generator | None = None,
        noise: ArrayLike | None = None,
    ) -> FloatArray: ...


class StraightLinePaths:
    """The floor (gate G0): ``n`` copies of the straight joint line from ``q_start`` to ``q_goal``,
    ``(n, M, 7)``, whatever the scene. Through the same agent, retiming and wrapper as a trained
    policy, it measures what the goal configuration and the safety layer achieve without learning."""

    keys: KeyConfigurations | None = None

    def __init__(self, support_points: int = 50) -> None:
        self.support_points = support_points

    def sample_paths(
        self,
        q_start: ArrayLike,
        q_goal: ArrayLike,
        goal: ArrayLike,
        n: int,
        key_sdf: ArrayLike | None = None,
        obstacles: ArrayLike | None = None,
        mask: ArrayLike | None = None,
        generator: torch.Generator | None = None,
        noise: ArrayLike | None = None,
    ) -> FloatArray:
        line = straight_line(np.asarray(q_start, np.float64).reshape(7), np.asarray(q_goal, np.float64).reshape(7),
                             self.support_points)  # fmt: skip
        return np.repeat(line[None], n, axis=0)
