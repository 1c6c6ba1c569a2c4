r"""A few-call student of a path diffusion policy, distilled from its DDIM sampler, in resumable runs.

``python -m policies.path_diffusion.distill --teacher cadp --out out/pd/cadp_distilled --steps 20000``

The teacher samples a path in ``num_inference_steps`` (10) network calls; the first plan of an
episode draws 16-48 of them, which is most of why it misses the paper's 48 ms
(``docs/performance.md``). The student is the teacher's network, copied, trained to map any point
:math:`x_{t_i}` of the teacher's deterministic DDIM trajectory (:math:`\eta = 0`) from noise
:math:`z` to that trajectory's end, the teacher's sample :math:`x_0^T(z, c)`:

.. math::
    \mathcal L = \mathbb E_{c, z, i}\,\lVert \hat x_0(x_{t_i}, t_i, c) - x_0^T(z, c) \rVert^2, \qquad
    \hat x_0 = \sqrt{\bar\alpha_t}\,x_t - \sqrt{1 - \bar\alpha_t}\,v_\phi(x_t, t, c),

in the normalised residual space, :math:`i` uniform over the teacher's grid, :math:`v_\phi` the
student's output read as the velocity (:meth:`~policies.path_diffusion.policy.PathDiffusionPolicy.predict_clean`).
It is the consistency-distillation target of Consistency Policy (Prasad et al., RSS 2024) and
consistency models (Song et al., 2023) with the teacher's whole ODE solve in place of the
bootstrapped one-step target: exact, since a 10-call teacher is cheap to run to its end. The
student then samples in ``k`` calls (``distilled_steps``, :meth:`PathDiffusionPolicy.distilled_indices
<policies.path_diffusion.policy.PathDiffusionPolicy.distilled_indices>`), with DDIM's jump between
them, and warm-starts re-plans from the same grid point as the teacher.

**The data are the teacher's own.** The conditions are the ones the path agent builds at the
reset of fresh layouts of the teacher's training scenarios (Cluttered and the narrow passage,
seeds ``--seed-from`` on, disjoint from every evaluation's): the start, the goal configuration
the agent solves, the goal, the key-configuration SDFs and the obstacle rows
(:func:`collect_conditions`). The teacher then samples ``--noises`` trajectories for each
(:func:`teacher_trajectories`). No demonstration is needed, and the held-out scenarios stay
unseen. Both are cached in ``--out`` (``conditions.npz``, ``trajectories.npz``) and are the same
for the same arguments.

**Resuming.** The run saves a full checkpoint (:func:`~policies.path_diffusion.checkpoint.save_checkpoint`:
the student as a policy whose config has ``distilled_steps``) every ``--save-every`` minutes, at
``--max-minutes`` and at the end; the same command continues from it, each step's batch drawn
from a generator seeded by ``(seed, step)``. Without a checkpoint in ``--out``, ``--init-from``
starts from a kept student (its EMA weights and step count, the optimiser's moments afresh), so
that a run goes on from the weights in the repository on a fresh machine. The training record
(``training["distill"]``) names the teacher, the data and the command.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from tqdm import tqdm

from cadp_gym.cli import plain
from policies.diffusion.policy import make_ema
from policies.path_diffusion.checkpoint import load_checkpoint, save_checkpoint
from policies.path_diffusion.network import SceneInputs
from policies.path_diffusion.policy import PathDiffusionPolicy
from policies.path_diffusion.train import warmup_cosine

__all__ = ["Conditions", "collect_conditions", "make_student", "teacher_trajectories", "Distiller", "main"]

TRAINING_SCENARIOS = ("CADP-Cluttered-v0", "CADP-NarrowPassage-v0")  # the teacher's training data's
_FIELDS = ("q_start", "q_goal", "goal", "key_sdf", "obstacles", "mask")


@dataclasses.dataclass(frozen=True)
class Conditions:
    """What the path agent hands its sampler at a plan, for ``N`` problems.

    Attributes:
        q_start, q_goal: ``(N, 7)``; goal ``(N, 3)``; key_sdf ``(N, K)`` raw SDFs (m) or None;
        obstacles ``(N, n, 17)`` observation rows, mask ``(N, n)``; scenario ``(N,)`` its index in
        ``scenarios``, seed ``(N,)``.
    """

    q_start: NDArray[np.float64]
    q_goal: NDArray[np.float64]
    goal: NDArray[np.float64]
    key_sdf: NDArray[np.float64] | None
    obstacles: NDArray[np.float32]
    mask: NDArray[np.bool_]
    scenario: NDArray[np.int64]
    seed: NDArray[np.int64]
    scenarios: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.q_start)

    def save(self, path: Path) -> None:
        arrays = {f: getattr(self, f) for f in (*_FIELDS, "scenario", "seed") if getattr(self, f) is not None}
        np.savez_compressed(path, scenarios=np.array(self.scenarios), **arrays)

    @classmethod
    def load(cls, path: Path) -> Conditions:
        with np.load(path) as z:
            kw: dict[str, Any] = {f: (z[f] if f in z.files else None) for f in (*_FIELDS, "scenario", "seed")}
            return cls(**kw, scenarios=tuple(str(s) for s in z["scenarios"]))


class _Captured(Exception):
    """Raised by the recording sampler once the agent has built its first plan's inputs."""


class _Recorder:
    """A :class:`~policies.path_diffusion.policy.PathSampler` that records what it is asked for and
    stops the plan there (the agent's own inputs, without its screening and retiming)."""

    def __init__(self, keys: Any) -> None:
        self.keys = keys
        self.last: dict[str, Any] = {}

    def sample_paths(self, q_start: Any, q_goal: Any, goal: Any, n: int, key_sdf: Any = None,
                     obstacles: Any = None, mask: Any = None, **_: Any) -> Any:  # fmt: skip
        self.last = {"q_start": q_start, "q_goal": q_goal, "goal": goal, "key_sdf": key_sdf,
                     "obstacles": obstacles, "mask": mask}  # fmt: skip
        raise _Captured


def collect_conditions(
    teacher: PathDiffusionPolicy, scenarios: Sequence[str], seeds: Sequence[int], progress: bool = True
) -> Conditions:
    """The inputs of the path agent's first plan (:class:`~policies.path_diffusion.agent.PathDiffusionAgent`,
    its default config) at the reset of each seed of each scenario; a layout whose goal
    configuration the agent cannot solve is skipped."""
    import gymnasium as gym

    import cadp_gym  # noqa: F401
    from policies.path_diffusion.agent import PathDiffusionAgent

    rows: dict[str, list[Any]] = {f: [] for f in (*_FIELDS, "scenario", "seed")}
    bar = tqdm(total=len(scenarios) * len(seeds), desc="conditions", disable=not progress)
    for si, env_id in enumerate(scenarios):
        env = gym.make(env_id)
        recorder = _Recorder(teacher.keys)
        agent = PathDiffusionAgent(recorder, env)  # type: ignore[arg-type]
        for seed in seeds:
            obs, info = env.reset(seed=int(seed))
            recorder.last = {}
            try:
                agent.reset(obs, info)
            except _Captured:
                pass
            bar.update(1)
            if not recorder.last:
                continue
            for f in _FIELDS:
                rows[f].append(recorder.last[f])
            rows["scenario"].append(si)
            rows["seed"].append(int(seed))
        env.close()
    bar.close()
    if not rows["seed"]:
        raise RuntimeError("no layout gave the agent a plan to make")
    key = None if rows["key_sdf"][0] is None else np.asarray(rows["key_sdf"], dtype=np.float64)
    return Conditions(
        np.asarray(rows["q_start"], dtype=np.float64), np.asarray(rows["q_goal"], dtype=np.float64),
        np.asarray(rows["goal"], dtype=np.float64), key, np.asarray(rows["obstacles"], dtype=np.float32),
        np.asarray(rows["mask"]).astype(bool), np.asarray(rows["scenario"], dtype=np.int64),
        np.asarray(rows["seed"], dtype=np.int64), tuple(scenarios),
    )  # fmt: skip


def _inputs(policy: PathDiffusionPolicy, c: Conditions, index: NDArray[np.int64]) -> SceneInputs:
    return policy.inputs(
        c.q_start[index], c.q_goal[index], c.goal[index], None if c.key_sdf is None else c.key_sdf[index],
        c.obstacles[index], c.mask[index],
    )  # fmt: skip


@torch.inference_mode()
def teacher_trajectories(
    teacher: PathDiffusionPolicy,
    conditions: Conditions,
    noises: int,
    seed: int = 0,
    batch: int = 512,
    progress: bool = True,
) -> tuple[NDArray[np.float16], NDArray[np.float32], NDArray[np.int64]]:
    """``noises`` DDIM trajectories of the teacher per condition, from seeded noise: the states
    :math:`x_{t_i}` at each grid point ``(R, n, D)`` (float16; the input of the call at index
    ``i``), the samples :math:`x_0^T` ``(R, D)`` and each row's condition ``(R,)``,
    ``R = len(conditions) * noises``, all in the normalised residual space."""
    net = teacher.sampler
    net.eval()
    cond = np.repeat(np.arange(len(conditions)), noises)
    g = torch.Generator().manual_seed(int(seed))
    z = torch.randn((len(cond), teacher.config.interior_dim), generator=g)
    steps = teacher.ddim.timesteps
    states = np.empty((len(cond), len(steps), teacher.config.interior_dim), dtype=np.float16)
    final = np.empty((len(cond), teacher.config.interior_dim), dtype=np.float32)
    for lo in tqdm(range(0, len(cond), batch), desc="teacher", disable=not progress):
        idx = np.arange(lo, min(lo + batch, len(cond)))
        scene = net.scene_embedding(_inputs(teacher, conditions, cond[idx]))
        x = z[idx]
        for i, t in enumerate(steps):
            states[idx, i] = x.numpy().astype(np.float16)
            eps = net(x, t.reshape(1).expand(len(idx)), scene)
            x = teacher.ddim.step(eps, t, x).prev_sample
        final[idx] = x.numpy()
    return states, final, cond


def make_student(teacher: PathDiffusionPolicy, steps: int, ema_decay: float = 0.999) -> PathDiffusionPolicy:
    """A student of ``teacher`` sampling in ``steps`` calls: its network and EMA (``ema_decay``)
    copies of the teacher's EMA network, its config the teacher's with ``distilled_steps =
    steps``, its normalisers, key configurations and dataset identity the teacher's."""
    config = dataclasses.replace(teacher.config, distilled_steps=int(steps))
    net = copy.deepcopy(teacher.sampler)
    net.config = config
    ema = make_ema(net, ema_decay)
    return PathDiffusionPolicy(
        config, teacher.normalizers, teacher.keys, teacher.dataset_id, net=net, ema=ema, ema_decay=ema_decay
    )


class Distiller:
    """The student's training loop (module docstring): AdamW, a linear warm-up then a cosine
    decay from ``lr`` to ``lr_min`` over ``steps``, an EMA of the weights.

    Args:
        student: from :func:`make_student` or a resumed checkpoint.
        conditions, states, final, cond: the data (:func:`collect_conditions`,
            :func:`teacher_trajectories`).
        steps, batch_size, lr, lr_min, warmup, seed: the schedule.
        state: a resumed run's training record and ``optimizer_state``.
    """

    def __init__(
        self,
        student: PathDiffusionPolicy,
        conditions: Conditions,
        states: NDArray[np.float16],
        final: NDArray[np.float32],
        cond: NDArray[np.int64],
        steps: int,
        batch_size: int = 256,
        lr: float = 2e-4,
        lr_min: float = 2e-5,
        warmup: int = 500,
        seed: int = 0,
        state: dict[str, Any] | None = None,
    ) -> None:
        self.student, self.conditions = student, conditions
        self.states, self.final, self.cond = states, final, cond
        self.steps, self.batch_size, self.lr, self.lr_min, self.warmup, self.seed = (
            steps, batch_size, lr, lr_min, warmup, seed,
        )  # fmt: skip
        self.opt = torch.optim.AdamW(student.net.parameters(), lr=lr, weight_decay=0.0)
        record = dict(state or {})
        if record.get("optimizer_state") is not None:
            self.opt.load_state_dict(record.pop("optimizer_state"))
        self.step = int(record.get("step", 0))
        self.losses: list[list[float]] = [list(x) for x in record.get("losses", [])]

    def train_step(self) -> float:
        """One optimiser step on a batch drawn by ``(seed, step)``; returns the loss."""
        p = self.student
        g = np.random.default_rng([self.seed, self.step])
        rows = g.integers(0, len(self.final), self.batch_size)
        grid = g.integers(0, self.states.shape[1], self.batch_size)
        x = torch.as_tensor(self.states[rows, grid].astype(np.float32))
        target = torch.as_tensor(self.final[rows])
        t = p.ddim.timesteps[torch.as_tensor(grid)]
        abar = torch.as_tensor(p.ddim.alphas_cumprod.numpy()[t.numpy()], dtype=torch.float32)[:, None]
        p.net.train()
        scene = p.net.scene_embedding(_inputs(p, self.conditions, self.cond[rows]))
        v = p.net(x, t, scene)
        x0 = abar.sqrt() * x - (1.0 - abar).sqrt() * v
        loss = torch.nn.functional.mse_loss(x0, target)
        for group in self.opt.param_groups:
            group["lr"] = warmup_cosine(self.step, self.lr, self.lr_min, self.warmup, self.steps)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(p.net.parameters(), 1.0)
        self.opt.step()
        p.ema.update_parameters(p.net)
        self.step += 1
        return float(loss.detach())

    def record(self, extra: dict[str, Any]) -> dict[str, Any]:
        """The training record to save (the step, the logged losses, ``extra``)."""
        return {"step": self.step, "steps": self.steps, "batch_size": self.batch_size, "lr": self.lr,
                "lr_min": self.lr_min, "seed": self.seed, "ema_decay": 0.999, "losses": self.losses,
                **extra}  # fmt: skip


@torch.inference_mode()
def agreement(student: PathDiffusionPolicy, teacher_final: NDArray[np.float32], conditions: Conditions,
              cond: NDArray[np.int64], noise_seed: int, rows: int = 256) -> float:  # fmt: skip
    """The student's mean squared distance to the teacher's samples from the same noise (the
    generator of :func:`teacher_trajectories` seeded with ``noise_seed``), over the first ``rows``
    trajectories (normalised units): the run's held-in check."""
    g = torch.Generator().manual_seed(int(noise_seed))
    z = torch.randn((len(cond), student.config.interior_dim), generator=g)[:rows]
    x = student.sample_residuals(_inputs(student, conditions, cond[:rows]), z)
    return float(((x.numpy() - teacher_final[:rows]) ** 2).mean())


def main(argv: Sequence[str] | None = None) -> int:
    from policies.path_diffusion.pretrained import load_policy

    ap = argparse.ArgumentParser(
        prog="python -m policies.path_diffusion.distill",
        description=plain(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--teacher", default="cadp", help="a kept path diffusion policy or a checkpoint directory")
    ap.add_argument("--out", type=Path, required=True, help="the run's folder (checkpoint, cached data)")
    ap.add_argument("--distilled-steps", type=int, default=2, help="the student's network calls a sample")
    ap.add_argument(
        "--init-from",
        type=Path,
        default=None,
        help="without a checkpoint in --out: start from this (kept, inference-only) student",
    )
    ap.add_argument("--scenarios", nargs="+", default=list(TRAINING_SCENARIOS))
    ap.add_argument("--seed-from", type=int, default=20000, help="the first layout seed of the conditions")
    ap.add_argument("--layouts", type=int, default=1500, help="layouts a scenario")
    ap.add_argument("--noises", type=int, default=16, help="teacher trajectories a condition")
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--lr", type=float, default=2e-4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--save-every", type=float, default=10.0, help="minutes between checkpoints")
    ap.add_argument("--max-minutes", type=float, default=None, help="stop (and save) after this long")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    progress = not args.no_progress
    teacher = load_policy(args.teacher)
    cpath, tpath = out / "conditions.npz", out / "trajectories.npz"
    if cpath.is_file():
        conditions = Conditions.load(cpath)
    else:
        seeds = range(args.seed_from, args.seed_from + args.layouts)
        conditions = collect_conditions(teacher, args.scenarios, seeds, progress)
        conditions.save(cpath)
    if tpath.is_file():
        with np.load(tpath) as z:
            states, final, cond = z["states"], z["final"], z["cond"]
    else:
        states, final, cond = teacher_trajectories(teacher, conditions, args.noises, seed=args.seed, progress=progress)
        np.savez(tpath, states=states, final=final, cond=cond)
    state: dict[str, Any] | None = None
    init_from: dict[str, Any] | None = None
    if (out / "policy.json").is_file():
        student, state, opt = load_checkpoint(out, with_optimizer=True)
        state = {**state, "optimizer_state": opt}
        init_from = state.get("init_from")
    elif args.init_from is not None:  # a kept student: its EMA weights and step, fresh optimiser moments
        student, record, _ = load_checkpoint(args.init_from)
        if not student.config.distilled_steps:
            raise SystemExit(f"--init-from {args.init_from} is not a distilled student")
        state = {"step": record.get("step", 0), "losses": record.get("losses", [])}
        init_from = {"weights": str(args.init_from), "step": state["step"], "command": record.get("command")}
    else:
        student = make_student(teacher, args.distilled_steps)
    trainer = Distiller(student, conditions, states, final, cond, args.steps, args.batch_size, args.lr,
                        seed=args.seed, state=state)  # fmt: skip
    extra: dict[str, Any] = {
        "distill": {
            "teacher": str(args.teacher),
            "scenarios": list(conditions.scenarios),
            "layouts": len(conditions),
            "seed_from": args.seed_from,
            "noises": args.noises,
            "trajectories": len(final),
        },
        "command": "python -m policies.path_diffusion.distill " + shlex.join(sys.argv[1:] if argv is None else argv),
        "init_from": init_from,
    }
    start, last_save = time.monotonic(), time.monotonic()
    bar = tqdm(total=args.steps, initial=trainer.step, desc="distill", disable=not progress)
    running: list[float] = []
    while trainer.step < args.steps:
        running.append(trainer.train_step())
        bar.update(1)
        if trainer.step % 250 == 0:
            trainer.losses.append([trainer.step, float(np.mean(running))])
            bar.set_postfix(loss=f"{np.mean(running):.4f}")
            running = []
        now = time.monotonic()
        out_of_time = args.max_minutes is not None and now - start >= 60 * args.max_minutes
        if now - last_save >= 60 * args.save_every or out_of_time:
            save_checkpoint(out, trainer.student, trainer.record(extra), trainer.opt.state_dict())
            last_save = now
        if out_of_time:
            break
    bar.close()
    extra["agreement"] = agreement(trainer.student, final, conditions, cond, args.seed)
    save_checkpoint(out, trainer.student, trainer.record(extra), trainer.opt.state_dict())
    print(f"step {trainer.step}: loss {trainer.losses[-1][1] if trainer.losses else float('nan'):.4f}, "
          f"student-teacher mse {extra['agreement']:.4f} -> {out}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
