"""The wrapper's cost per decision with each deadlock mode, measured in one run.

``python -m benchmarks.wrapper_cost --episodes 20`` runs the greedy agent through
``CADPSafetyWrapper`` in the four scenarios, each seed once with ``deadlock="hold"`` and once with
``"detour"`` in turn (so that both modes share the machine's load alike), and reports the
verification time per decision (``CADPSafetyWrapper.last_timings["verification_ms"]``: from the
action's arrival to the plan handed to the env, the detour search included) as median, 99th
percentile and maximum, per scenario and mode, and the ratio of the medians. Wall-clock time on a
shared machine: compare the two modes of one run only.
"""

from __future__ import annotations

import argparse
import json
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
from cadp_gym.cli import plain
from cadp_gym.registration import ENV_IDS
from cadp_gym.wrappers import CADPSafetyWrapper, WrapperConfig

__all__ = ["measure", "main"]

MODES = ("hold", "detour")


def measure(env_ids: Sequence[str], seeds: Sequence[int], progress: bool = True) -> dict[str, dict[str, Any]]:
    """Per scenario and mode: the decisions' verification times (ms), summarised."""
    from policies.agents import GreedyAgent

    out: dict[str, dict[str, Any]] = {}
    bar = tqdm(total=len(env_ids) * len(seeds) * len(MODES), desc="wrapper cost", unit="ep", disable=not progress)
    for env_id in env_ids:
        envs = {m: CADPSafetyWrapper(gym.make(env_id), WrapperConfig(deadlock=m)) for m in MODES}  # type: ignore[arg-type]
        times: dict[str, list[float]] = {m: [] for m in MODES}
        for seed in seeds:
            for m in MODES:
                env, agent = envs[m], GreedyAgent()
                obs, _ = env.reset(seed=seed)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    while True:
                        obs, _, term, trunc, _ = env.step(agent.act(obs))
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
        out[env_id]["median_ratio"] = out[env_id]["detour"]["median_ms"] / out[env_id]["hold"]["median_ms"]
        for env in envs.values():
            env.close()
    bar.close()
    return out


def render(res: dict[str, dict[str, Any]]) -> str:
    lines = [
        "| env | hold: median / p99 / max ms | detour: median / p99 / max ms | decisions (hold, detour) "
        "| median ratio |",
        "|---|---|---|---|---|",
    ]
    for env_id, r in res.items():
        h, d = r["hold"], r["detour"]
        lines.append(
            f"| {env_id} | {h['median_ms']:.2f} / {h['p99_ms']:.1f} / {h['max_ms']:.1f} | "
            f"{d['median_ms']:.2f} / {d['p99_ms']:.1f} / {d['max_ms']:.1f} | {h['decisions']}, {d['decisions']} | "
            f"{r['median_ratio']:.2f} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.wrapper_cost",
        description=plain(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--env", nargs="*", default=list(ENV_IDS), choices=ENV_IDS)
    parser.add_argument("--episodes", type=int, default=20, help="seeds per scenario (each run in both modes)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--out", type=Path, help="directory for results.json and results.md")
    args = parser.parse_args(argv)
    res = measure(args.env, range(args.seed, args.seed + args.episodes), progress=not args.no_progress)
    md = render(res)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "results.json").write_text(json.dumps(res, indent=1))
        (args.out / "results.md").write_text(md + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
