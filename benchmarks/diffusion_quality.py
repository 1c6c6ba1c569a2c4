"""Sampled plans of trained diffusion policies against their demonstrations and the barriers.

``python -m benchmarks.diffusion_quality CKPT [CKPT ...] --demos N --data-seed S`` rebuilds the
checkpoints' synthetic dataset (the one ``python -m policies.diffusion.train --dataset synthetic``
trained on; the dataset identity must match), draws ``--windows`` windows, samples one plan per
window and policy from the same initial noise, and reports per policy: the RMS distance to the
demonstrated plan (rad), the start error :math:`\\lVert \\hat q_0 - q_0 \\rVert` (rad), and the
fraction of plans whose every waypoint satisfies Eq. 6's barriers (collision, joint, velocity,
numpy :class:`cadp_gym.safety.barriers.Barriers` at the window's times, measured start velocity),
with the collision barrier's 5th percentile (m).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence

import numpy as np
import torch

from cadp_gym.cli import plain

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.diffusion_quality", description=plain(__doc__.split("\n\n")[0])
    )
    p.add_argument("checkpoints", nargs="+", help="policy checkpoint directories")
    p.add_argument("--demos", type=int, default=32)
    p.add_argument("--data-seed", type=int, default=0)
    p.add_argument("--windows", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    from cadp_gym.safety.barriers import Barriers
    from cadp_gym.safety.field import ObstacleField
    from cadp_gym.safety.limits import SafetyLimits
    from cadp_gym.safety.model import RobotModel
    from policies.diffusion.checkpoint import load_checkpoint
    from policies.diffusion.data import build_windows, fingerprint
    from policies.diffusion.demos import synthetic_demonstrations
    from policies.diffusion.errors import CheckpointMismatchError
    from policies.diffusion.processing import observation_of

    demos = synthetic_demonstrations(a.demos, seed=a.data_seed)
    dataset_id = f"synthetic:{a.demos}:{a.data_seed}:{fingerprint(demos)}"
    model, limits = RobotModel.fr3(), SafetyLimits()
    bars = [Barriers(model, ObstacleField(d.scene), limits) for d in demos]
    for path in a.checkpoints:
        policy = load_checkpoint(path)[0]
        if policy.dataset_id != dataset_id:
            raise CheckpointMismatchError(f"{path} was trained on {policy.dataset_id!r}, not {dataset_id!r}")
        cfg = policy.config
        w = build_windows(demos, cfg, policy.keys)
        pick = np.random.default_rng(a.seed).choice(len(w), size=min(a.windows, len(w)), replace=False)
        noise_gen = torch.Generator().manual_seed(a.seed)
        rms, start, safe, col = [], [], [], []
        for i in pick:
            c = w.conditions[i]
            obs = observation_of(c, cfg.use_key_configurations)
            noise = torch.randn(cfg.sequence_length, 7, generator=noise_gen)
            plan = policy.predict_action_chunk(obs, noise)
            rms.append(float(np.sqrt(((plan - w.targets[i]) ** 2).sum(-1).mean())))
            start.append(float(np.linalg.norm(plan[0] - c[:7])))
            vals = (
                bars[w.demo[i]].evaluate(plan[None], cfg.dt, t0=float(w.decision[i] * cfg.dt), qd0=c[None, 7:14]).values
            )
            b = np.minimum.reduce([vals[n][0] for n in ("collision", "joint", "velocity")])
            safe.append(bool(np.all(b >= 0)))
            col.append(float(vals["collision"][0].min()))
        print(
            json.dumps(
                {
                    "checkpoint": path,
                    "use_cbf_loss": cfg.use_cbf_loss,
                    "use_key_configurations": cfg.use_key_configurations,
                    "windows": len(pick),
                    "rms_to_demo_rad": float(np.mean(rms)),
                    "start_error_rad": float(np.median(start)),
                    "safe_fraction": float(np.mean(safe)),
                    "collision_barrier_p5_m": float(np.percentile(col, 5)),
                }
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
