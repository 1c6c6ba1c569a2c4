r"""Joint-torque controllers that track a reference: the protocol and the model-based nominal one.

A controller is called once per control tick with the measured state and the reference,

.. math:: \tau = \mathrm{ctrl}(t, q, \dot q, q_r, \dot q_r, \ddot q_r) \in \mathbb{R}^7,

and the env applies ``tau`` (clipped to the motors' limits) until the next tick. The plant is
:math:`M(q)\ddot q + C(q, \dot q)\dot q + g(q) + D\dot q = \tau + d`, with :math:`d` a disturbance.
The controllers here use the nominal Pinocchio model, never the simulator's, so a mass mismatch
between the two is a real model error.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from cadp_gym.robot import fr3
from cadp_gym.robot.dynamics import pinocchio_model

__all__ = ["Controller", "ComputedTorque", "RobotTerms"]

FloatArray = NDArray[np.float64]
_LOWER = np.tril_indices(7, -1)


@runtime_checkable
class Controller(Protocol):
    """``tau = controller(t, q, qd, q_ref, qd_ref, qdd_ref)``, all ``(7,)``; ``reset()`` per episode."""

    def reset(self) -> None: ...

    def __call__(
        self, t: float, q: FloatArray, qd: FloatArray, q_ref: FloatArray, qd_ref: FloatArray, qdd_ref: FloatArray
    ) -> FloatArray: ...


class RobotTerms:
    """The nominal model's ``M(q)`` (with armature) and ``h(q, qd) = C qd + g + D qd``, one data."""

    def __init__(self) -> None:
        self.model = pinocchio_model()
        self.data = self.model.createData()
        self.damping = fr3.JOINT_DAMPING.copy()

    def mass(self, q: FloatArray) -> FloatArray:
        """``M(q)`` ``(7, 7)``: Pinocchio's ``crba`` fills the upper triangle; mirror it."""
        M = np.array(pin.crba(self.model, self.data, q))
        M[_LOWER] = M.T[_LOWER]
        return M

    def bias(self, q: FloatArray, qd: FloatArray) -> FloatArray:
        return np.array(pin.nonLinearEffects(self.model, self.data, q, qd)) + self.damping * qd


class ComputedTorque:
    r"""Computed torque with the nominal model: :math:`\tau = M(\ddot q_r + K_p e + K_d \dot e) + h`,
    :math:`e = q_r - q`. The wrapper's ``"nominal"`` controller (no robustness term)."""

    def __init__(self, kp: float = 400.0, kd: float = 40.0) -> None:
        self.kp, self.kd = kp, kd
        self.terms = RobotTerms()

    def reset(self) -> None:
        return None

    def __call__(
        self, t: float, q: FloatArray, qd: FloatArray, q_ref: FloatArray, qd_ref: FloatArray, qdd_ref: FloatArray
    ) -> FloatArray:
        a = qdd_ref + self.kp * (q_ref - q) + self.kd * (qd_ref - qd)
        return self.terms.mass(q) @ a + self.terms.bias(q, qd)
