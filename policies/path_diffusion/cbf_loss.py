r"""Stage 2's CADP loss (Eq. 7) on the predicted clean path.

For a sample ``b`` with noisy residual :math:`x^{(t)}` and predicted noise :math:`\epsilon_\theta`,

.. math::
    \hat x^{(0)} = \mathrm{clip}\Big(\frac{x^{(t)} - \sqrt{1 - \bar\alpha_t}\,\epsilon_\theta}{\sqrt{\bar\alpha_t}},
    \pm 5\Big), \qquad \hat P = \mathrm{line}(q_s, q_g) + \sigma \odot \hat x^{(0)} + \mu,

and the barrier of the whole path is the smallest of the configuration barriers over its interior
points,

.. math::
    B_b = \min_{1 \le i \le M-2} \min\big(\mathrm{SDF}(\hat P_i) - \delta_{safe},\ B_{joint}(\hat P_i)\big),

with :class:`cadp_gym.safety.torch_barriers.TorchBarriers` in the sample's own scene (differentiable
in :math:`\hat P`, hence in :math:`\theta`). The loss is the one of
:func:`policies.diffusion.losses.cadp_loss` (exponential weighting :math:`\lambda_1 e^{-B/\gamma}`
of the denoising error and the squared violation :math:`\lambda_2 \max(0, -B)^2`), for the steps
:math:`t <` ``max_timestep`` only. The velocity and torque barriers of the paper's Eq. 6 are not
here: the path has no timing, and TOPP-RA's retiming enforces the velocity and acceleration limits
by construction.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.scene import Scene
from policies.diffusion.losses import BarrierBank

__all__ = ["CBFSettings", "PathBarriers"]


@dataclass(frozen=True)
class CBFSettings:
    """Eq. 7's weights and where they apply (the defaults of :class:`policies.diffusion.DiffusionConfig`)."""

    lambda1: float = 0.1
    lambda2: float = 0.05
    gamma: float = 0.05
    max_weight: float = 100.0
    max_timestep: int = 10
    episodes_per_batch: int = 16

    def __post_init__(self) -> None:
        if min(self.lambda1, self.lambda2) < 0 or self.gamma <= 0 or self.max_weight < 1:
            raise ValueError(f"CBFSettings: need lambdas >= 0, gamma > 0, max_weight >= 1, got {self}")
        if self.max_timestep < 1 or self.episodes_per_batch < 1:
            raise ValueError(f"CBFSettings: max_timestep and episodes_per_batch must be >= 1, got {self}")


class PathBarriers:
    """:math:`B_b` of predicted paths in their training scenes (the per-scene
    :class:`TorchBarriers` of :class:`policies.diffusion.losses.BarrierBank`, made on first use).

    ``limits``: one :class:`SafetyLimits` for all scenes, or one per scene: the limits each
    demonstration was made under (:func:`policies.diffusion.data.demonstration_limits`; the
    narrow passage's ``delta_safe`` is 0, and judged by the default 5 cm its own demonstrations
    would "violate" the barrier, ``docs/paper-notes.md``)."""

    def __init__(self, scenes: Sequence[Scene], limits: SafetyLimits | Sequence[SafetyLimits] | None = None) -> None:
        self.bank = BarrierBank(scenes, limits=limits)

    def path_barrier(self, paths: Tensor, scene: Tensor) -> Tensor:
        """``paths`` ``(B, M, 7)`` (rad), ``scene`` ``(B,)`` indices -> :math:`B_b` ``(B,)`` over the
        interior points (module docstring)."""
        inner = paths[:, 1:-1]
        b, m, _ = inner.shape
        out = torch.empty(b, m, dtype=paths.dtype)
        parts, rows = [], []
        for s in torch.unique(scene).tolist():
            idx = torch.nonzero(scene == s).reshape(-1)
            lim = self.bank.limits[int(s)]
            q = inner[idx]
            lo = torch.tensor(lim.q_min, dtype=paths.dtype)
            hi = torch.tensor(lim.q_max, dtype=paths.dtype)
            joint = torch.minimum(q - lo, hi - q).amin(dim=-1) - lim.joint_margin  # (b_s, m)
            sdf = self.bank.barriers(int(s)).sdf(q.reshape(-1, 7)).reshape(len(idx), m)
            parts.append(torch.minimum(sdf - lim.delta_safe, joint))
            rows.append(idx)
        out = out.index_put((torch.cat(rows),), torch.cat(parts))
        return out.amin(dim=1)
