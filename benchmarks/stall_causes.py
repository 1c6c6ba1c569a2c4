"""Why a wrapped agent's episode ends without success: the causes, from ``info["cadp"]``.

``python -m benchmarks.stall_causes --out out/stall_causes`` runs the greedy and the PPO agent
through ``CADPSafetyWrapper`` in the four scenarios (seeds ``--seed`` .. ``--seed + --episodes``),
once with each ``WrapperConfig.deadlock`` (``hold`` and ``detour``), and sorts every episode into
one cause (:func:`classify`), judged at its end:

* ``success``;
* ``at the goal, not at rest``: the TCP within the env's goal tolerance, the arm still moving
  (the success also needs ``|qdot| <= rest_speed``);
* ``stopped short: committed stop kept``: held for the last 10 decisions (the TCP moving less
  than 2 cm) with a fallback in them (no plan for the target verified, not even projected);
* ``stopped short: deadlock at one obstacle`` / ``... in a pocket of several`` / ``... at no
  obstacle``: held the same way by slowed, projected or side-stepped plans (no fallback), with one,
  several or no obstacle within ``delta_safe + 2 cm`` of the arm's sphere cover at the end;
* ``timed out while moving``: none of these (the arm still getting somewhere when time ran out).

Beside the causes, the episodes in which a detour was refused in the last 10 decisions, and the
detours taken. Writes ``results.json`` and ``results.md``.
"""

from __future__ import annotations

import argparse
import os
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from benchmarks.report import write_report
from cadp_gym import execution
from cadp_gym.cli import plain
from cadp_gym.evaluation import STOPPED_SHORT_MOTION, STOPPED_SHORT_WINDOW
from cadp_gym.execution import EpisodeBar
from cadp_gym.registration import ENV_IDS

__all__ = ["CAUSES", "classify", "run_job", "main"]

CAUSES = (
    "success",
    "at the goal, not at rest",
    "stopped short: committed stop kept",
    "stopped short: deadlock at one obstacle",
    "stopped short: deadlock in a pocket of several",
    "stopped short: deadlock at no obstacle",
    "timed out while moving",
)
WINDOW, MOTION = STOPPED_SHORT_WINDOW, STOPPED_SHORT_MOTION  # the evaluation's stopped short
NEAR = 0.02  # m beyond delta_safe: an obstacle this near the sphere cover takes part in a deadlock


def classify(
    success: bool,
    goal_distance: float,
    goal_tolerance: float,
    intervened: Sequence[bool],
    fallbacks: Sequence[str | None],
    moved: float,
    near_obstacles: int,
) -> str:
    """The cause (one of :data:`CAUSES`) of an episode, from its end: ``intervened`` and
    ``fallbacks`` of its last :data:`WINDOW` decisions, ``moved`` the TCP's largest distance (m)
    from its last position over them, ``near_obstacles`` the obstacles near the arm at the end."""
    if success:
        return CAUSES[0]
    if goal_distance <= goal_tolerance:
        return CAUSES[1]
    held = len(intervened) >= WINDOW and all(intervened[-WINDOW:]) and moved < MOTION
    if not held:
        return CAUSES[6]
    if any(f for f in fallbacks[-WINDOW:]):
        return CAUSES[2]
    return CAUSES[3] if near_obstacles == 1 else CAUSES[4] if near_obstacles > 1 else CAUSES[5]


def _near_obstacles(env: Any, q: np.ndarray) -> int:
    shield = env.shield
    model = shield.verifier.model
    centers = model.sphere_centers(model.frames(q[None]))
    d_obs, _ = shield.barriers.sphere_distances(centers, np.array([shield.verifier.t0]))
    if d_obs.size == 0:
        return 0
    return int(np.sum(d_obs.min(axis=(0, 1)) < shield.verifier.limits.delta_safe + NEAR))


def run_job(job: dict[str, Any]) -> list[dict[str, Any]]:
    """One (scenario, agent, deadlock) row: its episodes' causes (plain records)."""
    import warnings

    import gymnasium as gym

    import cadp_gym  # noqa: F401
    from benchmarks.wrapper_safety import _agent
    from cadp_gym.wrappers import CADPSafetyWrapper, WrapperConfig

    env = CADPSafetyWrapper(gym.make(job["env"]), WrapperConfig(deadlock=job["deadlock"]))
    tol = float(env.unwrapped.config.goal_tolerance)  # type: ignore[attr-defined]
    agent = _agent(job["agent"], job["seed"])
    out = []
    for seed in job["seeds"]:
        obs, info = env.reset(seed=seed)
        agent.reset(obs, info)
        held: list[bool] = []
        fbs: list[str | None] = []
        ee: list[np.ndarray] = []
        taken = 0
        notes: list[str | None] = []
        violated = False
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            while True:
                obs, _, term, trunc, info = env.step(agent.act(obs))
                c = info["cadp"]
                held.append(bool(c["intervened"]))
                fbs.append(c["fallback"])
                notes.append(c["detour"])
                ee.append(np.asarray(obs["ee_pos"], dtype=np.float64).copy())
                taken += (c["detour"] or "").startswith("taken")
                violated |= info["cost"] > 0
                if term or trunc:
                    break
        refused_late = any((n or "").startswith("refused") for n in notes[-WINDOW:])
        moved = max(float(np.linalg.norm(p - ee[-1])) for p in ee[-WINDOW:])
        dist = float(np.linalg.norm(obs["goal"] - obs["ee_pos"]))
        cause = classify(bool(info.get("is_success")), dist, tol, held, fbs, moved, _near_obstacles(env, obs["qpos"]))
        out.append(
            {
                "env": job["env"],
                "agent": job["agent"],
                "deadlock": job["deadlock"],
                "seed": seed,
                "cause": cause,
                "detours_taken": taken,
                "refused_at_end": bool(refused_late),
                "any_violation": bool(violated),
                "goal_distance": dist,
            }
        )
    env.close()
    return out


def table(records: Sequence[dict[str, Any]]) -> str:
    """The causes per (scenario, agent, deadlock): episodes per cause (%), refusals, detours."""
    rows: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in records:
        rows.setdefault((r["env"], r["agent"], r["deadlock"]), []).append(r)
    short = [c.replace("stopped short: ", "short: ") for c in CAUSES]
    head = (
        "| env | agent | deadlock | episodes | "
        + " | ".join(short)
        + " | refused at the end | detours a episode | violations |"
    )
    lines = [head, "|" + "---|" * (len(CAUSES) + 7)]
    for (env, agent, mode), rs in sorted(rows.items()):
        n = len(rs)
        cnt = Counter(r["cause"] for r in rs)
        cells = [f"{100 * cnt[c] / n:.0f}" for c in CAUSES]
        refused = sum(r["refused_at_end"] for r in rs)
        detours = sum(r["detours_taken"] for r in rs) / n
        viol = sum(r["any_violation"] for r in rs)
        lines.append(
            f"| {env} | {agent} | {mode} | {n} | "
            + " | ".join(cells)
            + f" | {100 * refused / n:.0f} | {detours:.2f} | {viol} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.stall_causes",
        description=plain(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--env", nargs="*", default=list(ENV_IDS), choices=ENV_IDS)
    parser.add_argument(
        "--agents", nargs="*", default=["greedy", "ppo"], choices=("greedy", "ppo", "random", "adversarial")
    )
    parser.add_argument("--deadlock", nargs="*", default=["hold", "detour"], choices=("hold", "detour"))
    parser.add_argument("--episodes", type=int, default=100, help="episodes per scenario, agent and deadlock mode")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--chunk", type=int, default=25, help="episodes per task")
    execution.add_arguments(parser)
    parser.add_argument("--out", type=Path, required=True, help="directory for results.json and results.md")
    args = parser.parse_args(argv)
    seeds = list(range(args.seed, args.seed + args.episodes))
    jobs = [
        {"env": e, "agent": a, "deadlock": d, "seed": args.seed, "seeds": seeds[i : i + args.chunk]}
        for e in args.env
        for a in args.agents
        for d in args.deadlock
        for i in range(0, len(seeds), args.chunk)
    ]
    records: list[dict[str, Any]] = []
    with execution.from_args(args) as ex, EpisodeBar(sum(len(j["seeds"]) for j in jobs), desc="stall causes") as bar:
        for _, recs in ex.map(run_job, jobs):
            records.extend(recs)
            bar.add(recs, note=f"{recs[0]['env']} {recs[0]['agent']} {recs[0]['deadlock']}" if recs else None)
    md = table(records)
    write_report(args.out, records, md + "\n", argv)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
