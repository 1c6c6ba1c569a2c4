r"""The training objectives: the standard loss (Eq. 3) and the CADP loss (Eq. 6-7, 20).

Per sample ``b`` of a batch (clean plan :math:`\xi^{(0)}`, noise :math:`\epsilon`, step :math:`t`,
:math:`\xi^{(t)} = \sqrt{\bar\alpha_t}\,\xi^{(0)} + \sqrt{1 - \bar\alpha_t}\,\epsilon`):

.. math::
    \ell_b = \frac{1}{7H} \sum_{k < H, j} (\epsilon - \epsilon_\theta)_{kj}^2
    \quad \text{(the padded tail } k \ge H \text{ is not counted)}, \qquad
    \mathcal{L}_{standard} = \frac{1}{B} \sum_b \ell_b .

The barrier is evaluated on the predicted clean plan, differentiably,

.. math::
    \hat\xi^{(0)} = \mathrm{clip}\Big(\frac{\xi^{(t)} - \sqrt{1 - \bar\alpha_t}\,\epsilon_\theta}
    {\sqrt{\bar\alpha_t}}, -1, 1\Big) \ \text{(normalised)}, \qquad
    B_b = \min_{k < H} \min_{i \in \mathcal{B}} B_i(\hat q_k, \dot{\hat q}_k, \ddot{\hat q}_k, t_0 + k\,dt),

with :math:`\hat q` the unnormalised :math:`\hat\xi^{(0)}`, :math:`\mathcal{B}` the configured
barriers (Eq. 6: collision, velocity, joint; :class:`cadp_gym.safety.torch_barriers.TorchBarriers`
in the demonstration's own scene) and the measured start velocity as :math:`\dot{\hat q}_0`. Then

.. math::
    \mathcal{L}_{CADP} = \frac{1}{B} \sum_b \Big(\ell_b + \lambda_1 m_b\, w_b\, \ell_b
    + \lambda_2 m_b \max(0, -B_b)^2\Big), \qquad
    w_b = \exp\big(\min(-B_b / \gamma,\ \log w_{max})\big),

with :math:`m_b = \mathbb{I}[t_b < t_{max}]` (``cbf_max_timestep``): at large ``t`` the estimate
:math:`\hat\xi^{(0)}` is mostly noise. The weight is not detached, so the gradient carries Eq. 8's
:math:`\frac{1}{\gamma} \frac{\partial B}{\partial q} \frac{\partial q}{\partial \theta} e^{-B/\gamma}` term.

Eq. 20 (per epoch): :math:`\lambda_i \leftarrow \mathrm{clip}(\lambda_i \exp(\alpha (\mathcal{V}_i -
\mathcal{V}_{target}) / \mathcal{V}_{target}))` with :math:`\mathcal{V}_1 = \mathcal{V}_2` the
epoch's fraction of masked samples whose :math:`\hat\xi^{(0)}` violates the composite barrier
(:math:`B < 0`): Eq. 6 is one barrier, so there is one violation rate. The fraction within
:math:`\gamma` of it (:math:`B < \gamma`) is logged as well.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel
from cadp_gym.safety.torch_barriers import TorchBarriers
from cadp_gym.scene import Scene
from policies.diffusion.config import DiffusionConfig
from policies.diffusion.processing import RangeNormalizer

__all__ = [
    "BarrierBank",
    "LossTerms",
    "adapt_weights",
    "cadp_loss",
    "epsilon_mse",
    "predicted_clean",
    "unnormalized_plan",
    "violation_rates",
]


def epsilon_mse(eps_pred: Tensor, eps: Tensor, horizon: int) -> Tensor:
    """:math:`\\ell_b`: ``(B, T, 7)`` twice -> ``(B,)``, the mean over the first ``horizon`` waypoints."""
    if eps_pred.shape != eps.shape or eps.ndim != 3:
        raise ValueError(
            f"eps_pred and eps must be one (B, T, 7) shape, got {tuple(eps_pred.shape)}, {tuple(eps.shape)}"
        )
    return ((eps_pred - eps)[:, :horizon] ** 2).mean(dim=(1, 2))


def predicted_clean(sample: Tensor, eps_pred: Tensor, alphas_cumprod: Tensor, timesteps: Tensor) -> Tensor:
    r""":math:`\hat\xi^{(0)} = (\xi^{(t)} - \sqrt{1 - \bar\alpha_t}\,\epsilon_\theta) / \sqrt{\bar\alpha_t}`,
    clipped to ``[-1, 1]``: ``(B, T, 7)`` -> ``(B, T, 7)``; ``alphas_cumprod`` the scheduler's
    ``(N,)``, ``timesteps`` ``(B,)``."""
    a = alphas_cumprod.to(sample.device, sample.dtype)[timesteps].reshape(-1, 1, 1)
    return ((sample - (1.0 - a).sqrt() * eps_pred) / a.sqrt()).clamp(-1.0, 1.0)


class BarrierBank:
    """Differentiable barriers of the training scenes: one :class:`TorchBarriers` per scene, made
    on first use (float32, CPU by default). ``limits``: one :class:`SafetyLimits` for all
    scenes, or one per scene (:func:`policies.diffusion.data.demonstration_limits`: the limits
    the demonstrations were made under)."""

    def __init__(
        self,
        scenes: Sequence[Scene],
        config: DiffusionConfig | None = None,
        model: RobotModel | None = None,
        limits: SafetyLimits | Sequence[SafetyLimits] | None = None,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str = "cpu",
    ) -> None:
        self.scenes = tuple(scenes)
        self.config = config
        self.model = RobotModel.fr3() if model is None else model
        if limits is None or isinstance(limits, SafetyLimits):
            self.limits: tuple[SafetyLimits, ...] = (SafetyLimits() if limits is None else limits,) * len(self.scenes)
        else:
            self.limits = tuple(limits)
            if len(self.limits) != len(self.scenes):
                raise ValueError(f"{len(self.limits)} limits for {len(self.scenes)} scenes")
        self.dtype = dtype
        self.device = torch.device(device)
        self._cache: dict[int, TorchBarriers] = {}

    def barriers(self, scene_index: int) -> TorchBarriers:
        """The :class:`TorchBarriers` of scene ``scene_index``."""
        tb = self._cache.get(scene_index)
        if tb is None:
            field = ObstacleField(self.scenes[scene_index])
            tb = TorchBarriers(self.model, field, self.limits[scene_index], dtype=self.dtype, device=self.device)
            self._cache[scene_index] = tb
        return tb

    def composite(self, q: Tensor, scene_index: NDArray[np.intp], t0: Tensor, qd0: Tensor | None = None) -> Tensor:
        r""":math:`B_b = \min_{k, i} B_i` of plans ``q`` ``(B, H, 7)`` (rad) in scenes ``(B,)``
        starting at times ``t0`` ``(B,)`` with velocities ``qd0`` ``(B, 7)`` -> ``(B,)``
        (differentiable in ``q``)."""
        b = q.shape[0]
        scene_index = np.asarray(scene_index).reshape(-1)
        if scene_index.shape != (b,):
            raise ValueError(f"scene_index must be ({b},), got {scene_index.shape}")
        if self.config is None:
            raise ValueError("BarrierBank.composite needs the DiffusionConfig (its dt and cbf_barriers)")
        out = torch.empty(b, dtype=q.dtype, device=q.device)
        parts = []
        rows = []
        for s in np.unique(scene_index):
            idx = np.flatnonzero(scene_index == s)
            it = torch.as_tensor(idx, device=q.device)
            tb = self.barriers(int(s))
            v0 = None if qd0 is None else qd0[it]
            vals = tb.evaluate(q[it], self.config.dt, t0[it], v0)
            comp = torch.stack([vals[n] for n in self.config.cbf_barriers]).amin(dim=0)  # (b_s, H)
            parts.append(comp.amin(dim=1).to(q.dtype))
            rows.append(it)
        if parts:
            out = out.index_put((torch.cat(rows),), torch.cat(parts))
        return out


@dataclass(frozen=True)
class LossTerms:
    """One batch's loss and its parts (scalars; ``barrier`` ``(B,)`` detached, ``mask`` ``(B,)``)."""

    loss: Tensor
    standard: Tensor
    weighted: Tensor
    penalty: Tensor
    barrier: Tensor
    mask: Tensor


def cadp_loss(
    mse: Tensor, barrier: Tensor, mask: Tensor, lambda1: float, lambda2: float, gamma: float, max_weight: float
) -> LossTerms:
    """Eq. 7 from the per-sample :math:`\\ell_b` ``(B,)``, :math:`B_b` ``(B,)`` and :math:`m_b`
    ``(B,)`` bool (module docstring). With ``lambda1 = lambda2 = 0`` it is the standard loss."""
    if not (mse.shape == barrier.shape == mask.shape and mse.ndim == 1):
        raise ValueError("mse, barrier and mask must be one (B,) shape")
    m = mask.to(mse.dtype)
    w = torch.exp(torch.clamp(-barrier / gamma, max=math.log(max_weight)))
    weighted = (m * w * mse).mean()
    penalty = (m * torch.relu(-barrier) ** 2).mean()
    standard = mse.mean()
    loss = standard + lambda1 * weighted + lambda2 * penalty
    return LossTerms(loss, standard, weighted, penalty, barrier.detach(), mask)


def violation_rates(barrier: Tensor, mask: Tensor, gamma: float) -> tuple[float, float]:
    """:math:`(\\mathcal{V}_1, \\mathcal{V}_2)`: fractions of masked samples with ``B < gamma`` and ``B < 0``."""
    b = barrier[mask]
    if b.numel() == 0:
        return 0.0, 0.0
    return float((b < gamma).float().mean()), float((b < 0).float().mean())


def adapt_weights(
    lambdas: tuple[float, float], rates: tuple[float, float], target: float, rate: float, bounds: tuple[float, float]
) -> tuple[float, float]:
    r"""Eq. 20 for both weights: :math:`\lambda_i \exp(\alpha (\mathcal{V}_i - \mathcal{V}_t) / \mathcal{V}_t)`, clipped
    (a weight of 0 stays 0: that term is off)."""
    lo, hi = bounds
    return tuple(  # type: ignore[return-value]
        0.0 if lam == 0 else float(np.clip(lam * math.exp(rate * (v - target) / target), lo, hi))
        for lam, v in zip(lambdas, rates, strict=True)
    )


def unnormalized_plan(x0: Tensor, normalizer: RangeNormalizer, horizon: int) -> Tensor:
    """The first ``horizon`` waypoints of a normalised plan ``(B, T, 7)``, in rad: ``(B, H, 7)``."""
    return normalizer.unnormalize_torch(x0[:, :horizon])
