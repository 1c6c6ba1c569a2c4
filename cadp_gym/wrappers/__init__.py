"""Gymnasium wrappers over the cadp_gym environments, thin over :mod:`cadp_gym.safety`."""

from cadp_gym.wrappers.qp_filter import CLFCBFQPFilter
from cadp_gym.wrappers.safety import CONTROLLERS, CADPSafetyWrapper, WrapperConfig, scene_from_observation

__all__ = ["CONTROLLERS", "CLFCBFQPFilter", "CADPSafetyWrapper", "WrapperConfig", "scene_from_observation"]
