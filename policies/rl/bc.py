r"""Behaviour cloning of expert demonstrations into a stable-baselines3 policy (PPO's initialisation).

Reinforcement learning from scratch does not find the goal in ``CADP-Cluttered-v0`` within our
CPU budget (600k PPO steps: 0 % success). :func:`pretrain` starts the PPO policy where the
expert is instead: it maximises the policy's log-likelihood of the expert's actions,

.. math::
    \min_\theta\; -\frac1N \sum_i \log \pi_\theta(a_i \mid \bar o_i),

over the decisions of the demonstrations (:func:`policies.expert.load_demonstrations`), then PPO
goes on from there with the env's reward. The expert plans joint positions; in the env's
``joint_delta`` action mode the same motion is

.. math::
    a_k = \mathrm{clip}\Big(\frac{q^{plan}_{k+1} - q^{plan}_k}{\dot q_{max}\,\Delta t}, -1, 1\Big),

paired with the observation :math:`o_k` recorded at decision ``k`` (the executed state, which
tracks the plan). :math:`\bar o` is the observation standardised with the statistics of the
demonstrations (:func:`observation_statistics`), which also seed VecNormalize's running ones.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from tqdm import tqdm

__all__ = ["expert_pairs", "observation_statistics", "pretrain", "standardise"]


def expert_pairs(
    demos: Sequence[Any], max_joint_speed: float, dt: float
) -> tuple[dict[str, NDArray[Any]], NDArray[np.float32]]:
    """``(observations, actions)``: every decision of ``demos`` (each with ``observations`` of
    ``(T + 1, ...)`` per key and ``plan`` ``(L, 7)``) as a dict of ``(N, ...)`` arrays and the
    ``joint_delta`` actions ``(N, 7)`` of the module docstring."""
    if not demos:
        raise ValueError("expert_pairs needs at least one demonstration")
    obs: dict[str, list[NDArray[Any]]] = {}
    acts = []
    for d in demos:
        T = len(d.observations["qpos"]) - 1
        plan = np.asarray(d.plan)
        idx = np.minimum(np.arange(T + 1), len(plan) - 1)
        a = np.clip(np.diff(plan[idx], axis=0) / (max_joint_speed * dt), -1.0, 1.0)  # (T, 7)
        acts.append(a.astype(np.float32))
        for k, v in d.observations.items():
            obs.setdefault(k, []).append(np.asarray(v)[:T])
    return {k: np.concatenate(v) for k, v in obs.items()}, np.concatenate(acts)


def observation_statistics(
    obs: dict[str, NDArray[Any]], keys: Sequence[str]
) -> dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """Per key in ``keys``: the mean and variance over the first axis ``(N, ...) -> (...), (...)``."""
    return {k: (obs[k].mean(axis=0).astype(np.float64), obs[k].var(axis=0).astype(np.float64)) for k in keys}


def standardise(
    obs: dict[str, NDArray[Any]],
    stats: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]],
    eps: float,
    clip: float,
) -> dict[str, NDArray[Any]]:
    r"""VecNormalize's observation transform with fixed statistics: per key of ``stats`` (mean,
    variance), :math:`\mathrm{clip}((o - \mu) / \sqrt{\sigma^2 + \epsilon}, \pm c)`; other keys
    pass through."""
    out = dict(obs)
    for k, (mean, var) in stats.items():
        out[k] = np.clip((np.asarray(obs[k]) - mean) / np.sqrt(var + eps), -clip, clip)
    return out


def pretrain(
    model: Any,
    obs: dict[str, NDArray[Any]],
    actions: NDArray[np.float32],
    epochs: int = 30,
    batch_size: int = 256,
    lr: float = 1e-3,
    seed: int = 0,
    progress: bool = True,
) -> list[float]:
    """Fit ``model.policy`` (an SB3 actor-critic) to the pairs by negative log-likelihood (every
    parameter but the action distribution's ``log_std``); the observations must already be
    standardised as the policy will see them. Returns the mean loss of each epoch."""
    policy = model.policy
    gen = torch.Generator().manual_seed(seed)
    n = len(actions)
    t_obs = {k: torch.as_tensor(np.asarray(v), dtype=torch.float32) for k, v in obs.items()}
    t_act = torch.as_tensor(actions, dtype=torch.float32)
    # The Gaussian's log_std stays as configured: fitted to a deterministic expert it would fall
    # without bound and leave PPO nothing to explore with.
    params = [p for name, p in policy.named_parameters() if name != "log_std"]
    opt = torch.optim.Adam(params, lr=lr)
    losses = []
    policy.set_training_mode(True)
    for _ in tqdm(range(epochs), desc="behaviour cloning", unit="epoch", disable=not progress):
        perm = torch.randperm(n, generator=gen)
        total = 0.0
        for i in range(0, n, batch_size):
            b = perm[i : i + batch_size]
            _, log_prob, _ = policy.evaluate_actions({k: v[b] for k, v in t_obs.items()}, t_act[b])
            loss = -log_prob.mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(b)
        losses.append(total / n)
    policy.set_training_mode(False)
    return losses
