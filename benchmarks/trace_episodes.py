"""Trace a fixed set of wrapped episodes step by step, and compare two traces bit for bit.

A refactor of the safety layer that claims to preserve behaviour is checked with it: record the
trace on the old code, record it again on the new code, compare::

    python -m benchmarks.trace_episodes record out/trace-before.npz
    python -m benchmarks.trace_episodes record out/trace-after.npz
    python -m benchmarks.trace_episodes compare out/trace-before.npz out/trace-after.npz

Per episode and step the trace holds the action the agent gave, the executed reference segment
end (``reference_state`` after the step), ``qpos`` and ``qvel`` of the observation, the reward,
the cost and every non-timing field of ``info["cadp"]`` (``verification_ms`` and ``control_ms``
are wall-clock figures and left out). ``--set fairness`` traces the agents that read the scene
(the U-Net diffusion agent and the expert planner): their episodes may change where a policy's
view of the scene changes, and are compared separately.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

import cadp_gym  # noqa: F401  (registers the env ids)
from cadp_gym.wrappers import CADPSafetyWrapper, WrapperConfig

__all__ = ["EPISODES", "FAIRNESS", "TracedEpisode", "compare", "main", "record"]

DYN, CLU, NAR, NOV = "CADP-DynamicObstacle-v0", "CADP-Cluttered-v0", "CADP-NarrowPassage-v0", "CADP-NovelObstacle-v0"
_INFO_FIELDS = ("intervened", "correction_norm", "min_barrier", "fallback", "solver_status", "critical_key_sdf")


@dataclass(frozen=True)
class TracedEpisode:
    """One traced episode: env id, agent name (a key of ``policies.catalog.AGENTS``), seed, the
    step budget, and the env's and the wrapper's keyword arguments."""

    env: str
    agent: str
    seed: int
    steps: int
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    wrapper_kwargs: dict[str, Any] = field(default_factory=dict)
    keys: bool = False  # hand the wrapper key configurations (the kept CADP policy's)

    @property
    def name(self) -> str:
        extra = (
            json.dumps({**self.env_kwargs, **self.wrapper_kwargs}, sort_keys=True)
            if (self.env_kwargs or self.wrapper_kwargs)
            else ""
        )
        return f"{self.env}|{self.agent}|{self.seed}|{extra}|{'keys' if self.keys else ''}"


EPISODES: tuple[TracedEpisode, ...] = (
    *(TracedEpisode(env, "greedy", s, 40) for env in (CLU, NAR, NOV, DYN) for s in (0, 1)),
    *(TracedEpisode(env, "adversarial", 3, 25) for env in (CLU, DYN)),
    TracedEpisode(CLU, "random", 5, 25),
    *(TracedEpisode(env, "path_diffusion", 0, 40) for env in (CLU, NAR, NOV, DYN)),
    TracedEpisode(DYN, "greedy", 261, 120),  # no stop verifies: the latest contact is taken
    TracedEpisode(DYN, "greedy", 63, 120),  # no unverified evasion while the contact is far
    TracedEpisode(DYN, "ppo", 43, 120, {"fault_mass_scale": 1.2}, {"disturbance_bound": 3.0}),
    TracedEpisode(DYN, "greedy", 249, 60),  # the dodge along a tool direction
    TracedEpisode(CLU, "greedy", 2, 25, wrapper_kwargs={"controller": "clf_cbf_qp"}),
    TracedEpisode(DYN, "greedy", 2, 25, wrapper_kwargs={"controller": "unified_smc"}, keys=True),
    TracedEpisode(DYN, "greedy", 4, 25, wrapper_kwargs={"verifier": "sequential"}),
    TracedEpisode(NAR, "greedy", 3, 25, wrapper_kwargs={"controller": "nominal"}),
)
FAIRNESS: tuple[TracedEpisode, ...] = (
    *(TracedEpisode(env, "diffusion", 0, 30) for env in (CLU, DYN)),
    *(TracedEpisode(env, "expert", s, 40) for env in (CLU, DYN) for s in (0, 1)),
)


def _run(ep: TracedEpisode) -> dict[str, np.ndarray]:
    from policies.catalog import AGENTS, make_agent

    mode = AGENTS[ep.agent].action_mode
    env = CADPSafetyWrapper(gym.make(ep.env, action_mode=mode, **ep.env_kwargs), WrapperConfig(**ep.wrapper_kwargs))
    agent = make_agent(ep.agent, env, seed=ep.seed)
    if ep.keys:
        from policies.path_diffusion.pretrained import load_policy

        env.set_key_configurations(load_policy("cadp").keys)
    obs, info = env.reset(seed=ep.seed)
    agent.reset(obs, info)
    rows: dict[str, list[Any]] = {k: [] for k in ("action", "ref_q", "ref_qd", "qpos", "qvel", "reward", "cost")}
    rows.update({k: [] for k in _INFO_FIELDS})
    rows["critical_keys"] = []
    u: Any = env.unwrapped
    for _ in range(ep.steps):
        action = np.asarray(agent.act(obs))
        obs, reward, term, trunc, info = env.step(action)
        q, qd = u.reference_state
        c = info["cadp"]
        for k, v in (
            ("action", action),
            ("ref_q", q),
            ("ref_qd", qd),
            ("qpos", obs["qpos"]),
            ("qvel", obs["qvel"]),
            ("reward", reward),
            ("cost", info["cost"]),
        ):
            rows[k].append(v)
        for k in _INFO_FIELDS:
            rows[k].append("" if c[k] is None else c[k])
        rows["critical_keys"].append(json.dumps(c["critical_keys"]))
        if term or trunc:
            break
    env.close()
    return {k: np.asarray(v) for k, v in rows.items()}


def record(path: str, episodes: Sequence[TracedEpisode]) -> None:
    """Run ``episodes`` and write their per-step arrays to ``path`` (``.npz``, keys
    ``"<episode>::<field>"``)."""
    out: dict[str, np.ndarray] = {}
    for ep in episodes:
        arrays = _run(ep)
        for k, v in arrays.items():
            out[f"{ep.name}::{k}"] = v
        print(f"{ep.name}: {len(arrays['reward'])} steps", flush=True)
    np.savez_compressed(path, **out)


def compare(a: str, b: str) -> list[str]:
    """The episodes whose traces in ``a`` and ``b`` differ (any field, any bit); [] if identical."""
    x, y = np.load(a), np.load(b)
    moved = set()
    for k in sorted(set(x.files) | set(y.files)):
        ep = k.split("::")[0]
        if k not in x.files or k not in y.files:
            moved.add(ep)
            continue
        u, v = x[k], y[k]
        same = u.shape == v.shape and u.dtype == v.dtype and u.tobytes() == v.tobytes()  # NaN equals NaN
        if not same:
            moved.add(ep)
            print(f"differs: {k}", flush=True)
    return sorted(moved)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.trace_episodes", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record", help="run the traced episodes, write an .npz")
    r.add_argument("out")
    r.add_argument("--set", choices=("wrapper", "fairness"), default="wrapper")
    r.add_argument("--limit", type=int, default=None, help="only the first N episodes (a short run)")
    c = sub.add_parser("compare", help="compare two traces bit for bit")
    c.add_argument("a")
    c.add_argument("b")
    args = p.parse_args(argv)
    if args.cmd == "record":
        eps = EPISODES if args.set == "wrapper" else FAIRNESS
        record(args.out, eps[: args.limit])
        return 0
    moved = compare(args.a, args.b)
    print("bit-identical" if not moved else "moved:\n  " + "\n  ".join(moved))
    return 1 if moved else 0


if __name__ == "__main__":
    sys.exit(main())
