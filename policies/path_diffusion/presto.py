r"""PRESTO (Seo et al. 2024, arXiv 2409.16012) on the path diffusion backbone: its training loss
and its post-hoc path optimisation.

**Training loss** (stage 2 of :mod:`policies.path_diffusion.train` with ``--stage2-loss presto``).
For a sample ``b`` with denoising error :math:`\ell_b` (Eq. 3), predicted clean path
:math:`\hat P` ``(M, 7)`` (the one-step :math:`\hat x_0` mapped to a path as in
:mod:`~policies.path_diffusion.cbf_loss`) and demonstration :math:`D` ``(M, 7)`` (its clean
residual mapped the same way), with the clearance :math:`s_i = \mathrm{SDF}(\hat P_i) -
\delta_{safe}` of the interior points in the sample's own scene,

.. math::
    \mathcal L = w_d\,\frac1B \sum_b \ell_b
    + w_c\,\frac1B \sum_b m_b\, C(\hat P_b)
    + w_s\,\frac1B \sum_b m_b\, S(\hat P_b)
    + w_f\,\frac1B \sum_b m_b\, F(\hat P_b, D_b),

.. math::
    C(P) = \sum_{i=1}^{M-2} \max(0,\ \mu - s_i)^2, \quad
    S(P) = \frac{1}{M-1} \sum_{i=0}^{M-2} \lVert P_{i+1} - P_i \rVert^2, \quad
    F(P, D) = \frac{1}{M-2} \sum_{i=1}^{M-2} \lVert p(P_i) - p(D_i) \rVert^2,

with :math:`p` the tool centre point (:meth:`TorchBarriers.tcp
<cadp_gym.safety.torch_barriers.TorchBarriers.tcp>`), :math:`\mu` the hinge margin and
:math:`m_b = \mathbb I[\bar\alpha_{t_b} \ge \bar\alpha_{min}]`. PRESTO's weights
:math:`(w_d, w_c, w_s, w_f) = (1, 0.05, 0.005, 0.1)` and :math:`\mu` = 0.01 m are
:class:`PrestoWeights`' defaults. :math:`C` is in m², :math:`S` in rad², :math:`F` in m². The
clearance is that of the sphere cover at the ``M - 2`` support points (PRESTO sweeps the spheres
between waypoints).

The mask stands in for PRESTO's v-prediction: there :math:`\hat x_0 = \sqrt{\bar\alpha_t}\,x_t -
\sqrt{1 - \bar\alpha_t}\,v_\theta` moves at most as much as the network's error
(:math:`|\partial \hat x_0 / \partial v_\theta| \le 1`) at every step; our
:math:`\epsilon`-prediction's :math:`\hat x_0` moves :math:`\sqrt{(1 - \bar\alpha_t) / \bar\alpha_t}`
times the error, no more than 1 where :math:`\bar\alpha_t \ge 1/2` (the default
:math:`\bar\alpha_{min}`; the first 49 of 100 steps of the kept schedule). At the last steps the
estimate is the clip of noise and the terms would be those of random paths.

**Post-hoc optimisation** (:class:`PrestoOptimiser`, the PRESTO baseline's plan step): projected
gradient descent on the interior points of a sampled path, the ends fixed,

.. math::
    c(P) = \sum_{i=1}^{M-2} \max(0,\ \mu - s_i)^2 + w \sum_{i=1}^{M-2} \lVert P_{i+1} - 2 P_i + P_{i-1} \rVert^2,
    \qquad P^{k+1}_{1:M-2} = \Pi\big(P^k_{1:M-2} - \eta\, \nabla c(P^k)\big),

:math:`\Pi` the clamp into :math:`[q_{min} + m_q, q_{max} - m_q]`, ``K`` steps from :math:`P^0 =
\Pi(P)`; each path is the iterate of smallest :math:`c`, so its cost is never above that of
:math:`\Pi(P)`. The obstacles are those of the scene at ``t = 0`` (a moving one where it is then).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import Tensor

from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel
from cadp_gym.safety.torch_barriers import TorchBarriers
from cadp_gym.scene import Scene
from policies.diffusion.losses import BarrierBank
from policies.path_diffusion.checks import is_int, is_number

__all__ = [
    "OptimiserConfig",
    "PrestoOptimiser",
    "PrestoTerms",
    "PrestoWeights",
    "collision_hinge",
    "fk_distance",
    "presto_loss",
    "scene_clearance",
    "second_differences",
    "smoothness",
    "tcp_path",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PrestoWeights:
    r"""PRESTO's training loss (module docstring).

    Attributes:
        denoise, collision, smoothness, fk: :math:`w_d, w_c, w_s, w_f` (PRESTO's 1, 0.05, 0.005, 0.1).
        margin: :math:`\mu` (m), the clearance beyond :math:`\delta_{safe}` below which the hinge acts.
        min_alpha_bar: :math:`\bar\alpha_{min}`, the auxiliary terms count for the steps with
            :math:`\bar\alpha_t \ge \bar\alpha_{min}` only (0: every step; module docstring).
        episodes_per_batch: the scenes a stage-2 batch is drawn from (one differentiable SDF each,
            as :class:`~policies.path_diffusion.cbf_loss.CBFSettings`').
    """

    denoise: float = 1.0
    collision: float = 0.05
    smoothness: float = 0.005
    fk: float = 0.1
    margin: float = 0.01
    min_alpha_bar: float = 0.5
    episodes_per_batch: int = 16

    def __post_init__(self) -> None:
        for name in ("denoise", "collision", "smoothness", "fk", "margin"):
            if not is_number(getattr(self, name)):
                raise ValueError(f"PrestoWeights.{name} must be a finite number >= 0, got {getattr(self, name)!r}")
        if not is_number(self.min_alpha_bar) or self.min_alpha_bar > 1:
            raise ValueError(f"PrestoWeights.min_alpha_bar must be in [0, 1], got {self.min_alpha_bar!r}")
        if not is_int(self.episodes_per_batch) or self.episodes_per_batch < 1:
            raise ValueError(f"PrestoWeights.episodes_per_batch must be an int >= 1, got {self.episodes_per_batch!r}")


@dataclass(frozen=True)
class PrestoTerms:
    """One batch's loss and its unweighted terms (scalars): ``loss`` = ``denoise * w_d +
    collision * w_c + smoothness * w_s + fk * w_f``; ``masked`` the samples the auxiliary terms saw."""

    loss: Tensor
    denoise: Tensor
    collision: Tensor
    smoothness: Tensor
    fk: Tensor
    masked: int


# ---------------------------------------------------------------------- the terms
def collision_hinge(clearance: Tensor, margin: float) -> Tensor:
    r""":math:`C = \sum_i \max(0, \mu - s_i)^2`: clearances ``(B, M - 2)`` (m) -> ``(B,)`` (m²)."""
    return (torch.relu(margin - clearance) ** 2).sum(dim=-1)


def smoothness(paths: Tensor) -> Tensor:
    r""":math:`S = \frac{1}{M-1} \sum_i \lVert P_{i+1} - P_i \rVert^2`: ``(B, M, 7)`` -> ``(B,)`` (rad²).
    Among the paths with the same ends the straight line has the least, :math:`\lVert q_g - q_s
    \rVert^2 / (M-1)^2` (Cauchy-Schwarz)."""
    return (torch.diff(paths, dim=-2) ** 2).sum(dim=-1).mean(dim=-1)


def second_differences(paths: Tensor) -> Tensor:
    r""":math:`\sum_{i=1}^{M-2} \lVert P_{i+1} - 2 P_i + P_{i-1} \rVert^2`: ``(B, M, 7)`` -> ``(B,)``
    (rad²); 0 for points equally spaced on a line."""
    d2 = paths[:, 2:] - 2.0 * paths[:, 1:-1] + paths[:, :-2]
    return (d2**2).sum(dim=(1, 2))


def tcp_path(kinematics: TorchBarriers, paths: Tensor) -> Tensor:
    """The tool centre points of ``paths`` ``(..., M, 7)`` -> ``(..., M, 3)`` (m, differentiable)."""
    return kinematics.tcp(kinematics.frames(paths))


def fk_distance(kinematics: TorchBarriers, paths: Tensor, demo: Tensor) -> Tensor:
    r""":math:`F = \frac{1}{M-2} \sum_i \lVert p(P_i) - p(D_i) \rVert^2` over the interior points:
    ``paths``, ``demo`` ``(B, M, 7)`` -> ``(B,)`` (m²)."""
    d = tcp_path(kinematics, paths[:, 1:-1]) - tcp_path(kinematics, demo[:, 1:-1])
    return (d**2).sum(dim=-1).mean(dim=-1)


def scene_clearance(bank: BarrierBank, paths: Tensor, scene: Tensor) -> Tensor:
    r""":math:`s_i = \mathrm{SDF}(P_i) - \delta_{safe}` of the interior points, each path in its own
    scene of ``bank`` (its limits' :math:`\delta_{safe}`): ``paths`` ``(B, M, 7)``, ``scene``
    ``(B,)`` indices -> ``(B, M - 2)`` (m, differentiable; ``+inf`` where nothing is there)."""
    inner = paths[:, 1:-1]
    b, m, _ = inner.shape
    parts, rows = [], []
    for s in torch.unique(scene).tolist():
        idx = torch.nonzero(scene == s).reshape(-1)
        sdf = bank.barriers(int(s)).sdf(inner[idx].reshape(-1, 7)).reshape(len(idx), m)
        parts.append(sdf.to(paths.dtype) - bank.limits[int(s)].delta_safe)
        rows.append(idx)
    out = torch.empty(b, m, dtype=paths.dtype)
    if parts:
        out = out.index_put((torch.cat(rows),), torch.cat(parts))
    return out


def presto_loss(
    mse: Tensor,
    paths: Tensor,
    demo: Tensor,
    scene: Tensor,
    bank: BarrierBank,
    weights: PrestoWeights,
    mask: Tensor | None = None,
) -> PrestoTerms:
    r"""PRESTO's training loss (module docstring).

    Args:
        mse: :math:`\ell_b` ``(B,)``, the per-sample denoising error.
        paths: :math:`\hat P` ``(B, M, 7)`` (rad), the predicted clean paths (differentiable).
        demo: :math:`D` ``(B, M, 7)`` (rad), the demonstrations' paths.
        scene: ``(B,)`` the scene index of each sample in ``bank``.
        bank: the training scenes' differentiable barriers (SDF and :math:`\delta_{safe}`; the
            kinematics of the first sample's scene serve all: one robot).
        weights: :math:`w` and :math:`\mu`.
        mask: :math:`m_b` ``(B,)`` bool (``None``: all).

    Returns:
        :class:`PrestoTerms`, each auxiliary term the mean over all ``B`` (zero where unmasked).
    """
    b = mse.shape[0]
    if paths.shape != demo.shape or paths.ndim != 3 or paths.shape[0] != b or scene.shape != (b,):
        raise ValueError(
            f"need mse (B,), paths and demo (B, M, 7), scene (B,); got {tuple(mse.shape)}, "
            f"{tuple(paths.shape)}, {tuple(demo.shape)}, {tuple(scene.shape)}"
        )
    m = torch.ones(b, dtype=torch.bool) if mask is None else mask
    zero = mse.new_zeros(())
    collision = smooth = fk = zero
    n = int(m.sum())
    if n:
        p, sc = paths[m], scene[m]
        collision = collision_hinge(scene_clearance(bank, p, sc), weights.margin).sum() / b
        smooth = smoothness(p).sum() / b
        fk = fk_distance(bank.barriers(int(sc[0])), p, demo[m].to(p.dtype)).sum() / b
    denoise = mse.mean()
    w = weights
    loss = w.denoise * denoise + w.collision * collision + w.smoothness * smooth + w.fk * fk
    return PrestoTerms(loss, denoise, collision, smooth, fk, n)


# ---------------------------------------------------------------------- the post-hoc optimisation
@dataclass(frozen=True)
class OptimiserConfig:
    r"""PRESTO's post-hoc path optimisation (module docstring).

    Attributes:
        iterations: ``K`` gradient steps (0: the clamp alone).
        step: :math:`\eta` (rad² per unit of cost, plain gradient descent).
        margin: :math:`\mu` (m), as in training.
        smoothness: :math:`w` of the second differences (m² of hinge per rad²).

    The smoothness term alone is a quadratic whose Hessian has eigenvalues below :math:`32 w`, so
    plain descent on it is stable only for :math:`16 \eta w < 1` (checked). The defaults raise the
    smallest clearance of the kept CADP policy's paths in Cluttered by about 3 cm on average in
    10 steps, none of them lowered; a step twice as large (:math:`16 \eta w = 0.8`) lowers some,
    and :math:`w = 0` leaves kinks that TOPP-RA pays for in time (``python -m benchmarks.presto_optimiser``).
    """

    iterations: int = 10
    step: float = 0.5
    margin: float = 0.01
    smoothness: float = 0.05

    def __post_init__(self) -> None:
        if not is_int(self.iterations) or self.iterations < 0:
            raise ValueError(f"OptimiserConfig.iterations must be an int >= 0, got {self.iterations!r}")
        if not is_number(self.step, strict=True):
            raise ValueError(f"OptimiserConfig.step must be a finite number > 0, got {self.step!r}")
        for name in ("margin", "smoothness"):
            if not is_number(getattr(self, name)):
                raise ValueError(f"OptimiserConfig.{name} must be a finite number >= 0, got {getattr(self, name)!r}")
        if 16.0 * self.step * self.smoothness >= 1.0:
            raise ValueError(
                f"OptimiserConfig: step * smoothness = {self.step * self.smoothness:g} diverges on the smoothness "
                "term (need 16 step smoothness < 1)"
            )


class PrestoOptimiser:
    r"""PRESTO's post-hoc optimisation of sampled paths in one scene (module docstring).

    Args:
        scene: the obstacles (at ``t = 0``) and the table.
        limits: :math:`\delta_{safe}`, the joint limits and :math:`m_q`.
        config: ``K``, :math:`\eta`, :math:`\mu`, :math:`w` (default :class:`OptimiserConfig`).
        model: the robot's sphere cover (default ``RobotModel.fr3()``).
    """

    def __init__(
        self,
        scene: Scene,
        limits: SafetyLimits,
        config: OptimiserConfig | None = None,
        model: RobotModel | None = None,
    ) -> None:
        self.config = OptimiserConfig() if config is None else config
        if not isinstance(self.config, OptimiserConfig):
            raise TypeError(f"config must be an OptimiserConfig, got {type(config).__name__}")
        self.scene, self.limits = scene, limits
        self.barriers = TorchBarriers(RobotModel.fr3() if model is None else model, ObstacleField(scene), limits)
        tb = self.barriers
        self._lo, self._hi = tb.q_min + limits.joint_margin, tb.q_max - limits.joint_margin  # (7,)

    def clearance(self, paths: Tensor) -> Tensor:
        r"""``(B, M, 7)`` -> :math:`s_i = \mathrm{SDF}(P_i) - \delta_{safe}` ``(B, M - 2)`` (m)."""
        inner = paths[:, 1:-1]
        b, m, _ = inner.shape
        return self.barriers.sdf(inner.reshape(-1, 7)).reshape(b, m) - self.limits.delta_safe

    def cost(self, paths: Tensor) -> Tensor:
        r""":math:`c(P)` of ``(B, M, 7)`` (float64) -> ``(B,)``."""
        c = self.config
        return collision_hinge(self.clearance(paths), c.margin) + c.smoothness * second_differences(paths)

    def optimise(self, paths: ArrayLike) -> FloatArray:
        r"""The optimised paths: ``(B, M, 7)`` (rad) -> ``(B, M, 7)``, the ends the given ones
        exactly, the interior inside the joint box, each the iterate of least :math:`c`."""
        p0 = torch.as_tensor(np.asarray(paths, dtype=np.float64), dtype=self.barriers.dtype)
        if p0.ndim != 3 or p0.shape[-1] != 7 or p0.shape[1] < 3:
            raise ValueError(f"paths must be (B, M, 7) with M >= 3, got {tuple(p0.shape)}")
        c = self.config
        ends = (p0[:, :1], p0[:, -1:])
        inner = torch.clamp(p0[:, 1:-1], self._lo, self._hi)
        best = torch.cat([ends[0], inner, ends[1]], dim=1)
        with torch.inference_mode(False), torch.enable_grad():
            x = inner.clone().requires_grad_(True)
            best_cost = torch.full((p0.shape[0],), math.inf, dtype=p0.dtype)
            for k in range(c.iterations + 1):
                path = torch.cat([ends[0], x, ends[1]], dim=1)
                cost = self.cost(path)
                better = cost.detach() < best_cost
                best = torch.where(better[:, None, None], path.detach(), best)
                best_cost = torch.where(better, cost.detach(), best_cost)
                if k == c.iterations:
                    break
                (grad,) = torch.autograd.grad(cost.sum(), x)
                x = torch.clamp(x.detach() - c.step * grad, self._lo, self._hi).requires_grad_(True)
        out: FloatArray = best.numpy().astype(np.float64)
        return out
