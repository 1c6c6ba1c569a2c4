"""stable-baselines3 agents: the training script and a Policy adapter for saved models."""

from policies.rl.agent import SB3Agent, load_pretrained

__all__ = ["SB3Agent", "load_pretrained"]
