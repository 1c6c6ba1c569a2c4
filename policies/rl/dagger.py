r"""DAgger (Ross et al., 2011) from a cheap teacher into a stable-baselines3 policy.

Cloning the expert planner's demonstrations did not give a working PPO initialisation
(:mod:`policies.rl.bc`: 0/30 successes): its decisions depend on where it is in its plan, which
the observation does not show, and a cloned policy that drifts off the demonstrations has never
seen the states it drifts into. DAgger fixes the second problem by asking the teacher about the
states the *learner* visits: with a teacher :math:`\pi^*` that can be queried at any state,

1. roll out :math:`\pi^*` for ``steps`` decisions; the pairs :math:`(o, \pi^*(o))` start the data
   set :math:`\mathcal D` and their statistics the observation normalisation;
2. fit :math:`\pi_\theta` to :math:`\mathcal D` (:func:`policies.rl.bc.pretrain`, the Gaussian's
   negative log-likelihood with its ``log_std`` held, i.e. a weighted squared error on the mean);
3. for each further iteration ``i``: roll out the mixture that executes :math:`\pi^*(o)` with
   probability :math:`\beta_i = \beta_0^{\,i}` and the learner's mean action otherwise, label every
   visited observation with :math:`\pi^*(o)`, add the pairs to :math:`\mathcal D`, refit.

The teacher has to be a function of the observation alone; :class:`policies.agents.GreedyAgent`
(damped least squares to the goal) is one, the planner is not (its action depends on its plan).
A greedy teacher knows nothing about obstacles, nor does the imitation: safety comes from the
wrapper, and any avoidance would have to come from PPO fine-tuning on the env's collision penalty
(``train --steps``; the kept checkpoint has none).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from numpy.typing import NDArray
from tqdm import tqdm

from policies.rl.bc import observation_statistics, pretrain, standardise

__all__ = ["DAggerResult", "dagger"]

Observation = dict[str, NDArray[Any]]


@dataclass
class DAggerResult:
    """What :func:`dagger` did: per iteration the pairs gathered, the mixture's ``beta``, the
    episodes that ended and their success rate, and the fit's last loss; the normalisation used."""

    pairs: list[int] = field(default_factory=list)
    beta: list[float] = field(default_factory=list)
    episodes: list[int] = field(default_factory=list)
    success_rate: list[float] = field(default_factory=list)
    loss: list[float] = field(default_factory=list)
    statistics: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]] = field(default_factory=dict)


def _rollout(
    envs: Sequence[gym.Env[Any, Any]],
    teacher: Callable[[], Any],
    learner: Callable[[Observation], NDArray[np.float32]] | None,
    beta: float,
    steps: int,
    rng: np.random.Generator,
    seed: int,
    bar: tqdm[Any],
) -> tuple[dict[str, list[NDArray[Any]]], list[NDArray[np.float32]], list[bool]]:
    """``steps`` decisions over ``envs`` in lock step: every observation with the teacher's label;
    the action executed is the teacher's with probability ``beta`` (per episode), else the
    learner's. Returns the observations (per key), the labels and the ended episodes' successes."""
    agents = [teacher() for _ in envs]
    obs_list = []
    use_teacher = []
    for i, (env, agent) in enumerate(zip(envs, agents, strict=True)):
        o, info = env.reset(seed=seed + i)
        agent.reset(o, info)
        obs_list.append(o)
        use_teacher.append(learner is None or rng.random() < beta)
    seen: dict[str, list[NDArray[Any]]] = {}
    labels: list[NDArray[np.float32]] = []
    ended: list[bool] = []
    episode = len(envs)
    taken = 0
    while taken < steps:
        wanted = [np.asarray(agent.act(o), dtype=np.float32) for agent, o in zip(agents, obs_list, strict=True)]
        if learner is not None and not all(use_teacher):
            batch = {k: np.stack([o[k] for o in obs_list]) for k in obs_list[0]}
            mine = learner(batch)
        for i, env in enumerate(envs):
            for k, v in obs_list[i].items():
                seen.setdefault(k, []).append(np.asarray(v))
            labels.append(wanted[i])
            action = wanted[i] if use_teacher[i] else mine[i]
            o, _, term, trunc, info = env.step(action)
            if term or trunc:
                ended.append(bool(info.get("is_success", False)))
                o, info = env.reset(seed=seed + episode)
                episode += 1
                agents[i].reset(o, info)
                use_teacher[i] = learner is None or rng.random() < beta
            obs_list[i] = o
        taken += len(envs)
        bar.update(len(envs))
    return seen, labels, ended


def dagger(
    model: Any,
    env_id: str,
    teacher: Callable[[], Any],
    keys: Sequence[str],
    iterations: int = 6,
    steps: int = 20_000,
    beta0: float = 0.5,
    epochs: int = 10,
    n_envs: int = 4,
    seed: int = 0,
    eps: float = 1e-8,
    clip: float = 10.0,
    progress: bool = True,
) -> DAggerResult:
    """Train ``model.policy`` (an SB3 actor-critic) by DAgger (module docstring) on ``env_id``.

    ``teacher()`` makes a fresh teacher (``reset(obs, info)``, ``act(obs) -> (7,)``); ``keys`` are
    the observation keys standardised with the statistics of the teacher's first rollout
    (returned in ``DAggerResult.statistics``, for VecNormalize); ``iterations`` counts the
    teacher's rollout as the first. Episode seeds are ``seed + k`` (k = 0, 1, ...) per iteration,
    offset by 10^6 per iteration, so that iterations see different scenes."""
    if iterations < 1 or steps < n_envs:
        raise ValueError("dagger needs iterations >= 1 and steps >= n_envs")
    envs = [gym.make(env_id) for _ in range(n_envs)]
    rng = np.random.default_rng(seed)
    result = DAggerResult()
    data: dict[str, list[NDArray[Any]]] = {}
    labels: list[NDArray[np.float32]] = []
    policy = model.policy

    def learner(batch: Observation) -> NDArray[np.float32]:
        x = standardise(batch, result.statistics, eps, clip)
        with torch.no_grad():
            t = {k: torch.as_tensor(np.asarray(v), dtype=torch.float32) for k, v in x.items()}
            mean = policy.get_distribution(t).distribution.mean
        return np.clip(mean.numpy(), -1.0, 1.0).astype(np.float32)

    bar = tqdm(total=iterations * steps, desc="DAgger decisions", unit="step", disable=not progress)
    try:
        for it in range(iterations):
            beta = 1.0 if it == 0 else beta0**it
            seen, lab, ended = _rollout(
                envs, teacher, None if it == 0 else learner, beta, steps, rng, seed + it * 1_000_000, bar
            )
            for k, v in seen.items():
                data.setdefault(k, []).extend(v)
            labels.extend(lab)
            obs = {k: np.stack(v) for k, v in data.items()}
            if it == 0:
                result.statistics = observation_statistics(obs, keys)
            acts = np.stack(labels)
            losses = pretrain(model, standardise(obs, result.statistics, eps, clip), acts, epochs=epochs,
                              seed=seed + it, progress=False)  # fmt: skip
            result.pairs.append(len(lab))
            result.beta.append(beta)
            result.episodes.append(len(ended))
            result.success_rate.append(float(np.mean(ended)) if ended else float("nan"))
            result.loss.append(losses[-1])
            bar.set_postfix(loss=f"{losses[-1]:.3f}", success=f"{result.success_rate[-1]:.2f}")
    finally:
        bar.close()
        for env in envs:
            env.close()
    return result
