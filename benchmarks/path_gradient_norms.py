r"""Table VI on the path backbone: gradient norms of the standard loss (Eq. 3) and the CADP loss
(Eq. 7) by distance to the constraint.

``python -m benchmarks.path_gradient_norms`` takes a trained path diffusion policy (the kept
``cadp`` by default) and expert demonstrations (the bundled small Cluttered and narrow-passage
sets by default, so that it runs on a fresh clone), builds the training samples the trainer would
(:func:`policies.path_diffusion.data.build_samples`), and bins them by the barrier of their clean
path,

.. math::
    d = \min_{1 \le i \le M-2} \min\big(\mathrm{SDF}(P_i) - \delta_{safe},\ B_{joint}(P_i)\big)
    \quad \text{(m; each demonstration judged under the limits it was made with)},

into Table VI's bins (``> 0.1``, ``0.05-0.1``, ``< 0.05`` m). For each bin it draws ``--batches``
batches of ``--batch-size`` samples and, on the same diffusion steps :math:`t < t_{max}` (where
Eq. 7's barrier terms are on; ``--t-max``, default the CBF settings' ``max_timestep``) and the same
noise, measures :math:`\lVert \nabla_\theta \mathcal{L}_{standard} \rVert_2` and
:math:`\lVert \nabla_\theta \mathcal{L}_{CADP} \rVert_2` over all the network's parameters,
before clipping (:meth:`policies.path_diffusion.train.Trainer.batch_loss`). Prints the table
with the paper's values in parentheses; ``--json`` writes it.

The paper's claim (Sec. V-B, Table VI) is that the CBF-informed loss amplifies the gradients near
the constraint; the ratio column tests it on this backbone.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from benchmarks.gradient_norms import BINS, bin_windows, gradient_norm
from cadp_gym.cli import plain

__all__ = ["main", "measure"]

DATASETS = ("cadp/cluttered-expert-small-v0", "cadp/narrowpassage-expert-small-v0")
# the paper's Table VI per bin: standard and CBF-informed gradient norm (mean, std), beside ours
PAPER = (((0.82, 0.14), (0.79, 0.12)), ((0.91, 0.18), (1.43, 0.21)), ((0.88, 0.16), (2.31, 0.34)))


def measure(
    policy: Any,
    episodes: Sequence[Any],
    batches: int = 8,
    batch_size: int = 64,
    t_max: int | None = None,
    seed: int = 0,
    progress: bool = False,
) -> list[dict[str, Any]]:
    """Per bin of :data:`~benchmarks.gradient_norms.BINS`: its sample count and the means and
    standard deviations of the two gradient norms over ``batches`` batches (module docstring).

    Args:
        policy: a :class:`~policies.path_diffusion.PathDiffusionPolicy` (its weights are not changed).
        episodes: expert :class:`~policies.expert.Demonstration` s.
        batches, batch_size: the batches per bin and their size (a bin with fewer samples than
            ``batch_size`` draws with replacement; an empty bin has no norms).
        t_max: diffusion steps drawn from ``[0, t_max)`` (default: Eq. 7's ``max_timestep``).
        seed: the draws of samples, steps and noise.
    """
    from policies.diffusion.data import demonstration_limits
    from policies.path_diffusion.cbf_loss import CBFSettings
    from policies.path_diffusion.data import build_samples
    from policies.path_diffusion.train import Trainer

    cbf = CBFSettings()
    t_max = cbf.max_timestep if t_max is None else int(t_max)
    if not 1 <= t_max <= policy.config.num_train_timesteps:
        raise ValueError(f"t_max must be in [1, {policy.config.num_train_timesteps}], got {t_max}")
    samples = build_samples(episodes, policy.config.support_points, policy.keys, "table6", progress=progress)
    trainer = Trainer(
        policy, samples, steps=1, scenes=[e.scene for e in episodes], stage2_from=0, cbf=cbf,
        limits=demonstration_limits(episodes),
    )  # fmt: skip
    assert trainer.path_barriers is not None
    with torch.no_grad():
        everyone = torch.arange(len(samples))
        clean = trainer._paths(trainer.data["x0"], trainer.data, everyone)
        distance = trainer.path_barriers.path_barrier(clean, trainer.data["episode"]).numpy()
    params = [p for p in policy.net.parameters() if p.requires_grad]
    was = policy.net.training
    policy.net.train()
    rows = []
    g = torch.Generator().manual_seed(seed)
    for (name, _lo, _hi), members in zip(BINS, bin_windows(distance), strict=True):
        row: dict[str, Any] = {"bin": name, "samples": len(members)}
        std_norms: list[float] = []
        cadp_norms: list[float] = []
        for _ in tqdm(range(batches if len(members) else 0), desc=name, disable=not progress):
            pick = torch.as_tensor(members)[torch.randint(0, len(members), (batch_size,), generator=g)]
            t = torch.randint(0, t_max, (batch_size,), generator=g)
            draw = int(torch.randint(0, 2**31 - 1, (1,), generator=g))
            for norms, stage2 in ((std_norms, False), (cadp_norms, True)):  # the same noise for both
                loss = trainer.batch_loss(pick, torch.Generator().manual_seed(draw), stage2, t)
                norms.append(gradient_norm(loss, params))
        for key, norms in (("standard", std_norms), ("cadp", cadp_norms)):
            row[key] = {"mean": float(np.mean(norms)), "std": float(np.std(norms))} if norms else None
        if std_norms:
            row["ratio"] = float(np.mean(np.asarray(cadp_norms) / np.asarray(std_norms)))
        rows.append(row)
    policy.net.train(was)
    return rows


def table(rows: Sequence[dict[str, Any]]) -> str:
    """``rows`` of :func:`measure` as a Markdown table."""

    def cell(v: dict[str, float] | None, paper: tuple[float, float]) -> str:
        ours = "-" if v is None else f"{v['mean']:.3f} +- {v['std']:.3f}"
        return f"{ours} ({paper[0]:.2f} +- {paper[1]:.2f})"

    out = ["| distance to the constraint | samples | standard (Eq. 3) | CADP (Eq. 7) | ratio |"]
    out.append("|---|---|---|---|---|")
    for r, (std, cbf) in zip(rows, PAPER, strict=True):
        ratio = (f"{r['ratio']:.2f}" if "ratio" in r else "-") + f" ({cbf[0] / std[0]:.2f})"
        out.append(f"| {r['bin']} | {r['samples']} | {cell(r['standard'], std)} | {cell(r['cadp'], cbf)} | {ratio} |")
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    about = plain(__doc__.split("\n\n")[0])
    p = argparse.ArgumentParser(prog="python -m benchmarks.path_gradient_norms", description=about)
    p.add_argument("--policy", default="cadp", help="a kept path policy name or a checkpoint directory")
    p.add_argument("--minari", action="append", help=f"dataset id (repeatable; default: {' and '.join(DATASETS)})")
    p.add_argument("--minari-root", default=None, help="datasets root (default: the bundled datasets)")
    p.add_argument("--batches", type=int, default=8)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--t-max", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--json", type=Path, default=None, help="write the rows here")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.batches < 1 or args.batch_size < 1:
        p.error("--batches and --batch-size must be >= 1")
    if args.threads:
        torch.set_num_threads(args.threads)
    from policies.expert.dataset import BUNDLED_ROOT, load_demonstrations
    from policies.path_diffusion.pretrained import load_policy

    root = BUNDLED_ROOT if args.minari_root is None else args.minari_root
    episodes = [e for m in (args.minari or DATASETS) for e in load_demonstrations(m, root=root)]
    rows = measure(load_policy(args.policy), episodes, args.batches, args.batch_size, args.t_max, args.seed,
                   not args.no_progress)  # fmt: skip
    print(f"policy {args.policy}, {len(episodes)} demonstrations, {args.batches} batches of {args.batch_size} a bin\n")
    print(table(rows))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"policy": args.policy, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
