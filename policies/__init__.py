"""Agents that act in the cadp_gym environments: the Policy protocol, baselines, SB3 agents."""

from policies.base import Planner, Policy

__all__ = ["Planner", "Policy"]
