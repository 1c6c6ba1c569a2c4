r"""The shield's view of an observed scene: arrays for exact comparison and motion prediction.

:class:`ObservedScene` holds a scene's obstacles as arrays. Two observations are the same when
every name, type and number is equal bit for bit; a later observation *moved as predicted* when
each obstacle is where its constant velocity has taken it, :math:`p = p_s + v (t - t_s)` within
``1e-9`` m, with its type, pose, size and velocity as before. The shield keeps its verifier's
scene while the observations move as predicted, and rebuilds it otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cadp_gym.scene import Scene

__all__ = ["ObservedScene"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ObservedScene:
    """A scene as arrays, for exact comparison: names, types, positions ``(n, 3)``, the rest
    (quaternion, size, velocity) ``(n, 10)``, and the velocities ``(n, 3)`` (a view of the rest)."""

    names: tuple[str, ...]
    types: tuple[str, ...]
    pos: FloatArray
    rest: FloatArray
    vel: FloatArray

    @classmethod
    def of(cls, scene: Scene) -> ObservedScene:
        obs = scene.obstacles
        rest = np.array([[*o.quat, *o.size, *o.velocity] for o in obs], dtype=np.float64).reshape(-1, 10)
        return cls(
            tuple(o.name for o in obs),
            tuple(o.type for o in obs),
            np.array([o.pos for o in obs], dtype=np.float64).reshape(-1, 3),
            rest,
            rest[:, 7:10],
        )

    def same(self, other: ObservedScene) -> bool:
        """Whether ``other`` is this observation, bit for bit."""
        return (
            self.names == other.names
            and self.types == other.types
            and self.pos.tobytes() == other.pos.tobytes()
            and self.rest.tobytes() == other.rest.tobytes()
        )

    def moved_as_predicted(self, now: ObservedScene, elapsed: float) -> bool:
        """Whether ``now``, observed ``elapsed`` s after this one, has its obstacles where their
        constant velocities have taken them (within ``1e-9`` m), all else unchanged."""
        if now.names != self.names or now.types != self.types or not np.array_equal(now.rest, self.rest):
            return False
        predicted = self.pos + self.vel * elapsed
        return bool(np.all(np.abs(now.pos - predicted) <= 1e-9))
