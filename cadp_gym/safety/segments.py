r"""Plans as the env executes them: shaped segments, stops at ``a_max``, their dense samples.

A *plan* is an array of waypoints ``(K, 2, 7)`` (position and velocity at each), one decision
period ``dt`` apart, after a reference state ``(q0, v0)``; between two waypoints the env executes
the cubic Hermite segment (:func:`~cadp_gym.safety.timing.hermite_path`). The shield builds its
plans from two operations:

* shaping: the segment end ``(q1', v1)`` that follows a target ``q1`` from ``(q0, v0)`` within the
  speed limits (the norm ``v_lim``, per joint ``qd_max``) and ``a_max``, with
  :math:`q_1' = q_0 + (v_0 + v_1)\,dt / 2` so that the cubic has constant acceleration;
* stopping: the waypoints after ``(q, v)`` of a stop at ``a_max`` along the current path,
  :math:`\dot q(t) = \dot q_0 (1 - t / t_s)_+`, :math:`t_s = \lVert \dot q_0 \rVert_\infty / a_{max}`,
  clipped to the joint limits, the last waypoint at rest.

Both are compiled (numba) kernels; beside each is the numpy formula it stands for
(:func:`shape_segments_reference`, :func:`stop_segments_reference`), which the tests compare
with it bit for bit: the shield's decisions must not depend on which of the two ran.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel
from cadp_gym.safety.timing import hermite_path, resample

__all__ = [
    "dense_plans",
    "plan_from_waypoints",
    "shape",
    "shape_segments",
    "shape_segments_reference",
    "stop",
    "stop_segments",
    "stop_segments_reference",
]

FloatArray = NDArray[np.float64]
_KEEP = 1.0 - 1e-6  # shaped velocities stay strictly inside the limits: the next decision re-checks them


@numba.njit(cache=True)
def shape_segments(
    q0: FloatArray,  # (B, 7)
    v0: FloatArray,  # (B, 7)
    q1: FloatArray,  # (B, 7) the targets
    v_lim: FloatArray,  # (B,) the speed limit (norm) of each segment
    qd_max: FloatArray,  # (7,)
    a_max: float,
    dt: float,
) -> tuple[FloatArray, FloatArray]:
    """The shaped segment ends ``(q1', v1)``, ``(B, 7)`` each: :func:`shape_segments_reference`
    in its order of operations (the same bits)."""
    B = q0.shape[0]
    q_out, v_out = np.empty((B, 7)), np.empty((B, 7))
    keep = 1.0 - 1e-6
    a_keep = a_max * keep * dt
    vd, dv = np.empty(7), np.empty(7)
    for b in range(B):
        sq, kj = 0.0, -np.inf
        for j in range(7):
            vd[j] = (q1[b, j] - q0[b, j]) / dt
            sq += vd[j] * vd[j]  # numpy's norm of a row of 7: the same sequential sum
            kj = max(kj, abs(vd[j]) / (qd_max[j] * keep))
        k = max(max(math.sqrt(sq) / (v_lim[b] * keep), kj), 1.0)
        ka = -np.inf
        for j in range(7):
            dv[j] = vd[j] / k - v0[b, j]
            ka = max(ka, abs(dv[j]) / a_keep)
        ka = max(ka, 1.0)
        for j in range(7):
            v1 = v0[b, j] + dv[j] / ka
            v_out[b, j] = v1
            q_out[b, j] = q0[b, j] + 0.5 * (v0[b, j] + v1) * dt
    return q_out, v_out


def shape_segments_reference(
    q0: FloatArray, v0: FloatArray, q1: FloatArray, v_lim: FloatArray, qd_max: FloatArray, a_max: float, dt: float
) -> tuple[FloatArray, FloatArray]:
    r"""The numpy formula of :func:`shape_segments`: the desired velocity :math:`(q_1 - q_0)/dt`
    scaled into the limits (norm ``v_lim`` ``(B,)``, per joint ``qd_max`` ``(7,)``, both times
    ``1 - 1e-6``), reached from ``v0`` with at most ``a_max`` (infinity norm).

    Args:
        q0, v0, q1: ``(B, 7)`` start states and targets.
        v_lim: ``(B,)``; qd_max: ``(7,)``; a_max: rad/s^2; dt: the period (s).

    Returns:
        ``(q1', v1)``, ``(B, 7)`` each.
    """
    v_des = (q1 - q0) / dt
    k_joint = np.max(np.abs(v_des) / (qd_max * _KEEP), axis=1)
    k = np.maximum(np.maximum(np.linalg.norm(v_des, axis=1) / (v_lim * _KEEP), k_joint), 1.0)
    dv = v_des / k[:, None] - v0
    k_a = np.maximum(np.max(np.abs(dv), axis=1) / (a_max * _KEEP * dt), 1.0)
    v1 = v0 + dv / k_a[:, None]
    return q0 + 0.5 * (v0 + v1) * dt, v1


@numba.njit(cache=True)
def stop_segments(
    q: FloatArray,  # (B, 7)
    v: FloatArray,  # (B, 7)
    a_max: float,
    dt: float,
    q_min: FloatArray,
    q_max: FloatArray,
) -> tuple[FloatArray, NDArray[np.int64]]:
    """The stops of :func:`stop_segments_reference` in its order of operations (the same bits):
    waypoints ``(B, K, 2, 7)`` and counts ``(B,)``."""
    B = q.shape[0]
    t_stop = np.empty(B)
    n = np.empty(B, dtype=np.int64)
    K = 0
    for b in range(B):
        m = 0.0
        for j in range(7):
            m = max(m, abs(v[b, j]))
        t_stop[b] = m / a_max
        n[b] = max(1, math.ceil(t_stop[b] / dt)) + 1
        K = max(K, n[b])
    out = np.empty((B, K, 2, 7))
    for b in range(B):
        moving = t_stop[b] > 0
        ts = t_stop[b] if moving else 1.0
        cap = t_stop[b] if moving else 0.0
        for k in range(K):
            t = dt * (k + 1)
            tc = min(t, cap)
            s = tc - tc * tc / (2 * ts)
            f = min(max(1.0 - t / ts, 0.0), 1.0)
            for j in range(7):
                out[b, k, 0, j] = min(max(q[b, j] + v[b, j] * s, q_min[j]), q_max[j])
                out[b, k, 1, j] = v[b, j] * f if moving else 0.0
    return out, n


def stop_segments_reference(
    q: FloatArray, v: FloatArray, a_max: float, dt: float, q_min: FloatArray, q_max: FloatArray
) -> tuple[FloatArray, NDArray[np.intp]]:
    r"""The numpy formula of :func:`stop_segments`: each joint decelerates in proportion,
    :math:`\dot q(t) = \dot q_0 (1 - t / t_s)_+`, positions clipped to ``[q_min, q_max]``.

    Args:
        q, v: ``(B, 7)`` states; a_max: rad/s^2; dt: the period (s); q_min, q_max: ``(7,)``.

    Returns:
        Waypoints ``(B, K, 2, 7)`` and counts ``n`` ``(B,)``: stop ``b`` is ``[b, :n[b]]`` (its
        last waypoint at rest), ``K = max(n)``.
    """
    t_stop = np.max(np.abs(v), axis=1) / a_max
    n = np.maximum(1, np.ceil(t_stop / dt).astype(np.intp)) + 1
    t = dt * np.arange(1, int(n.max()) + 1)
    moving = t_stop > 0
    ts = np.where(moving, t_stop, 1.0)[:, None, None]
    tc = np.minimum(t[None, :, None], np.where(moving, t_stop, 0.0)[:, None, None])
    qs = np.clip(q[:, None] + v[:, None] * (tc - tc**2 / (2 * ts)), q_min, q_max)
    vs = v[:, None] * np.clip(1.0 - t[None, :, None] / ts, 0.0, 1.0)
    vs[~moving] = 0.0
    return np.stack([qs, vs], axis=2), n


def shape(
    q0: FloatArray, v0: FloatArray, q1: FloatArray, limits: SafetyLimits, dt: float
) -> tuple[FloatArray, FloatArray]:
    """The segment ends that follow the targets ``q1`` from ``(q0, v0)`` within ``limits``: the
    norm limit is the smaller speed-zone limit at the TCP of the two ends (``v_max`` outside
    every zone), then :func:`shape_segments`.

    Args:
        q0, v0, q1: ``(B, 7)``.
        limits: the plan's limits (``v_max``, ``qd_max``, ``a_max``, ``speed_zones``).
        dt: the decision period (s).

    Returns:
        ``(q1', v1)``, ``(B, 7)`` each.
    """
    B = len(q0)
    if limits.speed_zones:
        tcp = RobotModel.tcp(RobotModel.frames(np.concatenate([q0, q1])))
        v_lim = np.min(limits.speed_limit(tcp).reshape(2, B), axis=0)
    else:
        v_lim = np.full(B, limits.v_max)
    return shape_segments(
        np.ascontiguousarray(q0, np.float64),
        np.ascontiguousarray(v0, np.float64),
        np.ascontiguousarray(q1, np.float64),
        np.ascontiguousarray(v_lim, np.float64),
        limits.qd_max,
        float(limits.a_max),
        float(dt),
    )


def stop(q: FloatArray, v: FloatArray, limits: SafetyLimits, dt: float) -> tuple[FloatArray, NDArray[np.intp]]:
    """:func:`stop_segments` of the states ``(q, v)`` ``(B, 7)`` at ``limits.a_max``, within the
    joint limits: waypoints ``(B, K, 2, 7)`` and their counts ``(B,)``."""
    stops, n = stop_segments(
        np.ascontiguousarray(q, np.float64),
        np.ascontiguousarray(v, np.float64),
        float(limits.a_max),
        float(dt),
        limits.q_min,
        limits.q_max,
    )
    return stops, n.astype(np.intp)


def dense_plans(
    q0: FloatArray, v0: FloatArray, plans: list[FloatArray], lengths: NDArray[np.intp], dt: float, n: int
) -> FloatArray:
    """The executed references of ``plans`` from ``(q0, v0)``, sampled ``n`` times a period, in one
    padded batch.

    Args:
        q0, v0: ``(7,)`` the reference state the plans start from.
        plans: each ``(K_i, 2, 7)``.
        lengths: ``(B,)``, each ``>= K_i``: plan ``i`` is held at rest at its last waypoint up to
            ``lengths[i]`` waypoints, and after that up to ``max(lengths)`` by its last sample
            (every plan ends at rest, so the padding changes no barrier).
        dt: the decision period (s); n: samples per period.

    Returns:
        ``(B, 1 + max(lengths) n, 7)``.
    """
    K = int(lengths.max())
    stack = np.empty((2, len(plans), 1 + K, 7))  # positions, velocities
    stack[0, :, 0], stack[1, :, 0] = q0, v0
    for i, p in enumerate(plans):
        stack[:, i, 1 : 1 + len(p)] = p.transpose(1, 0, 2)
        stack[0, i, 1 + len(p) :], stack[1, i, 1 + len(p) :] = p[-1, 0], 0.0
    batch = hermite_path(stack[0], stack[1], dt, n)  # (B, 1 + K n, 7)
    for i, k in enumerate(lengths):  # the padding after the held plan: its last sample, exactly
        batch[i, 1 + k * n :] = batch[i, k * n]
    return batch


def plan_from_waypoints(q: FloatArray, dt_q: float, dt: float) -> FloatArray:
    """Waypoints ``(T, 7)`` ``dt_q`` apart, from the reference state (Algorithm 1's output), as a
    plan ``(T' - 1, 2, 7)`` at the period ``dt``: re-sampled, central-difference velocities, at
    rest at the end."""
    qs = resample(q, dt_q, dt) if abs(dt_q - dt) > 1e-12 else q
    v = np.gradient(qs, dt, axis=0)
    v[-1] = 0.0
    return np.stack([qs[1:], v[1:]], axis=1)
