"""What the shield's ways out use of the shield (:class:`ShieldOps`): a protocol, so that the
fallback, the dodge and the detour modules are handed the shield and never import it
(:class:`cadp_gym.safety.shield.Shield` is the one implementation)."""

from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar, Protocol

import numpy as np
from numpy.typing import NDArray

from cadp_gym.safety.barriers import Barriers
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.verify import VerificationReport, Verifier

if TYPE_CHECKING:  # its DetourConfig field's module hands the shield to its detour as a ShieldOps
    from cadp_gym.safety.shield_config import ShieldConfig

__all__ = ["ShieldOps"]

FloatArray = NDArray[np.float64]


class ShieldOps(Protocol):
    """The shield's limits, resolution and verifier, and its plan primitives: waypoints are
    ``(K, 2, 7)`` (position and velocity), a reference state ``(q0, v0)`` ``(7,)`` each."""

    SLOWER: ClassVar[tuple[float, ...]]  # the slower candidates: fractions of the shaped step
    limits: SafetyLimits
    config: ShieldConfig
    verifier: Verifier

    @property
    def barriers(self) -> Barriers:
        """The sphere-cover barriers of the verifier's scene."""
        ...

    def configuration_barriers(self, q: FloatArray, dt: float = 0.0) -> tuple[FloatArray, FloatArray]:
        """The collision and joint barriers of configurations ``q`` ``(N, 7)``, ``dt`` s ahead."""
        ...

    def shape_segment(self, q0: FloatArray, v0: FloatArray, q1: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The segment towards ``q1`` shaped within the limits: its end ``(q1, v1)``."""
        ...

    def candidate(self, q1: FloatArray, v1: FloatArray) -> FloatArray:
        """The segment end ``(q1, v1)``, then its stop."""
        ...

    def stop(self, q: FloatArray, v: FloatArray) -> FloatArray:
        """A stop at ``a_max`` after ``(q, v)``, the last waypoint at rest."""
        ...

    def held(self, plan: FloatArray) -> FloatArray:
        """``plan`` with its last waypoint held at rest as long as the shield verifies plans."""
        ...

    def verify_plans(self, q0: FloatArray, v0: FloatArray, plans: list[FloatArray]) -> VerificationReport:
        """The verifier's report on ``plans`` from ``(q0, v0)``, densely sampled, in one batch."""
        ...

    def verify_plan(self, q0: FloatArray, v0: FloatArray, plan: FloatArray) -> tuple[bool, float]:
        """Whether ``plan`` verifies from ``(q0, v0)``, and its smallest barrier."""
        ...

    def contact_scores(self, rep: VerificationReport) -> FloatArray:
        """Per plan of ``rep``, how long it stays clear of contact (s; ``-inf``: it breaks another barrier)."""
        ...

    @staticmethod
    def choose(report: VerificationReport) -> int | None:
        """The plan of ``report`` the shield takes, or ``None``."""
        ...
