"""The observation codec: a :class:`~cadp_gym.scene.Scene` <-> obstacle rows and their mask.

An FR3 env's observation shows the obstacles present now as a padded array ``obstacles``
``(N, 17)`` with a mask ``obstacle_mask`` ``(N,)``; row ``k`` is slot ``k`` of the scene:

=========  ======================================================
columns    meaning
=========  ======================================================
0:4        one-hot type, in the order of ``OBSTACLE_TYPES``
4:7        position at the observation's time (m)
7:11       orientation, unit quaternion ``wxyz``
11:14      size (the type's meaning, :class:`~cadp_gym.scene.Obstacle`)
14:17      velocity (m/s)
=========  ======================================================

The env writes the rows with :func:`obstacle_rows`; everyone who reads them (the safety wrapper,
the policies) builds the scene they show with :func:`scene_from_rows` or
:func:`scene_from_observation`, and knows nothing of an obstacle that is not shown.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cadp_gym.scene.primitives import OBSTACLE_TYPES, Obstacle, Scene

__all__ = ["OBSTACLE_FEATURES", "ROW_POSITION", "obstacle_rows", "scene_from_observation", "scene_from_rows"]

OBSTACLE_FEATURES: Final[int] = 17
_TYPE, _POS, _QUAT, _SIZE, _VEL = slice(0, 4), slice(4, 7), slice(7, 11), slice(11, 14), slice(14, 17)
ROW_POSITION: Final[slice] = _POS  # a row's position (m), for code that perturbs the rows it does not decode


def obstacle_rows(scene: Scene, t: float, present: ArrayLike, n: int) -> tuple[NDArray[np.float64], NDArray[np.int8]]:
    """The rows of the obstacles of ``scene`` present at time ``t``.

    Args:
        scene: at most ``n`` obstacles; slot ``k`` is ``scene.obstacles[k]``.
        t: the time (s) at which positions are taken.
        present: ``(n,)`` bool, which slots are shown (the env's appearances).
        n: the number of slots.

    Returns:
        ``rows`` ``(n, 17)`` (zeros where not present) and ``mask`` ``(n,)`` int8.
    """
    mask = np.asarray(present, dtype=bool)
    rows = np.zeros((n, OBSTACLE_FEATURES))
    for k, ob in enumerate(scene.obstacles):
        if not mask[k]:
            continue
        rows[k, OBSTACLE_TYPES.index(ob.type)] = 1.0
        rows[k, _POS] = ob.position_at(t)
        rows[k, _QUAT] = ob.quat
        rows[k, _SIZE] = ob.size
        rows[k, _VEL] = ob.velocity
    return rows, mask.astype(np.int8)


def scene_from_rows(rows: ArrayLike, mask: ArrayLike, table_height: float | None) -> Scene:
    """The obstacles that ``rows`` ``(N, 17)`` show where ``mask`` ``(N,)`` is set, posed at the
    rows' time (``t = 0`` of the returned scene) with their velocities; obstacle ``k`` is named
    ``"obstacle<k>"`` after its slot. ``table_height``: the env's (not in the rows)."""
    r = np.asarray(rows)
    obstacles = []
    for k in np.flatnonzero(np.asarray(mask)):
        row = r[k]
        kind = OBSTACLE_TYPES[int(np.argmax(row[_TYPE]))]
        obstacles.append(Obstacle(kind, row[_POS], row[_SIZE], row[_QUAT], row[_VEL], name=f"obstacle{k}"))
    return Scene(obstacles, table_height=table_height)


def scene_from_observation(obs: Mapping[str, Any], table_height: float | None) -> Scene:
    """:func:`scene_from_rows` of an observation's ``obstacles`` and ``obstacle_mask``."""
    return scene_from_rows(obs["obstacles"], obs["obstacle_mask"], table_height)
