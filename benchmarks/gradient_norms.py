r"""Table VI: gradient norms of the standard (Eq. 3) and the CBF-informed (Eq. 7) loss by distance bin.

``python -m benchmarks.gradient_norms`` builds a demonstration set (synthetic by default, the
expert planner's with ``--dataset planner``, or the expert datasets with ``--dataset minari
--minari ID``), trains a policy of the default config with the standard loss for ``--epochs``
epochs (so the gradients are those of a network in training, not of a random one) or takes a
trained one (``--checkpoint``), then, for each bin of the *distance to the constraint* of a window,

.. math::
    d = \min_{k < H} \mathrm{SDF}(q_k, t_k) - \delta_{safe} \quad \text{(the clean target plan; m)},

with :math:`\delta_{safe}` and the barriers' limits those the demonstrations were made under
(:func:`policies.diffusion.data.demonstration_limits`), and with the bins of Table VI
(``> 0.1``, ``0.05-0.1``, ``< 0.05`` m), draws ``--batches`` batches
of ``--batch-size`` windows of that bin and measures, on the same diffusion steps and noise,

.. math::
    \lVert \nabla_\theta \mathcal{L}_{standard} \rVert_2 \quad\text{and}\quad
    \lVert \nabla_\theta \mathcal{L}_{CADP} \rVert_2

(all parameters, before clipping), with :math:`\lambda_1, \lambda_2` the config's initial
weights (``--lambda1``, ``--lambda2`` override them). ``--t-max`` restricts the diffusion steps
to :math:`t < t_{max}` (default: the config's ``cbf_max_timestep``, where the barrier terms are
on; ``0`` = all steps as in training). ``--barrier-sets`` gives the barriers whose minimum is
``B`` (default: Eq. 6's, and the collision barrier alone, whose distance the bins are). Prints a
table per set (mean +- std per bin, the ratio, and the norms of the two added terms
:math:`\lambda_1 e^{-B/\gamma}\ell` and :math:`\lambda_2 \max(0, -B)^2` alone) and, with
``--json``, writes them.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cadp_gym.cli import plain

__all__ = ["BINS", "bin_windows", "gradient_norm", "main"]

BINS = (("> 0.1 m (safe)", 0.1, np.inf), ("0.05-0.1 m (caution)", 0.05, 0.1), ("< 0.05 m (danger)", -np.inf, 0.05))


def bin_windows(distance: np.ndarray) -> list[np.ndarray]:
    """Window indices per bin of :data:`BINS` (``lo <= d < hi``)."""
    return [np.flatnonzero((distance >= lo) & (distance < hi)) for _, lo, hi in BINS]


def gradient_norm(loss: torch.Tensor, params: list[torch.nn.Parameter], retain_graph: bool = False) -> float:
    r""":math:`\lVert \nabla_\theta \mathcal{L} \rVert_2` over ``params`` (0 for a constant)."""
    if not loss.requires_grad:
        return 0.0
    grads = torch.autograd.grad(loss, params, allow_unused=True, retain_graph=retain_graph)
    return float(torch.sqrt(sum((g.detach() ** 2).sum() for g in grads if g is not None)))  # type: ignore[arg-type]


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.gradient_norms", description=plain(__doc__.split("\n\n")[0]))
    p.add_argument("--dataset", choices=("synthetic", "planner", "minari"), default="synthetic")
    p.add_argument("--minari", action="append", default=[], help="expert dataset id (with --dataset minari)")
    p.add_argument("--minari-root", default=None, help="datasets root of --minari ids")
    p.add_argument(
        "--checkpoint",
        type=Path,
        help="measure this trained policy (a checkpoint directory or a kept policy's name) instead of training one",
    )
    p.add_argument("--demos", type=int, default=32, help="demonstrations")
    p.add_argument("--data-seed", type=int, default=0)
    p.add_argument("--epochs", type=int, default=10, help="standard-loss epochs before measuring")
    p.add_argument("--batches", type=int, default=20, help="batches per bin")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lambda1", type=float, help="override the config's lambda1")
    p.add_argument("--lambda2", type=float, help="override the config's lambda2")
    p.add_argument("--t-max", type=int, help="diffusion steps t < t_max (default cbf_max_timestep; 0 = all)")
    p.add_argument(
        "--barrier-sets",
        nargs="+",
        default=["collision,joint,velocity", "collision"],
        help="comma-separated barriers whose minimum is B (one table per set; Eq. 6 = collision,joint,velocity)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, help="write the table as JSON")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    torch.set_num_threads(1)

    from cadp_gym.safety.barriers import Barriers
    from cadp_gym.safety.field import ObstacleField
    from cadp_gym.safety.model import RobotModel
    from policies.diffusion.config import DiffusionConfig
    from policies.diffusion.data import build_windows, demonstration_limits, fingerprint
    from policies.diffusion.demos import planner_demonstrations, synthetic_demonstrations
    from policies.diffusion.losses import BarrierBank
    from policies.diffusion.train import Trainer, compute_loss, prepare, to_batch

    if a.dataset == "synthetic":
        demos: list[Any] = synthetic_demonstrations(a.demos, seed=a.data_seed)
    elif a.dataset == "planner":
        demos = planner_demonstrations(a.demos, seed=a.data_seed)
    else:
        from policies.expert.dataset import load_demonstrations

        demos = []
        for name in a.minari:
            demos.extend(list(load_demonstrations(name, root=a.minari_root, split="train"))[: a.demos or None])
    if a.checkpoint is not None:
        from policies.diffusion.pretrained import load_policy

        policy = load_policy(a.checkpoint)
        cfg = policy.config
        windows = build_windows(demos, cfg, policy.keys)
        data = to_batch(windows, policy.processor, cfg)
    else:
        cfg = DiffusionConfig(stage1_epochs=max(a.epochs, 0), stage2_epochs=0)
        policy, windows = prepare(demos, cfg, fingerprint(demos), seed=a.seed)
        data = to_batch(windows, policy.processor, cfg)
        trainer = Trainer(policy, data, None, seed=a.seed)
        trainer.run(progress=not a.no_progress)

    model, limits_of = RobotModel.fr3(), demonstration_limits(demos)
    distance = np.empty(len(windows))
    for i in range(len(demos)):
        rows = np.flatnonzero(windows.demo == i)
        limits = limits_of[i]
        bar = Barriers(model, ObstacleField(windows.scenes[i]), limits)
        q = windows.targets[rows].reshape(-1, 7)
        t = (windows.decision[rows, None] + np.arange(cfg.horizon)[None]) * cfg.dt
        sdf = bar.sdf(q, t.reshape(-1))[0].reshape(len(rows), cfg.horizon)
        distance[rows] = sdf.min(axis=1) - limits.delta_safe
    lambdas = (cfg.lambda1 if a.lambda1 is None else a.lambda1, cfg.lambda2 if a.lambda2 is None else a.lambda2)
    t_max = cfg.cbf_max_timestep if a.t_max is None else (a.t_max or None)
    params = [q for q in policy.net.parameters() if q.requires_grad]
    bins = bin_windows(distance)
    tables = []
    for spec in a.barrier_sets:
        names = tuple(n.strip() for n in spec.split(",") if n.strip())
        policy.config = cfg.replace(cbf_barriers=names)
        bank = BarrierBank(windows.scenes, policy.config, limits=limits_of)
        rng = np.random.default_rng(a.seed)
        rows_out = []
        for (name, _, _), idx in zip(BINS, bins, strict=True):
            norms: dict[str, list[float]] = {"standard": [], "cbf": [], "weighted": [], "penalty": []}
            for j in range(a.batches if idx.size else 0):
                pick = torch.as_tensor(rng.choice(idx, size=min(a.batch_size, idx.size), replace=False))
                batch = data.select(pick)
                std = compute_loss(policy, batch, 1, lambdas, bank, torch.Generator().manual_seed(j), t_max)
                cbf = compute_loss(policy, batch, 2, lambdas, bank, torch.Generator().manual_seed(j), t_max)
                norms["standard"].append(gradient_norm(std.loss, params))
                norms["cbf"].append(gradient_norm(cbf.loss, params, retain_graph=True))
                norms["weighted"].append(gradient_norm(lambdas[0] * cbf.weighted, params, retain_graph=True))
                norms["penalty"].append(gradient_norm(lambdas[1] * cbf.penalty, params))
            row: dict[str, Any] = {"bin": name, "windows": int(idx.size)}
            for k, v in norms.items():
                arr = np.asarray(v)
                row[f"{k}_mean"] = float(arr.mean()) if arr.size else float("nan")
                row[f"{k}_std"] = float(arr.std()) if arr.size else float("nan")
            row["ratio"] = row["cbf_mean"] / row["standard_mean"] if norms["standard"] else float("nan")
            rows_out.append(row)
        tables.append({"barriers": list(names), "rows": rows_out})
        print(
            f"B = min({', '.join(names)}); lambda1={lambdas[0]} lambda2={lambdas[1]} t < {t_max}; "
            f"{f'policy {a.checkpoint}' if a.checkpoint else f'{a.epochs} standard epochs'} "
            f"on {len(demos)} {a.dataset} demonstrations"
        )
        print(
            f"{'distance to constraint':24s} {'windows':>7s} {'standard':>15s} {'CBF-informed':>17s} {'ratio':>6s}"
            f" {'|grad l1 w l|':>13s} {'|grad l2 pen|':>13s}"
        )
        for r in rows_out:
            print(
                f"{r['bin']:24s} {r['windows']:7d} {r['standard_mean']:7.3f} +- {r['standard_std']:5.3f}"
                f" {r['cbf_mean']:8.3f} +- {r['cbf_std']:6.3f} {r['ratio']:6.2f}"
                f" {r['weighted_mean']:13.3f} {r['penalty_mean']:13.3f}"
            )
    if a.json:
        a.json.write_text(
            json.dumps({"lambdas": lambdas, "t_max": t_max, "epochs": a.epochs, "tables": tables}, indent=1)
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
