"""Train a stable-baselines3 agent on a cadp_gym scenario (unwrapped, the env's own reward).

``python -m policies.rl.train --env CADP-Cluttered-v0 --algo ppo --steps 300000 --seed 0
--out policies/rl/checkpoints/ppo_cluttered.zip`` writes the model and, next to it, a JSON file
with the command, the seed, the library versions and the mean episode return of the last rollouts.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import gymnasium as gym
import torch
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from tqdm import tqdm

import cadp_gym
from cadp_gym.registration import ENV_IDS

__all__ = ["train", "main"]


class _Progress(BaseCallback):
    """A tqdm bar over the environment steps."""

    def __init__(self, total: int) -> None:
        super().__init__()
        self.bar = tqdm(total=total, desc="env steps", unit="step")

    def _on_step(self) -> bool:
        self.bar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        self.bar.close()


def train(
    env_id: str, algo: str, steps: int, seed: int, out: Path, n_envs: int = 4, log_std_init: float = 0.0
) -> dict[str, object]:
    """Train and save; returns the metadata written next to the model."""
    torch.set_num_threads(1)
    t0 = time.time()
    if algo == "ppo":
        venv = make_vec_env(env_id, n_envs=n_envs, seed=seed)
        model = PPO(
            "MultiInputPolicy",
            venv,
            seed=seed,
            n_steps=512,
            batch_size=256,
            verbose=0,
            device="cpu",
            policy_kwargs={"log_std_init": log_std_init},
        )
    elif algo == "sac":
        venv = make_vec_env(env_id, n_envs=1, seed=seed)
        kwargs = {"log_std_init": log_std_init}
        model = SAC("MultiInputPolicy", venv, seed=seed, verbose=0, device="cpu", policy_kwargs=kwargs)
    else:
        raise ValueError(f"algo must be 'ppo' or 'sac', got {algo!r}")
    model.learn(total_timesteps=steps, callback=_Progress(steps))
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(out)
    returns = [ep["r"] for ep in model.ep_info_buffer]
    meta = {
        "command": "python -m policies.rl.train " + " ".join(sys.argv[1:]),
        "env": env_id,
        "algo": algo,
        "steps": steps,
        "seed": seed,
        "n_envs": n_envs,
        "log_std_init": log_std_init,
        "minutes": (time.time() - t0) / 60,
        "mean_return_last_episodes": float(sum(returns) / len(returns)) if returns else None,
        "versions": {"cadp_gym": cadp_gym.__version__, "gymnasium": gym.__version__, "torch": torch.__version__},
    }
    out.with_suffix(".json").write_text(json.dumps(meta, indent=2))
    venv.close()
    return meta


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m policies.rl.train", description=__doc__)
    parser.add_argument("--env", default="CADP-Cluttered-v0", choices=ENV_IDS)
    parser.add_argument("--algo", default="ppo", choices=("ppo", "sac"))
    parser.add_argument("--steps", type=int, default=300_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-envs", type=int, default=4)
    parser.add_argument("--log-std-init", type=float, default=0.0, help="initial log std of the Gaussian policy")
    parser.add_argument("--out", type=Path, default=Path("policies/rl/checkpoints/ppo_cluttered.zip"))
    args = parser.parse_args(argv)
    meta = train(args.env, args.algo, args.steps, args.seed, args.out, args.n_envs, args.log_std_init)
    print(json.dumps(meta, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
