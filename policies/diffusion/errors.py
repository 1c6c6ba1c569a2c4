"""Errors of the diffusion policy: one base (a :class:`cadp_gym.exceptions.CADPError`), one per failure."""

from __future__ import annotations

from cadp_gym.exceptions import CADPError

__all__ = ["CheckpointCorruptError", "CheckpointError", "CheckpointMismatchError", "DiffusionPolicyError"]


class DiffusionPolicyError(CADPError):
    """Base class of the diffusion policy's errors."""


class CheckpointError(DiffusionPolicyError, ValueError):
    """A checkpoint directory is missing, incomplete or not a CADP diffusion checkpoint."""


class CheckpointCorruptError(CheckpointError):
    """A checkpoint file does not parse, or its content hash differs from the one recorded."""


class CheckpointMismatchError(CheckpointError):
    """A checkpoint does not fit what it is loaded into (config, weights' shapes, dataset)."""
