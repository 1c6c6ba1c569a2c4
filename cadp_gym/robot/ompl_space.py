"""OMPL in the FR3's joint space: the problem set-up and the path read-out that every planner of
the project shares (the expert planner, :mod:`policies.expert.planner`; the wrapper's planned
detour, :mod:`cadp_gym.safety.detour_search`).

OMPL's Python bindings come with the ``expert`` extra and are imported when a function here is
first called. The callers seed OMPL's generator (``ompl.util.RNG.setSeed``) before
:func:`joint_space_setup`, and pick and run the planner on the returned ``SimpleSetup``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["joint_space_setup", "solution_path"]

FloatArray = NDArray[np.float64]


def joint_space_setup(
    lo: FloatArray,
    hi: FloatArray,
    valid: Callable[[FloatArray], bool],
    resolution: float,
    q_start: FloatArray,
    q_goal: FloatArray,
) -> Any:
    """An ``ompl.geometric.SimpleSetup`` over the joint box ``[lo, hi]`` (``(7,)`` each), states
    valid where ``valid(q)`` (``q`` ``(7,)``; an exception it raises makes the state invalid,
    never crosses into C++), checked every ``resolution`` of the box's extent along a motion, from
    ``q_start`` to ``q_goal`` (``(7,)`` each)."""
    from ompl import base as ob
    from ompl import geometric as og

    space = ob.RealVectorStateSpace(7)
    bounds = ob.RealVectorBounds(7)
    for i in range(7):
        bounds.setLow(i, float(lo[i]))
        bounds.setHigh(i, float(hi[i]))
    space.setBounds(bounds)
    ss = og.SimpleSetup(space)

    def is_valid(state: Any) -> bool:
        try:
            return bool(valid(np.array([state[i] for i in range(7)])))
        except Exception:  # an exception must not cross into C++: treat the state as invalid
            return False

    ss.setStateValidityChecker(is_valid)
    ss.getSpaceInformation().setStateValidityCheckingResolution(resolution)
    start, goal = space.allocState(), space.allocState()
    for i in range(7):
        start[i] = float(q_start[i])
        goal[i] = float(q_goal[i])
    ss.setStartAndGoalStates(start, goal)
    return ss


def solution_path(ss: Any, q_start: FloatArray, q_goal: FloatArray) -> FloatArray | None:
    """The solution path of ``ss`` as ``(K, 7)``, or None where it does not join ``q_start`` and
    ``q_goal`` (within 1e-6 rad; seen with OMPL 2.0.1's AORRTC, which returned ``[goal, goal]``):
    never trust a path that does not."""
    p = ss.getSolutionPath()
    path = np.array([[p.getState(k)[i] for i in range(7)] for k in range(p.getStateCount())])
    if len(path) < 2 or not (np.allclose(path[0], q_start, atol=1e-6) and np.allclose(path[-1], q_goal, atol=1e-6)):
        return None
    return path
