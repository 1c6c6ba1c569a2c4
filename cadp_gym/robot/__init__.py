"""The Franka Research 3: facts, MJCF, Pinocchio dynamics, kinematics and collision spheres."""

from cadp_gym.robot import fr3
from cadp_gym.robot.collision import CAPSULES, Capsule, SphereCover, sphere_cover
from cadp_gym.robot.dynamics import RobotDynamics, pinocchio_model
from cadp_gym.robot.kinematics import flange_pose, link_frames, tcp_jacobian, tcp_position
from cadp_gym.robot.mjcf import robot_only_mjcf

__all__ = [
    "fr3",
    "CAPSULES",
    "Capsule",
    "SphereCover",
    "sphere_cover",
    "RobotDynamics",
    "pinocchio_model",
    "flange_pose",
    "link_frames",
    "tcp_jacobian",
    "tcp_position",
    "robot_only_mjcf",
]
