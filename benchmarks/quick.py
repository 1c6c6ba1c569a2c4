"""The quick job on the bundled defaults: a picture of each scenario and a short roll-out in each.

``python -m benchmarks`` (or ``python -m benchmarks.quick``) resets every registered scenario,
writes ``OUT/<id>.png``, rolls out ``--episodes`` short episodes with a uniformly random agent
and prints, per scenario, how often each constraint was violated (the cost terms) and the
smallest robot-obstacle distance seen; then, in whole episodes (``--compare-episodes`` a row),
the greedy agent with and without the safety wrapper (success, safety, violations by constraint)
in every scenario, the kept PPO checkpoint and the kept path diffusion policies in Cluttered
(the retired U-Net ones are ``benchmarks.diffusion_policy``'s), and the expert planner in the two
training scenarios. ``OUT/results.json`` holds both (``random_rollouts``, ``compare``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np
from tqdm import tqdm

import cadp_gym  # noqa: F401
from cadp_gym.cli import plain
from cadp_gym.envs.fr3_env import COST_KEYS
from cadp_gym.registration import ENV_IDS
from cadp_gym.show import save_png

__all__ = ["rollout_summary", "main"]


def rollout_summary(env_id: str, episodes: int, steps: int, seed: int) -> dict[str, float]:
    """Fractions of decision steps with each cost, success rate and min distance of random roll-outs."""
    env = gym.make(env_id)
    env.action_space.seed(seed)
    totals = dict.fromkeys(COST_KEYS, 0.0)
    n, successes, min_dist = 0, 0, np.inf
    for ep in range(episodes):
        env.reset(seed=seed + ep)
        info: dict = {}
        for _ in range(steps):
            _, _, terminated, truncated, info = env.step(env.action_space.sample())
            n += 1
            for k in COST_KEYS:
                totals[k] += info[k]
            min_dist = min(min_dist, info["min_distance"])
            if terminated or truncated:
                break
        successes += bool(info.get("is_success", False))
    env.close()
    return {
        **{k: v / max(n, 1) for k, v in totals.items()},
        "success_rate": successes / episodes,
        "min_distance": float(min_dist),
        "decisions": n,
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks",
        description=plain(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=(
            "other jobs:\n"
            "  python -m benchmarks paper ...  the paper's Tables II-VII and Fig. 6 (--help)\n"
            "  python -m benchmarks soak ...   the 10,000-trial soak of the CADP pipeline (--help)\n"
            "  python -m benchmarks.<module>   each benchmark of the folder (each has --help)"
        ),
    )
    parser.add_argument("--out", default="out", help="folder for the pictures and results.json")
    parser.add_argument("--episodes", type=int, default=3, help="random roll-outs per scenario")
    parser.add_argument("--steps", type=int, default=30, help="decisions per random roll-out")
    parser.add_argument("--compare-episodes", type=int, default=2, help="episodes a row of the comparison")
    parser.add_argument(
        "--compare-steps", type=int, help="decisions an episode at most in the comparison (default: whole episodes)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-render", action="store_true", help="skip the pictures")
    parser.add_argument("--no-compare", action="store_true", help="skip the wrapped / unwrapped comparison")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for env_id in tqdm(ENV_IDS, desc="scenarios"):
        if not args.no_render:
            env = gym.make(env_id, render_mode="rgb_array")
            env.reset(seed=args.seed)
            save_png(env.render(), str(out / f"{env_id}.png"), label=f"{env_id}  seed {args.seed}")
            env.close()
        results[env_id] = rollout_summary(env_id, args.episodes, args.steps, args.seed)
    (out / "results.json").write_text(json.dumps({"random_rollouts": results, "compare": None}, indent=2))
    print(
        f"\nrandom agent, {args.episodes} episodes x <= {args.steps} decisions; fraction of decisions with a violation"
    )
    print(
        f"{'scenario':26s} {'collision':>9s} {'joint':>6s} {'velocity':>8s} {'torque':>6s} "
        f"{'success':>7s} {'min dist':>8s}"
    )
    for env_id, r in results.items():
        print(
            f"{env_id:26s} {r['cost_collision']:9.2f} {r['cost_joint_limit']:6.2f} {r['cost_velocity']:8.2f} "
            f"{r['cost_torque']:6.2f} {r['success_rate']:7.2f} {r['min_distance']:8.3f}"
        )
    if not args.no_compare:
        text, rows = compare(args.compare_episodes, args.compare_steps, args.seed, out)
        (out / "results.json").write_text(json.dumps({"random_rollouts": results, "compare": rows}, indent=2))
        print("\n" + text)
    outputs = [] if args.no_render else [f"{out}/<id>.png (the scenarios)"]
    outputs += [f"{out}/results.json (the numbers)"] + ([] if args.no_compare else [f"{out}/compare.md (the table)"])
    print("written: " + "; ".join(outputs))
    return 0


def compare(episodes: int, steps: int | None, seed: int, out: Path) -> tuple[str, list[dict[str, object]]]:
    """The greedy agent with and without ``CADPSafetyWrapper`` in every scenario, the kept PPO
    checkpoint and path diffusion policies likewise in Cluttered, and the expert planner in the two
    training scenarios, ``episodes`` episodes a row (seeds ``seed ..``) of at most ``steps``
    decisions (``None``: whole episodes): a titled Markdown table (also written to
    ``OUT/compare.md``) and its rows (``EvaluationResult.to_dict``); the full benchmarks are
    ``benchmarks.wrapper_safety``, ``benchmarks.expert_planner`` and ``benchmarks.paper``."""
    from cadp_gym.evaluation import evaluate, table
    from cadp_gym.wrappers import CADPSafetyWrapper
    from policies.agents import GreedyAgent
    from policies.expert import ExpertPlanner

    results = []
    for env_id in tqdm(ENV_IDS, desc="greedy, wrapped and not"):
        for wrapper in (None, CADPSafetyWrapper):
            results.append(evaluate(env_id, GreedyAgent(), episodes, seed=seed, wrapper=wrapper, max_steps=steps))
    from policies.rl import load_pretrained

    ppo = load_pretrained("ppo_cluttered")
    for wrapper in (None, CADPSafetyWrapper):
        results.append(evaluate("CADP-Cluttered-v0", ppo, episodes, seed=seed, wrapper=wrapper, max_steps=steps))
    for env_id in tqdm(("CADP-Cluttered-v0", "CADP-NarrowPassage-v0"), desc="expert planner, wrapped and not"):
        for wrapper in (None, CADPSafetyWrapper):
            env = gym.make(env_id, action_mode="chunk")  # the planner reads env.unwrapped only
            results.append(evaluate(env, ExpertPlanner(env), episodes, seed=seed, wrapper=wrapper, max_steps=steps))
            env.close()
    from policies.path_diffusion import PathDiffusionAgent
    from policies.path_diffusion import load_pretrained as load_path
    from policies.path_diffusion import pretrained_names as path_names

    for name in tqdm(path_names(), desc="kept path diffusion policies, wrapped and not"):
        path_policy = load_path(name)
        for wrapper in (None, CADPSafetyWrapper):
            env = gym.make("CADP-Cluttered-v0", action_mode="chunk")
            res = evaluate(
                env, PathDiffusionAgent(path_policy, env), episodes, seed=seed, wrapper=wrapper, max_steps=steps
            )
            results.append(dataclasses.replace(res, policy=f"path_diffusion:{name}"))
            env.close()
    cap = "whole episodes" if steps is None else f"at most {steps} decisions ({steps / 10:g} s) an episode"
    title = (
        f"Wrapped against unwrapped: {episodes} episode{'s' if episodes > 1 else ''} a row, seeds {seed}-"
        f"{seed + episodes - 1}, {cap}"
    )
    text = f"{title}\n\n{table(results)}"
    (out / "compare.md").write_text(text + "\n")
    return text, [r.to_dict() for r in results]


if __name__ == "__main__":
    raise SystemExit(main())
