"""The path diffusion policies kept in the repository, and the command that exports one.

``policies/path_diffusion/weights/NAME/`` is an inference-only checkpoint
(:func:`~policies.path_diffusion.checkpoint.save_checkpoint` with ``inference_only=True``: the EMA
weights in float16, the config, normalisers, key configurations, dataset identity and training
record with its command) plus ``card.json`` (what it is, how it was trained, its evaluation).

::

    from policies.path_diffusion import load_pretrained
    policy = load_pretrained("cadp")

    python -m policies.path_diffusion.pretrained export out/pd/cadp --name cadp \
        --root policies/path_diffusion/weights --description "..."   # default root: out/weights
    # pin the kept policies' outputs (tests/path_diffusion/test_pretrained.py compares against them;
    # --name NAME ... for some of them only):
    python -m policies.path_diffusion.pretrained golden --out tests/path_diffusion/golden

The golden outputs: for each kept policy, the paths it samples from seeded noise for the first
state of the first bundled Cluttered and narrow-passage demonstrations, with the inputs they were
sampled from (start, goal configuration, goal, key SDFs, obstacle rows), so the test runs the
network alone.

A training run resumed from a kept policy (``train --init-from policies/path_diffusion/weights/cadp``)
starts from its EMA weights and step count (the optimiser's moments start afresh).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from policies.diffusion import pretrained as _diffusion
from policies.path_diffusion.checkpoint import load_checkpoint, save_checkpoint
from policies.path_diffusion.policy import PathDiffusionPolicy

__all__ = [
    "WEIGHTS",
    "card",
    "export",
    "golden_inputs",
    "golden_outputs",
    "load_policy",
    "load_pretrained",
    "main",
    "pretrained_names",
]

WEIGHTS = Path(__file__).resolve().parent / "weights"
# where the export CLI writes by default: a user folder, so that an export neither lands in the
# package (the git tree under an editable install) nor joins the kept policies unasked
EXPORTS = Path("out/weights")
_CARD = "card.json"  # the same layout as policies.diffusion.pretrained's


def pretrained_names(root: str | Path = WEIGHTS) -> list[str]:
    """The kept policies' names (directories of ``root`` with a ``card.json``), sorted."""
    return _diffusion.pretrained_names(root)


def card(name: str, root: str | Path = WEIGHTS) -> dict[str, Any]:
    """The ``card.json`` of the kept policy ``name`` (a ``CheckpointError`` naming the kept ones if
    there is none)."""
    return _diffusion.card(name, root)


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
    checkpoint: str | Path, name: str, description: str, root: str | Path = EXPORTS, evaluation: Any = None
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


def golden_inputs() -> list[dict[str, np.ndarray]]:
    """The problems of the golden outputs: the first state of the first bundled Cluttered and
    narrow-passage demonstrations, with 4 candidates of seeded noise each (``noise`` ``(4, 336)``
    for ``M = 50``; sliced to a policy's size)."""
    from policies.expert.dataset import BUNDLED_ROOT, load_demonstrations

    out = []
    for i, ds in enumerate(("cadp/cluttered-expert-small-v0", "cadp/narrowpassage-expert-small-v0")):
        d = load_demonstrations(ds, root=BUNDLED_ROOT)[0]
        out.append(
            {
                "q_start": d.plan[0],
                "q_goal": d.goal_q,
                "goal": d.goal,
                "obstacles": d.observations["obstacles"][0],
                "mask": d.observations["obstacle_mask"][0],
                "noise": np.random.default_rng(i).standard_normal((4, 48 * 7)),
                "scene": np.array(d.scene.to_json()),
            }
        )
    return out


def golden_outputs(policy: PathDiffusionPolicy) -> list[dict[str, np.ndarray]]:
    """``policy``'s paths ``(4, M, 7)`` for each problem of :func:`golden_inputs` (and the key SDFs
    it encoded), from the problems' noise."""
    from cadp_gym.safety.barriers import Barriers
    from cadp_gym.safety.field import ObstacleField
    from cadp_gym.safety.keyconfig import encode_scene
    from cadp_gym.safety.limits import SafetyLimits
    from cadp_gym.safety.model import RobotModel
    from cadp_gym.scene import Scene

    res = []
    dim = policy.config.interior_dim
    for g in golden_inputs():
        key_sdf = None
        if policy.keys is not None:
            bar = Barriers(RobotModel.fr3(), ObstacleField(Scene.from_json(str(g["scene"]))), SafetyLimits())
            key_sdf = encode_scene(policy.keys, bar).sdf
        paths = policy.sample_paths(
            g["q_start"], g["q_goal"], g["goal"], 4, key_sdf, g["obstacles"], g["mask"], noise=g["noise"][:, :dim]
        )
        res.append({"paths": paths, "key_sdf": np.zeros(0) if key_sdf is None else key_sdf})
    return res


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m policies.path_diffusion.pretrained export CKPT --name NAME --description TEXT``."""
    p = argparse.ArgumentParser(
        prog="python -m policies.path_diffusion.pretrained", description=__doc__.split("\n\n")[0]
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="write a trained checkpoint's inference-only form (float16) and its card")
    e.add_argument("checkpoint", type=Path)
    e.add_argument("--name", required=True)
    e.add_argument("--description", default="")
    e.add_argument(
        "--root", type=Path, default=EXPORTS,
        help="where NAME/ is written (default out/weights, outside the package; "
        "policies/path_diffusion/weights keeps it in the repository)",
    )  # fmt: skip
    e.add_argument("--evaluation", type=Path, default=None, help="a benchmarks.path_policy results.json to attach")
    gd = sub.add_parser("golden", help="write the kept policies' golden outputs")
    gd.add_argument("--out", type=Path, required=True)
    gd.add_argument("--name", nargs="+", default=None, help="only these kept policies (default: all)")
    args = p.parse_args(argv)
    if args.cmd == "export":
        ev = None if args.evaluation is None else json.loads(args.evaluation.read_text())
        print(export(args.checkpoint, args.name, args.description, args.root, ev))
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.name or pretrained_names():
        arrays = {}
        for i, r in enumerate(golden_outputs(load_pretrained(name))):
            arrays.update({f"{k}_{i}": v for k, v in r.items()})
        np.savez_compressed(args.out / f"{name}.npz", **arrays)  # type: ignore[arg-type]  # numpy stub: allow_pickle
        print(args.out / f"{name}.npz")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
