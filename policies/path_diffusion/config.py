"""The configuration of a goal-configuration path diffusion policy (one frozen dataclass).

Every default is written once, here. The network sizes are the 2-core CPU backbone of
``docs/paper-notes.md`` (a FiLM MLP, about 4M parameters); the schedule is the one the existing
U-Net policy uses (DDPM with 100 steps for training, DDIM with 10 trailing steps for sampling).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal

__all__ = ["PathDiffusionConfig"]

# Per-sample condition features (policies.path_diffusion.representation.condition_features):
# q_s (7), q_g (7), q_g - q_s (7), goal (3), goal - p(q_s) (3).
CONDITION_DIM = 27
# Per-obstacle features of the set encoder (representation.obstacle_features).
OBSTACLE_FEATURES = 22


@dataclass(frozen=True)
class PathDiffusionConfig:
    """What a path diffusion policy is: its representation, network and noise schedule.

    Attributes:
        support_points: ``M``, the points of the time-normalised path from the start to the goal
            configuration (both ends included and pinned; the network sees the ``M - 2`` interior).
        width: hidden width of the FiLM MLP.
        depth: residual FiLM blocks.
        embed_dim: width of the time, condition, key and obstacle embeddings.
        use_key_configurations: condition on the K key-configuration SDFs (Eq. 4-5).
        n_key_configurations: ``K`` (Table I's K_base = 100).
        use_obstacle_encoder: condition on a DeepSets encoding of the observed obstacle rows.
        key_sdf_clip: ``(lo, hi)`` m, the key SDFs are clipped to this before normalisation.
        num_train_timesteps: DDPM steps ``T``.
        num_inference_steps: DDIM steps at sampling.
        beta_schedule: diffusers' beta schedule name.
        dropout: dropout inside the residual blocks.
        distilled_steps: ``0``: the network predicts the noise and DDIM samples over its
            ``num_inference_steps`` timesteps (a diffusion policy). ``k >= 1``: a distilled
            student (:mod:`policies.path_diffusion.distill`): the network predicts the clean path
            through the velocity parameterisation and sampling takes ``k`` network calls at
            points of the same timestep grid (:meth:`PathDiffusionPolicy.distilled_indices
            <policies.path_diffusion.policy.PathDiffusionPolicy.distilled_indices>`).
    """

    support_points: int = 50
    width: int = 512
    depth: int = 4
    embed_dim: int = 256
    use_key_configurations: bool = True
    n_key_configurations: int = 100
    use_obstacle_encoder: bool = True
    key_sdf_clip: tuple[float, float] = (-0.1, 0.6)
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    beta_schedule: Literal["squaredcos_cap_v2", "linear", "scaled_linear"] = "squaredcos_cap_v2"
    dropout: float = 0.0
    distilled_steps: int = 0

    def __post_init__(self) -> None:
        for name in ("support_points", "width", "depth", "embed_dim", "n_key_configurations"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"PathDiffusionConfig.{name} must be an int >= 1, got {v!r}")
        if self.support_points < 3:
            raise ValueError(f"PathDiffusionConfig.support_points must be >= 3, got {self.support_points}")
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError(
                f"need 1 <= num_inference_steps <= num_train_timesteps, got {self.num_inference_steps}, "
                f"{self.num_train_timesteps}"
            )
        lo, hi = (float(x) for x in self.key_sdf_clip)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(
                f"PathDiffusionConfig.key_sdf_clip must be finite (lo, hi) with lo < hi, got {self.key_sdf_clip}"
            )
        object.__setattr__(self, "key_sdf_clip", (lo, hi))
        d = self.distilled_steps
        if isinstance(d, bool) or not isinstance(d, int) or not 0 <= d <= self.num_inference_steps:
            raise ValueError(
                f"PathDiffusionConfig.distilled_steps must be an int in [0, num_inference_steps], got {d!r}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"PathDiffusionConfig.dropout must be in [0, 1), got {self.dropout}")

    @property
    def interior_dim(self) -> int:
        """``(M - 2) * 7``: the flattened residual the network denoises."""
        return (self.support_points - 2) * 7

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict (tuples as lists)."""
        d = dataclasses.asdict(self)
        d["key_sdf_clip"] = list(self.key_sdf_clip)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PathDiffusionConfig:
        """The inverse of :meth:`to_dict`; unknown keys are an error."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown PathDiffusionConfig fields {sorted(unknown)}")
        kw = dict(d)
        if "key_sdf_clip" in kw:
            kw["key_sdf_clip"] = tuple(kw["key_sdf_clip"])
        return cls(**kw)
