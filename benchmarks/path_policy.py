"""The path diffusion agent in the four scenarios, nominal and wrapped: success, safety, plan costs.

``python -m benchmarks.path_policy POLICY [POLICY ...] --episodes 100 --workers 2 --out out/path_policy``

``POLICY`` is a checkpoint directory (``policies.path_diffusion.train --out``), the name of a kept
policy (``policies.path_diffusion.load_pretrained``), or ``straight`` (the floor, gate G0: the
straight joint line to the goal configuration through the same agent). For each policy, scenario
(``--env``) and execution (``--modes``):

* ``nominal``: the agent's plan goes to the env's computed-torque controller as it is;
* ``wrapped``: through :class:`cadp_gym.wrappers.CADPSafetyWrapper` (verification + SMC).

Episode ``i`` is reset with ``seed + i`` (the benchmarks' seeds, below the training seeds of
:mod:`policies.expert.collect`). Per plan the agent records its candidates that passed the
screening, whether the executed plan verified or was projected, and the time of each step; the
table gives their shares and medians. Writes ``results.json`` and ``results.md``. Chunks of
``--chunk`` episodes are the tasks of the executor (``--workers N`` local processes, or
``--executor ray``, the weights through Ray's object store: :mod:`cadp_gym.execution`).

Each finished chunk's episode records are appended to ``OUT/episodes.jsonl``, keyed by policy,
scenario, execution, seed and the agent's settings: the same command run again after an
interruption runs only the chunks not recorded, and the table counts each episode once. The key
names a policy as given (a kept name or a directory), not its weights: after retraining a
checkpoint in place, use a fresh ``--out``.

``--obstacle-faults`` runs, instead of ``--env`` and ``--modes``, every row of
:data:`benchmarks.wrapper_safety.OBSTACLE_FAULTS` (``--fault-match`` keeps the rows whose name
contains it) wrapped in ``CADP-DynamicObstacle-v0``: a perception fault or a mover outside the
constant-velocity contract, with the wrapper's obstacle model for it; the table then has a row
per fault and a table of the contacts (how many, how many with the arm driven into the obstacle,
how fast, how many judged unavoidable), as ``benchmarks.wrapper_safety`` gives the stepping
agents.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from cadp_gym.cli import plain

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np

import cadp_gym  # noqa: F401
from benchmarks.paper.records import RecordStore
from benchmarks.report import write_report
from cadp_gym import execution
from cadp_gym.evaluation import evaluate, wilson_interval
from cadp_gym.execution import EpisodeBar, Executor, SharedFiles
from cadp_gym.wrappers import CADPSafetyWrapper, WrapperConfig

__all__ = ["main", "run_episodes"]

ENVS = ("CADP-Cluttered-v0", "CADP-NarrowPassage-v0", "CADP-DynamicObstacle-v0", "CADP-NovelObstacle-v0")
MODES = ("nominal", "wrapped")


def _agent_defaults() -> Any:
    from policies.path_diffusion.agent import AgentConfig

    return AgentConfig()


_DEFAULTS = _agent_defaults()


def _load(spec: str, weights: SharedFiles | None = None) -> Any:
    from policies.path_diffusion.policy import StraightLinePaths
    from policies.path_diffusion.pretrained import load_policy

    if weights is not None:
        return load_policy(weights.path())
    return StraightLinePaths() if spec == "straight" else load_policy(spec)


def _share(spec: str, executor: Executor) -> SharedFiles | None:
    """The checkpoint directory of ``spec`` (a directory or a kept name) shared with the workers."""
    from policies.path_diffusion.pretrained import WEIGHTS

    if spec == "straight":
        return None
    return executor.share_files(spec if (Path(spec) / "policy.json").is_file() else WEIGHTS / spec)


def run_episodes(
    spec: str,
    env_id: str,
    mode: str,
    seed: int,
    episodes: int,
    agent_config: dict[str, Any] | None = None,
    weights: SharedFiles | None = None,
    deadlock: str = "auto",
    env_kwargs: dict[str, Any] | None = None,
    obstacles: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """Episodes ``seed .. seed + episodes - 1`` of the agent of ``spec`` in ``env_id``, executed
    ``mode``-ly: one record per episode (its evaluation record and its plans); ``weights``: the
    checkpoint of ``spec`` as an executor shared it; ``deadlock``: the wrapper's
    ``WrapperConfig.deadlock``; ``env_kwargs``: the env's settings (faults, say); ``obstacles``:
    the wrapper's obstacle model (``ObstacleModel``'s fields)."""
    from cadp_gym.safety.obstacle_model import ObstacleModel
    from policies.path_diffusion.agent import AgentConfig, PathDiffusionAgent

    env: gym.Env[Any, Any] = gym.make(env_id, action_mode="chunk", **(env_kwargs or {}))
    if mode == "wrapped":
        cfg = WrapperConfig(deadlock=deadlock, obstacles=ObstacleModel(**(obstacles or {})))  # type: ignore[arg-type]
        env = CADPSafetyWrapper(env, cfg)
    agent = PathDiffusionAgent(_load(spec, weights), env, AgentConfig(**(agent_config or {})))
    out = []
    for i in range(episodes):
        res = evaluate(env, agent, 1, seed=seed + i)
        e = res.episodes[0]
        out.append({**e.to_dict(), "plans": [asdict(r) for r in agent.records]})
    env.close()
    return out


def _job(args: tuple[Any, ...]) -> tuple[tuple[str, str, str], list[dict[str, Any]]]:
    spec, env_id, mode, seed, n, cfg, weights, deadlock, env_kwargs, obstacles = args
    return (spec, env_id, mode), run_episodes(
        spec, env_id, mode, seed, n, cfg, weights, deadlock, env_kwargs, obstacles
    )


def _row(key: tuple[str, str, str], eps: list[dict[str, Any]], n_samples: int) -> dict[str, Any]:
    spec, env_id, mode = key
    n = len(eps)
    won = sum(bool(e["success"]) for e in eps)
    safe = sum(not e["any_violation"] for e in eps)
    plans = [p for e in eps for p in e["plans"]]
    tm = {k: [p["timings_ms"][k] for p in plans if k in p["timings_ms"]] for k in ("sample", "screen", "retime_verify")}
    total = [sum(p["timings_ms"].values()) for p in plans if p["timings_ms"]]

    def med(xs: list[float]) -> float | None:
        return float(np.median(xs)) if xs else None

    return {
        "policy": spec,
        "env": env_id,
        "mode": mode,
        "episodes": n,
        "success": won / n,
        "success_ci": wilson_interval(won, n),
        "safety": safe / n,
        "safety_ci": wilson_interval(safe, n),
        "collision_episodes": sum(e["collisions"] > 0 for e in eps) / n,
        # a contact with the arm's reference moving into it (cadp_gym.evaluation.DRIVEN_SPEED)
        "driven_contact_episodes": sum(e.get("driven_contacts", 0) > 0 for e in eps) / n,
        "unavoidable_episodes": sum(e.get("unavoidable", 0) > 0 for e in eps) / n,
        "violations": {c: sum(e["violations"][c] > 0 for e in eps) / n for c in eps[0]["violations"]},
        "stopped_short": sum(bool(e["stopped_short"]) for e in eps) / n,
        "plans_per_episode": len(plans) / n,
        "first_plan_valid": sum(e["plans"][0]["valid"] > 0 for e in eps if e["plans"]) / n,
        "valid_candidates": float(np.mean([p["valid"] for p in plans])) / n_samples if plans else None,
        "plans_with_valid": float(np.mean([p["valid"] > 0 for p in plans])) if plans else None,
        "plans_verified": float(np.mean([p["verified"] for p in plans])) if plans else None,
        "plans_projected": float(np.mean([p["projected"] for p in plans])) if plans else None,
        "plans_path_projected": float(np.mean([p.get("chosen_path_projected", False) for p in plans]))
        if plans
        else None,
        "plan_ms_median": {k: med(v) for k, v in tm.items()} | {"total": med(total)},
        "plan_ms_p90": float(np.percentile(total, 90)) if total else None,
        "inference_ms_mean": float(np.mean([e["inference_ms_mean"] for e in eps])),
        "plan_ms_per_decision": sum(total) / max(1, sum(e["steps"] for e in eps)),
        "time_to_goal_median_s": med([e["time_to_goal_s"] for e in eps if e.get("time_to_goal_s") is not None]),
        "failed_seeds": [e["seed"] for e in eps if not e["success"]],
        "violating_seeds": [e["seed"] for e in eps if e["any_violation"]],
    }


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def _markdown(rows: list[dict[str, Any]]) -> str:
    out = [
        "| policy | env | execution | episodes | success % [95% CI] | safety % [95% CI] | collision % | "
        "driven into it % | "
        "stopped short % | plans / episode | first plan has a valid candidate % | valid candidates % | "
        "plans with a valid one % | path-projected % | verified % | "
        "projected % | plan ms (median: sample / screen / retime+verify / total) | plan ms p90 | "
        "plan ms per decision |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        t = r["plan_ms_median"]
        ms = " / ".join("-" if t[k] is None else f"{t[k]:.0f}" for k in ("sample", "screen", "retime_verify", "total"))
        out.append(
            f"| {Path(r['policy']).name}{' (blind)' if r.get('blind') else ''} | {r['env']}"
            f"{', ' + r['fault'] if r.get('fault') else ''} | {r['mode']} | "
            f"{r['episodes']} | {_pct(r['success'])} "
            f"[{_pct(r['success_ci'][0])}-{_pct(r['success_ci'][1])}] | {_pct(r['safety'])} "
            f"[{_pct(r['safety_ci'][0])}-{_pct(r['safety_ci'][1])}] | {_pct(r['collision_episodes'])} | "
            f"{_pct(r.get('driven_contact_episodes'))} | "
            f"{_pct(r['stopped_short'])} | {r['plans_per_episode']:.2f} | {_pct(r['first_plan_valid'])} | "
            f"{_pct(r['valid_candidates'])} | "
            f"{_pct(r['plans_with_valid'])} | {_pct(r.get('plans_path_projected'))} | {_pct(r['plans_verified'])} | "
            f"{_pct(r['plans_projected'])} | {ms} | "
            f"{'-' if r.get('plan_ms_p90') is None else format(r['plan_ms_p90'], '.0f')} | "
            f"{r['plan_ms_per_decision']:.1f} |"
        )
    return "\n".join(out) + "\n"


def _contacts_markdown(rows: list[dict[str, Any]], eps_by_row: list[list[dict[str, Any]]]) -> str:
    """The contacts of the fault rows (``--obstacle-faults``), as ``benchmarks.wrapper_safety``
    tabulates them (:func:`~benchmarks.wrapper_safety.contact_cells`)."""
    out = [
        "| policy | fault | episodes with contact | driven into it (> 1 cm/s) | fastest driven approach m/s | "
        "fastest measured approach m/s | episodes judged unavoidable |",
        "|---|---|---|---|---|---|---|",
    ]
    from benchmarks.wrapper_safety import contact_cells

    for r, eps in zip(rows, eps_by_row, strict=True):
        out.append(f"| {Path(r['policy']).name} | {r['fault']} | {contact_cells(eps)} |")
    return "\n".join(out) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point (``--help``)."""
    p = argparse.ArgumentParser(prog="python -m benchmarks.path_policy", description=plain(__doc__.split("\n\n")[0]))
    p.add_argument("policies", nargs="+", help="checkpoint directories, kept policy names, or 'straight'")
    p.add_argument("--env", nargs="+", default=list(ENVS), choices=ENVS)
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n-samples", type=int, default=16, help="candidates per batch")
    p.add_argument("--batches", type=int, default=_DEFAULTS.batches,
                   help="batches at most per plan (another while none is valid or the shortest is long)")  # fmt: skip
    p.add_argument("--selection", choices=("margin", "length", "time", "duration"), default="length")
    p.add_argument(
        "--long-path",
        type=float,
        default=_DEFAULTS.long_path,
        help="rad: a shortest valid path longer than this asks for another batch (<= 0: off)",
    )
    p.add_argument(
        "--joint-margin",
        type=float,
        default=_DEFAULTS.joint_margin,
        help="rad the plans keep off the joint limits (<= 0: the env's)",
    )
    p.add_argument("--retime-tries", type=int, default=_DEFAULTS.retime_tries,
                   help="candidates retimed (and verified) at most")  # fmt: skip
    p.add_argument("--blind", action="store_true", help="show the network an empty scene (gate G1's check)")
    p.add_argument("--smoothing", type=int, default=10, help="sine modes kept of each path's residual (0: none)")
    p.add_argument(
        "--path-projection", type=int, default=4,
        help="best candidates projected as paths when none passes the screening (0: off, the raw floor for G0)",
    )  # fmt: skip
    p.add_argument(
        "--warm-steps", type=int, default=_DEFAULTS.warm_steps or 0,
        help="DDIM steps of a re-plan warm-started from the remaining plan (0: every batch from noise)",
    )  # fmt: skip
    p.add_argument(
        "--layer-timing", action="store_true",
        help="time the plans to the wrapper's speed zones as well as the env's (AgentConfig.layer_timing)",
    )  # fmt: skip
    p.add_argument(
        "--env-kwargs", type=json.loads, default=None, metavar="JSON",
        help='the env\'s settings, e.g. \'{"mover_behavior": "chase", "mover_speed": 0.2}\' (faults)',
    )  # fmt: skip
    p.add_argument(
        "--obstacles", type=json.loads, default=None, metavar="JSON",
        help='the wrapper\'s obstacle model (ObstacleModel), e.g. \'{"kind": "bounded_speed", "speed": 0.2}\'',
    )  # fmt: skip
    p.add_argument(
        "--obstacle-faults", action="store_true",
        help="every perception-fault and mover row of benchmarks.wrapper_safety, wrapped, in the dynamic scenario",
    )  # fmt: skip
    p.add_argument("--fault-match", default=None, help="with --obstacle-faults: only the rows whose name contains this")
    p.add_argument("--chunk", type=int, default=10, help="episodes per worker task")
    p.add_argument(
        "--deadlock",
        choices=("auto", "detour", "hold"),
        default="auto",
        help="the wrapped mode's WrapperConfig.deadlock (default: the wrapper's default, auto)",
    )
    execution.add_arguments(p)
    p.add_argument("--out", type=Path, default=Path("out/path_policy"))
    args = p.parse_args(argv)
    cfg = {
        "n_samples": args.n_samples, "batches": args.batches, "selection": args.selection, "blind": args.blind,
        "smoothing": args.smoothing or None, "path_projection": args.path_projection,
        "long_path": args.long_path if args.long_path and args.long_path > 0 else None,
        "joint_margin": args.joint_margin if args.joint_margin and args.joint_margin > 0 else None,
        "retime_tries": args.retime_tries,
    }  # fmt: skip
    # a record counts only for the settings it ran with; warm_steps is in them only when on, so
    # that the records made before the option (every batch from noise) match --warm-steps 0
    # the wrapper's deadlock mode too (the records made before it held the arm, and before the
    # barrier floors: they match no settings of today's)
    # layer_timing likewise only when on (it changes nothing nominal)
    base = (
        cfg
        | ({"warm_steps": args.warm_steps} if args.warm_steps else {})
        | {"deadlock": args.deadlock}
        | ({"layer_timing": True} if args.layer_timing else {})
    )
    # the runs: (fault label or None, the env's settings, the wrapper's obstacle model)
    runs: list[tuple[str | None, dict[str, Any] | None, dict[str, Any] | None]]
    envs, modes = list(args.env), list(args.modes)
    if args.obstacle_faults:
        if args.env_kwargs or args.obstacles:
            p.error("--obstacle-faults sets the env's settings and the obstacle model of each row itself")
        from benchmarks.wrapper_safety import OBSTACLE_FAULTS

        runs = [(name, env_kw or None, model or None) for name, env_kw, model in OBSTACLE_FAULTS
                if args.fault_match is None or args.fault_match in name]  # fmt: skip
        if not runs:
            p.error(f"no obstacle fault row matches {args.fault_match!r}")
        envs, modes = ["CADP-DynamicObstacle-v0"], ["wrapped"]
    else:
        runs = [(None, args.env_kwargs, args.obstacles)]

    def settings_of(env_kw: dict[str, Any] | None, model: dict[str, Any] | None) -> str:
        extra = ({"env_kwargs": env_kw} if env_kw else {}) | ({"obstacles": model} if model else {})
        return json.dumps(base | extra, sort_keys=True)

    cfg["warm_steps"] = args.warm_steps or None
    cfg["layer_timing"] = args.layer_timing
    store = RecordStore(args.out / "episodes.jsonl", key_fields=("policy", "env", "mode", "seed", "settings"))
    chunks = [
        (s, e, m, args.seed + k, min(args.chunk, args.episodes - k), r)
        for r in range(len(runs))
        for s in args.policies
        for e in envs
        for m in modes
        for k in range(0, args.episodes, args.chunk)
    ]
    keyed_settings = [settings_of(env_kw, model) for _, env_kw, model in runs]
    todo = [
        c for c in chunks if any((c[0], c[1], c[2], c[3] + i, keyed_settings[c[5]]) not in store for i in range(c[4]))
    ]
    if len(todo) < len(chunks):
        print(f"{len(chunks) - len(todo)} of {len(chunks)} chunks recorded in {store.path}", file=sys.stderr)
    # every worker runs one torch thread (cadp_gym.execution.single_thread): the timings compare across --workers
    if todo:
        with execution.from_args(args) as executor:
            weights = {s: _share(s, executor) for s in args.policies}
            jobs = [(*c[:5], cfg, weights[c[0]], args.deadlock, runs[c[5]][1], runs[c[5]][2]) for c in todo]
            with EpisodeBar(sum(c[4] for c in todo)) as bar:
                for i, (key, eps) in executor.map(_job, jobs):  # as the tasks finish
                    keyed = {"policy": key[0], "env": key[1], "mode": key[2], "settings": keyed_settings[todo[i][5]]}
                    store.add([{**ep, **keyed} for ep in eps])
                    bar.add(eps, note=f"{Path(key[0]).name} {key[1][5:-3]} {key[2]}")
    rows, eps_by_row = [], []
    for r, (label, _, _) in enumerate(runs):
        for s in args.policies:
            for e in envs:
                for m in modes:
                    seeds = range(args.seed, args.seed + args.episodes)
                    eps = [store.get((s, e, m, k, keyed_settings[r])) for k in seeds]
                    rows.append(_row((s, e, m), eps, args.n_samples) | {"blind": args.blind, "fault": label})
                    eps_by_row.append(eps)
    md = _markdown(rows)
    if args.obstacle_faults:
        md += "\nContacts judged (obstacle faults):\n\n" + _contacts_markdown(rows, eps_by_row)
    write_report(args.out, {"rows": rows, "agent": cfg}, md, argv)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
