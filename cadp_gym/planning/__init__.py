"""What both planners of the project share: the goal configuration of a goal TCP (goal IK and the
insertion into an opening) and the time-optimal retiming of a joint-space path (TOPP-RA).

The OMPL expert (:mod:`policies.expert`) and the CADP path agent (:mod:`policies.path_diffusion`)
each build on these; neither imports the other. The retiming needs ``toppra`` (the ``planning``
extra); the goal IK needs nothing beyond the package."""

from cadp_gym.planning.goal import GoalConfig, JointProblem, goal_configuration
from cadp_gym.planning.retime import RetimeConfig, executed_speed_ratio, preload_toppra, retime_path

__all__ = [
    "GoalConfig",
    "JointProblem",
    "RetimeConfig",
    "executed_speed_ratio",
    "goal_configuration",
    "preload_toppra",
    "retime_path",
]
