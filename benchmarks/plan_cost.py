r"""What one plan of the CADP path agent costs, stage by stage, against the paper's 48 ms.

``python -m benchmarks.plan_cost`` resets a kept path diffusion policy's agent
(:class:`~policies.path_diffusion.PathDiffusionAgent`, its default config) on ``--seeds`` fresh
layouts of each scenario and times the plan each reset makes: the agent's own stages (sampling
``N`` paths with the DDIM steps, screening them along the densified paths, the path projection
where none passes, retiming and verifying), the whole ``reset`` (with the goal IK), and the
process CPU time of the reset. On one torch thread the CPU time is what the plan costs a core
whatever else the machine runs; the wall time is that only on an otherwise idle core. Prints a
Markdown table of the medians and the 90th and 99th percentiles; ``--json`` writes the per-plan rows too.

A re-plan costs the same stages without the goal IK (:attr:`PlanRecord.timings_ms`): the
``stages`` column is the paper's "sampling + verification + selection" (its 48 ms total,
Table VII), the ``reset`` column adds the goal configuration's IK.

``--replans`` times the re-plans instead: each seed's episode runs to its end through
:class:`~cadp_gym.wrappers.CADPSafetyWrapper`, and every plan the agent makes after the first
(a tracking error, a changed scene, a goal configuration solved again, a hold retried) is a row,
``cpu`` its process CPU time (:attr:`PlanRecord.cpu_ms`). ``--warm-steps K`` warm-starts them from
the remaining plan (:attr:`AgentConfig.warm_steps`), ``0`` samples each from noise.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from cadp_gym.cli import plain

__all__ = ["main", "measure"]

SEEDS_FROM = 1000  # layouts no other benchmark's table uses first
WARM_UP_SEED = SEEDS_FROM - 1  # the layout of the discarded warm-up plan


def _row(seed: int, r: Any, **extra: Any) -> dict[str, Any]:
    stages = dict(r.timings_ms)
    return {"seed": seed, "reason": r.reason, **stages, "stages": float(sum(stages.values())), **extra,
            "sampled": r.sampled, "valid": r.valid, "warm": r.warm}  # fmt: skip


def measure(
    policy: str,
    env_id: str,
    seeds: Sequence[int],
    progress: bool = False,
    replans: bool = False,
    warm_steps: int | None = None,
    cold: bool = False,
) -> list[dict[str, Any]]:
    """One row per seed: the reset plan's stage times (ms), ``stages`` (their sum), ``reset`` (the
    wall time of ``agent.reset``), ``cpu`` (its process CPU time), and the candidates sampled and
    valid. ``replans``: one row per re-plan of each seed's wrapped episode instead (``cpu`` the
    plan's CPU time, no ``reset``); ``warm_steps``: :attr:`AgentConfig.warm_steps`. Unless
    ``cold``, the agent first makes one plan on seed :data:`WARM_UP_SEED`'s layout and discards
    it (:meth:`~policies.path_diffusion.PathDiffusionAgent.warm_up`): the process's one-off costs
    (kernels loaded from their caches, first calls) are not a plan's; ``cold`` leaves them on the
    first seed's row."""
    import gymnasium as gym
    import torch

    import cadp_gym  # noqa: F401  (registers the envs)
    from cadp_gym.wrappers import CADPSafetyWrapper
    from policies.path_diffusion.agent import AgentConfig, PathDiffusionAgent
    from policies.path_diffusion.pretrained import load_policy

    torch.set_num_threads(1)
    env: gym.Env[Any, Any] = gym.make(env_id, action_mode="chunk")
    run = CADPSafetyWrapper(env) if replans else env
    agent = PathDiffusionAgent(load_policy(policy), env.unwrapped, AgentConfig(warm_steps=warm_steps))
    if not cold:
        agent.warm_up(*run.reset(seed=WARM_UP_SEED))
    rows = []
    for s in tqdm(seeds, desc=env_id[5:-3], disable=not progress, leave=False):
        obs, info = run.reset(seed=int(s))
        wall, cpu = time.perf_counter(), time.process_time()
        agent.reset(obs, info)
        wall, cpu = 1e3 * (time.perf_counter() - wall), 1e3 * (time.process_time() - cpu)
        if not replans:
            rows.append(_row(int(s), agent.records[-1], reset=wall, cpu=cpu))
            continue
        done = False
        while not done:
            obs, _, term, trunc, _ = run.step(agent.act(obs))
            done = term or trunc
        rows += [_row(int(s), r, cpu=r.cpu_ms) for r in agent.records[1:]]
    env.close()
    return rows


def _cell(rows: list[dict[str, Any]], key: str) -> str:
    v = np.array([r.get(key, 0.0) for r in rows], dtype=float)
    return " / ".join(f"{x:.0f}" for x in np.percentile(v, [50, 90, 99]))


def table(results: dict[str, list[dict[str, Any]]], replans: bool = False) -> str:
    """The Markdown table of :func:`measure`'s rows per scenario: median / 90th / 99th percentile (ms)."""
    cols = ["sample", "screen", "project_paths", "retime_verify", "project", "stages"]
    cols += ["cpu"] if replans else ["reset", "cpu"]
    head = "| scenario | plans | " + " | ".join(cols) + " | valid of sampled |"
    lines = [head, "|" + "---|" * (len(cols) + 3)]
    for env_id, rows in results.items():
        valid = f"{sum(r['valid'] for r in rows)} / {sum(r['sampled'] for r in rows)}"
        cells = " | ".join(_cell(rows, c) for c in cols) if rows else " | ".join("-" for _ in cols)
        lines.append(f"| {env_id[5:-3]} | {len(rows)} | {cells} | {valid} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point (``--help``)."""
    from cadp_gym.registration import ENV_IDS
    from policies.catalog import AGENTS

    p = argparse.ArgumentParser(prog="python -m benchmarks.plan_cost", description=plain(__doc__.split("\n\n")[0]))
    p.add_argument("--policy", default=AGENTS["path_diffusion"].weights,
                   help="a kept path diffusion policy or a checkpoint directory (default: %(default)s)")  # fmt: skip
    p.add_argument("--scenarios", nargs="+", default=list(ENV_IDS), choices=list(ENV_IDS))
    p.add_argument("--seeds", type=int, default=20, help="layouts a scenario (seeds from 1000)")
    p.add_argument("--replans", action="store_true",
                   help="time the re-plans of each seed's wrapped episode instead of the reset plan")  # fmt: skip
    p.add_argument("--warm-steps", type=int, default=None,
                   help="warm-start the re-plans with this many DDIM steps (default: the agent's; 0: off)")  # fmt: skip
    p.add_argument("--cold", action="store_true",
                   help="no discarded warm-up plan: the process's one-off costs fall on the first seed")  # fmt: skip
    p.add_argument("--json", type=Path, help="write the rows and the table here")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.seeds < 1:
        p.error("--seeds must be >= 1")
    if args.warm_steps is not None and args.warm_steps < 0:
        p.error("--warm-steps must be >= 0")
    from policies.path_diffusion.agent import AgentConfig

    warm = AgentConfig().warm_steps if args.warm_steps is None else (args.warm_steps or None)
    seeds = range(SEEDS_FROM, SEEDS_FROM + args.seeds)
    results = {
        e: measure(
            args.policy, e, seeds, progress=not args.no_progress, replans=args.replans, warm_steps=warm, cold=args.cold
        )
        for e in args.scenarios
    }
    text = table(results, replans=args.replans)
    what = f"re-plans (warm_steps={warm})" if args.replans else "reset plans"
    print(f"Plan cost of `{args.policy}`, {what} (ms, median / 90th / 99th percentile; one torch thread)\n\n{text}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps({"policy": args.policy, "what": what, "rows": results, "table": text}, indent=1)
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
