"""How often the expert planner solves a scenario's layouts, and how fast.

``python -m benchmarks.expert_planner --env CADP-Cluttered-v0 --episodes 100`` resets the env
(``action_mode="chunk"``) with the seeds ``seed, seed + 1, ...``, plans each layout with
:class:`policies.expert.ExpertPlanner` and executes the plan in the env (nominal controller).
A layout is *solved* when the plan verified and the executed episode reached the goal
(``info["is_success"]``) with zero cost at every step (no collision, joint-limit, velocity or
torque violation). It reports the solved rate with its Wilson 95 % interval, the planning time
(median, 95th percentile), the planned motions' durations, a histogram of the failure reasons and
demonstrations per second (planning and execution of all episodes over the wall time).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections import Counter
from collections.abc import Sequence
from typing import Any

from cadp_gym.cli import plain

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np
from tqdm import tqdm

import cadp_gym  # noqa: F401  (registers the ids)
from cadp_gym.envs.fr3_env import COST_KEYS
from cadp_gym.evaluation import wilson_interval
from cadp_gym.registration import ENV_IDS
from policies.expert import ExpertPlanner, PlannerConfig
from policies.expert.planner import failure_kind

__all__ = ["main", "run_episode", "summarise"]


def run_episode(env: gym.Env, planner: ExpertPlanner, seed: int) -> dict[str, Any]:
    """Reset with ``seed``, plan, execute: the episode's record (see the module docstring)."""
    obs, info = env.reset(seed=seed)
    tic = time.perf_counter()
    planner.reset(obs, info)
    plan_wall = time.perf_counter() - tic
    r = planner.result
    assert r is not None
    rec: dict[str, Any] = {
        "seed": seed,
        "planned": bool(r.success),
        "strategy": r.strategy,
        "planning_time_s": float(r.planning_time_s),
        "plan_wall_s": plan_wall,
        "duration_s": float(r.duration_s),
        "waypoints": None if r.plan is None else len(r.plan),
        "reason": r.reason,
    }
    if not r.success:
        rec.update(solved=False, failure=f"plan: {failure_kind(r.reason)[:160]}", steps=0)
        return rec
    costs: Counter[str] = Counter()
    steps, success = 0, False
    while True:
        obs, _, terminated, truncated, info = env.step(planner.act(obs))
        steps += 1
        for k in COST_KEYS:
            costs[k] += int(info[k] > 0)
        if terminated or truncated:
            success = bool(info["is_success"])
            break
    rec.update(steps=steps, reached=success, costs=dict(costs), goal_distance=float(info["goal_distance"]))
    violated = sorted(k for k, v in costs.items() if v)
    rec["solved"] = success and not violated
    if violated:
        rec["failure"] = "execution: " + ", ".join(violated)
    elif not success:
        rec["failure"] = f"execution: goal not reached ({'truncated' if truncated else 'ended'})"
    return rec


def summarise(records: list[dict[str, Any]], wall_s: float) -> dict[str, Any]:
    """Solved rate (Wilson 95 %), planning times, failure histogram, demonstrations per second."""
    n = len(records)
    k = sum(r["solved"] for r in records)
    lo, hi = wilson_interval(k, n)
    t = np.array([r["planning_time_s"] for r in records]) if records else np.zeros(0)
    d = np.array([r["duration_s"] for r in records if r["planned"]])
    strategies = Counter(r["strategy"] for r in records if r["planned"])
    return {
        "episodes": n,
        "solved": k,
        "solved_rate": k / n if n else float("nan"),
        "wilson95": [lo, hi],
        "planned": sum(r["planned"] for r in records),
        "planning_time_median_s": float(np.median(t)) if n else float("nan"),
        "planning_time_p95_s": float(np.percentile(t, 95)) if n else float("nan"),
        "planning_time_max_s": float(t.max()) if n else float("nan"),
        "motion_duration_median_s": float(np.median(d)) if len(d) else float("nan"),
        "motion_duration_max_s": float(d.max()) if len(d) else float("nan"),
        "strategies": dict(strategies),
        "failures": dict(Counter(r["failure"] for r in records if not r["solved"]).most_common()),
        "wall_s": wall_s,
        "demos_per_s": k / wall_s if wall_s > 0 else float("nan"),
        "episodes_per_s": n / wall_s if wall_s > 0 else float("nan"),
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.expert_planner",
        description=plain(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--env", default="CADP-Cluttered-v0", choices=ENV_IDS)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0, help="first reset seed")
    parser.add_argument("--out", help="write the summary and every episode's record to this JSON file")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    env = gym.make(args.env, action_mode="chunk")
    planner = ExpertPlanner(env, PlannerConfig())
    records = []
    tic = time.perf_counter()
    bar = tqdm(range(args.seed, args.seed + args.episodes), desc=args.env, disable=args.no_progress)
    for seed in bar:
        records.append(run_episode(env, planner, seed))
        bar.set_postfix(solved=f"{sum(r['solved'] for r in records)}/{len(records)}")
    wall = time.perf_counter() - tic
    env.close()
    summary = summarise(records, wall)
    lo, hi = summary["wilson95"]
    print(
        f"{args.env}: solved {summary['solved']}/{summary['episodes']} = {100 * summary['solved_rate']:.1f} % "
        f"(Wilson 95 %: {100 * lo:.1f}-{100 * hi:.1f} %); planning time median "
        f"{summary['planning_time_median_s']:.2f} s, p95 {summary['planning_time_p95_s']:.2f} s; "
        f"{summary['demos_per_s']:.2f} demos/s"
    )
    for reason, count in summary["failures"].items():
        print(f"  {count:4d} x {reason}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"env": args.env, "seed": args.seed, "summary": summary, "episodes": records}, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
