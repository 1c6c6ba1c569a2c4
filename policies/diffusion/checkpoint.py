"""Checkpoints: a directory with the weights (safetensors) and everything else (JSON).

Layout of ``DIR``:

* ``policy.json``: format tag and version, the :class:`DiffusionConfig`, the normalisers, the
  dataset identity, the key configurations, the training state (stage, epoch, step, weights
  :math:`\\lambda_1, \\lambda_2`, loss history) and the SHA-256 of every other file;
* ``model.safetensors``: the network's parameters; ``ema.safetensors``: the EMA copy's;
* ``optimizer.pt`` (optional, for resuming): the optimiser and learning-rate scheduler states,
  read back with ``torch.load(weights_only=True)``.

An inference-only checkpoint (``save_checkpoint(..., inference_only=True)``, the form of the
pretrained weights in :mod:`policies.diffusion.pretrained`) has ``ema.safetensors`` alone: sampling
reads only the EMA network, and it halves the size. Loaded, its ``net`` is a copy of the EMA network.

Loading checks the hashes first (:class:`CheckpointCorruptError`), then that the weights fit the
config (:class:`CheckpointMismatchError`).
"""

from __future__ import annotations

import copy
import hashlib
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from cadp_gym.safety.keyconfig import KeyConfigurations
from policies.diffusion.config import DiffusionConfig
from policies.diffusion.errors import CheckpointCorruptError, CheckpointError, CheckpointMismatchError
from policies.diffusion.model import ConditionalUnet1D
from policies.diffusion.policy import DiffusionPolicy, make_ema
from policies.diffusion.processing import DiffusionProcessor

__all__ = ["FORMAT", "VERSION", "load_checkpoint", "load_weights", "read_record", "save_checkpoint", "write_record"]

FORMAT = "cadp-diffusion-policy"
VERSION = 1
_META = "policy.json"
_MODEL = "model.safetensors"
_EMA = "ema.safetensors"
_OPTIM = "optimizer.pt"


def sha256_file(path: Path) -> str:
    """The SHA-256 hex digest of a file's bytes."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _tensors(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous().clone() for k, v in module.state_dict().items()}


def save_checkpoint(
    directory: str | Path,
    policy: DiffusionPolicy,
    training: dict[str, Any] | None = None,
    optimizer_state: dict[str, Any] | None = None,
    inference_only: bool = False,
) -> Path:
    """Write ``policy`` (and optionally the training and optimiser state) to ``directory``
    (created; files in it are replaced). ``inference_only`` writes the EMA weights alone (no
    optimiser state either: it cannot be resumed). Returns the directory."""
    if inference_only and optimizer_state is not None:
        raise ValueError("an inference-only checkpoint has no optimiser state")
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    files = [_EMA]
    save_file(_tensors(policy.ema), str(d / _EMA))
    if inference_only:
        if (d / _MODEL).exists():
            (d / _MODEL).unlink()
    else:
        save_file(_tensors(policy.net), str(d / _MODEL))
        files.insert(0, _MODEL)
    if optimizer_state is not None:
        torch.save(optimizer_state, d / _OPTIM)
        files.append(_OPTIM)
    elif (d / _OPTIM).exists():
        (d / _OPTIM).unlink()
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "config": policy.config.to_dict(),
        "processor": policy.processor.to_dict(),
        "dataset_id": policy.dataset_id,
        "key_configurations": None if policy.keys is None else policy.keys.to_dict(),
        "training": training or {},
        "inference_only": inference_only,
    }
    return write_record(d, meta, files)


def write_record(d: Path, meta: dict[str, Any], files: Sequence[str]) -> Path:
    """Write ``meta`` with the SHA-256 of each of ``files`` (names in ``d``) as ``d/policy.json``,
    atomically (a temporary file replaced); the twin of :func:`read_record`. Returns ``d``."""
    record = {**meta, "sha256": {f: sha256_file(d / f) for f in files}}
    tmp = d / (_META + ".tmp")
    tmp.write_text(json.dumps(record, indent=1))
    tmp.replace(d / _META)
    return d


def read_record(d: Path, fmt: str, version: int, required: Callable[[dict[str, Any]], Sequence[str]]) -> dict[str, Any]:
    """The ``policy.json`` record of checkpoint directory ``d``, checked: its format tag ``fmt``
    and ``version``, content hashes for (at least) the files ``required(record)`` names, and every
    hashed file present with that hash. Shared by the checkpoints of :mod:`policies.path_diffusion`."""
    if not d.is_dir():
        raise CheckpointError(f"no checkpoint directory at {d}")
    p = d / _META
    if not p.is_file():
        raise CheckpointError(f"{d} is not a {fmt} checkpoint (no {_META})")
    try:
        meta = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointCorruptError(f"{p}: not valid JSON: {e}") from e
    if not isinstance(meta, dict) or meta.get("format") != fmt:
        raise CheckpointError(f"{p}: not a {fmt!r} record")
    if meta.get("version") != version:
        raise CheckpointMismatchError(f"{p}: checkpoint version {meta.get('version')!r}, this code reads {version}")
    hashes = meta.get("sha256")
    if not isinstance(hashes, dict) or any(n not in hashes for n in required(meta)):
        raise CheckpointCorruptError(f"{p}: no content hashes of the weight files")
    for name, digest in hashes.items():
        f = d / name
        if not f.is_file():
            raise CheckpointError(f"{d}: {name} is missing")
        if sha256_file(f) != digest:
            raise CheckpointCorruptError(f"{f}: content hash differs from the one recorded (corrupted or edited)")
    return meta


def _read_meta(d: Path) -> dict[str, Any]:
    return read_record(d, FORMAT, VERSION, lambda m: (_EMA,) if m.get("inference_only") else (_MODEL, _EMA))


def load_weights(module: torch.nn.Module, path: Path) -> None:
    """Load a safetensors file into ``module`` (cast to the module's dtypes, so float16 files load
    into a float32 network); a file of other names or shapes is a ``CheckpointMismatchError``."""
    try:
        state = load_file(str(path))
    except (SafetensorError, OSError) as e:
        raise CheckpointCorruptError(f"{path}: unreadable safetensors file: {e}") from e
    own = module.state_dict()
    if set(state) != set(own):
        missing, extra = sorted(set(own) - set(state))[:3], sorted(set(state) - set(own))[:3]
        raise CheckpointMismatchError(f"{path}: weights do not fit the config (missing {missing}, unexpected {extra})")
    bad = [k for k in own if tuple(own[k].shape) != tuple(state[k].shape)]
    if bad:
        raise CheckpointMismatchError(f"{path}: shapes differ from the config's network at {bad[:3]}")
    module.load_state_dict({k: v.to(own[k].dtype) for k, v in state.items()})


def load_checkpoint(
    directory: str | Path, with_optimizer: bool = False
) -> tuple[DiffusionPolicy, dict[str, Any], dict[str, Any] | None]:
    """Read a checkpoint written by :func:`save_checkpoint`: ``(policy, training, optimizer_state)``
    (``optimizer_state`` only when ``with_optimizer`` and present).

    Raises :class:`CheckpointError` (missing or not a checkpoint), :class:`CheckpointCorruptError`
    (unparsable, or a hash differs), :class:`CheckpointMismatchError` (version, or weights that do
    not fit the recorded config).
    """
    d = Path(directory)
    meta = _read_meta(d)
    try:
        config = DiffusionConfig.from_dict(meta["config"])
        processor = DiffusionProcessor.from_dict(meta["processor"])
        kc = meta.get("key_configurations")
        keys = None if kc is None else KeyConfigurations.from_dict(kc)
        dataset_id = str(meta["dataset_id"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointMismatchError(f"{d / _META}: invalid record: {e}") from e
    ema = make_ema(ConditionalUnet1D(config), config.ema_decay)
    load_weights(ema, d / _EMA)
    net: ConditionalUnet1D
    if meta.get("inference_only"):
        net = copy.deepcopy(ema.module)  # type: ignore[assignment]  # AveragedModel.module is the EMA's net
    else:
        net = ConditionalUnet1D(config)
        load_weights(net, d / _MODEL)
    try:
        policy = DiffusionPolicy(config, processor, keys, dataset_id, net=net, ema=ema)
    except ValueError as e:
        raise CheckpointMismatchError(f"{d}: {e}") from e
    opt = None
    if with_optimizer and (d / _OPTIM).is_file() and _OPTIM in meta.get("sha256", {}):
        try:
            opt = torch.load(d / _OPTIM, weights_only=True)
        except Exception as e:  # torch raises several types for a bad pickle
            raise CheckpointCorruptError(f"{d / _OPTIM}: unreadable: {e}") from e
    return policy, dict(meta.get("training") or {}), opt
