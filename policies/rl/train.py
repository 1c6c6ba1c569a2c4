"""Train a stable-baselines3 agent on a cadp_gym scenario (unwrapped, the env's own reward).

``python -m policies.rl.train --env CADP-Cluttered-v0 --algo ppo --steps 300000 --seed 0
--out policies/rl/checkpoints/ppo_cluttered.zip`` writes the model and, next to it, a JSON file
with the command, the seed, the library versions, the mean episode return and success rate of the
last episodes and (with ``--normalize``, the default) the running mean and variance of the
observations that :class:`~stable_baselines3.common.vec_env.VecNormalize` learned, so that
:class:`policies.rl.agent.SB3Agent` normalises observations exactly as in training (stored as JSON,
not as VecNormalize's pickle).

The checkpoint kept in the repository (``policies/rl/checkpoints/ppo_cluttered.zip``) is a PPO
actor-critic trained by DAgger from the greedy teacher at half gain, reading the arm and the goal
only (its JSON holds the command). PPO from scratch (600k steps) and behaviour cloning of the
expert planner both gave 0 % success: the env's success needs the arm at rest within 3 cm, which
a Gaussian policy's exploration noise never is, and which an imitation of a precise teacher
reaches only when the imitation is precise too (``--policy-keys``, ``--dagger-gain``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize
from tqdm import tqdm

import cadp_gym
from cadp_gym.cli import plain
from cadp_gym.registration import ENV_IDS

__all__ = ["train", "main"]


class _Progress(BaseCallback):
    """A tqdm bar over the environment steps."""

    def __init__(self, total: int) -> None:
        super().__init__()
        self.bar = tqdm(total=total, desc="env steps", unit="step")

    def _on_step(self) -> bool:
        self.bar.update(self.training_env.num_envs)
        if self.n_calls % 50 == 0 and self.model.ep_info_buffer:
            eps = list(self.model.ep_info_buffer)
            self.bar.set_postfix(
                ret=f"{sum(e['r'] for e in eps) / len(eps):.2f}",
                success=f"{sum(bool(e.get('is_success', False)) for e in eps) / len(eps):.2f}",
            )
        return True

    def _on_training_end(self) -> None:
        self.bar.close()


# The observation keys VecNormalize standardises (the binary obstacle mask stays as it is).
NORMALIZED_KEYS = ("qpos", "qvel", "ee_pos", "goal", "obstacles")


def train(
    env_id: str,
    algo: str,
    steps: int,
    seed: int,
    out: Path,
    n_envs: int = 4,
    log_std_init: float = 0.0,
    normalize: bool = True,
    bc_dataset: str | None = None,
    bc_root: str | None = None,
    bc_epochs: int = 30,
    net_arch: Sequence[int] = (64, 64),
    dagger_teacher: str | None = None,
    dagger_iterations: int = 6,
    dagger_steps: int = 20_000,
    learning_rate: float = 3e-4,
    policy_keys: Sequence[str] | None = None,
    dagger_gain: float = 1.0,
) -> dict[str, object]:
    """Train and save; returns the metadata written next to the model. With ``bc_dataset`` (a
    training dataset of :mod:`policies.expert.collect`, PPO only) the policy is first fitted to
    the expert's decisions by :func:`policies.rl.bc.pretrain`; with ``dagger_teacher``
    (``"greedy"``, PPO only; ``dagger_gain`` its ``GreedyAgent.gain``) it is first trained by DAgger
    from that teacher (:mod:`policies.rl.dagger`), and the observation statistics of the teacher's rollout are then
    held fixed (VecNormalize stops updating; no reward normalisation), so that PPO fine-tunes the
    policy on the inputs it was fitted to. ``policy_keys`` restricts the networks' inputs to
    those observation keys (:class:`policies.rl.features.KeysExtractor`). Then PPO runs ``steps``
    steps."""
    torch.set_num_threads(1)
    t0 = time.time()
    monitor = {"info_keywords": ("is_success",)}
    if dagger_teacher is not None and (algo != "ppo" or bc_dataset is not None):
        raise ValueError("DAgger initialises the PPO policy, and replaces behaviour cloning")
    if algo == "ppo":
        venv = make_vec_env(env_id, n_envs=n_envs, seed=seed, monitor_kwargs=monitor)
        if normalize:
            venv = VecNormalize(
                venv, norm_obs=True, norm_reward=dagger_teacher is None, norm_obs_keys=list(NORMALIZED_KEYS)
            )
        model = PPO(
            "MultiInputPolicy",
            venv,
            seed=seed,
            n_steps=512,
            batch_size=256,
            learning_rate=learning_rate,
            verbose=0,
            device="cpu",
            policy_kwargs=_policy_kwargs(log_std_init, net_arch, policy_keys),
        )
    elif algo == "sac":
        venv = make_vec_env(env_id, n_envs=1, seed=seed, monitor_kwargs=monitor)
        if normalize:
            venv = VecNormalize(venv, norm_obs=True, norm_reward=True, norm_obs_keys=list(NORMALIZED_KEYS))
        kwargs = _policy_kwargs(log_std_init, net_arch, policy_keys)
        model = SAC(
            "MultiInputPolicy", venv, seed=seed, learning_rate=learning_rate, verbose=0, device="cpu",
            policy_kwargs=kwargs,
        )  # fmt: skip
    else:
        raise ValueError(f"algo must be 'ppo' or 'sac', got {algo!r}")
    bc: dict[str, object] | None = None
    if bc_dataset is not None:
        if algo != "ppo":
            raise ValueError("behaviour cloning initialises the PPO policy only")
        bc = _behaviour_cloning(model, venv, env_id, bc_dataset, bc_root, bc_epochs, seed)
    dag: dict[str, object] | None = None
    if dagger_teacher is not None:
        dag = _dagger(model, venv, env_id, dagger_teacher, dagger_iterations, dagger_steps, n_envs, seed, dagger_gain)
    if steps > 0:
        model.learn(total_timesteps=steps, callback=_Progress(steps))
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(out)
    episodes = list(model.ep_info_buffer or [])  # None when no step was taken (behaviour cloning only)
    returns = [ep["r"] for ep in episodes]
    successes = [bool(ep.get("is_success", False)) for ep in episodes]
    obs_norm = None
    if isinstance(venv, VecNormalize):
        rms = venv.obs_rms
        assert isinstance(rms, dict)
        obs_norm = {
            "clip_obs": float(venv.clip_obs),
            "epsilon": float(venv.epsilon),
            "keys": {
                k: {"mean": rms[k].mean.tolist(), "var": rms[k].var.tolist(), "count": float(rms[k].count)}
                for k in NORMALIZED_KEYS
            },
        }
    meta = {
        "command": "python -m policies.rl.train " + " ".join(sys.argv[1:]),
        "env": env_id,
        "algo": algo,
        "steps": steps,
        "seed": seed,
        "n_envs": n_envs,
        "log_std_init": log_std_init,
        "net_arch": list(net_arch),
        "policy_keys": list(policy_keys) if policy_keys else None,
        "minutes": (time.time() - t0) / 60,
        "mean_return_last_episodes": float(sum(returns) / len(returns)) if returns else None,
        "success_rate_last_episodes": float(sum(successes) / len(successes)) if successes else None,
        "observation_normalization": obs_norm,
        "behaviour_cloning": bc,
        "dagger": dag,
        "learning_rate": learning_rate,
        "versions": {"cadp_gym": cadp_gym.__version__, "gymnasium": gym.__version__, "torch": torch.__version__},
    }
    out.with_suffix(".json").write_text(json.dumps(meta, indent=2))
    venv.close()
    return meta


def _behaviour_cloning(
    model: Any, venv: Any, env_id: str, dataset: str, root: str | None, epochs: int, seed: int
) -> dict[str, object]:
    """Fit the PPO policy to the expert (see :mod:`policies.rl.bc`); VecNormalize starts from the
    demonstrations' observation statistics, and the pairs are standardised with them."""

    from policies.expert import load_demonstrations
    from policies.rl.bc import expert_pairs, observation_statistics, pretrain, standardise

    demos = load_demonstrations(dataset, root=root, env_id=env_id)
    cfg = venv.get_attr("unwrapped", [0])[0].config  # the training env's own config
    obs, actions = expert_pairs(demos, cfg.max_joint_speed, cfg.dt)
    if isinstance(venv, VecNormalize):
        rms = venv.obs_rms
        assert isinstance(rms, dict)
        stats = observation_statistics(obs, NORMALIZED_KEYS)
        for k, (mean, var) in stats.items():
            rms[k].mean, rms[k].var, rms[k].count = mean, var, float(len(actions))
        obs = standardise(obs, stats, venv.epsilon, venv.clip_obs)
    losses = pretrain(model, obs, actions, epochs=epochs, seed=seed)
    return {
        "dataset": demos.identity,
        "demonstrations": len(demos),
        "pairs": len(actions),
        "epochs": epochs,
        "loss_first_last": [losses[0], losses[-1]],
    }


def _policy_kwargs(log_std_init: float, net_arch: Sequence[int], keys: Sequence[str] | None) -> dict[str, Any]:
    kw: dict[str, Any] = {"log_std_init": log_std_init, "net_arch": list(net_arch)}
    if keys:
        from policies.rl.features import KeysExtractor

        kw["features_extractor_class"] = KeysExtractor
        kw["features_extractor_kwargs"] = {"keys": list(keys)}
    return kw


TEACHERS = ("greedy",)


def _dagger(
    model: Any, venv: Any, env_id: str, teacher: str, iterations: int, steps: int, n_envs: int, seed: int, gain: float
) -> dict[str, object]:
    """DAgger from ``teacher`` (:mod:`policies.rl.dagger`); its observation statistics become
    VecNormalize's, frozen."""
    from policies.agents import GreedyAgent
    from policies.rl.dagger import dagger

    if teacher not in TEACHERS:
        raise ValueError(f"dagger teacher must be one of {TEACHERS}, got {teacher!r}")
    eps, clip = (venv.epsilon, venv.clip_obs) if isinstance(venv, VecNormalize) else (1e-8, float("inf"))
    keys = NORMALIZED_KEYS if isinstance(venv, VecNormalize) else ()
    res = dagger(model, env_id, partial(GreedyAgent, gain=gain), keys, iterations, steps, n_envs=n_envs,
                 seed=seed + 200_000, eps=eps, clip=clip)  # fmt: skip
    if isinstance(venv, VecNormalize):
        rms = venv.obs_rms
        assert isinstance(rms, dict)
        for k, (mean, var) in res.statistics.items():
            rms[k].mean, rms[k].var, rms[k].count = mean, var, float(res.pairs[0])
        venv.training = False  # the policy was fitted to these statistics: keep them
    return {
        "teacher": teacher,
        "teacher_gain": gain,
        "iterations": iterations,
        "steps_per_iteration": steps,
        "pairs": res.pairs,
        "beta": res.beta,
        "episodes": res.episodes,
        "rollout_success_rate": res.success_rate,
        "loss": res.loss,
        "episode_seeds_from": seed + 200_000,
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m policies.rl.train", description=plain(__doc__))
    parser.add_argument("--env", default="CADP-Cluttered-v0", choices=ENV_IDS)
    parser.add_argument("--algo", default="ppo", choices=("ppo", "sac"))
    parser.add_argument("--steps", type=int, default=300_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-envs", type=int, default=4)
    parser.add_argument("--log-std-init", type=float, default=0.0, help="initial log std of the Gaussian policy")
    parser.add_argument(
        "--normalize", action=argparse.BooleanOptionalAction, default=True, help="VecNormalize observations/rewards"
    )
    parser.add_argument("--bc-dataset", default=None, help="expert dataset id/path: behaviour cloning first (PPO)")
    parser.add_argument("--bc-root", default=None, help="datasets root of --bc-dataset")
    parser.add_argument("--bc-epochs", type=int, default=30)
    parser.add_argument("--net-arch", type=int, nargs="+", default=[64, 64], help="hidden layer sizes")
    parser.add_argument("--dagger-teacher", default=None, choices=TEACHERS, help="DAgger from this teacher first (PPO)")
    parser.add_argument("--dagger-iterations", type=int, default=6)
    parser.add_argument("--dagger-steps", type=int, default=20_000, help="decisions per DAgger iteration")
    parser.add_argument("--dagger-gain", type=float, default=1.0, help="the greedy teacher's GreedyAgent.gain")
    parser.add_argument("--learning-rate", type=float, default=3e-4, help="PPO/SAC learning rate")
    parser.add_argument(
        "--policy-keys", nargs="+", default=None, help="observation keys the networks read (default: all)"
    )
    parser.add_argument("--out", type=Path, default=Path("policies/rl/checkpoints/ppo_cluttered.zip"))
    args = parser.parse_args(argv)
    meta = train(
        args.env, args.algo, args.steps, args.seed, args.out, args.n_envs, args.log_std_init, args.normalize,
        args.bc_dataset, args.bc_root, args.bc_epochs, args.net_arch, args.dagger_teacher, args.dagger_iterations,
        args.dagger_steps, args.learning_rate, args.policy_keys, args.dagger_gain,
    )  # fmt: skip
    print(json.dumps(meta, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
