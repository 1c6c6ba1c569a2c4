r"""Two-stage training of the CADP diffusion policy (Section V-B), and its command line.

Stage 1, ``stage1_epochs`` epochs of the standard loss (Eq. 3); stage 2, ``stage2_epochs`` epochs
of the CADP loss (Eq. 7, :mod:`policies.diffusion.losses`) with the weights adapted after each
epoch by Eq. 20. AdamW, cosine annealing of the learning rate over each stage, gradient clipping,
EMA of the weights after every step. A batch: windows drawn without replacement by a seeded
generator, diffusion steps :math:`t \sim U\{0, N-1\}`, noise :math:`\epsilon \sim \mathcal{N}(0, I)`,
:math:`\xi^{(t)}` = diffusers' ``DDPMScheduler.add_noise``.

Command line (``python -m policies.diffusion.train --help``)::

    python -m policies.diffusion.train --out out/dp --dataset synthetic --demos 64 \
        --stage1-epochs 20 --stage2-epochs 5 --seed 0
    python -m policies.diffusion.train --out out/dp --resume        # continue where it stopped
    python -m policies.diffusion.train --out out/dp --resume --stage2-epochs 3   # add stage 2
    python -m policies.diffusion.train --out out/dp2 --resume-from out/dp --stage2-epochs 3  # ... elsewhere

A checkpoint (:mod:`policies.diffusion.checkpoint`) is written after every ``--save-every``
epochs and at the end; ``--resume`` reads it back (weights, optimiser, learning-rate schedule,
generator, weights :math:`\lambda`, history) and refuses a different dataset; with
``--stage1-epochs``/``--stage2-epochs`` it extends the run (a stage-1-only "vanilla" run gets its
CADP stage 2 this way, so both checkpoints share stage 1 step for step).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from cadp_gym.cli import plain
from cadp_gym.provenance import code_version
from cadp_gym.safety.keyconfig import KeyConfigurations, KeySelectionSettings, select_key_configurations
from policies.diffusion.checkpoint import load_checkpoint, save_checkpoint
from policies.diffusion.config import DiffusionConfig
from policies.diffusion.data import (
    DemonstrationLike,
    TrainingWindows,
    build_windows,
    demonstration_limits,
    fingerprint,
    key_candidates,
)
from policies.diffusion.errors import CheckpointMismatchError
from policies.diffusion.losses import (
    BarrierBank,
    LossTerms,
    adapt_weights,
    cadp_loss,
    epsilon_mse,
    predicted_clean,
    violation_rates,
)
from policies.diffusion.policy import DiffusionPolicy
from policies.diffusion.processing import DiffusionProcessor, from_plan_frame, to_plan_frame

__all__ = ["Batch", "TrainState", "Trainer", "compute_loss", "frame_targets", "main", "prepare", "to_batch"]

_FAR = 1e6  # barrier value of the samples that the CADP terms skip (weight and penalty 0)


@dataclass
class TrainState:
    """Where training stands: ``stage`` (1 or 2), epochs done in it, optimiser steps in all,
    the weights :math:`(\\lambda_1, \\lambda_2)` and one history record per epoch."""

    stage: int = 1
    epoch: int = 0
    step: int = 0
    lambdas: tuple[float, float] = (0.0, 0.0)
    history: list[dict[str, float]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "stage": self.stage,
            "epoch": self.epoch,
            "step": self.step,
            "lambdas": list(self.lambdas),
            "history": self.history,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainState:
        lam = d.get("lambdas", (0.0, 0.0))
        return cls(
            int(d["stage"]), int(d["epoch"]), int(d["step"]), (float(lam[0]), float(lam[1])), list(d.get("history", []))
        )


@dataclass(frozen=True)
class Batch:
    """Training tensors of ``W`` windows: normalised ``targets`` ``(W, T, 7)`` in the plan frame
    (padded with the last waypoint), normalised ``conditions`` ``(W, D)``, start configurations
    ``q0`` and velocities ``qd0`` ``(W, 7)`` (rad, rad/s), start times ``t0`` ``(W,)`` (s),
    ``demo`` ``(W,)`` (numpy: indexes the scenes)."""

    targets: Tensor
    conditions: Tensor
    q0: Tensor
    qd0: Tensor
    t0: Tensor
    demo: np.ndarray

    def __len__(self) -> int:
        return int(self.targets.shape[0])

    def select(self, idx: Tensor) -> Batch:
        return Batch(
            self.targets[idx],
            self.conditions[idx],
            self.q0[idx],
            self.qd0[idx],
            self.t0[idx],
            self.demo[idx.cpu().numpy()],
        )

    def to(self, device: torch.device | str) -> Batch:
        """The tensors on ``device`` (``demo`` stays numpy)."""
        d = torch.device(device)
        return Batch(self.targets.to(d), self.conditions.to(d), self.q0.to(d), self.qd0.to(d), self.t0.to(d), self.demo)


def frame_targets(windows: TrainingWindows, config: DiffusionConfig) -> np.ndarray:
    """The windows' target plans ``(W, H, 7)`` in the config's plan frame."""
    return np.asarray(to_plan_frame(windows.targets, windows.conditions[:, :7], config.plan_frame))


def to_batch(windows: TrainingWindows, processor: DiffusionProcessor, config: DiffusionConfig) -> Batch:
    """The normalised, padded tensors of all windows."""
    x = processor.normalize_plan(frame_targets(windows, config))  # (W, H, 7)
    pad = config.sequence_length - config.horizon
    x = np.concatenate([x, np.repeat(x[:, -1:], pad, axis=1)], axis=1)
    c = processor.condition.normalize(windows.conditions)
    f32 = torch.float32
    return Batch(
        torch.as_tensor(x, dtype=f32),
        torch.as_tensor(c, dtype=f32),
        torch.as_tensor(windows.conditions[:, :7], dtype=f32),
        torch.as_tensor(windows.conditions[:, 7:14], dtype=f32),
        torch.as_tensor(windows.decision * config.dt, dtype=f32),
        windows.demo,
    )


def compute_loss(
    policy: DiffusionPolicy,
    batch: Batch,
    stage: int,
    lambdas: tuple[float, float],
    bank: BarrierBank | None,
    generator: torch.Generator,
    t_max: int | None = None,
) -> LossTerms:
    r"""One batch's loss: Eq. 3 in stage 1 (or without the CBF loss), Eq. 7 in stage 2 (module
    docstring of :mod:`policies.diffusion.losses`). Draws the noise and
    :math:`t \sim U\{0, t_{max} - 1\}` (default: all steps) from ``generator``."""
    cfg = policy.config
    b = len(batch)
    dev = batch.targets.device  # the generator is a CPU one: draws are the same on any device
    noise = torch.randn(batch.targets.shape, generator=generator).to(dev)
    t = torch.randint(0, cfg.num_train_timesteps if t_max is None else t_max, (b,), generator=generator).to(dev)
    xt = policy.ddpm.add_noise(batch.targets, noise, t)
    eps = policy.net(xt, t, batch.conditions)
    mse = epsilon_mse(eps, noise, cfg.horizon)
    cbf = stage == 2 and cfg.use_cbf_loss and (lambdas[0] > 0 or lambdas[1] > 0)
    if not cbf and (stage != 2 or bank is None):
        zeros = torch.zeros_like(mse, dtype=torch.bool)
        return cadp_loss(mse, torch.full_like(mse, _FAR), zeros, 0.0, 0.0, cfg.gamma, cfg.max_weight)
    if bank is None:
        raise ValueError("stage 2 with the CBF loss needs a BarrierBank")
    # Stage 2 evaluates the barrier even without the CBF loss (detached, for the violation rates).
    mask = t < (cfg.num_train_timesteps if cfg.cbf_max_timestep is None else cfg.cbf_max_timestep)
    barrier = torch.full_like(mse, _FAR)
    if bool(mask.any()):
        with torch.set_grad_enabled(cbf and torch.is_grad_enabled()):
            sel = torch.nonzero(mask).reshape(-1)
            x0 = predicted_clean(xt[sel], eps[sel], policy.ddpm.alphas_cumprod, t[sel])
            x = policy.processor.unnormalize_plan_torch(x0[:, : cfg.horizon])
            q = from_plan_frame(x, batch.q0[sel], cfg.plan_frame, anchor=cfg.anchor_start)  # as sampling does
            vals = bank.composite(q, batch.demo[sel.cpu().numpy()], batch.t0[sel], batch.qd0[sel])
            barrier = barrier.index_put((sel,), vals)
    lam = lambdas if cbf else (0.0, 0.0)
    return cadp_loss(mse, barrier, mask, lam[0], lam[1], cfg.gamma, cfg.max_weight)


class Trainer:
    """Runs the two stages on one batch set; :meth:`run` trains to the config's epoch counts.

    ``state`` and ``optimizer_state`` (from a checkpoint) resume a run. ``device`` holds the
    network and the batches (the random draws stay on a CPU generator; the GPU path is untested
    here, this machine has none).
    """

    def __init__(
        self,
        policy: DiffusionPolicy,
        data: Batch,
        bank: BarrierBank | None,
        seed: int = 0,
        state: TrainState | None = None,
        optimizer_state: dict[str, Any] | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        self.policy = policy
        self.device = torch.device(device)
        policy.net.to(self.device)
        policy.ema.to(self.device)
        self.data = data.to(self.device)
        self.bank = bank
        cfg = policy.config
        self.state = state or TrainState(lambdas=(cfg.lambda1, cfg.lambda2))
        self.generator = torch.Generator().manual_seed(seed)
        self.steps_per_epoch = max(1, math.ceil(len(data) / cfg.batch_size))
        self.optimizer = torch.optim.AdamW(policy.net.parameters(), lr=cfg.learning_rate, weight_decay=cfg.weight_decay)
        self.scheduler = self._cosine(self.state.stage)
        if optimizer_state is not None:
            self.optimizer.load_state_dict(optimizer_state["optimizer"])
            if "scheduler" in optimizer_state:
                self.scheduler.load_state_dict(optimizer_state["scheduler"])
            else:  # a changed stage length: a fresh cosine over the rest, from the full learning rate
                self.scheduler = self._cosine(self.state.stage, self.state.epoch)
            self.generator.set_state(optimizer_state["generator"])

    def _cosine(self, stage: int, done: int = 0) -> torch.optim.lr_scheduler.LRScheduler:
        """Cosine annealing from the full learning rate over the stage's epochs after ``done``."""
        cfg = self.policy.config
        for g in self.optimizer.param_groups:
            g["lr"] = cfg.learning_rate
            g["initial_lr"] = cfg.learning_rate
        epochs = (cfg.stage1_epochs if stage == 1 else cfg.stage2_epochs) - done
        return torch.optim.lr_scheduler.CosineAnnealingLR(self.optimizer, T_max=max(1, epochs * self.steps_per_epoch))

    def optimizer_state(self) -> dict[str, Any]:
        return {
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "generator": self.generator.get_state(),
        }

    def epoch(self) -> dict[str, float]:
        """One epoch of the current stage; returns its record (means over the steps)."""
        cfg, st = self.policy.config, self.state
        t_wall, t_cpu = time.perf_counter(), time.process_time()
        self.policy.net.train()
        perm = torch.randperm(len(self.data), generator=self.generator)
        sums: dict[str, float] = {"loss": 0.0, "standard": 0.0, "weighted": 0.0, "penalty": 0.0}
        barriers, masks = [], []
        for i in range(self.steps_per_epoch):
            idx = perm[i * cfg.batch_size : (i + 1) * cfg.batch_size]
            terms = compute_loss(self.policy, self.data.select(idx), st.stage, st.lambdas, self.bank, self.generator)
            self.optimizer.zero_grad(set_to_none=True)
            terms.loss.backward()
            torch.nn.utils.clip_grad_norm_(self.policy.net.parameters(), cfg.grad_clip)
            self.optimizer.step()
            self.scheduler.step()
            self.policy.ema.update_parameters(self.policy.net)
            st.step += 1
            for k in sums:
                sums[k] += float(getattr(terms, k).detach())
            barriers.append(terms.barrier)
            masks.append(terms.mask)
        rec = {k: v / self.steps_per_epoch for k, v in sums.items()}
        rec.update(stage=float(st.stage), epoch=float(st.epoch), lambda1=st.lambdas[0], lambda2=st.lambdas[1])
        rec.update(wall_s=time.perf_counter() - t_wall, cpu_s=time.process_time() - t_cpu)
        if st.stage == 2:
            near, violation = violation_rates(torch.cat(barriers), torch.cat(masks), cfg.gamma)
            rec.update(near_rate=near, violation_rate=violation)
            if cfg.use_cbf_loss and cfg.adapt_rate > 0:
                rates = (violation, violation)  # one composite barrier (Eq. 6): one violation rate
                st.lambdas = adapt_weights(st.lambdas, rates, cfg.violation_target, cfg.adapt_rate, cfg.lambda_bounds)
        st.epoch += 1
        st.history.append(rec)
        return rec

    def done(self) -> bool:
        cfg, st = self.policy.config, self.state
        return st.stage == 2 and st.epoch >= cfg.stage2_epochs

    def run(self, on_epoch: Callable[[TrainState], None] | None = None, progress: bool = True) -> TrainState:
        """Train until both stages are done; ``on_epoch`` after every epoch (e.g. a checkpoint)."""
        cfg, st = self.policy.config, self.state
        total = cfg.stage1_epochs + cfg.stage2_epochs
        done = st.epoch if st.stage == 1 else cfg.stage1_epochs + st.epoch
        bar = tqdm(total=total, initial=done, disable=not progress, desc="train", unit="epoch", file=sys.stderr)
        while not self.done():
            if st.stage == 1 and st.epoch >= cfg.stage1_epochs:
                st.stage, st.epoch = 2, 0
                self.scheduler = self._cosine(2)
                continue
            rec = self.epoch()
            bar.set_postfix(stage=st.stage, loss=f"{rec['loss']:.4f}")
            bar.update(1)
            if on_epoch is not None:
                on_epoch(st)
        bar.close()
        return st


def prepare(
    demos: Sequence[DemonstrationLike], config: DiffusionConfig, dataset_id: str, seed: int = 0
) -> tuple[DiffusionPolicy, TrainingWindows]:
    """A fresh policy for ``demos``: key configurations selected from them (Eq. 4-5), windows
    built, normalisers fitted, network initialised from ``seed``."""
    keys: KeyConfigurations | None = None
    if config.use_key_configurations:
        q, sdf, idx = key_candidates(demos, dt=config.dt)
        keys = select_key_configurations(
            q, sdf, idx, dataset_id, KeySelectionSettings(k=config.n_key_configurations, seed=seed)
        )
        if len(keys) < config.n_key_configurations:
            raise ValueError(
                f"only {len(keys)} distinct key configurations in the data, config wants {config.n_key_configurations}"
            )
    windows = build_windows(demos, config, keys)
    processor = DiffusionProcessor.fit(
        frame_targets(windows, config), windows.conditions, config.trajectory_normalization == "per_waypoint"
    )
    torch.manual_seed(seed)
    return DiffusionPolicy(config, processor, keys, dataset_id, seed=seed), windows


def _demos(args: argparse.Namespace) -> tuple[list[Any], str]:
    from policies.diffusion.demos import planner_demonstrations, synthetic_demonstrations

    demos: list[Any] = []
    if args.dataset == "minari":
        from policies.expert.dataset import load_demonstrations

        if not args.minari:
            raise SystemExit("--dataset minari needs --minari ID_OR_PATH (repeatable)")
        ids: list[str] = []
        for name in args.minari:  # training datasets only: load_demonstrations refuses held-out ones
            ds = load_demonstrations(name, root=args.minari_root, split="train")
            take = list(ds)[: args.demos] if args.demos else list(ds)
            demos.extend(take)
            ids.append(f"{ds.identity}[:{len(take)}]")
        return demos, "+".join(ids)
    if args.dataset == "synthetic":
        demos.extend(synthetic_demonstrations(args.demos, seed=args.data_seed))
    else:
        demos.extend(planner_demonstrations(args.demos, seed=args.data_seed, env_id=args.env_id))
    return demos, f"{args.dataset}:{args.demos}:{args.data_seed}:{fingerprint(demos)}"


# Config fields that a resumed run may change (--set): the stage-2 loss only, never the network,
# the data processing or the schedule of the diffusion.
_RESUMABLE = frozenset(
    {
        "cbf_barriers",
        "lambda1",
        "lambda2",
        "gamma",
        "max_weight",
        "cbf_max_timestep",
        "adapt_rate",
        "violation_target",
        "lambda_bounds",
        "use_cbf_loss",
    }
)
_TUPLES = frozenset({"hidden_dims", "attention_resolutions", "cbf_barriers", "lambda_bounds"})


def _set_changes(a: argparse.Namespace) -> dict[str, Any]:
    """The ``--set FIELD=JSON`` overrides (lists as tuples where the config has tuples)."""
    changes: dict[str, Any] = {}
    for item in a.set:
        k, v = item.split("=", 1)
        val = json.loads(v)
        changes[k] = tuple(val) if k in _TUPLES and isinstance(val, list) else val
    return changes


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m policies.diffusion.train", description=plain(__doc__.split("\n\n")[0]))
    p.add_argument("--out", required=True, type=Path, help="checkpoint directory")
    p.add_argument(
        "--dataset", choices=("synthetic", "planner", "minari"), default="synthetic", help="demonstration source"
    )
    p.add_argument("--minari", action="append", default=[], help="expert dataset id or path (with --dataset minari)")
    p.add_argument("--minari-root", default=None, help="datasets root of --minari ids (default $MINARI_DATASETS_PATH)")
    p.add_argument("--demos", type=int, default=64, help="number of demonstrations (per --minari dataset; 0 = all)")
    p.add_argument("--data-seed", type=int, default=0, help="seed of the demonstrations")
    p.add_argument("--env-id", default="CADP-Cluttered-v0", help="env of the planner dataset")
    p.add_argument(
        "--config", choices=("cpu", "paper"), default="cpu", help="DiffusionConfig() or DiffusionConfig.paper()"
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=JSON",
        help="override a config field, e.g. hidden_dims=[16,32]",
    )
    p.add_argument("--stage1-epochs", type=int, help="override stage1_epochs")
    p.add_argument("--stage2-epochs", type=int, help="override stage2_epochs")
    p.add_argument("--no-key-configurations", action="store_true", help="ablation: no key-configuration encoding")
    p.add_argument("--no-cbf-loss", action="store_true", help="ablation: stage 2 with the standard loss")
    p.add_argument("--seed", type=int, default=0, help="seed of the network, batches, noise and key selection")
    p.add_argument("--save-every", type=int, default=1, help="epochs between checkpoints")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    p.add_argument(
        "--resume-from",
        type=Path,
        default=None,
        help="continue from this checkpoint, writing to --out (e.g. stage 2 of a kept stage-1 run)",
    )
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--device", default="cpu", help="torch device of the network and batches (e.g. cuda)")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    a = p.parse_args(argv)
    version = code_version()  # first: the tree as it is when this run starts
    torch.set_num_threads(a.threads)
    demos, dataset_id = _demos(a)
    given = (("stage1_epochs", a.stage1_epochs), ("stage2_epochs", a.stage2_epochs))
    more = {n: v for n, v in given if v is not None}  # the stage lengths asked for
    if a.resume or a.resume_from is not None:
        policy, training, opt = load_checkpoint(a.resume_from or a.out, with_optimizer=True)
        if opt is None:
            raise CheckpointMismatchError(
                f"{a.resume_from or a.out} has no optimiser state (an inference-only checkpoint, e.g. kept "
                "weights): it cannot be resumed"
            )
        if policy.dataset_id != dataset_id:
            raise CheckpointMismatchError(
                f"checkpoint was trained on {policy.dataset_id!r}, this run's data is {dataset_id!r}"
            )
        state = TrainState.from_dict(training)
        prior_commands: list[Any] = list(training.get("commands", []))
        changes = _set_changes(a)
        bad = sorted(set(changes) - _RESUMABLE)
        if bad:
            raise SystemExit(f"--resume: --set may change only the stage-2 loss fields {sorted(_RESUMABLE)}, not {bad}")
        if a.no_cbf_loss:
            changes["use_cbf_loss"] = False
        if more:  # extend (or shorten, down to what is done) the run: e.g. stage 2 after a stage-1-only run
            done1 = state.epoch if state.stage == 1 else policy.config.stage1_epochs
            if more.get("stage1_epochs", policy.config.stage1_epochs) < done1 or (
                state.stage == 2 and more.get("stage1_epochs", done1) != done1
            ):
                raise SystemExit(f"--resume: stage 1 has run {done1} epochs; it cannot be changed to {more}")
            if state.stage == 2 and more.get("stage2_epochs", state.epoch) < state.epoch:
                raise SystemExit(f"--resume: stage 2 has run {state.epoch} epochs already")
            key = f"stage{state.stage}_epochs"
            if key in more and more[key] != getattr(policy.config, key):
                opt.pop("scheduler")  # the current stage's length changed: its cosine restarts from here
        if {"lambda1", "lambda2"} & set(changes):
            if state.stage == 2 and state.epoch > 0:
                raise SystemExit("--resume: lambda1/lambda2 are adapted by Eq. 20 once stage 2 runs; set them before")
            state.lambdas = (
                float(changes.get("lambda1", policy.config.lambda1)),
                float(changes.get("lambda2", policy.config.lambda2)),
            )
        if changes or more:
            cfg = policy.config.replace(**changes, **more)
            policy = DiffusionPolicy(cfg, policy.processor, policy.keys, policy.dataset_id, policy.net, policy.ema)
        windows = build_windows(demos, policy.config, policy.keys)
    else:
        changes = {**_set_changes(a), **more}
        if a.no_key_configurations:
            changes["use_key_configurations"] = False
        if a.no_cbf_loss:
            changes["use_cbf_loss"] = False
        config = DiffusionConfig.paper(**changes) if a.config == "paper" else DiffusionConfig(**changes)
        policy, windows = prepare(demos, config, dataset_id, seed=a.seed)
        state, opt = None, None
        prior_commands = []
    data = to_batch(windows, policy.processor, policy.config)
    limits = demonstration_limits(demos) if policy.config.stage2_epochs > 0 else None
    bank = BarrierBank(windows.scenes, policy.config, limits=limits, device=a.device)
    trainer = Trainer(policy, data, bank, seed=a.seed, state=state, optimizer_state=opt, device=a.device)

    this = {
        "argv": ["python", "-m", "policies.diffusion.train", *(sys.argv[1:] if argv is None else argv)],
        "code_version": version,
    }
    commands = [*prior_commands, this]

    def save(st: TrainState) -> None:
        n = len(st.history)
        if n % a.save_every == 0 or trainer.done():
            save_checkpoint(a.out, policy, {**st.to_dict(), "commands": commands}, trainer.optimizer_state())

    st = trainer.run(on_epoch=save, progress=not a.no_progress)
    save_checkpoint(a.out, policy, {**st.to_dict(), "commands": commands}, trainer.optimizer_state())
    last = st.history[-1] if st.history else {}
    print(json.dumps({"out": str(a.out), "epochs": len(st.history), "steps": st.step, "last": last}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
