"""DiffusionConfig: network size, diffusion schedule, the two training stages, the ablations.

One frozen dataclass, validated in ``__post_init__``; each default is written once, here. The
default is a CPU size (trains in minutes, a 10-step DDIM plan in milliseconds); :meth:`paper`
is Section V-A/B's size (hidden dims [512, 1024, 1024, 512], self-attention at resolution 16,
batch 64, 100 + 400 epochs).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal

from cadp_gym.envs.config import FR3EnvConfig

__all__ = ["BetaSchedule", "DiffusionConfig", "PlanFrame", "PredictionType", "TrajectoryNormalization"]

BetaSchedule = Literal["linear", "scaled_linear", "squaredcos_cap_v2"]
PredictionType = Literal["epsilon"]
PlanFrame = Literal["absolute", "relative"]
TrajectoryNormalization = Literal["pooled", "per_waypoint"]
BarrierName = Literal["collision", "joint", "velocity", "torque"]


def _int(v: Any, name: str, low: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < low:
        raise ValueError(f"DiffusionConfig.{name} must be an int >= {low}, got {v!r}")
    return v


def _num(v: Any, name: str, low: float, strict: bool = False) -> float:
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    if not ok or v < low or (strict and v == low):
        raise ValueError(f"DiffusionConfig.{name} must be a finite number {'>' if strict else '>='} {low}, got {v!r}")
    return float(v)


@dataclass(frozen=True)
class DiffusionConfig:
    """Everything that defines a CADP diffusion policy and its training.

    Trajectory and conditioning:
        horizon: waypoints per plan ``H`` (50 at 10 Hz, Section V-A).
        dt: waypoint period (s).
        padded_horizon: the U-Net's sequence length ``T >= H`` (a multiple of ``2**(levels-1)``);
            the plan is padded with its last waypoint, the loss counts the first ``H``.
            ``None`` = the smallest valid length.
        n_key_configurations: ``K``, the length of the key-configuration encoding.
        use_key_configurations: ablation switch; ``False`` drops the encoding from the condition.
        encoding_clip: SDF values (m) above this are clipped before normalisation (far is far;
            an empty scene reads ``+inf``).
        plan_frame: ``"relative"`` models the plan as offsets from the configuration at the
            decision, ``"absolute"`` as joint positions (:mod:`policies.diffusion.processing`).
        anchor_start: with ``plan_frame="relative"``, subtract the sampled plan's waypoint-0 offset
            (0 in every training target) from all waypoints, so a plan starts exactly at the
            robot's configuration instead of at the network's error there.
        trajectory_normalization: ``"pooled"`` (one range per joint) or ``"per_waypoint"`` (one
            per joint and waypoint index; :class:`~policies.diffusion.processing.DiffusionProcessor`).

    Network (:class:`policies.diffusion.model.ConditionalUnet1D`):
        hidden_dims: channels per U-Net level (the down path; the up path mirrors it).
        attention_resolutions: sequence lengths at which a self-attention block follows the
            residual blocks.
        kernel_size, n_groups: temporal convolution width; GroupNorm groups.
        step_embed_dim: sinusoidal diffusion-step embedding width.
        cond_embed_dim: width of the condition MLP's output (``z`` of Eq. 19 is both, concatenated).
        attention_heads: heads of each self-attention block.

    Diffusion (diffusers' ``DDPMScheduler`` for training, ``DDIMScheduler`` for sampling):
        num_train_timesteps, beta_schedule, prediction_type, clip_sample.
        num_inference_steps: DDIM steps per plan.

    Training:
        batch_size, learning_rate (cosine annealing over all epochs of a stage), weight_decay,
        ema_decay, grad_clip.
        stage1_epochs: epochs of the standard loss (Eq. 3).
        stage2_epochs: epochs of the CADP loss (Eq. 7).
        use_cbf_loss: ablation switch; ``False`` trains stage 2 with the standard loss too.

    CADP loss (Eq. 6-7, 20):
        cbf_barriers: the barriers whose minimum is ``B``. Default: the collision barrier alone;
            Eq. 6's composite (collision, velocity, joint) is ``("collision", "joint",
            "velocity")``. With the composite, the velocity barrier of the noisy ``x0_hat``
            dominates (95 % of the training batches' ``x0_hat`` violate it) and one epoch of
            stage 2 raised the standard loss of the 2026-12-15 run from 0.009 to 0.17; with the
            collision barrier alone, to 0.013 (docs/performance.md).
        lambda1, lambda2: initial weights of the exponential weighting and of the violation
            penalty (Section V-B: 0.1, 0.05).
        gamma: :math:`\\gamma` of :math:`e^{-B/\\gamma}`.
        max_weight: cap of :math:`e^{-B/\\gamma}` (a predicted trajectory far inside a
            constraint would otherwise overflow).
        cbf_max_timestep: barrier terms only for diffusion steps ``t <`` this (``x0_hat`` at
            large ``t`` is mostly noise); ``None`` = all steps.
        adapt_rate: :math:`\\alpha` of Eq. 20; ``0`` keeps the weights fixed.
        violation_target: :math:`\\mathcal{V}_{target}` of Eq. 20.
        lambda_bounds: the adapted weights are clipped to this interval.
    """

    horizon: int = 50
    dt: float = FR3EnvConfig().dt  # the env's decision period
    padded_horizon: int | None = None
    n_key_configurations: int = 32
    use_key_configurations: bool = True
    encoding_clip: float = 0.5
    plan_frame: PlanFrame = "relative"
    trajectory_normalization: TrajectoryNormalization = "per_waypoint"
    anchor_start: bool = True

    hidden_dims: tuple[int, ...] = (32, 64, 128)
    attention_resolutions: tuple[int, ...] = ()
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 32
    cond_embed_dim: int = 64
    attention_heads: int = 4

    num_train_timesteps: int = 100
    beta_schedule: BetaSchedule = "squaredcos_cap_v2"
    prediction_type: PredictionType = "epsilon"
    clip_sample: bool = True
    num_inference_steps: int = 10

    batch_size: int = 128
    learning_rate: float = 1e-3
    weight_decay: float = 1e-6
    ema_decay: float = 0.99
    grad_clip: float = 1.0
    stage1_epochs: int = 40
    stage2_epochs: int = 20
    use_cbf_loss: bool = True

    cbf_barriers: tuple[BarrierName, ...] = ("collision",)
    lambda1: float = 0.1
    lambda2: float = 0.05
    gamma: float = 0.05
    max_weight: float = 100.0
    cbf_max_timestep: int | None = 10
    adapt_rate: float = 0.1
    violation_target: float = 0.05
    lambda_bounds: tuple[float, float] = (1e-3, 1.0)

    def __post_init__(self) -> None:
        _int(self.horizon, "horizon", 2)
        _num(self.dt, "dt", 0.0, strict=True)
        _int(self.n_key_configurations, "n_key_configurations", 1)
        if not isinstance(self.use_key_configurations, bool):
            raise ValueError("DiffusionConfig.use_key_configurations must be a bool")
        _num(self.encoding_clip, "encoding_clip", 0.0, strict=True)
        if self.plan_frame not in ("absolute", "relative"):
            raise ValueError(f"DiffusionConfig.plan_frame must be 'absolute' or 'relative', got {self.plan_frame!r}")
        if self.trajectory_normalization not in ("pooled", "per_waypoint"):
            raise ValueError(
                "DiffusionConfig.trajectory_normalization must be 'pooled' or 'per_waypoint', "
                f"got {self.trajectory_normalization!r}"
            )
        dims = tuple(self.hidden_dims)
        if not dims or any(isinstance(d, bool) or not isinstance(d, int) or d < 1 for d in dims):
            raise ValueError(f"DiffusionConfig.hidden_dims must be ints >= 1, got {self.hidden_dims!r}")
        object.__setattr__(self, "hidden_dims", dims)
        _int(self.n_groups, "n_groups", 1)
        if any(d % self.n_groups for d in dims):
            raise ValueError(f"DiffusionConfig.hidden_dims {dims} must be multiples of n_groups={self.n_groups}")
        _int(self.kernel_size, "kernel_size", 1)
        if self.kernel_size % 2 == 0:
            raise ValueError(f"DiffusionConfig.kernel_size must be odd, got {self.kernel_size}")
        _int(self.step_embed_dim, "step_embed_dim", 2)
        if self.step_embed_dim % 2:
            raise ValueError(f"DiffusionConfig.step_embed_dim must be even, got {self.step_embed_dim}")
        _int(self.cond_embed_dim, "cond_embed_dim", 1)
        _int(self.attention_heads, "attention_heads", 1)
        factor = 2 ** (len(dims) - 1)
        if self.padded_horizon is not None:
            _int(self.padded_horizon, "padded_horizon", self.horizon)
        T = self.sequence_length
        if T % factor:
            raise ValueError(f"DiffusionConfig.padded_horizon={T} must be a multiple of 2**(levels-1) = {factor}")
        res = tuple(self.attention_resolutions)
        object.__setattr__(self, "attention_resolutions", res)
        bad = [r for r in res if r not in self.level_lengths]
        if bad:
            raise ValueError(
                f"DiffusionConfig.attention_resolutions {bad} not among the level lengths {self.level_lengths}"
            )
        for r, d in zip(self.level_lengths, dims, strict=True):
            if r in res and d % self.attention_heads:
                raise ValueError(f"DiffusionConfig: {d} channels at resolution {r} not divisible by attention_heads")
        _int(self.num_train_timesteps, "num_train_timesteps", 2)
        if self.beta_schedule not in ("linear", "scaled_linear", "squaredcos_cap_v2"):
            raise ValueError(f"DiffusionConfig.beta_schedule unknown: {self.beta_schedule!r}")
        if self.prediction_type != "epsilon":
            raise ValueError(f"DiffusionConfig.prediction_type must be 'epsilon', got {self.prediction_type!r}")
        _int(self.num_inference_steps, "num_inference_steps", 1)
        if self.num_inference_steps > self.num_train_timesteps:
            raise ValueError("DiffusionConfig.num_inference_steps must be <= num_train_timesteps")
        for name in ("clip_sample", "use_cbf_loss", "anchor_start"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"DiffusionConfig.{name} must be a bool")
        _int(self.batch_size, "batch_size", 1)
        _num(self.learning_rate, "learning_rate", 0.0, strict=True)
        _num(self.weight_decay, "weight_decay", 0.0)
        if not 0.0 <= _num(self.ema_decay, "ema_decay", 0.0) < 1.0:
            raise ValueError(f"DiffusionConfig.ema_decay must be in [0, 1), got {self.ema_decay}")
        _num(self.grad_clip, "grad_clip", 0.0, strict=True)
        _int(self.stage1_epochs, "stage1_epochs", 0)
        _int(self.stage2_epochs, "stage2_epochs", 0)
        names = tuple(self.cbf_barriers)
        if not names or any(n not in ("collision", "joint", "velocity", "torque") for n in names):
            raise ValueError(f"DiffusionConfig.cbf_barriers must name barriers of Eq. 2, got {self.cbf_barriers!r}")
        object.__setattr__(self, "cbf_barriers", names)
        _num(self.lambda1, "lambda1", 0.0)
        _num(self.lambda2, "lambda2", 0.0)
        _num(self.gamma, "gamma", 0.0, strict=True)
        _num(self.max_weight, "max_weight", 1.0)
        if self.cbf_max_timestep is not None:
            _int(self.cbf_max_timestep, "cbf_max_timestep", 1)
        _num(self.adapt_rate, "adapt_rate", 0.0)
        _num(self.violation_target, "violation_target", 0.0, strict=True)
        lo, hi = (float(x) for x in self.lambda_bounds)
        if not (0 <= lo <= hi and math.isfinite(hi)):
            raise ValueError(f"DiffusionConfig.lambda_bounds must be 0 <= low <= high, got {self.lambda_bounds!r}")
        object.__setattr__(self, "lambda_bounds", (lo, hi))

    # ------------------------------------------------------------------ derived
    @property
    def sequence_length(self) -> int:
        """The U-Net's sequence length ``T``: ``padded_horizon``, or the smallest multiple of
        ``2**(levels-1)`` that holds ``horizon``."""
        if self.padded_horizon is not None:
            return int(self.padded_horizon)
        factor = 2 ** (len(self.hidden_dims) - 1)
        return -(-self.horizon // factor) * factor

    @property
    def level_lengths(self) -> tuple[int, ...]:
        """Sequence length at each U-Net level, ``T, T/2, ...``."""
        T = self.sequence_length
        return tuple(T // 2**i for i in range(len(self.hidden_dims)))

    @property
    def condition_dim(self) -> int:
        """Width of the condition vector: start ``q`` (7), velocity (7), goal (3), goal minus the
        start's TCP (3), encoding (K)."""
        return 20 + (self.n_key_configurations if self.use_key_configurations else 0)

    # ------------------------------------------------------------------ variants
    @classmethod
    def paper(cls, **changes: Any) -> DiffusionConfig:
        """Section V-A/B: hidden dims [512, 1024, 1024, 512], self-attention at resolution 16 (the
        plan padded to 64: levels 64, 32, 16, 8), K = 100 key configurations, batch 64,
        learning rate 1e-4, 100 DDPM epochs then 400 CADP epochs. For a GPU."""
        base: dict[str, Any] = dict(
            hidden_dims=(512, 1024, 1024, 512),
            padded_horizon=64,
            attention_resolutions=(16,),
            n_groups=8,
            kernel_size=5,
            step_embed_dim=128,
            cond_embed_dim=256,
            n_key_configurations=100,
            num_train_timesteps=100,
            num_inference_steps=10,
            batch_size=64,
            learning_rate=1e-4,
            ema_decay=0.999,
            stage1_epochs=100,
            stage2_epochs=400,
        )
        base.update(changes)
        return cls(**base)

    def replace(self, **changes: Any) -> DiffusionConfig:
        """A validated copy with ``changes``."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples as lists)."""
        return {
            f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v) for f in dataclasses.fields(self)
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DiffusionConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown DiffusionConfig fields {sorted(unknown)}")
        tuples = {"hidden_dims", "attention_resolutions", "cbf_barriers", "lambda_bounds"}
        kwargs: dict[str, Any] = {k: (tuple(v) if k in tuples and isinstance(v, list) else v) for k, v in d.items()}
        return cls(**kwargs)
