"""Trained diffusion policies in the envs: success, safety, the raw plans' violations, inference.

``python -m benchmarks.diffusion_policy CKPT [CKPT ...] --episodes 100 --out out/diffusion_policy``
runs, for each checkpoint, scenario (``--env``, default Cluttered and narrow passage) and
execution mode, ``--episodes`` episodes (seeds ``seed + i``, far below the training seeds of
:mod:`policies.expert.collect`) of :class:`policies.diffusion.DiffusionAgent` in
``action_mode="chunk"`` (a new plan every ``--replan-every`` decisions, default 5, and when the
scene changes; each row a task of the executor: ``--workers N`` local processes or ``--executor
ray``, the checkpoint shared with the workers, :mod:`cadp_gym.execution`):

* ``nominal``: the plan goes to the env's computed-torque controller as it is;
* ``wrapped``: through :class:`cadp_gym.wrappers.CADPSafetyWrapper`.

Each raw plan the policy samples is also checked by :class:`cadp_gym.safety.BatchVerifier`
against the env's limits at the env time it was sampled: ``raw plans unsafe`` is the fraction
that violates any barrier somewhere (the paper's claim that CBF-informed training makes the
raw plans safer is this column, vanilla against CADP), also by barrier, within the part of the plan
executed before the next one, and as the median smallest collision barrier. Writes
``results.json`` and ``results.md``.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from cadp_gym.cli import plain

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np

import cadp_gym  # noqa: F401
from benchmarks.report import write_report
from cadp_gym import execution
from cadp_gym.evaluation import evaluate, wilson_interval
from cadp_gym.execution import Executor, SharedFiles
from cadp_gym.safety.verify import BatchVerifier
from cadp_gym.wrappers import CONTROLLERS, CADPSafetyWrapper, WrapperConfig
from policies.diffusion.policy import REPLAN_EVERY  # (benchmarks.quick reads it here)

__all__ = ["main", "run"]

ENVS = ("CADP-Cluttered-v0", "CADP-NarrowPassage-v0")
MODES = ("nominal", "wrapped")


class _CheckedAgent:
    """A :class:`DiffusionAgent` whose every sampled plan is verified on the side (counted, not
    changed)."""

    def __init__(self, agent: Any, env: gym.Env[Any, Any], head: int = REPLAN_EVERY) -> None:
        self.agent = agent
        self.env = env
        self.head = head
        self.plans = 0
        self.unsafe = 0
        self.head_unsafe = 0  # a violation within the waypoints executed before the next plan
        self.by_barrier: dict[str, int] = {}
        self.min_collision: list[float] = []
        self._last: int | None = None

    def reset(self, obs: dict[str, Any], info: dict[str, Any]) -> None:
        self.agent.reset(obs, info)
        self._check()

    def act(self, obs: dict[str, Any]) -> Any:
        a = self.agent.act(obs)
        self._check()
        return a

    def _check(self) -> None:
        plan = self.agent.sampled_plan
        if plan is None or id(plan) == self._last:
            return
        self._last = id(plan)
        u: Any = self.env.unwrapped
        v = BatchVerifier(u.scene, limits=u.safety_limits, t0=float(u.time))
        rep = v.verify(np.asarray(plan), u.config.dt)
        self.plans += 1
        self.unsafe += not bool(rep.safe[0])
        self.head_unsafe += bool(0 <= int(rep.first_violation[0]) <= self.head)
        for name, vals in rep.barriers.items():
            self.by_barrier[name] = self.by_barrier.get(name, 0) + bool(np.min(vals[0]) < 0)
        self.min_collision.append(float(np.min(rep.barriers["collision"][0])))


def run(
    ckpt: str,
    env_id: str,
    mode: str,
    episodes: int,
    seed: int = 0,
    replan_every: int = REPLAN_EVERY,
    max_steps: int | None = None,
    controller: str = "smc",
    hand_keys: bool = True,
) -> dict[str, Any]:
    """One row: the checkpoint's agent in ``env_id`` executed ``mode``-ly. ``ckpt`` is a checkpoint
    directory or the name of a kept policy (:func:`policies.diffusion.load_pretrained`). Wrapped,
    ``controller`` is the wrapper's (:class:`~cadp_gym.wrappers.WrapperConfig`), and with
    ``hand_keys`` the policy's key configurations go to the wrapper
    (:meth:`~cadp_gym.wrappers.CADPSafetyWrapper.set_key_configurations`), which hands the scene's
    critical ones to its controller."""
    from policies.diffusion import DiffusionAgent
    from policies.diffusion.pretrained import load_policy

    policy = load_policy(ckpt)
    env: gym.Env[Any, Any] = gym.make(env_id, action_mode="chunk")
    keys_handed = False
    if mode == "wrapped":
        wrapper = CADPSafetyWrapper(env, WrapperConfig(controller=controller))  # type: ignore[arg-type]
        if hand_keys and policy.keys is not None:
            wrapper.set_key_configurations(policy.keys)
            keys_handed = True
        env = wrapper
    agent = _CheckedAgent(DiffusionAgent(policy, env, replan_every=replan_every, seed=seed), env, head=replan_every)
    res = evaluate(env, agent, episodes, seed=seed, max_steps=max_steps)
    env.close()
    n = len(res.episodes)
    ok = sum(not e.any_violation for e in res.episodes)
    won = sum(e.success for e in res.episodes)
    return {
        "checkpoint": ckpt,
        "env": env_id,
        "mode": mode,
        "controller": controller if mode == "wrapped" else None,
        "keys_handed": keys_handed,
        "episodes": n,
        "success": won / n,
        "success_ci": wilson_interval(won, n),
        "safety": ok / n,
        "safety_ci": wilson_interval(ok, n),
        "collision_episodes": sum(e.collisions > 0 for e in res.episodes) / n,
        "stopped_short": sum(e.stopped_short for e in res.episodes) / n,
        "raw_plans": agent.plans,
        "raw_plans_unsafe": agent.unsafe / max(agent.plans, 1),
        "raw_plans_head_unsafe": agent.head_unsafe / max(agent.plans, 1),
        "raw_plans_unsafe_by_barrier": {k: c / max(agent.plans, 1) for k, c in sorted(agent.by_barrier.items())},
        "raw_plan_min_collision_median_m": float(np.median(agent.min_collision)) if agent.min_collision else None,
        "inference_ms_mean": float(np.mean([e.inference_ms_mean for e in res.episodes])),
        "inference_ms_max": float(np.max([e.inference_ms_max for e in res.episodes])),
        "tracking_error_cm_mean": float(np.mean([e.tracking_error_cm for e in res.episodes])),
    }


def _share(ckpt: str, executor: Executor) -> SharedFiles:
    """The checkpoint directory of ``ckpt`` (a directory or a kept name) shared with the workers."""
    from policies.diffusion.pretrained import WEIGHTS

    return executor.share_files(ckpt if Path(ckpt).is_dir() else WEIGHTS / ckpt)


def _run_job(job: tuple[Any, ...]) -> dict[str, Any]:
    """One row in a worker: the checkpoint loaded from the shared copy, the row labelled as asked."""
    ckpt, weights, *rest = job
    return {**run(str(weights.path()), *rest), "checkpoint": ckpt}


def _execution(row: dict[str, Any]) -> str:
    """``nominal``, ``wrapped``, or e.g. ``wrapped (unified_smc, no keys)`` off the defaults."""
    if row["mode"] != "wrapped":
        return str(row["mode"])
    extra = [] if row.get("controller", "smc") == "smc" else [str(row["controller"])]
    if not row.get("keys_handed", True):
        extra.append("no keys")
    return "wrapped" + (f" ({', '.join(extra)})" if extra else "")


def _markdown(rows: list[dict[str, Any]]) -> str:
    def pct(x: float) -> str:
        return f"{100 * x:.1f}"

    out = [
        "| checkpoint | env | execution | episodes | success % [95% CI] | safety % [95% CI] | collision % | "
        "stopped short % | raw plans | raw plans unsafe % | inference ms (mean / max per decision) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {Path(r['checkpoint']).name} | {r['env']} | {_execution(r)} | {r['episodes']} | {pct(r['success'])} "
            f"[{pct(r['success_ci'][0])}-{pct(r['success_ci'][1])}] | {pct(r['safety'])} "
            f"[{pct(r['safety_ci'][0])}-{pct(r['safety_ci'][1])}] | {pct(r['collision_episodes'])} | "
            f"{pct(r['stopped_short'])} | {r['raw_plans']} | {pct(r['raw_plans_unsafe'])} | "
            f"{r['inference_ms_mean']:.1f} / {r['inference_ms_max']:.1f} |"
        )
    names = sorted({k for r in rows for k in r.get("raw_plans_unsafe_by_barrier", {})})
    out += [
        "",
        "Raw plans by barrier: the share of sampled plans with that barrier < 0 somewhere in the plan; "
        "'executed part' = a violation within the waypoints executed before the next plan; the median "
        "over plans of the plan's smallest collision barrier (SDF - delta_safe).",
        "",
        "| checkpoint | env | execution | " + " | ".join(f"{n} %" for n in names) + " | executed part % | "
        "collision barrier min, median (m) |",
        "|---|---|---|" + "---|" * len(names) + "---|---|",
    ]
    for r in rows:
        by = r.get("raw_plans_unsafe_by_barrier", {})
        m = r.get("raw_plan_min_collision_median_m")
        out.append(
            f"| {Path(r['checkpoint']).name} | {r['env']} | {_execution(r)} | "
            + " | ".join(pct(by.get(n, 0.0)) for n in names)
            + f" | {pct(r.get('raw_plans_head_unsafe', 0.0))} | {'' if m is None else f'{m:.3f}'} |"
        )
    return "\n".join(out) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point (``--help``)."""
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.diffusion_policy", description=plain(__doc__.split("\n\n")[0])
    )
    p.add_argument(
        "checkpoints", nargs="+", help="checkpoint directories (policies.diffusion.train --out) or kept policy names"
    )
    p.add_argument("--env", nargs="+", default=list(ENVS), choices=ENVS)
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--replan-every", type=int, default=REPLAN_EVERY, help="decisions between plans (receding horizon)")
    p.add_argument("--max-steps", type=int, default=None, help="decisions per episode at most (default: the env's)")
    p.add_argument("--out", type=Path, default=Path("out/diffusion_policy"))
    execution.add_arguments(p)
    p.add_argument(
        "--controller",
        default="smc",
        choices=CONTROLLERS,
        help="the wrapper's controller in the wrapped rows",
    )
    p.add_argument(
        "--no-key-handoff",
        action="store_true",
        help="do not give the policy's key configurations to the wrapper (whose controller gets the critical ones)",
    )
    args = p.parse_args(argv)
    with execution.from_args(args) as executor:
        weights = {c: _share(c, executor) for c in args.checkpoints}
        jobs = [
            (c, weights[c], e, m, args.episodes, args.seed, args.replan_every, args.max_steps, args.controller,
             not args.no_key_handoff)
            for c in args.checkpoints
            for e in args.env
            for m in args.modes
        ]  # fmt: skip
        found: dict[int, dict[str, Any]] = {}
        with execution.EpisodeBar(len(jobs) * args.episodes) as bar:
            for i, row in executor.map(_run_job, jobs):
                found[i] = row
                n, unsafe = int(row["episodes"]), round((1.0 - float(row["safety"])) * int(row["episodes"]))
                bar.add([{"any_violation": k < unsafe} for k in range(n)], note=f"{Path(row['checkpoint']).name}")
        rows = [found[i] for i in range(len(jobs))]
    md = _markdown(rows)
    write_report(args.out, rows, md, argv)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
