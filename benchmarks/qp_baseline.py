"""The CLF-CBF-QP baseline on its own: unverified references tracked by the QP (Tables II and V).

``python -m benchmarks.qp_baseline --episodes 100 --out out/qp_baseline`` runs, for each scenario
and agent, ``--episodes`` episodes (seeds ``seed + i``) of the agent's references executed through
:class:`cadp_gym.wrappers.CLFCBFQPFilter` (no verification, no projection, no committed stop), and
writes ``results.json`` and ``results.md``: success, episodes with a collision or a violation,
the QP's infeasible ticks (of all ticks) and the episodes with any infeasible tick. The paper
reports 31.6 % infeasibility overall and 45 % in the narrow passage for its CLF-CBF-QP; this is
the test of that claim in our scenarios (the wrapper's own CLF-CBF-QP rows, which only track
verified references, are in ``benchmarks.wrapper_safety``).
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

import cadp_gym  # noqa: F401
from benchmarks.report import write_report
from cadp_gym.evaluation import evaluate, wilson_interval
from cadp_gym.registration import ENV_IDS
from cadp_gym.wrappers import CLFCBFQPFilter

__all__ = ["main", "run"]

AGENTS = ("greedy", "random")


def _agent(name: str, seed: int) -> Any:
    from policies.agents import GreedyAgent, RandomAgent

    if name == "greedy":
        return GreedyAgent()
    if name == "random":
        return RandomAgent(seed)
    raise ValueError(f"agent must be one of {AGENTS}, got {name!r}")


def run(
    env_id: str, agent: str, episodes: int, seed: int = 0, progress: bool = False, max_steps: int | None = None
) -> dict[str, Any]:
    """One row: the agent's episodes through the QP filter, with the QP's infeasibility."""
    env = CLFCBFQPFilter(gym.make(env_id))
    res = evaluate(env, _agent(agent, seed), episodes, seed=seed, progress=progress, max_steps=max_steps)
    env.close()  # records the last episode if it was cut at max_steps
    ticks = sum(t for t, _ in env.episodes)
    bad = sum(i for _, i in env.episodes)
    any_bad = sum(i > 0 for _, i in env.episodes)
    n = len(res.episodes)
    collided = sum(e.collisions > 0 for e in res.episodes)
    violated = sum(e.any_violation for e in res.episodes)
    return {
        "env": env_id,
        "agent": agent,
        "episodes": n,
        "success": sum(e.success for e in res.episodes) / n,
        "collision_episodes": collided / n,
        "violation_episodes": violated / n,
        "violation_ci": wilson_interval(violated, n),
        "infeasible_tick_rate": bad / ticks if ticks else 0.0,
        "infeasible_episodes": any_bad / n,
        "infeasible_episodes_ci": wilson_interval(any_bad, n),
    }


def _markdown(rows: list[dict[str, Any]]) -> str:
    head = (
        "| scenario | agent | episodes | success | collision | any violation | infeasible ticks | "
        "episodes with an infeasible QP |\n|---|---|---|---|---|---|---|---|\n"
    )

    def pct(x: float) -> str:
        return f"{100 * x:.1f} %"

    lines = [
        f"| {r['env']} | {r['agent']} | {r['episodes']} | {pct(r['success'])} | {pct(r['collision_episodes'])} | "
        f"{pct(r['violation_episodes'])} | {pct(r['infeasible_tick_rate'])} | {pct(r['infeasible_episodes'])} "
        f"({pct(r['infeasible_episodes_ci'][0])}-{pct(r['infeasible_episodes_ci'][1])}) |"
        for r in rows
    ]
    return head + "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point (``--help``)."""
    p = argparse.ArgumentParser(prog="python -m benchmarks.qp_baseline", description=plain(__doc__.split("\n\n")[0]))
    p.add_argument("--env", nargs="+", default=list(ENV_IDS), choices=ENV_IDS)
    p.add_argument("--agents", nargs="+", default=list(AGENTS), choices=AGENTS)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("out/qp_baseline"))
    p.add_argument("--max-steps", type=int, default=None, help="decisions per episode at most (default: the env's)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    args = p.parse_args(argv)
    rows = [run(e, a, args.episodes, args.seed, not args.quiet, args.max_steps) for e in args.env for a in args.agents]
    md = _markdown(rows)
    write_report(args.out, rows, md, argv)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
