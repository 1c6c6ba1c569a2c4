"""The pretrained diffusion policies kept in the repository, and the command that exports them.

``policies/diffusion/weights/NAME/`` is an inference-only checkpoint
(:func:`policies.diffusion.checkpoint.save_checkpoint` with ``inference_only=True``: the EMA
weights, the config, the normalisers, the key configurations, the dataset identity, the
training history and the commands that trained it) plus ``card.json``: what it is, the training
commands, the dataset identity, the training time and, once measured, its evaluation figures
(``benchmarks.diffusion_policy``'s rows for it).

::

    from policies.diffusion import load_pretrained, pretrained_names
    policy = load_pretrained("cadp")          # a DiffusionPolicy

    # export a trained checkpoint (and later its evaluation) into the repository:
    python -m policies.diffusion.pretrained export out/dp/cadp --name cadp \
        --root policies/diffusion/weights --description "..."   # default root: out/weights
    python -m policies.diffusion.pretrained card cadp --evaluation out/diffusion_policy/results.json
    # pin the kept policies' outputs (tests/diffusion/test_pretrained.py compares against them):
    python -m policies.diffusion.pretrained golden --out tests/diffusion/golden

The golden outputs: for each kept policy, the plans it samples from fixed noise (seeded) for the
first decisions of the bundled demonstrations (``policies/expert/datasets``: 3 windows of the
first Cluttered and the first narrow-passage demonstration), with the observations they were
sampled from, so the test runs the network alone.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cadp_gym.cli import plain
from policies.diffusion.checkpoint import load_checkpoint, save_checkpoint
from policies.diffusion.errors import CheckpointError
from policies.diffusion.policy import DiffusionPolicy

__all__ = [
    "WEIGHTS",
    "card",
    "export",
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
_CARD = "card.json"


def pretrained_names(root: str | Path = WEIGHTS) -> list[str]:
    """The names of the kept policies (directories of ``root`` with a ``card.json``), sorted."""
    r = Path(root)
    return sorted(p.name for p in r.iterdir() if (p / _CARD).is_file()) if r.is_dir() else []


def card(name: str, root: str | Path = WEIGHTS) -> dict[str, Any]:
    """The ``card.json`` of the kept policy ``name``."""
    d = Path(root) / name
    if not (d / _CARD).is_file():
        raise CheckpointError(f"no pretrained diffusion policy {name!r}; kept: {pretrained_names(root)}")
    out: dict[str, Any] = json.loads((d / _CARD).read_text())
    return out


def load_pretrained(name: str, root: str | Path = WEIGHTS) -> DiffusionPolicy:
    """The kept policy ``name`` (see :func:`pretrained_names`) as a :class:`DiffusionPolicy`.

    Raises :class:`CheckpointError` for an unknown name and the checkpoint errors of
    :func:`~policies.diffusion.checkpoint.load_checkpoint` for damaged files (their hashes are
    checked)."""
    card(name, root)
    policy, _, _ = load_checkpoint(Path(root) / name)
    return policy


def load_policy(ref: str | Path) -> DiffusionPolicy:
    """A checkpoint directory, or else the name of a kept policy: the :class:`DiffusionPolicy`.
    (The benchmarks' ``CKPT`` arguments take either.)"""
    if not Path(ref).is_dir() and str(ref) in pretrained_names():
        return load_pretrained(str(ref))
    return load_checkpoint(ref)[0]


def export(checkpoint: str | Path, name: str, description: str, root: str | Path = EXPORTS) -> Path:
    """Copy the EMA network of the training checkpoint ``checkpoint`` into ``root/name`` (inference
    only) and write its card. Returns the directory."""
    policy, training, _ = load_checkpoint(checkpoint)
    hist = list(training.get("history", []))
    out = save_checkpoint(Path(root) / name, policy, training, inference_only=True)
    rec: dict[str, Any] = {
        "name": name,
        "description": description,
        "dataset_id": policy.dataset_id,
        "commands": training.get("commands", []),
        "epochs": {
            "stage1": sum(1 for h in hist if h.get("stage") == 1),
            "stage2": sum(1 for h in hist if h.get("stage") == 2),
        },
        "optimizer_steps": int(training.get("step", 0)),
        "training_wall_s": round(sum(float(h.get("wall_s", 0.0)) for h in hist), 1),
        "training_cpu_s": round(sum(float(h.get("cpu_s", 0.0)) for h in hist), 1),
        "final_standard_loss": float(hist[-1]["standard"]) if hist else None,
        "parameters": sum(p.numel() for p in policy.ema.module.parameters()),
        "evaluation": None,
    }
    (out / _CARD).write_text(json.dumps(rec, indent=1) + "\n")
    return out


def _set_evaluation(name: str, results: Path, root: str | Path) -> dict[str, Any]:
    rec = card(name, root)
    rows = json.loads(results.read_text())
    rows = rows.get("rows", rows) if isinstance(rows, dict) else rows
    mine = [r for r in rows if isinstance(r, dict) and Path(str(r.get("checkpoint", ""))).name == name]
    if not mine:
        raise SystemExit(f"{results}: no rows with checkpoint == {name!r}")
    rec["evaluation"] = {"results": str(results), "rows": mine}
    (Path(root) / name / _CARD).write_text(json.dumps(rec, indent=1) + "\n")
    return rec


GOLDEN_WINDOWS = ((0, 0), (0, 10), (0, 20))  # (demonstration, decision) of each bundled dataset
GOLDEN_NOISE_SEED = 1234


def golden_outputs(policy: DiffusionPolicy) -> dict[str, np.ndarray]:
    """The golden record of ``policy`` (module docstring): ``obs_qpos`` ``(N, 7)``, ``obs_qvel``
    ``(N, 7)``, ``obs_goal`` ``(N, 3)``, ``obs_key_sdf`` ``(N, K)`` (``K = 0`` without key
    configurations), ``noise`` ``(N, T, 7)`` and the sampled ``plans`` ``(N, H, 7)``."""
    import torch

    from policies.diffusion.data import build_windows
    from policies.diffusion.processing import observation_of
    from policies.expert.dataset import BUNDLED_ROOT, load_demonstrations

    cfg = policy.config
    obs: list[dict[str, Any]] = []
    for name in ("cadp/cluttered-expert-small-v0", "cadp/narrowpassage-expert-small-v0"):
        demos = load_demonstrations(name, root=BUNDLED_ROOT, split="train")
        for i, k in GOLDEN_WINDOWS:
            w = build_windows([demos[i]], cfg, policy.keys)
            obs.append(
                observation_of(w.conditions[int(np.flatnonzero(w.decision == k)[0])], cfg.use_key_configurations)
            )
    gen = torch.Generator().manual_seed(GOLDEN_NOISE_SEED)
    noise = torch.randn(len(obs), cfg.sequence_length, 7, generator=gen)
    plans = np.stack([policy.predict_action_chunk(o, noise[j]) for j, o in enumerate(obs)])
    empty = np.zeros(0)
    return {
        "obs_qpos": np.stack([o["qpos"] for o in obs]),
        "obs_qvel": np.stack([o["qvel"] for o in obs]),
        "obs_goal": np.stack([o["goal"] for o in obs]),
        "obs_key_sdf": np.stack([o["key_sdf"] if o["key_sdf"] is not None else empty for o in obs]),
        "noise": noise.numpy(),
        "plans": plans,
    }


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m policies.diffusion.pretrained", description=plain(__doc__.split("\n\n")[0])
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="write a training checkpoint's EMA network and its card (default out/weights)")
    e.add_argument("checkpoint", type=Path)
    e.add_argument("--name", required=True)
    e.add_argument("--description", default="")
    e.add_argument(
        "--root", type=Path, default=EXPORTS,
        help="where NAME/ is written (default out/weights, outside the package; "
        "policies/diffusion/weights keeps it in the repository)",
    )  # fmt: skip
    c = sub.add_parser("card", help="print a kept policy's card; --evaluation records its benchmark rows")
    c.add_argument("name")
    c.add_argument("--evaluation", type=Path, help="benchmarks.diffusion_policy results.json")
    c.add_argument("--root", type=Path, default=WEIGHTS)
    sub.add_parser("list", help="the kept policies")
    g = sub.add_parser("golden", help="write the kept policies' golden outputs")
    g.add_argument("--out", type=Path, default=Path("tests/diffusion/golden"))
    a = p.parse_args(argv)
    if a.cmd == "export":
        print(export(a.checkpoint, a.name, a.description, a.root))
    elif a.cmd == "card":
        rec = _set_evaluation(a.name, a.evaluation, a.root) if a.evaluation else card(a.name, a.root)
        print(json.dumps(rec, indent=1))
    elif a.cmd == "golden":
        a.out.mkdir(parents=True, exist_ok=True)
        for name in pretrained_names():
            record: dict[str, Any] = golden_outputs(load_pretrained(name))
            np.savez_compressed(a.out / f"{name}.npz", **record)
            print(a.out / f"{name}.npz")
    else:
        print("\n".join(pretrained_names()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
