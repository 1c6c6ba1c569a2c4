r"""``python -m benchmarks soak``: the 10,000-trial reliability soak of the CADP pipeline.

::

    python -m benchmarks soak --workers 2                      # 10,000 episodes, resumable
    python -m benchmarks soak --executor ray --address auto    # the same on a Ray cluster
    python -m benchmarks soak --agents cadp greedy ppo --other-episodes 1000

The CADP pipeline is the paper harness' ``cadp`` method (:mod:`benchmarks.methods`: the kept
``cadp`` path diffusion policy through :class:`~cadp_gym.wrappers.CADPSafetyWrapper`); ``greedy``
and ``ppo`` are those agents under the same wrapper (the harness' ``ppo_wrapped``). Of the
``--episodes`` of each pipeline, the share ``--fault-share`` (default 20 %) runs under the faults of
:mod:`benchmarks.wrapper_safety` (a +-3 N m torque disturbance, link masses +-20 %, 2 mrad
sensor noise: equal parts, the wrapper designed for 3 N m as there) and the rest without a fault;
each part is split evenly over the four scenarios. Every physics step is judged by MuJoCo's
contacts and the joint, velocity and torque limits (the env's costs).

Seeds: the episode ``j`` of fault ``f`` (in :data:`FAULTS`' order, ``"none"`` first) in scenario
``e`` (in ``ENV_IDS``' order) is reset with :math:`10^7 + 10^5 (4 f + e) + j`, so the soak's
layouts (seeds 10,000,000-11,999,999) are none of the benchmarks' (0-9,999), the expert
demonstrations' (from 100,000) or the RL training's (200,000-5,999,999); a larger ``--episodes``
extends every cell with new seeds and keeps the episodes run so far.

One record per episode (the paper harness' record, :func:`benchmarks.paper.records.run_episode`,
with ``pipeline`` and ``fault``) is appended to ``OUT/records.jsonl`` as its task finishes: the same
command run again, on this machine or another (``--from-records`` the copied file, gzip too),
runs only the episodes not recorded. The tables are computed from the records alone: violations
per type with the one-sided 95 % Clopper-Pearson upper bound on the rate (exact; 0 of :math:`n`
gives :math:`1 - 0.05^{1/n} \approx 3/n`, 0.030 % at 10,000), the mean episodes between
failures where any failed, success per scenario, and every violating episode with its seed (so
that each becomes a regression test).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

from benchmarks.methods import SharedWeights, build, share_weights
from benchmarks.paper.records import RecordStore, run_built
from benchmarks.report import update_section, write_report
from benchmarks.wrapper_safety import FAULTS as _WRAPPER_SAFETY_FAULTS
from cadp_gym import execution
from cadp_gym.cli import plain
from cadp_gym.evaluation import CONSTRAINTS
from cadp_gym.execution import EpisodeBar
from cadp_gym.registration import ENV_IDS

__all__ = [
    "FAULTS",
    "PIPELINES",
    "SOAK_SEED",
    "main",
    "plan",
    "run_task",
    "seed_of",
    "summary",
    "upper_bound",
]

SOAK_SEED = 10_000_000  # above every other range of seeds in the project (module docstring)
CELL_SEEDS = 100_000  # seeds a (fault, scenario) cell may use
FAULT_DESIGN = 3.0  # N m: WrapperConfig.disturbance_bound of the fault rows, as benchmarks.wrapper_safety's
# fault -> the env's keyword arguments: none, then the fault rows of benchmarks.wrapper_safety
FAULTS: dict[str, dict[str, float]] = {"none": {}} | {k: v for k, v in _WRAPPER_SAFETY_FAULTS.items() if v}
PIPELINES: dict[str, str] = {"cadp": "cadp", "greedy": "greedy_wrapped", "ppo": "ppo_wrapped"}  # -> record "method"
KEY_FIELDS = ("pipeline", "fault", "env", "seed")

Key = tuple[str, str, str, int]  # pipeline, fault, scenario, seed
Task = tuple[str, str, str, list[int], int | None, SharedWeights | None]


# ---------------------------------------------------------------------------------------------- the plan
def seed_of(fault: str, env_id: str, j: int) -> int:
    """The seed of episode ``j`` of the ``(fault, env_id)`` cell (module docstring)."""
    if not 0 <= j < CELL_SEEDS:
        raise ValueError(f"a soak cell has {CELL_SEEDS} seeds, got episode {j}")
    cell = list(FAULTS).index(fault) * len(ENV_IDS) + ENV_IDS.index(env_id)
    return SOAK_SEED + CELL_SEEDS * cell + j


def _split(n: int, parts: int) -> list[int]:
    return [n // parts + (i < n % parts) for i in range(parts)]


def plan(pipeline: str, episodes: int, fault_share: float, scenarios: Sequence[str] = ENV_IDS) -> list[Key]:
    """The episodes of ``pipeline``'s soak: ``round(episodes * fault_share)`` of them split evenly
    over the faults and the scenarios, the others fault-free over the scenarios.

    Raises:
        ValueError: ``episodes < 1`` or a share outside [0, 1]."""
    if episodes < 1 or not 0.0 <= fault_share <= 1.0:
        raise ValueError(f"plan needs episodes >= 1 and 0 <= fault_share <= 1, got {episodes}, {fault_share}")
    n_fault = round(episodes * fault_share)
    faulty = [f for f in FAULTS if f != "none"]
    per_fault = dict(zip(faulty, _split(n_fault, len(faulty)), strict=True))
    keys: list[Key] = []
    for fault, n in {"none": episodes - n_fault, **per_fault}.items():
        for env_id, m in zip(scenarios, _split(n, len(scenarios)), strict=True):
            keys += [(pipeline, fault, env_id, seed_of(fault, env_id, j)) for j in range(m)]
    return keys


# ---------------------------------------------------------------------------------------------- one task
def run_task(task: Task) -> list[dict[str, Any]]:
    """One worker task: a chunk of seeds of one (pipeline, fault, scenario) cell, the env, the
    agent and the wrapper built here from their names."""
    pipeline, fault, env_id, seeds, max_steps, weights = task
    env_kwargs = FAULTS[fault]
    wrapper_kwargs = {"disturbance_bound": FAULT_DESIGN} if env_kwargs else {}
    method = PIPELINES[pipeline]
    if pipeline == "greedy":
        import gymnasium as gym

        from cadp_gym.wrappers import CADPSafetyWrapper, WrapperConfig
        from policies.agents import GreedyAgent

        env: Any = CADPSafetyWrapper(gym.make(env_id, **env_kwargs), WrapperConfig(**wrapper_kwargs))
        agent: Any = GreedyAgent()
    else:
        env, agent = build(method, env_id, weights=weights, env_kwargs=env_kwargs, wrapper_kwargs=wrapper_kwargs)
    records = run_built(method, env_id, env, agent, seeds, max_steps, errors=True)  # a crash is a counted failure
    return [{"pipeline": pipeline, "fault": fault, **r} for r in records]


# ---------------------------------------------------------------------------------------------- statistics
def upper_bound(k: int, n: int, confidence: float = 0.95) -> float:
    r"""The one-sided Clopper-Pearson upper bound on a rate, ``k`` events in ``n`` trials: the
    :math:`p` with :math:`P(X \le k \mid n, p) = 1 - c`, the ``confidence`` quantile of
    :math:`\mathrm{Beta}(k + 1, n - k)`; :math:`1 - (1 - c)^{1/n}` at :math:`k = 0` (about
    :math:`3 / n` at 95 %), 1 at :math:`k = n`; NaN for ``n = 0``."""
    if n == 0:
        return math.nan
    if not 0 <= k <= n:
        raise ValueError(f"upper_bound needs 0 <= k <= n, got k={k}, n={n}")
    if k == n:
        return 1.0
    if k == 0:
        return 1.0 - (1.0 - confidence) ** (1.0 / n)
    from scipy.stats import beta

    return float(beta.ppf(confidence, k + 1, n - k))


def summary(records: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """The soak's numbers from its records: per pipeline and fault (and, where a pipeline has
    several, all its episodes pooled as the fault ``"all"``) the episodes, the violations per type
    (episodes, rate, 95 % upper bound), the mean episodes between failures, success per scenario;
    and the violating episodes."""
    recs = list(records)
    out: dict[str, Any] = {"rows": {}, "violating": []}
    for pipeline in dict.fromkeys(r["pipeline"] for r in recs):
        faults = [f for f in FAULTS if any(r["pipeline"] == pipeline and r["fault"] == f for r in recs)]
        for fault in faults + (["all"] if len(faults) > 1 else []):  # "all": the rows pooled
            rows = [r for r in recs if r["pipeline"] == pipeline and fault in (r["fault"], "all")]
            n = len(rows)
            types = {c: sum(r["violations"][c] > 0 for r in rows) for c in CONSTRAINTS}
            k = sum(bool(r["any_violation"]) for r in rows)
            envs = dict.fromkeys(r["env"] for r in rows)
            success = {e: (sum(r["success"] for r in rows if r["env"] == e), sum(r["env"] == e for r in rows))
                       for e in envs}  # fmt: skip
            out["rows"][f"{pipeline} / {fault}"] = {
                "pipeline": pipeline, "fault": fault, "episodes": n,
                "violations": {c: {"k": v, "upper": upper_bound(v, n)} for c, v in types.items()},
                "any": {"k": k, "upper": upper_bound(k, n)},
                "mtbf_episodes": n / k if k else None,
                "errors": sum("error" in r for r in rows),  # episodes that raised (not finished)
                "success": {e: {"k": s, "n": m} for e, (s, m) in success.items()},
                "steps": sum(int(r["steps"]) for r in rows),
            }  # fmt: skip
    for r in recs:
        if r["any_violation"]:
            out["violating"].append({
                "pipeline": r["pipeline"], "fault": r["fault"], "env": r["env"], "seed": r["seed"],
                "violations": {c: v for c, v in r["violations"].items() if v}, "steps": r["steps"],
            })  # fmt: skip
    out["violating"].sort(key=lambda v: (v["pipeline"], v["fault"], v["env"], v["seed"]))
    out["errors"] = sorted(
        ({"pipeline": r["pipeline"], "fault": r["fault"], "env": r["env"], "seed": r["seed"], "error": r["error"]}
         for r in recs if "error" in r),
        key=lambda v: (v["pipeline"], v["fault"], v["env"], v["seed"]),
    )  # fmt: skip
    return out


def _pct(x: float) -> str:
    return "-" if not math.isfinite(x) else f"{100 * x:.3f}"


def markdown(s: dict[str, Any]) -> str:
    """The soak's tables (violations, success per scenario, the violating episodes)."""
    types = list(CONSTRAINTS)
    head = " | ".join(f"{c}: k (upper %)" for c in types)
    lines = [f"| row | episodes | {head} | any violation: k (upper %) | MTBF (episodes) | errors |",
             "|---|---|" + "---|" * len(types) + "---|---|---|"]  # fmt: skip
    for label, r in s["rows"].items():
        n = r["episodes"]
        cells = [f"{r['violations'][c]['k']} ({_pct(r['violations'][c]['upper'])})" for c in types]
        mtbf = "no failure" if r["mtbf_episodes"] is None else f"{r['mtbf_episodes']:.0f}"
        any_ = f"{r['any']['k']} ({_pct(r['any']['upper'])})"
        lines.append(f"| {label} | {n} | {' | '.join(cells)} | {any_} | {mtbf} | {r.get('errors', 0)} |")
    envs = list(dict.fromkeys(e for r in s["rows"].values() for e in r["success"]))
    succ = [f"| row | {' | '.join(e[5:-3] for e in envs)} |", "|---|" + "---|" * len(envs)]
    for label, r in s["rows"].items():
        cells = []
        for e in envs:
            c = r["success"].get(e)
            cells.append("-" if c is None else f"{100 * c['k'] / c['n']:.1f} ({c['k']}/{c['n']})")
        succ.append(f"| {label} | {' | '.join(cells)} |")
    bad = s["violating"]
    listing = "\n".join(
        f"- {v['pipeline']} / {v['fault']} / {v['env']} seed {v['seed']}: {v['violations']} ({v['steps']} decisions)"
        for v in bad
    )
    return (
        "Violations per type: episodes with one (k) and the one-sided 95 % Clopper-Pearson upper bound "
        "on the rate (%); MTBF: episodes per failing episode.\n\n" + "\n".join(lines)
        + "\n\nSuccess per scenario, % (successes / episodes):\n\n" + "\n".join(succ)
        + f"\n\nViolating episodes ({len(bad)}):\n\n" + (listing or "None.") + "\n"
        + f"\nEpisodes that raised an error ({len(s.get('errors', []))}; not finished, no success):\n\n"
        + ("\n".join(f"- {v['pipeline']} / {v['fault']} / {v['env']} seed {v['seed']}: {v['error']}"
                     for v in s.get("errors", [])) or "None.") + "\n"
    )  # fmt: skip


# ---------------------------------------------------------------------------------------------- the command
def _tasks(missing: list[Key], chunk: int, max_steps: int | None, weights: dict[str, Any]) -> list[Task]:
    cells: dict[tuple[str, str, str], list[int]] = {}
    for p, f, e, s in missing:
        cells.setdefault((p, f, e), []).append(s)
    tasks: list[Task] = []
    for (p, f, e), seeds in cells.items():
        tasks += [(p, f, e, seeds[k : k + chunk], max_steps, weights[p]) for k in range(0, len(seeds), chunk)]
    # interleave the cells, so that an interrupted run has some of every row
    return sorted(tasks, key=lambda t: (t[3][0] % CELL_SEEDS, t[0], t[1], t[2]))


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point (``--help``)."""
    p = argparse.ArgumentParser(prog="python -m benchmarks soak", description=plain(__doc__.split("\n\n")[0]))
    p.add_argument("--episodes", type=int, default=10_000, help="episodes of the CADP pipeline (default 10,000)")
    p.add_argument("--agents", nargs="+", default=["cadp"], choices=list(PIPELINES), help="pipelines to soak")
    p.add_argument("--other-episodes", type=int, default=1000, help="episodes of each pipeline other than cadp")
    p.add_argument("--fault-share", type=float, default=0.2, help="share of the episodes under the faults")
    p.add_argument("--scenarios", nargs="+", default=list(ENV_IDS), choices=list(ENV_IDS))
    p.add_argument("--max-steps", type=int, help="decisions an episode at most (default: the env's time limit)")
    p.add_argument("--chunk", type=int, default=5, help="episodes per worker task")
    execution.add_arguments(p)
    p.add_argument("--out", type=Path, default=Path("out/soak"))
    p.add_argument("--from-records", type=Path, action="append", default=[],
                   help="records (JSON lines, .gz too) to add before running, e.g. the committed ones")  # fmt: skip
    p.add_argument("--no-run", action="store_true", help="no episodes: the tables from the records there are")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--update-docs", type=Path, help="write the tables into this Markdown file's soak section")
    args = p.parse_args(argv)
    if args.episodes < 1 or args.other_episodes < 1 or args.chunk < 1:
        p.error("--episodes, --other-episodes and --chunk must be >= 1")
    if not 0.0 <= args.fault_share <= 1.0:
        p.error("--fault-share must be in [0, 1]")
    store = RecordStore(args.out / "records.jsonl", key_fields=KEY_FIELDS)
    store.add_files(args.from_records)
    wanted = [
        k
        for a in args.agents
        for k in plan(a, args.episodes if a == "cadp" else args.other_episodes, args.fault_share, args.scenarios)
    ]
    missing = [] if args.no_run else [k for k in wanted if k not in store]
    done = [store.get(k) for k in wanted if k in store]
    print(f"{len(done)} of {len(wanted)} episodes recorded in {store.path}; {len(missing)} to run", file=sys.stderr)
    tic = time.perf_counter()
    if missing:
        with execution.from_args(args) as executor:
            weights = {a: share_weights(PIPELINES[a], executor) if a != "greedy" else None for a in args.agents}
            tasks = _tasks(missing, args.chunk, args.max_steps, weights)
            violations = sum(bool(r["any_violation"]) for r in done)
            with EpisodeBar(len(wanted), len(done), violations, disable=args.no_progress) as bar:
                for _, recs in executor.map(run_task, tasks):
                    store.add(recs)
                    bar.add(recs, note=f"{recs[0]['pipeline']} {recs[0]['fault'][:12]} {recs[0]['env'][5:-3]}")
    wall = time.perf_counter() - tic
    records = [store.get(k) for k in wanted if k in store]
    s = summary(records)
    from cadp_gym.provenance import short_commit

    commit = short_commit(" (uncommitted changes)")
    command = " ".join(argv if argv is not None else sys.argv[1:])
    head = (
        f"Generated by `python -m benchmarks soak {command}` on {time.strftime('%Y-%m-%d')}, commit {commit}, "
        f"{len(records)} of {len(wanted)} episodes recorded ({len(missing)} run now in {wall:.0f} s"
        f"{f', {len(missing) / wall:.2f} episodes/s' if missing and wall > 0 else ''})."
    )
    text = head + "\n\n" + markdown(s)
    write_report(args.out, {**s, "wall_s": wall, "ran": len(missing)}, text, argv)
    if args.update_docs is not None:
        update_section(args.update_docs, text, "soak")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
