"""The Pinocchio model of the FR3, parsed from the same MJCF that MuJoCo simulates.

Pinocchio 4.1's MJCF parser reads only the first top-level body, so it is given the robot-only
model of :func:`cadp_gym.robot.mjcf.robot_only_mjcf`. It reads the joint armature too, so
``crba`` returns ``M(q) + diag(armature)``, the same matrix as MuJoCo's ``mj_fullM``. MuJoCo's
passive joint damping is not part of either bias: ``rnea(q, v, a) = M(q) a + C(q, v) v + g(q)``.
"""

from __future__ import annotations

import functools
import os
import tempfile

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from cadp_gym.robot.mjcf import robot_only_mjcf

__all__ = ["pinocchio_model", "RobotDynamics"]


@functools.lru_cache(maxsize=1)
def _model() -> pin.Model:
    fd, path = tempfile.mkstemp(suffix=".xml", prefix="cadp_fr3_")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(robot_only_mjcf())
        return pin.buildModelFromMJCF(path)
    finally:
        os.unlink(path)


def pinocchio_model() -> pin.Model:
    """A fresh copy of the FR3 Pinocchio model (7 revolute joints, frames ``flange`` and ``ee``)."""
    return pin.Model(_model())


class RobotDynamics:
    """Rigid-body dynamics of the FR3 with Pinocchio: ``M(q) qdd + C(q, qd) qd + g(q) = tau``.

    One instance owns its ``pin.Data``; it is not thread-safe (make one per thread).
    """

    def __init__(self) -> None:
        self.model = pinocchio_model()
        self.data = self.model.createData()

    def mass_matrix(self, q: ArrayLike) -> NDArray[np.float64]:
        """``M(q)`` including the rotor armature: ``(7,)`` -> ``(7, 7)``."""
        M = pin.crba(self.model, self.data, np.asarray(q, dtype=np.float64))
        return np.triu(M) + np.triu(M, 1).T

    def rnea(self, q: ArrayLike, qd: ArrayLike, qdd: ArrayLike) -> NDArray[np.float64]:
        """Inverse dynamics ``M qdd + C qd + g``: three ``(7,)`` -> ``(7,)``."""
        return np.array(
            pin.rnea(
                self.model,
                self.data,
                np.asarray(q, dtype=np.float64),
                np.asarray(qd, dtype=np.float64),
                np.asarray(qdd, dtype=np.float64),
            )
        )

    def bias(self, q: ArrayLike, qd: ArrayLike) -> NDArray[np.float64]:
        """``C(q, qd) qd + g(q)``: ``(7,)``, ``(7,)`` -> ``(7,)``."""
        return np.array(
            pin.nonLinearEffects(
                self.model, self.data, np.asarray(q, dtype=np.float64), np.asarray(qd, dtype=np.float64)
            )
        )

    def gravity(self, q: ArrayLike) -> NDArray[np.float64]:
        """``g(q)``: ``(7,)`` -> ``(7,)``."""
        return np.array(pin.computeGeneralizedGravity(self.model, self.data, np.asarray(q, dtype=np.float64)))
