"""Checkpoints of a path diffusion policy: a directory of safetensors weights and one JSON record.

Layout of ``DIR``:

* ``policy.json``: format tag and version, the :class:`PathDiffusionConfig`, the normalisers, the
  key configurations, the dataset identity, the training state (step, losses, the command) and the
  SHA-256 of every other file;
* ``ema.safetensors``: the EMA network (what sampling uses); ``model.safetensors``: the trained
  network, and ``optimizer.pt`` (AdamW's state), both only in a full (resumable) checkpoint.

An inference-only checkpoint (the form kept in the repository) has the EMA weights alone, stored
as float16 (half the bytes; sampling casts them back to float32). Training resumed from one starts
the network from the EMA weights with fresh optimiser moments (``docs/paper-notes.md``).
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save_file

from cadp_gym.safety.keyconfig import KeyConfigurations
from policies.diffusion.checkpoint import load_weights, read_record, write_record
from policies.diffusion.errors import CheckpointCorruptError, CheckpointMismatchError
from policies.diffusion.policy import make_ema
from policies.path_diffusion.config import PathDiffusionConfig
from policies.path_diffusion.network import PathDenoiser
from policies.path_diffusion.policy import Normalizer, PathDiffusionPolicy

__all__ = ["FORMAT", "VERSION", "load_checkpoint", "save_checkpoint"]

FORMAT = "cadp-path-diffusion-policy"
VERSION = 1
_META, _MODEL, _EMA, _OPTIM = "policy.json", "model.safetensors", "ema.safetensors", "optimizer.pt"


def _tensors(module: torch.nn.Module, dtype: torch.dtype | None = None) -> dict[str, torch.Tensor]:
    out = {}
    for k, v in module.state_dict().items():
        t = v.detach().cpu().contiguous().clone()
        out[k] = t.to(dtype) if dtype is not None and t.is_floating_point() else t
    return out


def save_checkpoint(
    directory: str | Path,
    policy: PathDiffusionPolicy,
    training: dict[str, Any] | None = None,
    optimizer_state: dict[str, Any] | None = None,
    inference_only: bool = False,
) -> Path:
    """Write ``policy`` to ``directory`` (created; its files replaced): the EMA weights, and unless
    ``inference_only`` the network and ``optimizer_state``. Returns the directory."""
    if inference_only and optimizer_state is not None:
        raise ValueError("an inference-only checkpoint has no optimiser state")
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    save_file(_tensors(policy.ema, torch.float16 if inference_only else None), str(d / _EMA))
    files = [_EMA]
    for name in (_MODEL, _OPTIM):
        if (d / name).exists():
            (d / name).unlink()
    if not inference_only:
        save_file(_tensors(policy.net), str(d / _MODEL))
        files.append(_MODEL)
        if optimizer_state is not None:
            torch.save(optimizer_state, d / _OPTIM)
            files.append(_OPTIM)
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "config": policy.config.to_dict(),
        "normalizers": {k: v.to_dict() for k, v in policy.normalizers.items()},
        "key_configurations": None if policy.keys is None else policy.keys.to_dict(),
        "dataset_id": policy.dataset_id,
        "training": training or {},
        "inference_only": inference_only,
    }
    return write_record(d, meta, files)


def _read_meta(d: Path) -> dict[str, Any]:
    return read_record(d, FORMAT, VERSION, lambda _: (_EMA,))


def load_checkpoint(
    directory: str | Path, with_optimizer: bool = False
) -> tuple[PathDiffusionPolicy, dict[str, Any], dict[str, Any] | None]:
    """``(policy, training, optimizer_state)`` from a directory of :func:`save_checkpoint`
    (``optimizer_state`` only when asked for and present). An inference-only checkpoint gives a
    policy whose ``net`` is a copy of its EMA network.

    Raises :class:`~policies.diffusion.errors.CheckpointError` (missing or not a checkpoint),
    ``CheckpointCorruptError`` (unparsable, a hash differs), ``CheckpointMismatchError`` (version,
    weights that do not fit the config)."""
    d = Path(directory)
    meta = _read_meta(d)
    try:
        config = PathDiffusionConfig.from_dict(meta["config"])
        normalizers = {k: Normalizer.from_dict(v) for k, v in meta["normalizers"].items()}
        kc = meta.get("key_configurations")
        keys = None if kc is None else KeyConfigurations.from_dict(kc)
        dataset_id = str(meta["dataset_id"])
        decay = float((meta.get("training") or {}).get("ema_decay", 0.999))
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointMismatchError(f"{d / _META}: invalid record: {e}") from e
    ema = make_ema(PathDenoiser(config), decay)
    load_weights(ema, d / _EMA)
    if (d / _MODEL).is_file() and _MODEL in meta["sha256"]:
        net = PathDenoiser(config)
        load_weights(net, d / _MODEL)
    else:
        net = copy.deepcopy(ema.module)  # type: ignore[assignment]
    try:
        policy = PathDiffusionPolicy(config, normalizers, keys, dataset_id, net=net, ema=ema, ema_decay=decay)
    except ValueError as e:
        raise CheckpointMismatchError(f"{d}: {e}") from e
    opt = None
    if with_optimizer and (d / _OPTIM).is_file() and _OPTIM in meta["sha256"]:
        try:
            opt = torch.load(d / _OPTIM, weights_only=True)
        except Exception as e:  # torch raises several types for a bad file
            raise CheckpointCorruptError(f"{d / _OPTIM}: unreadable: {e}") from e
    return policy, dict(meta.get("training") or {}), opt
