"""Goal-configuration path diffusion: the CADP policy's 2-core backbone.

The goal configuration is a hard condition (IK once per episode, kept across re-plans), the network
diffuses the geometry of the path (``M`` support points pinned at both ends, as a residual from the
straight joint line) and TOPP-RA computes its timing; ``N`` candidates per plan in one batch are
chosen through the batch verifier (:class:`PathDiffusionAgent`).
"""

from typing import TYPE_CHECKING, Any

from policies.path_diffusion.agent import AgentConfig, PathDiffusionAgent
from policies.path_diffusion.checkpoint import load_checkpoint, save_checkpoint
from policies.path_diffusion.config import PathDiffusionConfig
from policies.path_diffusion.policy import PathDiffusionPolicy, StraightLinePaths

if TYPE_CHECKING:
    from policies.path_diffusion.pretrained import load_pretrained, pretrained_names


def __getattr__(name: str) -> Any:
    # Lazy, so that ``python -m policies.path_diffusion.pretrained`` does not import its own module
    # twice (runpy warns when the package has imported it already).
    if name in ("load_pretrained", "pretrained_names"):
        from policies.path_diffusion import pretrained

        return getattr(pretrained, name)
    raise AttributeError(f"module 'policies.path_diffusion' has no attribute {name!r}")


__all__ = [
    "AgentConfig",
    "PathDiffusionAgent",
    "PathDiffusionConfig",
    "PathDiffusionPolicy",
    "StraightLinePaths",
    "load_checkpoint",
    "load_pretrained",
    "pretrained_names",
    "save_checkpoint",
]
