"""The path diffusion policies kept in the repository, and the command that exports one.

``policies/path_diffusion/weights/NAME/`` is an inference-only checkpoint
(:func:`~policies.path_diffusion.checkpoint.save_checkpoint` with ``inference_only=True``: the EMA
weights in float16, the config, normalisers, key configurations, dataset identity and training
record with its command) plus ``card.json`` (what it is, how it was trained, its evaluation).

::

    from policies.path_diffusion import load_pretrained
    policy = load_pretrained("cadp")

    python -m policies.path_diffusion.pretrained export out/pd/cadp --name cadp --description "..."

A training run resumed from a kept policy (``train --init-from policies/path_diffusion/weights/cadp``)
starts from its EMA weights and step count (the optimiser's moments start afresh).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from policies.diffusion.errors import CheckpointError
from policies.path_diffusion.checkpoint import load_checkpoint, save_checkpoint
from policies.path_diffusion.policy import PathDiffusionPolicy

__all__ = ["WEIGHTS", "card", "export", "load_policy", "load_pretrained", "main", "pretrained_names"]

WEIGHTS = Path(__file__).resolve().parent / "weights"
_CARD = "card.json"


def pretrained_names(root: str | Path = WEIGHTS) -> list[str]:
    """The kept policies' names (directories of ``root`` with a ``card.json``), sorted."""
    r = Path(root)
    return sorted(p.name for p in r.iterdir() if (p / _CARD).is_file()) if r.is_dir() else []


def card(name: str, root: str | Path = WEIGHTS) -> dict[str, Any]:
    """The ``card.json`` of the kept policy ``name``."""
    d = Path(root) / name
    if not (d / _CARD).is_file():
        raise CheckpointError(f"no kept path diffusion policy {name!r}; kept: {pretrained_names(root)}")
    out: dict[str, Any] = json.loads((d / _CARD).read_text())
    return out


def load_pretrained(name: str, root: str | Path = WEIGHTS) -> PathDiffusionPolicy:
    """The kept policy ``name`` (hashes checked: a damaged file raises a checkpoint error)."""
    card(name, root)
    policy, _, _ = load_checkpoint(Path(root) / name)
    return policy


def load_policy(spec: str | Path) -> PathDiffusionPolicy:
    """A checkpoint directory, or else the name of a kept policy."""
    p = Path(spec)
    if (p / "policy.json").is_file():
        policy, _, _ = load_checkpoint(p)
        return policy
    return load_pretrained(str(spec))


def export(
    checkpoint: str | Path, name: str, description: str, root: str | Path = WEIGHTS, evaluation: Any = None
) -> Path:
    """Write the inference-only form of ``checkpoint`` and its card to ``root/name``."""
    policy, training, _ = load_checkpoint(checkpoint)
    d = save_checkpoint(Path(root) / name, policy, training, inference_only=True)
    record = {
        "name": name,
        "description": description,
        "config": policy.config.to_dict(),
        "dataset_id": policy.dataset_id,
        "training": {k: v for k, v in training.items() if k not in ("losses", "val_losses")},
        "final_loss": training.get("losses", [[None, None]])[-1],
        "final_val_loss": training.get("val_losses", [[None, None]])[-1],
        "evaluation": evaluation,
    }
    (d / _CARD).write_text(json.dumps(record, indent=1) + "\n")
    return d


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m policies.path_diffusion.pretrained export CKPT --name NAME --description TEXT``."""
    p = argparse.ArgumentParser(
        prog="python -m policies.path_diffusion.pretrained", description=__doc__.split("\n\n")[0]
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="keep a trained checkpoint (inference-only, float16) in the package")
    e.add_argument("checkpoint", type=Path)
    e.add_argument("--name", required=True)
    e.add_argument("--description", default="")
    e.add_argument("--root", type=Path, default=WEIGHTS)
    e.add_argument("--evaluation", type=Path, default=None, help="a benchmarks.path_policy results.json to attach")
    args = p.parse_args(argv)
    ev = None if args.evaluation is None else json.loads(args.evaluation.read_text())
    print(export(args.checkpoint, args.name, args.description, args.root, ev))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
