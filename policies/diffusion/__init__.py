"""The CADP diffusion policy (Sections IV-A, IV-B, V-A, V-B): config, network, normalisation,
training windows, losses, sampling, checkpoints and training.

Module layout: ``config`` (DiffusionConfig), ``model`` (the FiLM U-Net), ``processing``
(normalisers), ``data`` (DemonstrationLike, windows, key-configuration candidates), ``demos``
(synthetic and planner demonstration sets), ``losses`` (Eq. 3, 6-8, 20), ``policy``
(DiffusionPolicy, DiffusionAgent), ``checkpoint``, ``train`` (the two stages, CLI), ``pretrained``
(the kept weights: ``load_pretrained(name)``), ``errors``.
"""

from typing import TYPE_CHECKING, Any

from policies.diffusion.checkpoint import load_checkpoint, save_checkpoint
from policies.diffusion.config import DiffusionConfig
from policies.diffusion.data import DemonstrationLike, TrainingWindows, build_windows, fingerprint, key_candidates
from policies.diffusion.errors import (
    CheckpointCorruptError,
    CheckpointError,
    CheckpointMismatchError,
    DiffusionPolicyError,
)
from policies.diffusion.model import ConditionalUnet1D
from policies.diffusion.policy import DiffusionAgent, DiffusionPolicy
from policies.diffusion.processing import DiffusionProcessor, RangeNormalizer

if TYPE_CHECKING:
    from policies.diffusion.pretrained import load_pretrained, pretrained_names


def __getattr__(name: str) -> Any:
    # Lazy, so that ``python -m policies.diffusion.pretrained`` does not import its own module
    # twice (runpy warns when the package has imported it already).
    if name in ("load_pretrained", "pretrained_names"):
        from policies.diffusion import pretrained

        return getattr(pretrained, name)
    raise AttributeError(f"module 'policies.diffusion' has no attribute {name!r}")


__all__ = [
    "CheckpointCorruptError",
    "CheckpointError",
    "CheckpointMismatchError",
    "ConditionalUnet1D",
    "DemonstrationLike",
    "DiffusionAgent",
    "DiffusionConfig",
    "DiffusionPolicy",
    "DiffusionPolicyError",
    "DiffusionProcessor",
    "RangeNormalizer",
    "TrainingWindows",
    "build_windows",
    "fingerprint",
    "key_candidates",
    "load_checkpoint",
    "load_pretrained",
    "pretrained_names",
    "save_checkpoint",
]
