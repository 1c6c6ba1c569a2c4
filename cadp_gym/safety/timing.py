r"""Algorithm 1, stage 4: uniform time scaling; and the braking trajectory that every fallback uses.

Stretching the period of a trajectory by :math:`k \ge 1` (same waypoints, :math:`dt' = k\,dt`)
scales its finite-difference velocities by :math:`1/k` and accelerations by :math:`1/k^2`. So

* velocity: :math:`k \ge \max_t \lVert \dot q_t \rVert / v_{max}(q_t)` (and per joint);
* acceleration: :math:`k \ge \sqrt{\max_t \lVert \ddot q_t \rVert_\infty / a_{max}}`. The paper's
  stage 4 writes :math:`dt \leftarrow dt \cdot a_{max} / \max \lVert A \rVert_\infty`, which
  *shortens* the period when the limit is exceeded and ignores the square; see
  ``docs/paper-notes.md``;
* torque: :math:`\tau(k) = g(q) + \frac{1}{k} D\dot q + \frac{1}{k^2}\left(M \ddot q +
  C(q, \dot q)\dot q\right)` is checked by bisection on :math:`k` (it cannot fall below the
  gravity torque, so a pose that gravity alone overloads is reported infeasible).

Waypoint 0 is the robot's state: when its measured velocity ``qd0`` is given it does not scale, and
the scale is computed from the other waypoints (the final verification still checks all of them).
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numpy.typing import NDArray

from cadp_gym.safety._jit import hermite_batch
from cadp_gym.safety.barriers import finite_differences
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel

__all__ = ["time_scale", "braking_trajectory", "hermite_path", "resample"]

FloatArray = NDArray[np.float64]


def _torque_ok(model: RobotModel, q: FloatArray, qd: FloatArray, qdd: FloatArray, tau_max: FloatArray) -> bool:
    tau = model.rnea(q, qd, qdd) + model.damping * qd
    return bool(np.all(np.abs(tau) <= tau_max))


def time_scale(
    model: RobotModel,
    limits: SafetyLimits,
    q: FloatArray,
    dt: float,
    qd0: FloatArray | None = None,
    v_lim: FloatArray | None = None,
    max_scale: float = 20.0,
) -> tuple[float, str]:
    """The smallest uniform stretch ``k >= 1`` of one trajectory ``q`` ``(T, 7)`` that meets the
    velocity, acceleration and torque limits, and what set it (``"none"``, ``"velocity"``,
    ``"acceleration"``, ``"torque"``); ``math.inf`` with the reason when no ``k <= max_scale``
    does. ``v_lim`` ``(T,)`` is the norm bound at each waypoint (default ``limits.v_max``)."""
    qd, qdd = finite_differences(q[None], dt, None if qd0 is None else qd0[None])
    qd, qdd = qd[0], qdd[0]
    first = 1 if qd0 is not None else 0
    vl = np.full(q.shape[0], limits.v_max) if v_lim is None else v_lim
    speed = np.linalg.norm(qd[first:], axis=1)
    k_vel = max(
        float(np.max(speed / vl[first:], initial=0.0)),
        float(np.max(np.abs(qd[first:]) / limits.qd_max, initial=0.0)),
    )
    k_acc = math.sqrt(float(np.max(np.abs(qdd[first:]), initial=0.0)) / limits.a_max)
    k = max(1.0, k_vel, k_acc)
    why = "none" if k == 1.0 else ("velocity" if k_vel >= k_acc else "acceleration")
    if k > max_scale:
        return math.inf, why
    tau_max = limits.tau_max
    if not _torque_ok(model, q[first:], qd[first:] / k, qdd[first:] / k**2, tau_max):
        if not _torque_ok(model, q[first:], np.zeros_like(qd[first:]), np.zeros_like(qd[first:]), tau_max):
            return math.inf, "torque"  # gravity alone exceeds the limit
        lo, hi = k, max_scale
        if not _torque_ok(model, q[first:], qd[first:] / hi, qdd[first:] / hi**2, tau_max):
            return math.inf, "torque"
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            if _torque_ok(model, q[first:], qd[first:] / mid, qdd[first:] / mid**2, tau_max):
                hi = mid
            else:
                lo = mid
        k, why = hi, "torque"
    return k, why


def braking_trajectory(
    q0: FloatArray, qd0: FloatArray, dt: float, n: int, a_max: float, q_min: FloatArray, q_max: FloatArray
) -> FloatArray:
    r"""Stop along the current path: ``n`` waypoints ``(n, 7)`` from ``q0`` with velocity ``qd0``.

    Every joint decelerates in proportion, :math:`\dot q(t) = \dot q_0 (1 - t / t_s)_+` with
    :math:`t_s = \lVert \dot q_0 \rVert_\infty / a_{max}`, so
    :math:`q(t) = q_0 + \dot q_0 (t - t^2 / (2 t_s))` until :math:`t_s` and constant after; clipped
    to the joint limits. It follows the direction the robot is already moving in, for the shortest
    stopping distance the acceleration limit allows.
    """
    t = dt * np.arange(n)[:, None]
    vmax = float(np.max(np.abs(qd0)))
    if vmax == 0.0:
        return np.repeat(q0[None], n, axis=0)
    ts = vmax / a_max
    tc = np.minimum(t, ts)
    q = q0 + qd0 * (tc - tc**2 / (2 * ts))
    return np.clip(q, q_min, q_max)


def resample(q: FloatArray, dt_from: float, dt_to: float) -> FloatArray:
    """Waypoints ``(T, 7)`` a period ``dt_from`` apart, re-sampled every ``dt_to`` along the same
    joint-space polyline (linear interpolation; the last waypoint is kept): ``(T', 7)``."""
    T = q.shape[0]
    duration = dt_from * (T - 1)
    n = max(1, math.ceil(duration / dt_to - 1e-9)) + 1 if T > 1 else 1
    s = np.minimum(np.arange(n) * dt_to, duration) / dt_from  # fractional waypoint index
    i = np.minimum(np.floor(s).astype(int), T - 2) if T > 1 else np.zeros(n, int)
    f = (s - i)[:, None]
    if T == 1:
        return q.copy()
    return (1 - f) * q[i] + f * q[i + 1]


def hermite_path(q: FloatArray, v: FloatArray, dt: float, n: int) -> FloatArray:
    r"""The piecewise-cubic reference through waypoints ``q`` ``(..., K, 7)`` with velocities ``v``
    ``(..., K, 7)``, ``dt`` apart, sampled ``n`` times a segment: ``(..., 1 + (K - 1) n, 7)``, from
    ``q[..., 0, :]`` to ``q[..., -1, :]`` (leading axes: a batch of paths). Segment ``k`` at
    :math:`s = j / n` is the cubic Hermite

    .. math::
        h_{00}(s) q_k + h_{10}(s)\,dt\,v_k + h_{01}(s) q_{k+1} + h_{11}(s)\,dt\,v_{k+1},

    the reference an FR3 env executes between two decisions."""
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    if q.ndim < 2 or q.shape != v.shape or q.shape[-2] < 1 or n < 1:
        raise ValueError(
            f"hermite_path: q and v must be equal (..., K, J) arrays and n >= 1, got {q.shape}, {v.shape}, {n}"
        )
    h00, h10, h01, h11 = _hermite_basis(int(n))
    lead, (K, J) = q.shape[:-2], q.shape[-2:]
    out = hermite_batch(
        np.ascontiguousarray(q.reshape(-1, K, J)),
        np.ascontiguousarray(v.reshape(-1, K, J)),
        h00,
        h10 * dt,  # numpy's association: (h10 dt) v
        h01,
        h11 * dt,
    )
    return out.reshape(*lead, 1 + (K - 1) * n, J)


@functools.lru_cache(maxsize=16)
def _hermite_basis(n: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """The cubic Hermite basis ``h00, h10, h01, h11`` at :math:`s = 1/n, ..., 1`, each ``(n,)``."""
    s = np.arange(1, n + 1) / n
    out = (2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2)
    for a in out:
        a.setflags(write=False)
    return out
