"""The wrapper's cost per decision with each of its settings, measured in one run.

``python -m benchmarks.wrapper_cost --episodes 20`` runs the greedy agent through
``CADPSafetyWrapper`` in the four scenarios, each seed once with ``deadlock="hold"``, once with
the local detours only (``DetourConfig(search=None)``), once with the planned detour searched by
RRT-Connect (its setting before AORRTC: 3 searches, each stopping at its first path and
shortcut, at most 0.1 s each) and once with the default detour (the planned one of
:mod:`cadp_gym.safety.detour_search`, by AORRTC, then the local ones) in turn (so that the
settings share the machine's load alike), and reports the verification time per decision
(``CADPSafetyWrapper.last_timings["verification_ms"]``: from the action's arrival to the plan
handed to the env, the detour search included) as median, 99th percentile and maximum, per
scenario and setting, and the ratio of each setting's median to the first one's. ``--agent
cadp`` runs the kept CADP path policy (``chunk`` mode) instead, with
``WrapperConfig.agent_plans`` off (``first waypoint``) and on (``agent plans``: its whole plan
verified first). ``--agent obstacles --env CADP-DynamicObstacle-v0`` runs the greedy agent under
the constant-velocity and the bounded-speed obstacle model (``WrapperConfig.obstacles``).
Wall-clock time on a shared machine: compare the settings of one run only.
"""

from __future__ import annotations

import argparse
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np
from tqdm import tqdm

import cadp_gym  # noqa: F401
from benchmarks.report import write_report
from cadp_gym.cli import plain
from cadp_gym.registration import ENV_IDS
from cadp_gym.safety.detour import DetourConfig
from cadp_gym.safety.detour_search import SearchConfig
from cadp_gym.safety.obstacle_model import ObstacleModel
from cadp_gym.wrappers import CADPSafetyWrapper, WrapperConfig

__all__ = ["measure", "main"]

# per agent: its settings (the baseline first) and the wrapper's configuration for each
SETTINGS: dict[str, dict[str, WrapperConfig]] = {
    "greedy": {
        "hold": WrapperConfig(deadlock="hold"),
        "local detours": WrapperConfig(deadlock="detour", detour=DetourConfig(search=None)),
        "detour, RRT-Connect": WrapperConfig(
            deadlock="detour",
            detour=DetourConfig(search=SearchConfig(planner="rrt_connect", time_budget_s=0.1, simplify_s=0.1)),
        ),
        "detour": WrapperConfig(deadlock="detour"),
    },
    "cadp": {"first waypoint": WrapperConfig(agent_plans=False), "agent plans": WrapperConfig(agent_plans=True)},
    # the greedy agent under the two obstacle models (meant for the dynamic scenario, --env)
    "obstacles": {
        "constant velocity": WrapperConfig(),
        "bounded speed 0.2 m/s": WrapperConfig(obstacles=ObstacleModel("bounded_speed", speed=0.2)),
    },
}


def _make_agent(name: str, env: gym.Env[Any, Any]) -> Any:
    if name in ("greedy", "obstacles"):
        from policies.agents import GreedyAgent

        return GreedyAgent()
    from policies.catalog import AGENTS
    from policies.path_diffusion.agent import PathDiffusionAgent
    from policies.path_diffusion.pretrained import load_policy

    return PathDiffusionAgent(load_policy(str(AGENTS["path_diffusion"].weights)), env)  # the shipped agent's


def measure(
    env_ids: Sequence[str], seeds: Sequence[int], progress: bool = True, agent: str = "greedy"
) -> dict[str, dict[str, Any]]:
    """Per scenario and setting of ``agent`` (:data:`SETTINGS`): the decisions' verification
    times (ms), summarised."""
    modes = SETTINGS[agent]
    kw: dict[str, Any] = {"action_mode": "chunk"} if agent == "cadp" else {}
    out: dict[str, dict[str, Any]] = {}
    bar = tqdm(total=len(env_ids) * len(seeds) * len(modes), desc="wrapper cost", unit="ep", disable=not progress)
    for env_id in env_ids:
        envs = {m: CADPSafetyWrapper(gym.make(env_id, **kw), c) for m, c in modes.items()}
        agents = {m: _make_agent(agent, e) for m, e in envs.items()}
        times: dict[str, list[float]] = {m: [] for m in modes}
        for seed in seeds:
            for m in modes:
                env, agent_m = envs[m], agents[m]
                obs, info = env.reset(seed=seed)
                agent_m.reset(obs, info)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    while True:
                        obs, _, term, trunc, _ = env.step(agent_m.act(obs))
                        times[m].append(env.last_timings["verification_ms"])
                        if term or trunc:
                            break
                bar.update(1)
        out[env_id] = {
            m: {
                "decisions": len(t),
                "median_ms": float(np.median(t)),
                "p99_ms": float(np.percentile(t, 99)),
                "max_ms": float(np.max(t)),
            }
            for m, t in times.items()
        }
        base, *others = modes
        out[env_id]["median_ratio"] = {m: out[env_id][m]["median_ms"] / out[env_id][base]["median_ms"] for m in others}
        for env in envs.values():
            env.close()
    bar.close()
    return out


def render(res: dict[str, dict[str, Any]], agent: str = "greedy") -> str:
    """The table: per scenario, each setting's median / p99 / max ms and decisions, and the ratio
    of each later setting's median to the first's."""
    names = list(SETTINGS[agent])
    head = " | ".join(f"{m}: median / p99 / max ms" for m in names)
    ratios = " | ".join(f"median ratio, {m}" for m in names[1:])
    lines = [
        f"| env | {head} | decisions ({', '.join(names)}) | {ratios} |",
        "|---|" + "---|" * (2 * len(names)),
    ]
    for env_id, r in res.items():
        cells = " | ".join(f"{r[m]['median_ms']:.2f} / {r[m]['p99_ms']:.1f} / {r[m]['max_ms']:.1f}" for m in names)
        counts = ", ".join(str(r[m]["decisions"]) for m in names)
        ratio = " | ".join(f"{r['median_ratio'][m]:.2f}" for m in names[1:])
        lines.append(f"| {env_id} | {cells} | {counts} | {ratio} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.wrapper_cost",
        description=plain(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--env", nargs="*", default=list(ENV_IDS), choices=ENV_IDS)
    parser.add_argument("--episodes", type=int, default=20, help="seeds per scenario (each run with every setting)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--agent", choices=tuple(SETTINGS), default="greedy", help="whose decisions, which settings")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--out", type=Path, help="directory for results.json and results.md")
    args = parser.parse_args(argv)
    res = measure(args.env, range(args.seed, args.seed + args.episodes), not args.no_progress, args.agent)
    md = render(res, args.agent)
    if args.out:
        write_report(args.out, res, md + "\n", argv)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
