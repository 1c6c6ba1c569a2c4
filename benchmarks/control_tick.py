"""The cost of one control tick of each of the wrapper's controllers (goal for SMC: <= 50 us).

``python -m benchmarks.control_tick`` times ``controller(t, q, qd, q_ref, qd_ref, qdd_ref)`` on
states of a recorded greedy, wrapped ``CADP-Cluttered-v0`` episode (so the QP sees the scene's
near pairs), in rounds that alternate the controllers, and prints the median and the 95th
percentile in microseconds.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Sequence

from cadp_gym.cli import plain

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np

import cadp_gym  # noqa: F401
from cadp_gym.safety.clf_cbf_qp import CLFCBFQP
from cadp_gym.safety.control import ComputedTorque, Controller
from cadp_gym.safety.smc import SlidingModeController, SMCConfig
from cadp_gym.safety.unified_smc import UnifiedSlidingMode
from cadp_gym.wrappers import CADPSafetyWrapper

__all__ = ["record_states", "measure", "main"]


def record_states(decisions: int = 40, seed: int = 0) -> tuple[list[tuple[np.ndarray, ...]], CADPSafetyWrapper]:
    """``(q, qd, q_ref, qd_ref, qdd_ref)`` at each decision of a wrapped greedy episode."""
    from policies.agents import GreedyAgent

    env = CADPSafetyWrapper(gym.make("CADP-Cluttered-v0"))
    agent = GreedyAgent()
    obs, _ = env.reset(seed=seed)
    states = []
    u = env.unwrapped
    for _ in range(decisions):
        q_ref, qd_ref = u.reference_state
        states.append((obs["qpos"], obs["qvel"], q_ref, qd_ref, np.zeros(7)))
        obs, _, term, trunc, _ = env.step(agent.act(obs))
        if term or trunc:
            break
    return states, env


def measure(rounds: int = 5, decisions: int = 40) -> dict[str, dict[str, float]]:
    """Median and p95 tick time (us) per controller."""
    states, env = record_states(decisions)
    barriers = env.verifier.barriers if env.verifier is not None else None
    reference = SlidingModeController()
    ctrls: dict[str, Controller] = {
        "smc": SlidingModeController(),
        # the same law line by line in numpy (what the compiled tick replaced), and the design for
        # a 3 N m disturbance (a 7x7 inverse more)
        "smc_numpy_reference": reference.tick_reference,
        "smc_designed_3Nm": SlidingModeController(SMCConfig(disturbance_bound=3.0)),
        "nominal": ComputedTorque(),
        "clf_cbf_qp": CLFCBFQP(),
        "paper_unified_smc": UnifiedSlidingMode(),
    }
    for c in ctrls.values():
        if hasattr(c, "set_scene"):
            c.set_scene(barriers, 0.0)
    times: dict[str, list[float]] = {k: [] for k in ctrls}
    for _ in range(rounds):
        for name, c in ctrls.items():
            for q, qd, qr, qdr, qddr in states:
                t0 = time.perf_counter()
                c(0.0, q, qd, qr, qdr, qddr)
                times[name].append(1e6 * (time.perf_counter() - t0))
    env.close()
    return {k: {"median_us": float(np.median(v)), "p95_us": float(np.percentile(v, 95))} for k, v in times.items()}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.control_tick", description=plain(__doc__))
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--decisions", type=int, default=40)
    args = parser.parse_args(argv)
    r = measure(args.rounds, args.decisions)
    print("| controller | median (us) | p95 (us) |\n|---|---|---|")
    for name, v in r.items():
        print(f"| {name} | {v['median_us']:.1f} | {v['p95_us']:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
