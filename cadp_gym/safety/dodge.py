r"""The dodge: out of a predicted collision, when the committed stop of the shield became unsafe.

From the reference state :math:`(q_0, v_0)` the dodge cruises for 1-12 decisions, then stops,
along one of ``1 + 2 N`` joint-space directions: the collision barrier's gradient :math:`g` at the
committed plan's first violated sample, and ``N = 12 + 14`` unit directions :math:`r_i`: 12 fixed
quasi-random ones and the 14 tool directions of a cube's axes and diagonals mapped to the joints
by damped least squares at :math:`q_0`, each as :math:`r_i` and blended :math:`g + r_i` (running
straight ahead of an obstacle that keeps coming is often not enough; stepping out of its path
is, and near the tool, between two obstacles, only a few directions do). Each cruise length is one
batched verification of every direction; the first safe plan (shortest cruise, :math:`g` first)
wins. If none is safe, the best effort is the plan whose first predicted collision comes latest
among those that keep every other barrier.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from cadp_gym.robot.kinematics import damped_least_squares, tcp_jacobian
from cadp_gym.safety import segments
from cadp_gym.safety.shield_ops import ShieldOps
from cadp_gym.safety.timing import hermite_path

__all__ = ["CRUISES", "JOINT_DIRECTIONS", "TOOL_DIRECTIONS", "Dodge", "dodge", "dodge_directions"]

FloatArray = NDArray[np.float64]

# 12 unit vectors in joint space, spread by a seeded draw (deterministic: the same state always
# gets the same dodge).
JOINT_DIRECTIONS: FloatArray = np.random.default_rng(7).normal(size=(12, 7))
JOINT_DIRECTIONS /= np.linalg.norm(JOINT_DIRECTIONS, axis=1, keepdims=True)
# 14 tool directions (the 6 axes and the 8 diagonals of a cube): near the tool is where the
# obstacles come.
TOOL_DIRECTIONS: FloatArray = np.array(
    [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
    + [[x, y, z] for x in (1, -1) for y in (1, -1) for z in (1, -1)],
    dtype=np.float64,
)
TOOL_DIRECTIONS /= np.linalg.norm(TOOL_DIRECTIONS, axis=1, keepdims=True)
CRUISES = (1, 2, 3, 5, 8, 12)  # decisions of cruise before the stop
_DAMPING = 0.05  # damped least squares of the tool directions


class Dodge(NamedTuple):
    """A dodge: ``plan`` ``(K, 2, 7)``, its smallest barrier, and its first predicted contact
    (s; ``inf`` when it verified)."""

    plan: FloatArray
    min_barrier: float
    contact_time: float


def dodge_directions(q0: FloatArray, gradient: FloatArray | None) -> FloatArray:
    """The dodge's unit directions ``(N_d, 7)`` at ``q0`` ``(7,)``: the collision gradient ``(7,)``
    (if given and not zero), then each of the joint and tool directions, each followed by its
    blend with the gradient."""
    norm = float(np.linalg.norm(gradient)) if gradient is not None else 0.0
    dirs = [gradient / norm] if gradient is not None and norm > 1e-9 else []
    J = tcp_jacobian(q0)  # (3, 7)
    tool = damped_least_squares(J, TOOL_DIRECTIONS.T, _DAMPING).T  # (14, 7)
    tool /= np.maximum(np.linalg.norm(tool, axis=1, keepdims=True), 1e-12)
    for r in (*JOINT_DIRECTIONS, *tool):
        dirs.append(r)
        if norm > 1e-9:
            blend = dirs[0] + r
            dirs.append(blend / max(float(np.linalg.norm(blend)), 1e-12))
    return np.stack(dirs)


def dodge(shield: ShieldOps, q0: FloatArray, v0: FloatArray, plan: FloatArray, collision: FloatArray) -> Dodge | None:
    """The dodge (module docstring) from the reference state ``(q0, v0)`` ``(7,)`` out of the
    collision that ``plan`` ``(K, 2, 7)`` runs into.

    Args:
        shield: verifies the dodges (its limits, period, held rest and verifier).
        collision: ``plan``'s collision barrier at its dense samples, as
            :meth:`Shield.verify_plans` gave it.

    Returns:
        The first verified dodge (``contact_time = inf``), else the best effort, or None (no
        violated sample, or no plan that keeps the other barriers).
    """
    dt, n, lim = shield.config.dt, shield.config.substeps, shield.limits
    held = shield.held(plan)
    dense = hermite_path(np.concatenate([q0[None], held[:, 0]]), np.concatenate([v0[None], held[:, 1]]), dt, n)
    bad = np.flatnonzero(collision < 0)
    if bad.size == 0:
        return None
    k = int(bad[0])
    t = shield.verifier.t0 + k * dt / n  # the scene's time of sample k
    _, g = shield.barriers.collision_gradient(dense[k : k + 1], np.array([t]))
    D = dodge_directions(q0, g[0])  # (N_d, 7)
    qa, va = np.repeat(q0[None], len(D), axis=0), np.repeat(v0[None], len(D), axis=0)
    heads: list[FloatArray] = []
    best: tuple[FloatArray, float, float] | None = None  # (plan, contact time, min barrier)
    for n_cruise in CRUISES:  # each cruise extends the previous one
        while len(heads) < n_cruise:
            qa, va = segments.shape(qa, va, qa + D * lim.v_max * dt, lim, dt)
            heads.append(np.stack([qa, va], axis=1))
        cruise = np.stack(heads, axis=1)  # (N_d, n_cruise, 2, 7)
        stops, m = segments.stop(qa, va, lim, dt)
        moving = np.any(va != 0, axis=1)
        alts = [np.concatenate([cruise[i], stops[i, : m[i]]]) if moving[i] else cruise[i] for i in range(len(D))]
        rep = shield.verify_plans(q0, v0, alts)
        b = rep.min_barrier.min(axis=1)  # (N_d,)
        safe = np.flatnonzero(rep.safe)
        if safe.size:
            i = int(safe[0])
            return Dodge(alts[i], float(b[i]), math.inf)
        score = shield.contact_scores(rep)
        i = int(np.argmax(score))
        if math.isfinite(score[i]) and (best is None or score[i] > best[1]):
            best = (alts[i], float(score[i]), float(b[i]))
    return None if best is None else Dodge(best[0], best[2], best[1])
