"""An expert demonstrator: OMPL joint-space planning, TOPP-RA retiming, BatchVerifier-checked plans."""

from policies.expert.planner import PLANNERS, ExpertPlanner, PlannerConfig, PlanResult, plan_problem

__all__ = ["PLANNERS", "ExpertPlanner", "PlanResult", "PlannerConfig", "plan_problem"]
