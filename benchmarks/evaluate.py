"""``python -m benchmarks.evaluate``: evaluate an agent the project ships on a cadp_gym scenario.

The command line over :func:`cadp_gym.evaluation.evaluate`: the agent by name (a key of
:data:`policies.catalog.AGENTS`), optionally behind the CADP safety wrapper; it prints the Markdown
table of :func:`cadp_gym.evaluation.table` and writes the result as JSON where asked. With
``--workers`` > 1 or ``--executor ray`` the episodes run in chunks on an executor
(:func:`evaluate_agent`). It is the application's (it builds the agents of :mod:`policies`), so it
lives here and not in the library.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym

from cadp_gym import execution
from cadp_gym.evaluation import EpisodeRecord, EvaluationResult, evaluate, table
from cadp_gym.execution import EpisodeBar, Executor, LocalExecutor, SharedFiles
from cadp_gym.registration import ENV_IDS
from cadp_gym.wrappers import CONTROLLERS, CADPSafetyWrapper, WrapperConfig
from policies.catalog import AGENTS, WEIGHTS_HELP, make_agent, weights_files

__all__ = ["evaluate_agent", "main"]


@dataclass(frozen=True)
class _Chunk:
    """One task of :func:`evaluate_agent`: consecutive seeds, and what the worker builds from."""

    env_id: str
    agent: str
    agent_seed: int
    weights: tuple[SharedFiles, str | None] | str | None
    controller: str | None
    first_seed: int
    episodes: int
    max_steps: int | None


def _run_chunk(c: _Chunk) -> tuple[str, str | None, tuple[EpisodeRecord, ...]]:
    """Worker side: the env, the agent (seeded ``agent_seed``) and the wrapper built from their
    names, ``c.episodes`` episodes from ``c.first_seed``; (policy class, layers, records)."""
    env: gym.Env[Any, Any] = gym.make(c.env_id, action_mode=AGENTS[c.agent].action_mode)
    try:
        weights: str | Path | None
        if isinstance(c.weights, tuple):
            root = c.weights[0].path()
            weights = root if c.weights[1] is None else root / c.weights[1]
        else:
            weights = c.weights
        policy = make_agent(c.agent, env, seed=c.agent_seed, weights=weights)
        wrapper: Callable[..., gym.Env[Any, Any]] | None = None
        kwargs: dict[str, Any] | None = None
        if c.controller is not None:
            wrapper, kwargs = CADPSafetyWrapper, {"config": WrapperConfig(controller=c.controller)}  # type: ignore[arg-type]
        r = evaluate(env, policy, c.episodes, seed=c.first_seed, wrapper=wrapper, wrapper_kwargs=kwargs,
                     max_steps=c.max_steps)  # fmt: skip
    finally:
        env.close()
    return r.policy, r.wrapper, r.episodes


def evaluate_agent(
    env_id: str,
    agent: str,
    n_episodes: int,
    seed: int = 0,
    controller: str | None = None,
    weights: str | Path | None = None,
    max_steps: int | None = None,
    executor: Executor | None = None,
    chunk: int = 5,
    progress: bool = False,
) -> EvaluationResult:
    """:func:`evaluate` for the shipped agent ``agent`` (a key of ``policies.catalog.AGENTS``), its
    episodes in chunks of ``chunk`` consecutive seeds on ``executor`` (default: this process).

    Each chunk is one task: the worker makes the env, the agent (seeded with ``seed``, as the
    command line's one agent is) and, where ``controller`` is given, the
    :class:`~cadp_gym.wrappers.CADPSafetyWrapper` with that controller; the weights (a learned
    agent's, ``weights`` or the kept default) are shared through the executor. An agent that
    reseeds at every reset (all but the random and adversarial ones) gives the records of
    :func:`evaluate`; the random and adversarial agents draw afresh in each chunk. The records do
    not depend on the executor, only on ``chunk``.

    Returns:
        The :class:`EvaluationResult`, episodes in seed order.
    """
    if n_episodes < 1 or chunk < 1:
        raise ValueError(f"n_episodes and chunk must be >= 1, got {n_episodes}, {chunk}")
    ex = executor if executor is not None else LocalExecutor()
    where = weights_files(agent, weights)
    shared: tuple[SharedFiles, str | None] | None = None if where is None else (ex.share_files(where[0]), where[1])
    chunks = [
        _Chunk(env_id, agent, seed, shared, controller, seed + k, min(chunk, n_episodes - k), max_steps)
        for k in range(0, n_episodes, chunk)
    ]
    tic = time.perf_counter()
    found: dict[int, tuple[str, str | None, tuple[EpisodeRecord, ...]]] = {}
    with EpisodeBar(n_episodes, desc=f"{env_id} {agent}", disable=not progress) as bar:
        for i, out in ex.map(_run_chunk, chunks):
            found[i] = out
            bar.add([{"any_violation": e.any_violation} for e in out[2]])
    policy, layers = found[0][0], found[0][1]
    return EvaluationResult(
        env_id=env_id,
        policy=policy,
        wrapper=layers,
        seed=seed,
        episodes=tuple(e for i in range(len(chunks)) for e in found[i][2]),
        max_steps=max_steps,
        wall_s=time.perf_counter() - tic,
    )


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
    execution.add_arguments(parser)
    parser.add_argument(
        "--chunk", type=int, default=5, help="episodes a task with --workers > 1 or --executor ray (default 5)"
    )
    args = parser.parse_args(argv)
    if args.controller is not None and not args.wrapped:
        parser.error("--controller needs --wrapped")
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    if args.max_steps is not None and args.max_steps < 1:
        parser.error("--max-steps must be >= 1")
    if args.chunk < 1 or args.workers < 1:
        parser.error("--chunk and --workers must be >= 1")
    if args.address is not None and args.executor != "ray":
        parser.error("--address needs --executor ray")
    entry = AGENTS[args.agent]
    if args.weights is not None and entry.weights is None:
        parser.error(f"--weights: the {args.agent} agent has none")
    if args.executor == "ray" or args.workers > 1:  # chunks of episodes as tasks
        with execution.from_args(args) as executor:
            result = evaluate_agent(
                args.env, args.agent, args.episodes, seed=args.seed,
                controller=(args.controller or "smc") if args.wrapped else None, weights=args.weights,
                max_steps=args.max_steps, executor=executor, chunk=args.chunk, progress=args.progress,
            )  # fmt: skip
        return _report(result, args, entry.weights)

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
    return _report(result, args, entry.weights)


def _report(result: EvaluationResult, args: argparse.Namespace, default_weights: str | None) -> int:
    if default_weights is not None:
        result = dataclasses.replace(result, policy=f"{args.agent}:{args.weights or default_weights}")
    print(table([result]))
    if args.json:
        result.to_json(args.json)
        print(f"-> {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
