r"""Train a path diffusion policy on expert datasets, in resumable runs.

``python -m policies.path_diffusion.train --out out/pd/cadp --minari cadp/cluttered-expert-v0
--minari cadp/narrowpassage-expert-v0 --minari-root out/datasets --steps 200000``

Stage 1 (Eq. 3): the standard denoising loss on the normalised residual,

.. math::
    \mathcal L = \mathbb E_{r_0, t, \epsilon}\,\lVert \epsilon - \epsilon_\theta(\sqrt{\bar\alpha_t} r_0
    + \sqrt{1 - \bar\alpha_t}\,\epsilon, t, c) \rVert^2,

AdamW, a linear warm-up then a cosine decay of the learning rate from ``--lr`` to ``--lr-min`` over
``--steps``, an EMA of the weights (sampling uses it).

Stage 2 (from step ``--stage2-from`` on), by ``--stage2-loss``: ``cadp`` (the default, Eq. 7) the
CADP loss of :mod:`policies.path_diffusion.cbf_loss` on the predicted clean path, in the sample's
own scene; ``presto`` PRESTO's loss of :mod:`policies.path_diffusion.presto` (denoising, collision
hinge, smoothness and TCP distance to the demonstration) on the same path; ``standard`` (the
ablation; ``--no-cbf-loss`` is its old name) keeps the standard loss. A ``cadp`` or ``presto``
stage-2 batch holds ``episodes_per_batch`` episodes' samples (one differentiable barrier per
scene). The run's record (``policy.json``'s ``training``) says which loss stage 2 used
(``stage2_loss``; with ``presto`` also ``presto_weights`` and ``presto_terms``, the logged means of
the unweighted terms ``[step, denoise, collision, smoothness, fk]``).

**Resuming.** The run saves a full checkpoint to ``--out`` every ``--save-every`` minutes, at
``--max-minutes`` and at the end. The same command run again continues from it: the step's batch
indices, noise and diffusion steps are drawn from a generator seeded by ``(seed, step)``, so a
resumed run takes the same batches as an uninterrupted one. Without a checkpoint in ``--out``,
``--init-from`` (a full or an inference-only checkpoint, e.g. the kept weights) gives the starting
weights, its key configurations and normalisers, and the step count it records.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal, get_args

import numpy as np
import torch
from tqdm import tqdm

from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.scene import Scene
from policies.diffusion.losses import cadp_loss
from policies.expert.dataset import load_demonstrations
from policies.path_diffusion.cbf_loss import CBFSettings, PathBarriers
from policies.path_diffusion.checkpoint import load_checkpoint, save_checkpoint
from policies.path_diffusion.config import PathDiffusionConfig
from policies.path_diffusion.data import PathSamples, build_samples, samples_identity, select_keys
from policies.path_diffusion.network import SceneInputs
from policies.path_diffusion.policy import Normalizer, PathDiffusionPolicy
from policies.path_diffusion.presto import PrestoWeights, presto_loss

__all__ = ["STAGE2_LOSSES", "Stage2Loss", "Trainer", "main", "warmup_cosine"]

Stage2Loss = Literal["cadp", "standard", "presto"]
STAGE2_LOSSES: tuple[str, ...] = get_args(Stage2Loss)


def warmup_cosine(step: int, lr: float, lr_min: float, warmup: int, steps: int) -> float:
    """The learning rate at ``step``: a linear warm-up to ``lr`` over ``warmup`` steps, then a
    cosine decay to ``lr_min`` at ``steps``."""
    if step < warmup:
        return lr * (step + 1) / warmup
    f = min(1.0, (step - warmup) / max(1, steps - warmup))
    return lr_min + 0.5 * (lr - lr_min) * (1.0 + math.cos(math.pi * f))


class Trainer:
    """The stage-1 training loop over :class:`PathSamples` (see the module docstring).

    Args:
        policy: the policy to train (its normalisers fitted to ``samples``).
        samples: the training samples; ``val`` optional held-out ones.
        steps: the run's total optimiser steps (the learning-rate schedule's length).
        state: a resumed run's training record (``step`` etc.) and ``optimizer_state``.
        scenes: the episodes' scenes (indexed like ``samples.episode``), for stage 2; ``limits``
            the limits each was made under (default ``SafetyLimits()`` for all).
        stage2_from: the first step of stage 2 (``None``: stage 1 throughout).
        cbf: Eq. 7's settings (``None`` in stage 2: the standard loss, the ablation).
        presto: PRESTO's loss weights, stage 2's loss in place of Eq. 7 (then ``cbf`` must be ``None``).
    """

    def __init__(
        self,
        policy: PathDiffusionPolicy,
        samples: PathSamples,
        steps: int,
        batch_size: int = 256,
        lr: float = 1e-3,
        lr_min: float = 1e-4,
        warmup: int = 500,
        weight_decay: float = 1e-6,
        seed: int = 0,
        val: PathSamples | None = None,
        state: dict[str, Any] | None = None,
        optimizer_state: dict[str, Any] | None = None,
        scenes: list[Scene] | None = None,
        stage2_from: int | None = None,
        cbf: CBFSettings | None = None,
        limits: Sequence[SafetyLimits] | None = None,
        presto: PrestoWeights | None = None,
    ) -> None:
        if cbf is not None and presto is not None:
            raise ValueError("stage 2 has one loss: give cbf (Eq. 7) or presto, not both")
        if stage2_from is not None and (cbf is not None or presto is not None) and scenes is None:
            raise ValueError(f"stage 2 with the {self._name(cbf, presto)} loss needs the episodes' scenes")
        self.policy = policy
        self.stage2_from, self.cbf, self.presto = stage2_from, cbf, presto
        self.stage2_loss: Stage2Loss = self._name(cbf, presto)
        aux = cbf is not None or presto is not None
        self.path_barriers = None if scenes is None or not aux else PathBarriers(scenes, limits)
        self.state_stats: list[float] = []
        self.presto_stats: list[list[float]] = []  # the PRESTO terms of the steps since the last log
        self.steps, self.batch_size, self.seed = steps, batch_size, seed
        self.lr, self.lr_min, self.warmup = lr, lr_min, warmup
        self.state: dict[str, Any] = dict(state or {})
        self.state.setdefault("step", 0)
        self.state.setdefault("losses", [])
        self.state.setdefault("val_losses", [])
        self.data = self._tensors(samples)
        self.val = None if val is None or len(val) == 0 else self._tensors(val)
        self.opt = torch.optim.AdamW(policy.net.parameters(), lr=lr, weight_decay=weight_decay)
        if optimizer_state is not None:
            self.opt.load_state_dict(optimizer_state)
        self.alphas = torch.as_tensor(policy.ddpm.alphas_cumprod, dtype=torch.float32)
        ep = self.data["episode"]
        self._episodes = torch.unique(ep)
        starts = torch.searchsorted(ep, self._episodes)  # samples are grouped by episode, in order
        self._rows = (starts, torch.searchsorted(ep, self._episodes, right=True) - starts)
        rn = policy.normalizers["residual"]
        self._r_mean = torch.as_tensor(rn.mean, dtype=torch.float32).reshape(-1)
        self._r_std = torch.as_tensor(rn.std, dtype=torch.float32).reshape(-1)

    @staticmethod
    def _name(cbf: CBFSettings | None, presto: PrestoWeights | None) -> Stage2Loss:
        return "presto" if presto is not None else "cadp" if cbf is not None else "standard"

    def _tensors(self, s: PathSamples) -> dict[str, torch.Tensor]:
        p = self.policy
        r = p.normalizers["residual"].normalize(s.residual).reshape(len(s), -1)
        out = {
            "x0": torch.as_tensor(r, dtype=torch.float32),
            "condition": torch.as_tensor(p.normalizers["condition"].normalize(s.condition), dtype=torch.float32),
            "episode": torch.as_tensor(s.episode),
            "start_tcp": torch.as_tensor(s.start_tcp),
            "goal": torch.as_tensor(s.goal),
            "q_start": torch.as_tensor(s.q_start, dtype=torch.float32),
            "q_goal": torch.as_tensor(s.q_goal, dtype=torch.float32),
            "obstacles": torch.as_tensor(s.obstacles),
            "mask": torch.as_tensor(s.mask),
        }
        if p.config.use_key_configurations:
            lo, hi = p.config.key_sdf_clip
            ks = p.normalizers["key_sdf"].normalize(np.clip(s.key_sdf, lo, hi))
            out["key_sdf"] = torch.as_tensor(ks, dtype=torch.float32)
        return out

    def _inputs(self, d: dict[str, torch.Tensor], idx: torch.Tensor) -> SceneInputs:
        ep = d["episode"][idx]
        cfg = self.policy.config
        return SceneInputs(
            d["condition"][idx],
            d["key_sdf"][ep] if cfg.use_key_configurations else None,
            d["obstacles"][ep] if cfg.use_obstacle_encoder else None,
            d["mask"][ep] if cfg.use_obstacle_encoder else None,
            d["start_tcp"][idx], d["goal"][idx],
        )  # fmt: skip

    def learning_rate(self, step: int) -> float:
        """:func:`warmup_cosine` with the run's ``lr``, ``lr_min``, ``warmup`` and ``steps``."""
        return warmup_cosine(step, self.lr, self.lr_min, self.warmup, self.steps)

    def _paths(self, x: torch.Tensor, d: dict[str, torch.Tensor], idx: torch.Tensor) -> torch.Tensor:
        """Normalised residuals ``(B, (M-2)*7)`` of the samples ``idx`` -> their paths ``(B, M, 7)`` (rad)."""
        b, m = x.shape[0], self.policy.config.support_points
        w = torch.linspace(0.0, 1.0, m)[None, :, None]
        qs, qg = d["q_start"][idx], d["q_goal"][idx]
        path = qs[:, None] + w * (qg - qs)[:, None]
        inner = (x * self._r_std + self._r_mean).reshape(b, m - 2, 7)
        return torch.cat([path[:, :1], path[:, 1:-1] + inner, path[:, -1:]], dim=1)

    def _loss(
        self,
        d: dict[str, torch.Tensor],
        idx: torch.Tensor,
        g: torch.Generator,
        net: Any,
        stage2: bool = False,
        t: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The batch ``idx``'s loss: the standard one, or (``stage2``) the run's stage-2 loss;
        ``t`` ``(B,)`` the diffusion steps (default: drawn uniformly from ``g``, then the noise)."""
        x0 = d["x0"][idx]
        b = x0.shape[0]
        if t is None:
            t = torch.randint(0, self.policy.config.num_train_timesteps, (b,), generator=g)
        eps = torch.randn(x0.shape, generator=g)
        a = self.alphas[t][:, None]
        xt = a.sqrt() * x0 + (1 - a).sqrt() * eps
        pred = net(xt, t, net.scene_embedding(self._inputs(d, idx)))
        if not stage2 or self.stage2_loss == "standard":
            return torch.nn.functional.mse_loss(pred, eps)
        assert self.path_barriers is not None
        mse = ((pred - eps) ** 2).mean(dim=1)
        x0_hat = ((xt - (1 - a).sqrt() * pred) / a.sqrt()).clamp(-5.0, 5.0)
        path = self._paths(x0_hat, d, idx)
        if self.presto is not None:
            pt = presto_loss(
                mse, path, self._paths(x0, d, idx), d["episode"][idx], self.path_barriers.bank, self.presto,
                a[:, 0] >= self.presto.min_alpha_bar,
            )  # fmt: skip
            self.presto_stats.append([float(x.detach()) for x in (pt.denoise, pt.collision, pt.smoothness, pt.fk)])
            return pt.loss
        assert self.cbf is not None
        mask = t < self.cbf.max_timestep
        barrier = torch.zeros(b)
        if bool(mask.any()):
            barrier = barrier.index_put((mask,), self.path_barriers.path_barrier(path[mask], d["episode"][idx][mask]))
        c = self.cbf
        terms = cadp_loss(mse, barrier, mask, c.lambda1, c.lambda2, c.gamma, c.max_weight)
        if bool(mask.any()):
            self.state_stats.append(float((barrier[mask] < 0).float().mean()))
        return terms.loss

    def batch_loss(
        self, idx: torch.Tensor, g: torch.Generator, stage2: bool = False, t: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The loss of the training samples ``idx`` ``(B,)`` under the training network, as
        :meth:`step` would take it (the standard loss, or with ``stage2`` the run's stage-2 loss),
        with the diffusion steps ``t`` ``(B,)`` where given; differentiable in the parameters."""
        return self._loss(self.data, idx, g, self.policy.net, stage2=stage2, t=t)

    def _batch(self, g: torch.Generator, stage2: bool) -> torch.Tensor:
        """The step's sample indices: uniform over all samples (stage 1, or stage 2 with the
        standard loss), or ``episodes_per_batch`` episodes' samples (stage 2 with the CBF or
        PRESTO loss: few scenes a batch)."""
        n = len(self.data["x0"])
        settings = self.presto if self.presto is not None else self.cbf
        if not stage2 or settings is None:
            return torch.randint(0, n, (self.batch_size,), generator=g)
        e = min(settings.episodes_per_batch, len(self._episodes))
        pick = torch.randint(0, len(self._episodes), (e,), generator=g)
        per = -(-self.batch_size // e)
        start, count = self._rows[0][pick], self._rows[1][pick]
        off = (torch.rand((e, per), generator=g) * count[:, None]).long()
        return (start[:, None] + off).reshape(-1)[: self.batch_size]

    def step(self) -> float:
        """One optimiser step (the batch of ``(seed, step)``); returns its loss."""
        k = int(self.state["step"])
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + k)
        stage2 = self.stage2_from is not None and k >= self.stage2_from
        idx = self._batch(g, stage2)
        net = self.policy.net
        net.train()
        loss = self._loss(self.data, idx, g, net, stage2=stage2)
        for group in self.opt.param_groups:
            group["lr"] = self.learning_rate(k)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        self.opt.step()
        self.policy.ema.update_parameters(net)
        self.state["step"] = k + 1
        return float(loss.detach())

    @torch.no_grad()
    def validate(self, n: int = 2048) -> float:
        """The EMA network's loss on (at most ``n``) held-out samples, fixed draws."""
        if self.val is None:
            return math.nan
        g = torch.Generator().manual_seed(12345)
        m = len(self.val["x0"])
        idx = torch.randperm(m, generator=g)[: min(n, m)]
        net = self.policy.sampler
        net.eval()
        return float(self._loss(self.val, idx, g, net))


def _split(samples: PathSamples, fraction: float, seed: int) -> tuple[PathSamples, PathSamples]:
    """Hold out whole episodes (``fraction`` of them) as the validation samples."""
    n_ep = int(samples.episode.max()) + 1
    rng = np.random.default_rng(seed)
    held = rng.random(n_ep) < fraction
    sel = ~held[samples.episode]

    def take(mask: np.ndarray) -> PathSamples:
        kw = {
            k: getattr(samples, k)[mask]
            for k in ("residual", "condition", "q_start", "q_goal", "goal", "start_tcp", "episode")
        }
        return PathSamples(**kw, obstacles=samples.obstacles, mask=samples.mask, key_sdf=samples.key_sdf,
                           identity=samples.identity)  # fmt: skip

    return take(sel), take(~sel)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m policies.path_diffusion.train",
        description="Train (or resume) a goal-configuration path diffusion policy on expert Minari datasets.",
    )
    p.add_argument("--out", required=True, type=Path, help="checkpoint directory (resumed from if it holds one)")
    p.add_argument("--minari", action="append", required=True, help="dataset id (repeatable)")
    p.add_argument("--minari-root", type=Path, default=None, help="datasets root (default $MINARI_DATASETS_PATH)")
    p.add_argument("--init-from", type=Path, default=None, help="checkpoint to start from when --out has none")
    p.add_argument("--steps", type=int, default=200_000, help="total optimiser steps of the run")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--lr-min", type=float, default=1e-4)
    p.add_argument("--warmup", type=int, default=500)
    p.add_argument("--ema-decay", type=float, default=0.999)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stride", type=int, default=2, help="every stride-th waypoint of a plan is a sample's start")
    p.add_argument("--support-points", type=int, default=PathDiffusionConfig.support_points)
    p.add_argument("--width", type=int, default=PathDiffusionConfig.width)
    p.add_argument("--depth", type=int, default=PathDiffusionConfig.depth)
    p.add_argument("--no-key-configurations", action="store_true", help="ablation: no key-configuration SDFs")
    p.add_argument("--no-obstacle-encoder", action="store_true", help="ablation: no obstacle set encoder")
    p.add_argument("--stage2-from", type=int, default=None, help="first step of stage 2 (Eq. 7); default: none")
    p.add_argument(
        "--stage2-loss",
        choices=STAGE2_LOSSES,
        default=None,
        help="stage 2's loss: cadp (Eq. 7, the default), standard (the ablation) or presto",
    )
    p.add_argument("--no-cbf-loss", action="store_true", help="ablation: --stage2-loss standard (the old name)")
    p.add_argument("--lambda1", type=float, default=CBFSettings.lambda1)
    p.add_argument("--lambda2", type=float, default=CBFSettings.lambda2)
    p.add_argument("--val-fraction", type=float, default=0.02, help="episodes held out for the validation loss")
    p.add_argument("--save-every", type=float, default=5.0, help="minutes between checkpoints")
    p.add_argument("--max-minutes", type=float, default=None, help="stop (and save) after this long; rerun to go on")
    p.add_argument("--stop-at", type=int, default=None, help="stop (and save) at this step; rerun to go on")
    p.add_argument("--log-every", type=int, default=500)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--no-progress", action="store_true")
    return p


def _stage2_loss(parser: argparse.ArgumentParser, args: argparse.Namespace) -> Stage2Loss:
    """``--stage2-loss``, with ``--no-cbf-loss`` as the alias of ``standard``."""
    if args.no_cbf_loss and args.stage2_loss not in (None, "standard"):
        parser.error(f"--no-cbf-loss is --stage2-loss standard, not {args.stage2_loss}")
    name: Stage2Loss = args.stage2_loss or ("standard" if args.no_cbf_loss else "cadp")
    return name


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    loss = _stage2_loss(parser, args)
    if args.threads:
        torch.set_num_threads(args.threads)
    tic = time.monotonic()
    demos = [load_demonstrations(m, root=args.minari_root) for m in args.minari]
    identity = "+".join(d.identity for d in demos)
    episodes = [e for d in demos for e in d]
    opt_state = None
    state: dict[str, Any] = {}
    if (args.out / "policy.json").is_file():
        policy, state, opt_state = load_checkpoint(args.out, with_optimizer=True)
        if policy.dataset_id != identity:
            raise SystemExit(f"{args.out} was trained on {policy.dataset_id}, not {identity}")
        began = state.get("stage2_from") is not None and int(state.get("step", 0)) > int(state["stage2_from"])
        if began and state.get("stage2_loss", loss) != loss:
            raise SystemExit(f"{args.out} trained stage 2 with the {state['stage2_loss']} loss, not {loss}")
        print(f"resuming {args.out} at step {state.get('step', 0)}", file=sys.stderr)
    elif args.init_from is not None:
        policy, state, _ = load_checkpoint(args.init_from)
        state = {k: state[k] for k in ("step", "losses", "val_losses") if k in state}
        # the run trains on these data from here on (its keys and normalisers stay the start's)
        policy.dataset_id = identity
        print(f"starting from {args.init_from} at step {state.get('step', 0)}", file=sys.stderr)
    else:
        policy = None
    if policy is None:
        config = PathDiffusionConfig(
            support_points=args.support_points, width=args.width, depth=args.depth,
            use_key_configurations=not args.no_key_configurations,
            use_obstacle_encoder=not args.no_obstacle_encoder,
        )  # fmt: skip
        keys = select_keys(episodes, config.n_key_configurations, identity) if config.use_key_configurations else None
    else:
        config, keys = policy.config, policy.keys
    cache = args.out / f"samples-{samples_identity([identity], config.support_points, keys, args.stride)}.npz"
    if cache.is_file():
        samples = PathSamples.load(cache)
    else:
        samples = build_samples(episodes, config.support_points, keys, identity, args.stride, not args.no_progress)
        samples.save(cache)
    train, val = _split(samples, args.val_fraction, args.seed)
    if policy is None:
        torch.manual_seed(args.seed)  # the fresh network's initial weights
        normalizers = {"residual": Normalizer.fit(train.residual), "condition": Normalizer.fit(train.condition)}
        if config.use_key_configurations:
            lo, hi = config.key_sdf_clip
            normalizers["key_sdf"] = Normalizer.fit(np.clip(train.key_sdf, lo, hi))
        policy = PathDiffusionPolicy(config, normalizers, keys, identity, ema_decay=args.ema_decay)
    print(
        f"{len(train)} training samples from {len(episodes)} episodes ({len(val)} held out); "
        f"{sum(p.numel() for p in policy.net.parameters()):,} parameters; data ready in {time.monotonic() - tic:.0f} s",
        file=sys.stderr,
    )
    limits = None
    if args.stage2_from is not None and loss != "standard":
        from policies.diffusion.data import demonstration_limits

        # each demonstration judged by its own env's margins (Demonstration's frozen fields vs the protocol's)
        limits = demonstration_limits(episodes)  # type: ignore[arg-type]
    trainer = Trainer(
        policy, train, args.steps, args.batch_size, args.lr, args.lr_min, args.warmup,
        seed=args.seed, val=val, state=state, optimizer_state=opt_state,
        scenes=[e.scene for e in episodes], stage2_from=args.stage2_from, limits=limits,
        cbf=CBFSettings(lambda1=args.lambda1, lambda2=args.lambda2) if loss == "cadp" else None,
        presto=PrestoWeights() if loss == "presto" else None,
    )  # fmt: skip
    command = "python -m policies.path_diffusion.train " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))

    def save() -> None:
        trainer.state.update(
            steps=args.steps, batch_size=args.batch_size, lr=args.lr, lr_min=args.lr_min, seed=args.seed,
            ema_decay=args.ema_decay, stride=args.stride, command=command,
            wall_s=float(trainer.state.get("wall_s", 0.0)) + (time.monotonic() - run_start),
            samples=len(train), episodes=len(episodes), running=list(running), stage2_from=args.stage2_from,
            cbf_loss=loss == "cadp", stage2_loss=loss,
        )  # fmt: skip
        if trainer.presto is not None:
            trainer.state["presto_weights"] = dataclasses.asdict(trainer.presto)
        save_checkpoint(args.out, policy, trainer.state, trainer.opt.state_dict())

    run_start = time.monotonic()
    last_save = time.monotonic()
    start = int(trainer.state["step"])
    bar = tqdm(total=args.steps, initial=start, desc="training", unit="step", disable=args.no_progress)
    running: list[float] = list(trainer.state.get("running", []))  # the losses since the last log line
    try:
        stop = args.steps if args.stop_at is None else min(args.steps, args.stop_at)
        while trainer.state["step"] < stop:
            running.append(trainer.step())
            bar.update(1)
            k = int(trainer.state["step"])
            if k % args.log_every == 0:
                v = trainer.validate()
                if trainer.state_stats:
                    trainer.state.setdefault("violations", []).append([k, float(np.mean(trainer.state_stats))])
                    trainer.state_stats.clear()
                if trainer.presto_stats:
                    mean = np.mean(trainer.presto_stats, axis=0).tolist()
                    trainer.state.setdefault("presto_terms", []).append([k, *mean])
                    trainer.presto_stats.clear()
                trainer.state["losses"].append([k, float(np.mean(running))])
                trainer.state["val_losses"].append([k, v])
                bar.set_postfix(loss=f"{np.mean(running):.4f}", val=f"{v:.4f}")
                print(f"step {k} loss {np.mean(running):.4f} val {v:.4f}", file=sys.stderr, flush=True)
                running = []
            now = time.monotonic()
            if now - last_save > 60 * args.save_every:
                save()
                run_start, last_save = now, now
            if args.max_minutes is not None and now - tic > 60 * args.max_minutes:
                break
    finally:
        bar.close()
        save()
    print(f"saved {args.out} at step {trainer.state['step']}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    raise SystemExit(main())
