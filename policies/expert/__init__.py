"""An expert demonstrator: OMPL joint-space planning, TOPP-RA retiming, BatchVerifier-checked plans,
and the Minari datasets of its executed plans (:mod:`policies.expert.collect`)."""

from policies.expert.dataset import Demonstration, DemonstrationSet, load_demonstrations
from policies.expert.planner import PLANNERS, ExpertPlanner, PlannerConfig, PlanResult, plan_problem

__all__ = [
    "PLANNERS",
    "Demonstration",
    "DemonstrationSet",
    "ExpertPlanner",
    "PlanResult",
    "PlannerConfig",
    "load_demonstrations",
    "plan_problem",
]
