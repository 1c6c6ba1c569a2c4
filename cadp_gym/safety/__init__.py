"""The safety core: barriers, Algorithm 1 verification, projection and time scaling.

Arrays in, arrays out: nothing here imports MuJoCo or gymnasium.
"""

from cadp_gym.safety.barriers import BARRIER_NAMES, Barriers, BarrierValues, finite_differences
from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.limits import SafetyLimits, SpeedLimitZone
from cadp_gym.safety.model import RobotModel
from cadp_gym.safety.obstacle_model import ObstacleModel
from cadp_gym.safety.projection import ProjectionSettings
from cadp_gym.safety.verify import BatchVerifier, EnforceResult, VerificationReport, Verifier

__all__ = [
    "BARRIER_NAMES",
    "Barriers",
    "BarrierValues",
    "BatchVerifier",
    "EnforceResult",
    "ObstacleField",
    "ObstacleModel",
    "ProjectionSettings",
    "RobotModel",
    "SafetyLimits",
    "SpeedLimitZone",
    "VerificationReport",
    "Verifier",
    "finite_differences",
]
