"""The cost of one 50x7 plan of the diffusion policy (goal for the CPU default: <= 30 ms on 1 thread).

``python -m benchmarks.diffusion_inference`` times :meth:`DiffusionPolicy.predict_action_chunk`
(``num_inference_steps`` DDIM steps of the EMA network, normalisation included; the scene
encoding is not: it is computed once per scene) on one torch thread, after ``--warmup`` calls,
and prints the median and the 95th percentile of the wall time and of the process CPU time (the
CPU time is what the call costs on a machine shared with other jobs) as a Markdown table;
``--json`` prints the record as JSON instead, ``--json PATH`` also writes it there.
``--checkpoint DIR|NAME`` times a trained policy; without it a fresh policy of the default config
(fitted on a few synthetic demonstrations: the weights do not change the cost).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cadp_gym.cli import plain

__all__ = ["main", "measure", "table"]


def measure(policy: object, calls: int = 50, warmup: int = 5, steps: int | None = None) -> dict[str, float]:
    """Median and p95 (ms) of wall and CPU time of ``calls`` plans."""
    from policies.diffusion.policy import DiffusionPolicy

    assert isinstance(policy, DiffusionPolicy)
    if steps is not None:
        policy.ddim.set_timesteps(steps)
    k = policy.config.n_key_configurations
    obs = {"qpos": np.zeros(7), "qvel": np.zeros(7), "goal": np.array([0.5, 0.0, 0.3]), "key_sdf": np.full(k, 0.1)}
    wall, cpu = [], []
    for i in range(warmup + calls):
        w0, c0 = time.perf_counter(), time.process_time()
        plan = policy.predict_action_chunk(obs)
        w1, c1 = time.perf_counter(), time.process_time()
        if i >= warmup:
            wall.append(w1 - w0)
            cpu.append(c1 - c0)
    assert plan.shape == (policy.config.horizon, 7)
    ms = 1e3
    return {
        "steps": float(len(policy.ddim.timesteps)),
        "wall_median_ms": float(np.median(wall) * ms),
        "wall_p95_ms": float(np.percentile(wall, 95) * ms),
        "cpu_median_ms": float(np.median(cpu) * ms),
        "cpu_p95_ms": float(np.percentile(cpu, 95) * ms),
    }


def table(record: dict[str, Any], policy: str, calls: int) -> str:
    """:func:`main`'s record as a Markdown table: one row, its title the policy and the setting."""
    title = (
        f"One plan of {policy}: {int(record['steps'])} DDIM steps, {'traced' if record['jit'] else 'eager'}, "
        f"{record['threads']} torch thread(s), hidden dims {record['hidden_dims']}, {calls} timed calls"
    )
    cols = ("wall median ms", "wall p95 ms", "CPU median ms", "CPU p95 ms")
    keys = ("wall_median_ms", "wall_p95_ms", "cpu_median_ms", "cpu_p95_ms")
    row = " | ".join(f"{record[k]:.2f}" for k in keys)
    return f"{title}\n\n| {' | '.join(cols)} |\n|{'---|' * len(cols)}\n| {row} |"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.diffusion_inference", description=plain(__doc__.split("\n\n")[0])
    )
    p.add_argument("--eager", action="store_true", help="sample with the eager network, not its torch.jit trace")
    p.add_argument(
        "--checkpoint", help="a checkpoint directory or a kept policy's name (default: a fresh default-config policy)"
    )
    p.add_argument("--calls", type=int, default=50, help="timed calls")
    p.add_argument("--warmup", type=int, default=5, help="untimed calls first")
    p.add_argument("--steps", type=int, help="DDIM steps (default: the config's)")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument(
        "--json",
        nargs="?",
        const="-",
        metavar="PATH",
        help="the record as JSON: printed (no PATH) instead of the table, or also written to PATH",
    )
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    from policies.diffusion.config import DiffusionConfig
    from policies.diffusion.data import fingerprint
    from policies.diffusion.demos import synthetic_demonstrations
    from policies.diffusion.pretrained import load_policy
    from policies.diffusion.train import prepare

    if a.checkpoint:
        policy = load_policy(a.checkpoint)
    else:
        demos = synthetic_demonstrations(4, seed=0)
        policy = prepare(demos, DiffusionConfig(), fingerprint(demos))[0]
    policy.jit = not a.eager
    res = measure(policy, a.calls, a.warmup, a.steps)
    record = {"threads": a.threads, "hidden_dims": list(policy.config.hidden_dims), "jit": policy.jit, **res}
    if a.json == "-":
        print(json.dumps(record))
        return 0
    print(table(record, a.checkpoint or "fresh default-config policy", a.calls))
    if a.json:
        Path(a.json).write_text(json.dumps(record, indent=1) + "\n")
        print(f"-> {a.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
