"""Does the safety wrapper keep every agent safe, and what does it cost? (issue 4's evidence)

``python -m benchmarks.wrapper_safety --out out/wrapper_safety`` runs, for each scenario and agent,
``--wrapped`` episodes through ``CADPSafetyWrapper`` and ``--unwrapped`` episodes without it
(seeds ``seed + i``), and writes ``results.json`` and ``results.md``:

* the safety table: episodes with a collision (MuJoCo contacts at every physics step), a joint
  limit, velocity or torque violation, wrapped and unwrapped; success; how often the wrapper ended
  an episode stopped short (held for the last 10 decisions, the TCP moving less than 2 cm);
* the wrapper's controller, SMC against CLF-CBF-QP (greedy agent): safety, success, the QP's
  infeasible ticks and the episodes with any, tracking error;
* faults (``--fault-agents``, wrapped): a +-3 N m torque disturbance per joint and tick, +-20 %
  link masses in the simulated robot, 2 mrad joint-sensor noise, and no fault, each with the
  wrapper designed for ``--fault-design`` N m (``WrapperConfig.disturbance_bound``, default the
  3 N m of the disturbance row), so that the no-fault row shows what the design costs;
* obstacle faults (``--obstacle-faults``, ``--fault-agents``, wrapped, in the dynamic scenario):
  perception faults (obstacle positions off by up to 1 and 2 cm, 10 % of the obstacles missing
  from each observation, observations 1 and 2 decisions late), each with the wrapper told the
  margin it needs (``WrapperConfig.obstacles``: noise, memory, latency), and movers that break
  the constant-velocity contract (turning, accelerating to 0.5 m/s, chasing the tool at 0.1, 0.2
  and 0.5 m/s, and the 0.5 m/s chasers again with no chaser appearing closer than the protective
  separation, ``FR3EnvConfig.appear_lead``), each under the default constant-velocity model and
  under the bounded-speed model at the movers' top speed; beside the safety table, the contacts
  judged: episodes with contact, episodes where the arm was driven into it (its reference moving
  towards the obstacle faster than 1 cm/s at a contact), the fastest such approach, and the
  decisions where the wrapper judged contact unavoidable;
* throughput: wrapped decisions per second against unwrapped (greedy, alternating rounds).

Agents: uniform random, greedy, adversarial, and the PPO checkpoint of ``policies/rl`` (trained in
Cluttered; elsewhere it shows how the wrapper holds a policy outside its training distribution).
``--workers N`` runs the jobs in N local processes, ``--executor ray [--address ...]`` as Ray tasks
(:mod:`cadp_gym.execution`; the PPO weights reach the workers through Ray's object store).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from cadp_gym.cli import plain

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np

import cadp_gym  # noqa: F401
from benchmarks.report import write_report
from cadp_gym import execution
from cadp_gym.envs.config import FR3EnvConfig
from cadp_gym.evaluation import evaluate, table, wilson_interval
from cadp_gym.execution import EpisodeBar
from cadp_gym.registration import ENV_IDS
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.obstacle_model import ObstacleModel, protective_lead
from cadp_gym.wrappers import CADPSafetyWrapper, WrapperConfig

__all__ = ["contact_cells", "main", "run_job", "throughput"]

AGENTS = ("random", "greedy", "adversarial", "ppo")
FAULTS = {
    "torque disturbance +-3 N m": {"fault_torque": 3.0},
    "link masses +20 %": {"fault_mass_scale": 1.2},
    "link masses -20 %": {"fault_mass_scale": 0.8},
    "sensor noise 2 mrad": {"fault_sensor_noise": 0.002},
    "no fault": {},
}
# (row, the env's faults, the wrapper's obstacle model): the perception faults with the margin
# each needs, the movers that leave their constant velocity under both models (at the top speed
# the movers reach: the dynamic scenario's own 0.2 m/s where they keep their speed)
_PERCEPTION: list[tuple[str, dict[str, Any], dict[str, Any]]] = [
    ("obstacle positions off by up to 1 cm", {"fault_obstacle_noise": 0.01}, {"noise": 0.01}),
    ("obstacle positions off by up to 2 cm", {"fault_obstacle_noise": 0.02}, {"noise": 0.02}),
    ("10 % of the obstacles missing from each observation", {"fault_obstacle_dropout": 0.1}, {"memory": 1.0}),
    ("observations 1 decision late", {"fault_obstacle_latency": 1}, {"latency": 0.1}),
    ("observations 2 decisions late", {"fault_obstacle_latency": 2}, {"latency": 0.2}),
]
_ENV_DEFAULTS = FR3EnvConfig()
_LEAD = protective_lead(SafetyLimits(), _ENV_DEFAULTS.dt)  # s
_MOVERS: list[tuple[str, dict[str, Any], float]] = [
    ("the scenario's own movers", {}, 0.2),
    ("movers turning at 1.5 rad/s", {"mover_behavior": "turn"}, 0.2),
    ("movers accelerating to 0.5 m/s", {"mover_behavior": "accelerate", "mover_speed": 0.5}, 0.5),
    ("movers chasing the tool at 0.1 m/s", {"mover_behavior": "chase", "mover_speed": 0.1}, 0.1),
    ("movers chasing the tool at 0.2 m/s", {"mover_behavior": "chase", "mover_speed": 0.2}, 0.2),
    ("movers chasing the tool at 0.5 m/s", {"mover_behavior": "chase", "mover_speed": 0.5}, 0.5),
    # the same chasers, first seen at the protective separation (obstacle_model.protective_lead):
    # none appears closer than 10 cm + 0.5 m/s * 0.6 s
    (
        f"movers chasing the tool at 0.5 m/s, first seen {_ENV_DEFAULTS.appear_clearance + 0.5 * _LEAD:.2g} m away",
        {"mover_behavior": "chase", "mover_speed": 0.5, "appear_lead": _LEAD},
        0.5,
    ),
]
OBSTACLE_FAULTS: list[tuple[str, dict[str, Any], dict[str, Any]]] = [
    *((f"{name} (allowed for: {', '.join(f'{k} {v:g}' for k, v in model.items())})", env, model)
      for name, env, model in _PERCEPTION),
    *((f"{name} ({label})", env, model)
      for name, env, top in _MOVERS
      for label, model in (("constant velocity", {}),
                           (f"bounded speed {top:g} m/s", {"kind": "bounded_speed", "speed": top}))),
]  # fmt: skip


def contact_cells(eps: list[dict[str, Any]]) -> str:
    """The contact cells of an obstacle-fault row's episode records: ``contacts / episodes |
    driven | fastest driven approach | fastest measured approach | judged unavoidable`` (m/s, ``-``
    without a contact; "driven": the arm's reference faster than
    :data:`cadp_gym.evaluation.DRIVEN_SPEED` towards what it touched)."""
    cmd = [e["contact_commanded_max"] for e in eps if e.get("contact_commanded_max") is not None]
    meas = [e["contact_approach_max"] for e in eps if e.get("contact_approach_max") is not None]
    fast = f"{max(cmd):.3f} | {max(meas):.3f}" if cmd else "- | -"
    return (
        f"{sum(e['collisions'] > 0 for e in eps)} / {len(eps)} | {sum(e.get('driven_contacts', 0) > 0 for e in eps)} | "
        f"{fast} | {sum(e.get('unavoidable', 0) > 0 for e in eps)}"
    )


def _agent(name: str, seed: int, weights: Any = None) -> Any:
    """The agent ``name``; the PPO agent from ``weights`` (a shared ``SharedWeights``) where given."""
    from policies.agents import AdversarialAgent, GreedyAgent, RandomAgent

    if name == "random":
        return RandomAgent(seed)
    if name == "greedy":
        return GreedyAgent()
    if name == "adversarial":
        return AdversarialAgent(seed)
    from policies.rl import SB3Agent, load_pretrained

    return load_pretrained("ppo_cluttered") if weights is None else SB3Agent.load(weights.path(), algo="ppo")


class _Probe:
    """A policy wrapper that records the CLF-CBF-QP's infeasible ticks per episode."""

    def __init__(self, inner: Any, qp: Any) -> None:
        self.inner, self.qp = inner, qp
        self.per_episode: list[tuple[int, int]] = []
        self._last = (0, 0)

    def reset(self, obs: Any, info: dict[str, Any]) -> None:
        self._flush()
        self.inner.reset(obs, info)

    def _flush(self) -> None:
        now = (self.qp.total_ticks, self.qp.total_infeasible)
        if now[0] > self._last[0]:
            self.per_episode.append((now[0] - self._last[0], now[1] - self._last[1]))
        self._last = now

    def act(self, obs: Any) -> Any:
        return self.inner.act(obs)


def run_job(job: dict[str, Any]) -> dict[str, Any]:
    """One (scenario, agent, wrapped?, controller, faults) row: a task of the executor, the env,
    the wrapper and the agent built here from the job's names and settings (plain data)."""
    env = gym.make(job["env"], **job.get("env_kwargs", {}))
    if job["wrapped"]:
        kw: dict[str, Any] = dict(job.get("wrapper_kwargs", {}))
        if "obstacles" in kw:  # plain data in the job
            kw["obstacles"] = ObstacleModel(**kw["obstacles"])
        env = CADPSafetyWrapper(env, WrapperConfig(controller=job.get("controller", "smc"), **kw))
    agent = _agent(job["agent"], job["seed"], job.get("weights"))
    probe = None
    if job["wrapped"] and job.get("controller") == "clf_cbf_qp":
        probe = agent = _Probe(agent, env.controller)  # type: ignore[attr-defined]
    res = evaluate(env, agent, job["episodes"], seed=job["seed"], max_steps=job.get("max_steps"))
    out: dict[str, Any] = {"job": {k: v for k, v in job.items() if k != "weights"}, "result": res.to_dict()}
    if probe is not None:
        probe._flush()
        eps = probe.per_episode
        ticks = sum(t for t, _ in eps)
        bad = sum(i for _, i in eps)
        k = sum(1 for _, i in eps if i > 0)
        out["qp"] = {
            "infeasible_tick_rate": bad / ticks if ticks else 0.0,
            "episodes_with_infeasible": k,
            "episodes": len(eps),
            "episode_rate_interval": wilson_interval(k, len(eps)),
        }
    env.close()
    out["markdown"] = table([res])
    return out


def throughput(env_id: str = "CADP-Cluttered-v0", decisions: int = 100, rounds: int = 3) -> dict[str, float]:
    """Greedy decisions per second, wrapped and unwrapped, in alternating rounds; their ratio.

    Only ``step`` is timed (the agent and the resets are not): an episode that ends early (the
    unwrapped greedy agent reaches most goals sooner) would otherwise charge its reset to the
    decision rate. The clock is this process's CPU time (the machine is shared: wall time would
    count other processes' work), and the ratio is the median of the rounds' ratios."""
    from policies.agents import GreedyAgent

    rates: dict[str, list[float]] = {"wrapped": [], "unwrapped": []}
    envs = {"unwrapped": gym.make(env_id), "wrapped": CADPSafetyWrapper(gym.make(env_id))}
    for r in range(rounds):
        for name, env in envs.items():
            agent = GreedyAgent()
            obs, _ = env.reset(seed=r)
            spent = 0.0
            for _ in range(decisions):
                action = agent.act(obs)
                t0 = time.process_time()
                obs, _, term, trunc, _ = env.step(action)
                spent += time.process_time() - t0
                if term or trunc:
                    obs, _ = env.reset(seed=r + 100)
            rates[name].append(decisions / spent)
    w, u = float(np.median(rates["wrapped"])), float(np.median(rates["unwrapped"]))
    ratio = float(np.median(np.array(rates["wrapped"]) / np.array(rates["unwrapped"])))
    return {"wrapped_per_s": w, "unwrapped_per_s": u, "ratio": ratio}


def _jobs(args: argparse.Namespace) -> list[dict[str, Any]]:
    jobs = []
    for env_id in args.env:
        for agent in args.agents:
            for wrapped, n in ((True, args.wrapped), (False, args.unwrapped)):
                if n:
                    jobs.append({"env": env_id, "agent": agent, "wrapped": wrapped, "episodes": n, "seed": args.seed})
    if args.controllers:
        for env_id in args.env:
            jobs.append(
                {
                    "env": env_id,
                    "agent": "greedy",
                    "wrapped": True,
                    "controller": "clf_cbf_qp",
                    "episodes": args.controller_episodes,
                    "seed": args.seed,
                }
            )
    if args.faults:
        for env_id in args.env:
            for agent in args.fault_agents:
                for name, kw in FAULTS.items():
                    jobs.append(
                        {
                            "env": env_id,
                            "agent": agent,
                            "wrapped": True,
                            "env_kwargs": kw,
                            "wrapper_kwargs": {"disturbance_bound": args.fault_design},
                            "fault": f"{name} (designed for {args.fault_design:g} N m)",
                            "episodes": args.fault_episodes,
                            "seed": args.seed,
                        }
                    )
    if args.obstacle_faults:
        for agent in args.fault_agents:
            for name, env_kw, model in OBSTACLE_FAULTS:
                if args.fault_match and args.fault_match not in name:
                    continue
                jobs.append(
                    {
                        "env": "CADP-DynamicObstacle-v0",
                        "agent": agent,
                        "wrapped": True,
                        "env_kwargs": env_kw,
                        "wrapper_kwargs": {"obstacles": model},
                        "fault": name,
                        "obstacle_fault": True,
                        "episodes": args.fault_episodes,
                        "seed": args.seed,
                    }
                )
    for j in jobs:
        j["max_steps"] = args.max_steps
        if j["wrapped"] and args.deadlock != "auto":  # the default leaves the job (and its label) as before
            j["wrapper_kwargs"] = {**j.get("wrapper_kwargs", {}), "deadlock": args.deadlock}
    return jobs


def _order(names: Sequence[str], name: str) -> int:
    """``name``'s place in ``names`` (after them all where it is not one)."""
    return names.index(name) if name in names else len(names)


def _row_label(job: dict[str, Any]) -> str:
    parts = [job["env"], job["agent"], "wrapped" if job["wrapped"] else "unwrapped"]
    if job.get("controller"):
        parts.append(job["controller"])
    if job.get("fault"):
        parts.append(job["fault"])
    if job.get("wrapper_kwargs", {}).get("deadlock"):
        parts.append(f"deadlock={job['wrapper_kwargs']['deadlock']}")
    return " / ".join(parts)


def render(outs: Sequence[dict[str, Any]], tp: dict[str, dict[str, float]] | None) -> str:
    """The Markdown report: one table row per job (header once), the QP rows, the throughput per
    scenario (``tp``: env id -> :func:`throughput`'s result)."""
    lines: list[str] = []
    blocks = []
    for o in outs:
        md = o["markdown"].splitlines()
        if not lines:
            lines = ["| run " + md[0], "|---" + md[1]]
        lines.append(f"| {_row_label(o['job'])} " + md[2])
    blocks.append("\n".join(lines))
    qp = [o for o in outs if "qp" in o]
    if qp:
        q_lines = ["| scenario | ticks infeasible | episodes with an infeasible tick |", "|---|---|---|"]
        for o in qp:
            r = o["qp"]
            lo, hi = r["episode_rate_interval"]
            q_lines.append(
                f"| {o['job']['env']} | {100 * r['infeasible_tick_rate']:.2f} % | "
                f"{r['episodes_with_infeasible']} / {r['episodes']} [{100 * lo:.0f}-{100 * hi:.0f} %] |"
            )
        blocks.append("CLF-CBF-QP as the wrapper's controller (greedy agent):\n\n" + "\n".join(q_lines))
    judged = [o for o in outs if o["job"].get("obstacle_fault")]
    if judged:
        j_lines = [
            "| run | episodes with contact | driven into it (> 1 cm/s) | fastest driven approach m/s | "
            "fastest measured approach m/s | episodes judged unavoidable |",
            "|---|---|---|---|---|---|",
        ]
        for o in judged:
            j_lines.append(f"| {_row_label(o['job'])} | {contact_cells(o['result']['episodes'])} |")
        blocks.append("Contacts judged (obstacle faults):\n\n" + "\n".join(j_lines))
    for env_id, r in (tp or {}).items():
        blocks.append(
            f"Throughput (greedy, {env_id}): wrapped {r['wrapped_per_s']:.0f} decisions/s, "
            f"unwrapped {r['unwrapped_per_s']:.0f}/s, ratio {100 * r['ratio']:.0f} %."
        )
    return "\n\n".join(blocks) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.wrapper_safety",
        description=plain(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--env", nargs="*", default=list(ENV_IDS), choices=ENV_IDS)
    parser.add_argument("--agents", nargs="*", default=list(AGENTS), choices=AGENTS)
    parser.add_argument("--wrapped", type=int, default=500, help="wrapped episodes per scenario and agent")
    parser.add_argument("--unwrapped", type=int, default=100, help="unwrapped episodes per scenario and agent")
    parser.add_argument("--controllers", action="store_true", help="also the CLF-CBF-QP controller rows")
    parser.add_argument("--controller-episodes", type=int, default=100)
    parser.add_argument("--faults", action="store_true", help="also the fault rows")
    parser.add_argument("--fault-episodes", type=int, default=100)
    parser.add_argument("--fault-agents", nargs="*", default=["random", "greedy", "adversarial"], choices=AGENTS)
    parser.add_argument(
        "--obstacle-faults", action="store_true",
        help="also the obstacle fault rows (perception faults, movers that turn, accelerate or chase; "
        "the dynamic scenario, --fault-agents, --fault-episodes each)",
    )  # fmt: skip
    parser.add_argument(
        "--fault-design", type=float, default=3.0, help="WrapperConfig.disturbance_bound of the fault rows (N m)"
    )
    parser.add_argument("--fault-match", default=None, help="only the obstacle fault rows whose name contains this")
    parser.add_argument("--max-steps", type=int, default=None, help="cut episodes short (for quick runs)")
    parser.add_argument(
        "--deadlock",
        choices=("auto", "detour", "hold"),
        default="auto",
        help="the wrapped rows' WrapperConfig.deadlock (default: the wrapper's default, auto)",
    )
    parser.add_argument("--seed", type=int, default=0)
    execution.add_arguments(parser)
    parser.add_argument("--no-throughput", action="store_true")
    parser.add_argument("--out", type=Path, help="directory for results.json and results.md")
    parser.add_argument(
        "--merge", nargs="+", type=Path, help="no runs: one report from these results.json files (split runs)"
    )
    args = parser.parse_args(argv)
    if args.merge:
        outs = [o for path in args.merge for o in json.loads(path.read_text())["runs"]]
        # one table: the runs by scenario, then agent, as one run lists them (stable otherwise)
        outs.sort(key=lambda o: (_order(ENV_IDS, o["job"]["env"]), _order(AGENTS, o["job"]["agent"])))
        text = render(outs, None)
        print(text)
        if args.out:
            write_report(args.out, None, text, argv)
        return 0
    jobs = _jobs(args)
    found: dict[int, dict[str, Any]] = {}
    with execution.from_args(args) as executor, EpisodeBar(sum(j["episodes"] for j in jobs)) as bar:
        if any(j["agent"] == "ppo" for j in jobs):
            from benchmarks.methods import share_weights

            ppo = share_weights("ppo", executor)
            jobs = [{**j, "weights": ppo} if j["agent"] == "ppo" else j for j in jobs]
        for i, out in executor.map(run_job, jobs):
            found[i] = out
            bar.add(out["result"]["episodes"], note=_row_label(out["job"]))
    outs = [found[i] for i in range(len(jobs))]
    tp = None if args.no_throughput else {env_id: throughput(env_id, rounds=5) for env_id in args.env}
    text = render(outs, tp)
    print(text)
    if args.out:
        write_report(args.out, {"runs": outs, "throughput": tp}, text, argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
