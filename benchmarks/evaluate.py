"""``python -m benchmarks.evaluate``: evaluate an agent the project ships on a cadp_gym scenario.

The command line over :func:`cadp_gym.evaluation.evaluate`: the agent by name (a key of
:data:`policies.catalog.AGENTS`), optionally behind the CADP safety wrapper; it prints the Markdown
table of :func:`cadp_gym.evaluation.table` and writes the result as JSON where asked. It is the
application's (it builds the agents of :mod:`policies`), so it lives here and not in the library.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym

from cadp_gym.evaluation import evaluate, table
from cadp_gym.registration import ENV_IDS
from cadp_gym.wrappers import CONTROLLERS, CADPSafetyWrapper, WrapperConfig
from policies.catalog import AGENTS, WEIGHTS_HELP, make_agent

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m benchmarks.evaluate``: evaluate a shipped agent and print the table."""
    width = max(map(len, AGENTS))
    listing = []
    for n, e in AGENTS.items():
        listing.append(f"  {n:{width}}  {e.summary}")
        if e.weights is not None:
            listing.append(f"  {'':{width}}  --weights: {WEIGHTS_HELP[n]} (default {e.weights})")
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.evaluate",
        description="Evaluate an agent the project ships on a cadp_gym scenario, optionally behind the\n"
        "CADP safety wrapper, and print a Markdown table of success, safety, timing and tracking.",
        epilog="agents (--agent):\n" + "\n".join(listing),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--env", choices=ENV_IDS, default="CADP-Cluttered-v0", help="registered scenario id")
    parser.add_argument("--agent", choices=tuple(AGENTS), default="greedy", help="the agent (see below)")
    parser.add_argument(
        "--weights", default=None, metavar="NAME|PATH", help="a learned agent's kept policy or checkpoint"
    )
    parser.add_argument("--episodes", type=int, default=5, help="number of episodes (default 5)")
    parser.add_argument("--seed", type=int, default=0, help="episode i is reset with seed + i; seeds the agent too")
    parser.add_argument("--wrapped", action="store_true", help="run behind cadp_gym.wrappers.CADPSafetyWrapper")
    parser.add_argument(
        "--controller", choices=CONTROLLERS, default=None, help="the wrapper's controller (with --wrapped; default smc)"
    )
    parser.add_argument("--max-steps", type=int, default=None, help="at most this many decisions per episode")
    parser.add_argument("--json", default=None, metavar="PATH", help="also write the result as JSON")
    parser.add_argument("--progress", action="store_true", help="show a progress bar")
    args = parser.parse_args(argv)
    if args.controller is not None and not args.wrapped:
        parser.error("--controller needs --wrapped")
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    if args.max_steps is not None and args.max_steps < 1:
        parser.error("--max-steps must be >= 1")
    entry = AGENTS[args.agent]
    if args.weights is not None and entry.weights is None:
        parser.error(f"--weights: the {args.agent} agent has none")

    env: gym.Env[Any, Any] = gym.make(args.env, action_mode=entry.action_mode)
    try:
        policy = make_agent(args.agent, env, seed=args.seed, weights=args.weights)
        wrapper: Callable[..., gym.Env[Any, Any]] | None = None
        wrapper_kwargs: dict[str, Any] | None = None
        if args.wrapped:
            wrapper = CADPSafetyWrapper
            wrapper_kwargs = {"config": WrapperConfig(controller=args.controller or "smc")}
        result = evaluate(
            env,
            policy,
            args.episodes,
            seed=args.seed,
            wrapper=wrapper,
            wrapper_kwargs=wrapper_kwargs,
            max_steps=args.max_steps,
            progress=args.progress,
        )
    finally:
        env.close()
    if entry.weights is not None:
        result = dataclasses.replace(result, policy=f"{args.agent}:{args.weights or entry.weights}")
    print(table([result]))
    if args.json:
        result.to_json(args.json)
        print(f"-> {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
