r"""PRESTO's post-hoc optimiser: its step size, smoothness weight and iterations, measured.

``python -m benchmarks.presto_optimiser --env CADP-Cluttered-v0 --seeds 8`` samples, for each seed,
``--samples`` paths from a kept path diffusion policy (``--weights``, default ``cadp``; smoothed as
the agent smooths them) to the agent's goal configuration, adds the straight line, and runs
:class:`~policies.path_diffusion.presto.PrestoOptimiser` with every combination of ``--steps``
(:math:`\eta`), ``--smoothness`` (:math:`w`) and ``--iterations`` (``K``). Per combination it
prints, over the sampled paths (the lines apart), the mean change of the smallest clearance

.. math::
    \Delta = \min_i \big(\mathrm{SDF}(Q_i) - \delta_{safe}\big) - \min_i \big(\mathrm{SDF}(P_i) - \delta_{safe}\big)

of the interior points and of the path densified to 0.02 rad (numpy barriers), its smallest value,
the share of paths below 0 after, the largest joint move, the change of the TOPP-RA time and the
time of one path's optimisation; ``--json`` writes the rows.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["main"]


def _floats(s: str) -> list[float]:
    return [float(x) for x in s.split(",")]


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.presto_optimiser", description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="CADP-Cluttered-v0")
    p.add_argument("--seeds", type=int, default=8, help="env seeds 0..n-1")
    p.add_argument("--samples", type=int, default=4, help="sampled paths per seed")
    p.add_argument("--weights", default="cadp", help="a kept path diffusion policy or a checkpoint directory")
    p.add_argument("--steps", type=_floats, default=[0.25, 0.5, 1.0], help="eta values, comma-separated")
    p.add_argument("--smoothness", type=_floats, default=[0.0, 0.05], help="w values, comma-separated")
    p.add_argument("--iterations", type=lambda s: [int(x) for x in s.split(",")], default=[10])
    p.add_argument("--json", type=Path, help="write the rows as JSON")
    a = p.parse_args(argv)

    import gymnasium as gym
    import torch

    import cadp_gym  # noqa: F401  (registers the ids)
    from cadp_gym.planning import RetimeConfig, goal_configuration, retime_path
    from cadp_gym.safety.barriers import Barriers
    from cadp_gym.safety.field import ObstacleField
    from cadp_gym.safety.keyconfig import encode_scene
    from cadp_gym.safety.model import RobotModel
    from cadp_gym.scene.observation import scene_from_observation
    from policies.path_diffusion.agent import AgentConfig, densify_paths
    from policies.path_diffusion.presto import OptimiserConfig, PrestoOptimiser
    from policies.path_diffusion.pretrained import load_policy
    from policies.path_diffusion.representation import smooth_paths, straight_line

    torch.set_num_threads(1)
    policy = load_policy(a.weights)
    env = gym.make(a.env, action_mode="chunk")
    u: Any = env.unwrapped
    model = RobotModel.fr3(sphere_eps=float(u.config.sphere_eps))
    problems = []
    for seed in range(a.seeds):
        obs, _ = env.reset(seed=seed)
        scene, lim = scene_from_observation(obs, u.table_height), u.safety_limits
        q = np.asarray(obs["qpos"], dtype=np.float64)
        qg = goal_configuration(scene, lim, q, obs["goal"], rng=0, model=model)
        if qg is None:
            continue
        bar = Barriers(model, ObstacleField(scene), lim)
        key_sdf = None if policy.keys is None else encode_scene(policy.keys, bar, 0.0).sdf
        paths = policy.sample_paths(q, qg, obs["goal"], a.samples, key_sdf, obs["obstacles"], obs["obstacle_mask"],
                                    generator=torch.Generator().manual_seed(seed))  # fmt: skip
        if AgentConfig.smoothing is not None:
            paths = smooth_paths(paths, AgentConfig.smoothing)
        problems.append((scene, lim, bar, np.concatenate([paths, straight_line(q, qg, len(paths[0]))[None]]), obs))
    env.close()

    def least(paths: np.ndarray, bar: Barriers, delta: float, dense: bool) -> np.ndarray:
        x = densify_paths(paths, 0.02) if dense else paths
        sdf = bar.sdf(x.reshape(-1, 7), 0.0)[0].reshape(x.shape[:2])
        return np.asarray(sdf[:, 1:-1].min(axis=1) - delta)

    def duration(path: np.ndarray, lim: Any, qd0: np.ndarray) -> float:
        timed, _ = retime_path(path, lim, RetimeConfig(dt=float(u.config.dt)), qd0=qd0)
        return float("nan") if timed is None else len(timed) * float(u.config.dt)

    rows = []
    print(f"{a.env}: {len(problems)} seeds, {a.samples} samples of {a.weights!r} and the line each")
    for step, w, k in itertools.product(a.steps, a.smoothness, a.iterations):
        cfg = OptimiserConfig(iterations=k, step=step, smoothness=w)
        gain, dense, below, move, d_time, ms, line = [], [], [], [], [], [], []
        for scene, lim, bar, paths, obs in problems:
            opt = PrestoOptimiser(scene, lim, cfg, model)
            tic = time.perf_counter()
            opt.optimise(paths[:1])
            ms.append(1e3 * (time.perf_counter() - tic))
            out = opt.optimise(paths)
            g = least(out, bar, lim.delta_safe, False) - least(paths, bar, lim.delta_safe, False)
            gd = least(out, bar, lim.delta_safe, True)
            gain.append(g[:-1])
            line.append(g[-1])
            dense.append(gd[:-1] - least(paths[:-1], bar, lim.delta_safe, True))
            below.append(gd[:-1] < 0)
            move.append(np.abs(out - paths)[:-1].max(axis=(1, 2)))
            pairs = zip(out[:-1], paths[:-1], strict=True)
            d_time += [duration(x, lim, obs["qvel"]) - duration(y, lim, obs["qvel"]) for x, y in pairs]
        g_all = np.concatenate(gain)
        row = {
            "step": step, "smoothness": w, "iterations": k,
            "gain_cm": 100 * float(g_all.mean()), "min_gain_cm": 100 * float(g_all.min()),
            "dense_gain_cm": 100 * float(np.mean(np.concatenate(dense))), "line_gain_cm": 100 * float(np.mean(line)),
            "below_after": float(np.mean(np.concatenate(below))), "max_move_rad": float(np.mean(np.concatenate(move))),
            "time_change_s": float(np.nanmean(d_time)), "ms_per_path": float(np.median(ms)),
        }  # fmt: skip
        rows.append(row)
        print(
            f"eta {step:5.2f} w {w:5.2f} K {k:3d}: clearance {row['gain_cm']:+.2f} cm (min {row['min_gain_cm']:+.2f}),"
            f" densified {row['dense_gain_cm']:+.2f}, line {row['line_gain_cm']:+.2f}; below 0 after "
            f"{row['below_after']:.2f}; move {row['max_move_rad']:.3f} rad; TOPP-RA {row['time_change_s']:+.2f} s;"
            f" {row['ms_per_path']:.1f} ms/path"
        )
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"env": a.env, "seeds": a.seeds, "weights": a.weights, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
