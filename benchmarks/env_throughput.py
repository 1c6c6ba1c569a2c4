"""Environment throughput against the raw cost of the same physics, and reset latency.

``python -m benchmarks.env_throughput`` measures, in one run and on one machine:

* decision steps per second of the unwrapped env (each decision = ``sim_freq / policy_freq``
  physics steps plus the controller, the constraint checks, the observation and the info);
* the same number of bare ``mj_step`` calls on the same model and state, expressed as decisions
  per second (the raw cost of the physics);
* their ratio (goal: >= 50 %), and the median time of ``reset`` with a new layout.

The env and the raw loop are measured in alternating rounds, so drifts in machine load hit both.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence

import gymnasium as gym
import mujoco
import numpy as np

import cadp_gym  # noqa: F401
from cadp_gym.cli import plain
from cadp_gym.registration import ENV_IDS

__all__ = ["measure", "main"]


def measure(env_id: str, decisions: int = 200, rounds: int = 5, resets: int = 50, seed: int = 0) -> dict[str, float]:
    """Median env and raw decision rates over ``rounds``, their ratio, and reset latency (ms)."""
    env = gym.make(env_id).unwrapped
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-0.3, 0.3, size=(decisions, 7)).astype(np.float32)
    n_phys = env.config.sim_freq // env.config.policy_freq
    m = env.model
    d_raw = mujoco.MjData(m)
    env_rates, raw_rates = [], []
    for _ in range(rounds):
        env.reset(seed=seed)
        mujoco.mj_copyData(d_raw, m, env.data)
        t0 = time.perf_counter()
        for a in actions:
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                env.reset(seed=seed)
        env_rates.append(decisions / (time.perf_counter() - t0))
        t0 = time.perf_counter()
        for _ in range(decisions):
            for _ in range(n_phys):
                mujoco.mj_step(m, d_raw)
        raw_rates.append(decisions / (time.perf_counter() - t0))
    reset_ms = []
    for s in range(resets):
        t0 = time.perf_counter()
        env.reset(seed=seed + 1 + s)
        reset_ms.append(1e3 * (time.perf_counter() - t0))
    env.close()
    env_rate, raw_rate = float(np.median(env_rates)), float(np.median(raw_rates))
    return {
        "env_decisions_per_s": env_rate,
        "raw_decisions_per_s": raw_rate,
        "ratio": env_rate / raw_rate,
        "reset_ms_median": float(np.median(reset_ms)),
        "reset_ms_p90": float(np.percentile(reset_ms, 90)),
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.env_throughput",
        description=plain(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--env", nargs="*", default=list(ENV_IDS), choices=ENV_IDS)
    parser.add_argument("--decisions", type=int, default=200)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--resets", type=int, default=50)
    parser.add_argument("--json", help="also write the results to this JSON file")
    args = parser.parse_args(argv)
    results = {}
    print(f"{'env':26s} {'env dec/s':>10s} {'raw dec/s':>10s} {'ratio':>6s} {'reset ms (median, p90)':>24s}")
    for env_id in args.env:
        r = measure(env_id, args.decisions, args.rounds, args.resets)
        results[env_id] = r
        print(
            f"{env_id:26s} {r['env_decisions_per_s']:10.0f} {r['raw_decisions_per_s']:10.0f} "
            f"{100 * r['ratio']:5.0f}% {r['reset_ms_median']:12.2f} {r['reset_ms_p90']:10.2f}"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
