"""The agents the project ships, by name: what ``python -m benchmarks.evaluate --agent`` offers.

Each :class:`AgentEntry` says which action mode the agent acts in (the env must be made with it)
and, for a learned agent, which kept policy it loads unless told otherwise. :func:`make_agent`
builds one for an env; every import of a policy package happens there, so that reading
:data:`AGENTS` costs nothing (no torch, no stable-baselines3, no OMPL).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from policies.base import Policy

__all__ = ["AGENTS", "WEIGHTS_HELP", "AgentEntry", "make_agent", "weights_files"]

ActionMode = Literal["joint_delta", "chunk"]


@dataclass(frozen=True)
class AgentEntry:
    """One shipped agent.

    Attributes:
        action_mode: the env's ``action_mode`` the agent acts in.
        weights: the kept policy a learned agent loads by default (a name that ``--weights``
            may replace by another kept name or a checkpoint); None for an agent without weights.
        summary: one line for a listing.
    """

    action_mode: ActionMode
    weights: str | None
    summary: str


AGENTS: dict[str, AgentEntry] = {
    "greedy": AgentEntry("joint_delta", None, "straight at the goal, whatever is in the way (policies.agents)"),
    "random": AgentEntry("joint_delta", None, "uniform random joint steps, seeded (policies.agents)"),
    "adversarial": AgentEntry("joint_delta", None, "at the nearest obstacle and a joint limit (policies.agents)"),
    "ppo": AgentEntry("joint_delta", "ppo_cluttered", "the PPO agent trained in Cluttered (policies.rl)"),
    "expert": AgentEntry("chunk", None, "the OMPL + TOPP-RA planner of the demonstrations (policies.expert)"),
    "path_diffusion": AgentEntry(
        "chunk", "cadp_distilled", "the CADP path diffusion policy, its 2-call student (policies.path_diffusion)"
    ),
    "diffusion": AgentEntry("chunk", "cadp", "the U-Net diffusion policies, cadp or vanilla (policies.diffusion)"),
}
WEIGHTS_HELP = {
    "ppo": "a checkpoint name of policies/rl/checkpoints or a stable-baselines3 .zip",
    "path_diffusion": "a kept policy name (policies/path_diffusion/weights) or a checkpoint directory",
    "diffusion": "a kept policy name (policies/diffusion/weights) or a checkpoint directory",
}  # what --weights may be, per learned agent


def weights_files(name: str, weights: str | Path | None = None) -> tuple[Path, str | None] | None:
    """Where the weights ``make_agent(name, ..., weights=weights)`` loads are on this machine, for
    an executor to share with its workers: ``(directory, member)``, the agent then loading
    ``directory / member`` (``member`` None: the directory itself); None for an agent without weights.

    A kept name is its directory of the package (PPO: the checkpoints directory, the ``.zip`` with
    the ``.json`` of its normalisation beside it); a path is itself (an SB3 ``.zip``: its directory).
    """
    entry = AGENTS[name]
    if entry.weights is None:
        return None
    spec = Path(str(entry.weights if weights is None else weights))
    if name == "ppo":
        if spec.is_file():
            return spec.parent.resolve(), spec.name
        from policies.rl.agent import CHECKPOINTS

        return CHECKPOINTS, f"{spec}.zip"
    if spec.is_dir():
        return spec.resolve(), None
    if name == "path_diffusion":
        from policies.path_diffusion.pretrained import WEIGHTS as PATH_WEIGHTS

        return PATH_WEIGHTS / str(spec), None
    from policies.diffusion.pretrained import WEIGHTS as DIFFUSION_WEIGHTS

    return DIFFUSION_WEIGHTS / str(spec), None


def make_agent(name: str, env: Any, seed: int = 0, weights: str | Path | None = None) -> Policy:
    """The agent ``name`` (a key of :data:`AGENTS`) for ``env``, a cadp_gym env made with the
    entry's ``action_mode`` (wrapped or not: the agents read ``env.unwrapped``).

    Args:
        name: the agent.
        env: the env it will act in.
        seed: seeds the agent's own randomness (the random and adversarial draws, the diffusion
            noise and goal IK, the planner's searches); the greedy and PPO agents have none.
        weights: a learned agent's kept policy name or checkpoint (default: the entry's).

    Returns:
        The agent, a :class:`~policies.base.Policy`.

    Raises:
        ValueError: an unknown name, weights for an agent without any, or an env in another
            action mode.
    """
    if name not in AGENTS:
        raise ValueError(f"unknown agent {name!r}; the agents: {', '.join(AGENTS)}")
    entry = AGENTS[name]
    if weights is not None and entry.weights is None:
        raise ValueError(f"the {name} agent takes no weights, got {str(weights)!r}")
    mode = getattr(getattr(env, "unwrapped", env), "config", None)
    mode = getattr(mode, "action_mode", None)
    if mode != entry.action_mode:
        raise ValueError(f"the {name} agent acts in action_mode={entry.action_mode!r}; the env's is {mode!r}")
    spec = str(entry.weights if weights is None else weights)
    if name in ("greedy", "random", "adversarial"):
        from policies.agents import AdversarialAgent, GreedyAgent, RandomAgent

        return GreedyAgent() if name == "greedy" else RandomAgent(seed) if name == "random" else AdversarialAgent(seed)
    if name == "ppo":
        from policies.rl import SB3Agent, load_pretrained

        return SB3Agent.load(spec, algo="ppo") if Path(spec).is_file() else load_pretrained(spec)
    if name == "expert":
        from policies.expert import ExpertPlanner, PlannerConfig

        return ExpertPlanner(env, dataclasses.replace(PlannerConfig(), seed=seed))
    if name == "path_diffusion":
        from policies.path_diffusion import AgentConfig, PathDiffusionAgent
        from policies.path_diffusion.pretrained import load_policy as load_path_policy

        return PathDiffusionAgent(load_path_policy(spec), env, AgentConfig(seed=seed))
    from policies.diffusion.policy import REPLAN_EVERY, DiffusionAgent
    from policies.diffusion.pretrained import load_policy

    return DiffusionAgent(load_policy(spec), env, replan_every=REPLAN_EVERY, seed=seed)
