r"""The path diffusion policy: N candidate paths to a pinned goal configuration in one batch.

:class:`PathDiffusionPolicy` holds the noise network and its EMA copy, the normalisers (outside the
network, per feature: :math:`\tilde x = (x - \mu) / \sigma`), the key configurations and the
schedulers. :meth:`PathDiffusionPolicy.sample_paths` runs DDIM (:math:`\eta = 0`, diffusers'
``DDIMScheduler``, trailing spacing) from :math:`r^{(T)} \sim \mathcal N(0, I)` on the normalised
residual ``((M - 2) * 7,)`` and maps the result back through
:func:`~policies.path_diffusion.representation.from_residual`, so every path starts at
:math:`q_s` and ends at :math:`q_g` exactly.

With a :class:`SamplingGuidance` (a differentiable path cost :math:`c(P) \ge 0`, a scale
:math:`s` and a number of late steps), the last steps are classifier-guided
(:meth:`PathDiffusionPolicy.sample_residuals_guided`): with the clean estimate

.. math::
    \hat x_0 = \frac{x_t - \sqrt{1 - \bar\alpha_t}\,\epsilon_\theta}{\sqrt{\bar\alpha_t}}, \qquad
    \hat P = \mathrm{line}(q_s, q_g) + \sigma \odot \hat x_0 + \mu \ \text{(interior)},

the noise prediction becomes :math:`\epsilon \leftarrow \epsilon + s \sqrt{1 - \bar\alpha_t}\,
\nabla_{x_t} c(\hat P)` before the DDIM step, the gradient taken through :math:`\hat x_0` alone
(:math:`\epsilon_\theta` held constant): :math:`\nabla_{x_t} c = \nabla_{\hat x_0} c / \sqrt{\bar\alpha_t}`.
"""

from __future__ import annotations

import math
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
from policies.path_diffusion.checks import is_int
from policies.path_diffusion.config import PathDiffusionConfig
from policies.path_diffusion.network import PathDenoiser, SceneInputs
from policies.path_diffusion.representation import (
    condition_features,
    from_residual,
    resample_path,
    straight_line,
    to_residual,
)

__all__ = [
    "Normalizer",
    "PathDiffusionPolicy",
    "PathSampler",
    "SamplingGuidance",
    "StraightLinePaths",
    "make_schedulers",
]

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


@runtime_checkable
class SamplingGuidance(Protocol):
    r"""What guides the late DDIM steps of :meth:`PathDiffusionPolicy.sample_paths` (module
    docstring): a differentiable cost :math:`c(P) \ge 0` of paths, lowered by the guidance.

    Attributes:
        scale: :math:`s \ge 0`, the guidance weight (``cost``'s units inverted).
        last_steps: how many of the last DDIM steps are guided (all of them if more).
    """

    @property
    def scale(self) -> float: ...

    @property
    def last_steps(self) -> int: ...

    def cost(self, paths: Tensor) -> Tensor:
        """``paths`` ``(B, M, 7)`` float64 (rad) -> :math:`c(P_b)` ``(B,)``, differentiable in ``paths``."""
        ...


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
        self.ema.eval()  # the EMA copy only samples (its weights follow the network's by update_parameters)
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
    def sample_residuals(self, inputs: SceneInputs, noise: Tensor, use_ema: bool = True, start: int = 0) -> Tensor:
        """DDIM from ``noise`` ``(B, (M-2)*7)`` -> the normalised clean residuals ``(B, (M-2)*7)``;
        ``start``: the index of the first DDIM step run (``noise`` is then :math:`x_t` at that
        step's timestep, :meth:`warm_start`)."""
        net = self.sampler if use_ema else self.net
        was = net.training
        if was:  # toggling walks every submodule (about 0.4 ms): the sampler is normally in eval mode
            net.eval()
        scene = net.scene_embedding(inputs)
        x = noise
        b = x.shape[0]
        if self.config.distilled_steps:
            x = self._sample_distilled(net, x, scene, start)
        else:
            for t in self.ddim.timesteps[start:]:
                eps = net(x, t.reshape(1).expand(b), scene)
                x = self.ddim.step(eps, t, x).prev_sample
        if was:
            net.train()
        return x

    # ------------------------------------------------------------------ a distilled student
    def distilled_indices(self, start: int = 0) -> list[int]:
        r"""The indices into the timestep grid (``ddim.timesteps``, :math:`n` of them) at which a
        distilled student (``config.distilled_steps`` :math:`= k`) calls its network, from grid
        index ``start`` (0: from noise; a warm start's later index): :math:`s + \lfloor (n - s)\,j /
        k \rfloor`, :math:`j = 0 \dots k - 1`, without repeats (from noise with :math:`n = 10`:
        ``[0]``, ``[0, 5]``, ``[0, 3, 6]``, i.e. :math:`t` = 99; 99, 49; 99, 69, 39)."""
        n, k = len(self.ddim.timesteps), max(1, self.config.distilled_steps)
        return sorted({start + ((n - start) * j) // k for j in range(k)})

    def predict_clean(self, net: PathDenoiser, x: Tensor, t: Tensor, scene: Tensor) -> Tensor:
        r"""A distilled student's clean estimate at timestep ``t`` (a 0-d tensor) from :math:`x_t`
        ``(B, D)``: the network predicts the velocity :math:`v`, and
        :math:`\hat x_0 = \sqrt{\bar\alpha_t}\,x_t - \sqrt{1 - \bar\alpha_t}\,v`, clipped to the
        DDIM sampler's range (a parameterisation that stays well scaled at every :math:`t`, where
        the noise's would divide by :math:`\sqrt{\bar\alpha_{99}} = 5 \cdot 10^{-4}`)."""
        abar = float(self.ddim.alphas_cumprod[int(t)])
        v = net(x, t.reshape(1).expand(x.shape[0]), scene)
        x0 = math.sqrt(abar) * x - math.sqrt(1.0 - abar) * v
        lim = float(self.ddim.config.clip_sample_range) if self.ddim.config.clip_sample else math.inf
        return x0.clamp(-lim, lim)

    def _sample_distilled(self, net: PathDenoiser, x: Tensor, scene: Tensor, start: int) -> Tensor:
        r"""The student's sampler: at each of :meth:`distilled_indices`' timesteps the clean
        estimate :math:`\hat x_0`, then (but after the last) DDIM's deterministic jump to the next
        one, :math:`x_{t'} = \sqrt{\bar\alpha_{t'}}\,\hat x_0 + \sqrt{1 - \bar\alpha_{t'}}\,\hat
        \epsilon` with :math:`\hat\epsilon = (x_t - \sqrt{\bar\alpha_t}\,\hat x_0) / \sqrt{1 -
        \bar\alpha_t}`. Returns :math:`\hat x_0` of the last call."""
        steps = self.ddim.timesteps
        idx = self.distilled_indices(start)
        x0 = x
        for j, i in enumerate(idx):
            t = steps[i]
            x0 = self.predict_clean(net, x, t, scene)
            if j + 1 < len(idx):
                a, a_next = (float(self.ddim.alphas_cumprod[int(steps[k])]) for k in (i, idx[j + 1]))
                eps = (x - math.sqrt(a) * x0) / math.sqrt(1.0 - a)
                x = math.sqrt(a_next) * x0 + math.sqrt(1.0 - a_next) * eps
        return x0

    def residual_paths(self, x: Tensor, q_start: Tensor, q_goal: Tensor) -> Tensor:
        r"""The differentiable twin of :meth:`sample_paths`' last step: normalised residuals ``x``
        ``(B, (M-2)*7)`` and the ends ``q_start``, ``q_goal`` ``(B, 7)`` -> the paths ``(B, M, 7)``,
        :math:`P_i = q_s + \tfrac{i}{M-1}(q_g - q_s) + \sigma_i \odot x_i + \mu_i` inside and the
        ends exact (the dtype of ``x``)."""
        m = self.config.support_points
        rn = self.normalizers["residual"]
        mean = torch.as_tensor(rn.mean, dtype=x.dtype, device=x.device)  # (M-2, 7)
        std = torch.as_tensor(rn.std, dtype=x.dtype, device=x.device)
        qs, qg = q_start.to(x.dtype)[:, None], q_goal.to(x.dtype)[:, None]  # (B, 1, 7)
        w = torch.linspace(0.0, 1.0, m, dtype=x.dtype, device=x.device)[None, :, None]  # (1, M, 1)
        line = qs + w * (qg - qs)  # (B, M, 7)
        inner = line[:, 1:-1] + x.reshape(-1, m - 2, 7) * std + mean
        return torch.cat([qs, inner, qg], dim=1)

    def guidance_term(
        self, x: Tensor, eps: Tensor, t: Tensor, q_start: Tensor, q_goal: Tensor, guidance: SamplingGuidance
    ) -> Tensor:
        r"""The classifier-guidance correction of the noise prediction at step ``t``:
        :math:`s \sqrt{1 - \bar\alpha_t}\,\nabla_{x_t} c(\hat P)` ``(B, (M-2)*7)`` (dtype of ``eps``),
        for ``x`` (:math:`x_t`) and ``eps`` (:math:`\epsilon_\theta`) ``(B, (M-2)*7)``, the ends
        ``(B, 7)``. :math:`\hat x_0 = (x_t - \sqrt{1-\bar\alpha_t}\,\epsilon_\theta)/\sqrt{\bar\alpha_t}`
        in float64, clipped as the DDIM step clips it (the gradient taken at the clipped point);
        :math:`\epsilon_\theta` is a constant, so :math:`\nabla_{x_t} c = \nabla_{\hat x_0} c / \sqrt{\bar\alpha_t}`
        and the correction is :math:`s \sqrt{1 - \bar\alpha_t} / \sqrt{\bar\alpha_t}\,\nabla_{\hat x_0} c`.
        Works under an outer ``no_grad`` or ``inference_mode``."""
        abar = float(self.ddim.alphas_cumprod[int(t)])
        root, noise = math.sqrt(abar), math.sqrt(1.0 - abar)
        lim = float(self.ddim.config.clip_sample_range) if self.ddim.config.clip_sample else math.inf
        with torch.inference_mode(False), torch.enable_grad():
            x0 = ((x.double() - noise * eps.double()) / root).clamp(-lim, lim).clone().requires_grad_(True)
            cost = guidance.cost(self.residual_paths(x0, q_start.clone(), q_goal.clone())).sum()
            (grad,) = torch.autograd.grad(cost, x0)
        return (guidance.scale * noise / root * grad).to(eps.dtype)

    def sample_residuals_guided(
        self,
        inputs: SceneInputs,
        noise: Tensor,
        q_start: Tensor,
        q_goal: Tensor,
        guidance: SamplingGuidance,
        use_ema: bool = True,
        start: int = 0,
    ) -> Tensor:
        r""":meth:`sample_residuals` with the last ``guidance.last_steps`` DDIM steps guided
        (:meth:`guidance_term` added to :math:`\epsilon_\theta`; module docstring): ``noise``
        ``(B, (M-2)*7)`` and the ends ``q_start``, ``q_goal`` ``(B, 7)`` -> the normalised clean
        residuals ``(B, (M-2)*7)``. The network runs without gradients, the cost with them;
        ``start`` as in :meth:`sample_residuals`."""
        if self.config.distilled_steps:
            raise ValueError("sampling guidance steers DDIM's noise predictions: a distilled student has none")
        net = self.sampler if use_ema else self.net
        was = net.training
        if was:  # toggling walks every submodule (about 0.4 ms): the sampler is normally in eval mode
            net.eval()
        steps = self.ddim.timesteps
        first = len(steps) - min(int(guidance.last_steps), len(steps))
        with torch.no_grad():
            scene = net.scene_embedding(inputs)
        x = noise
        b = x.shape[0]
        for i, t in enumerate(steps):
            if i < start:
                continue
            with torch.no_grad():
                eps = net(x, t.reshape(1).expand(b), scene)
            if i >= first:
                eps = eps + self.guidance_term(x, eps, t, q_start, q_goal, guidance)
            with torch.no_grad():
                x = self.ddim.step(eps, t, x).prev_sample
        if was:
            net.train()
        return x

    def warm_start(self, init: ArrayLike, noise: Tensor, steps: int) -> tuple[int, Tensor]:
        r"""SDEdit-style start of DDIM's last ``steps`` steps from a known path ``init``
        ``(K, 7)``: resampled to ``M`` support points in arc length, its shape taken as the residual
        from its *own* straight line (so that it carries over to new ends, e.g. a goal
        configuration solved again) and normalised, :math:`x_0`; then, at the first of those
        steps' timestep :math:`t`,

        .. math:: x_t = \sqrt{\bar\alpha_t}\, x_0 + \sqrt{1 - \bar\alpha_t}\, z,

        ``noise`` :math:`z` ``(B, (M-2)*7)``. Returns the index of that step and :math:`x_t`
        ``(B, (M-2)*7)`` (the dtype of ``noise``)."""
        n_steps = len(self.ddim.timesteps)
        if not is_int(steps) or not 1 <= steps <= n_steps:
            raise ValueError(f"init_steps must be an int in [1, {n_steps}], got {steps!r}")
        p = np.asarray(init, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 7 or len(p) < 2 or not np.isfinite(p).all():
            raise ValueError(f"init must be a finite (K >= 2, 7) path, got shape {p.shape}")
        m = self.config.support_points
        path = resample_path(p, m)
        x0 = self.normalizers["residual"].normalize(to_residual(path, path[0], path[-1])).reshape(1, -1)
        start = n_steps - int(steps)
        abar = float(self.ddim.alphas_cumprod[int(self.ddim.timesteps[start])])
        x0t = torch.as_tensor(x0, dtype=noise.dtype)
        return start, math.sqrt(abar) * x0t + math.sqrt(1.0 - abar) * noise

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
        guidance: SamplingGuidance | None = None,
        init: ArrayLike | None = None,
        init_steps: int = 3,
    ) -> FloatArray:
        """``n`` candidate paths ``(n, M, 7)`` for one problem (``q_start``, ``q_goal`` ``(7,)``,
        ``goal`` ``(3,)``, ``key_sdf`` ``(K,)``, ``obstacles`` ``(n_obs, 17)``, ``mask``
        ``(n_obs,)``), sampled in one batch; ``path[:, 0] = q_start``, ``path[:, -1] = q_goal``.
        ``noise`` ``(n, (M-2)*7)`` replaces the generator's draw (reproducible outputs).
        ``guidance``: guide the last DDIM steps (:meth:`sample_residuals_guided`); ``None`` (the
        default) samples exactly as without the argument.
        ``init`` ``(K, 7)``: warm-start from this path (a re-plan's remaining plan) instead of pure
        noise: only the last ``init_steps`` DDIM steps run, from ``init``'s shape noised to their
        first timestep (:meth:`warm_start`); ``noise`` is then that step's noise."""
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
        start = 0
        if init is not None:
            start, z = self.warm_start(init, z, init_steps)
        if guidance is None:
            x = self.sample_residuals(inputs, z, start=start).double().cpu().numpy()
        else:
            ends = (torch.as_tensor(np.repeat(qs[None], n, 0)), torch.as_tensor(np.repeat(qg[None], n, 0)))
            x = self.sample_residuals_guided(inputs, z, *ends, guidance, start=start).double().cpu().numpy()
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
        guidance: SamplingGuidance | None = None,
        init: ArrayLike | None = None,
        init_steps: int = 3,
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
        guidance: SamplingGuidance | None = None,
        init: ArrayLike | None = None,
        init_steps: int = 3,
    ) -> FloatArray:
        """``n`` copies of the straight line ``(n, M, 7)``; the scene, noise, ``guidance`` and
        ``init`` are ignored."""
        line = straight_line(np.asarray(q_start, np.float64).reshape(7), np.asarray(q_goal, np.float64).reshape(7),
                             self.support_points)  # fmt: skip
        return np.repeat(line[None], n, axis=0)
