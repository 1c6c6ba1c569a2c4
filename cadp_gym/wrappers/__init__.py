"""Gymnasium wrappers: the CADP safety layer (an adapter over ``cadp_gym.safety.shield``) and the
CLF-CBF-QP baseline filter."""

from cadp_gym.scene.observation import scene_from_observation
from cadp_gym.wrappers.config import CONTROLLERS, WrapperConfig
from cadp_gym.wrappers.qp_filter import CLFCBFQPFilter
from cadp_gym.wrappers.safety import CADPSafetyWrapper

__all__ = ["CONTROLLERS", "CLFCBFQPFilter", "CADPSafetyWrapper", "WrapperConfig", "scene_from_observation"]
