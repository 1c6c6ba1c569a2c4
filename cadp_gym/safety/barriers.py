r"""The four barriers of Eq. 2 and their minimum (Eq. 6), batched over (batch, time): in numpy, and
for finite waypoints in one compiled pass (:func:`cadp_gym.safety._jit.barrier_pass`, tested equal).

A trajectory is ``T`` waypoints ``q`` ``(B, T, 7)`` a period ``dt`` apart; waypoint ``k`` is at time
``t0 + k dt``. Its velocities and accelerations are the finite differences that the env's chunk
reference uses (:func:`finite_differences`). :class:`Barriers` evaluates, for every waypoint,

* ``collision``: :math:`\mathrm{SDF}(q, t) - \delta_{safe}` with
  :math:`\mathrm{SDF}(q, t) = \min_{s, k} \left(d_k(c_s(q), t) - r_s\right)` over the cover's
  spheres ``s`` (centre :math:`c_s`, radius :math:`r_s`) and the obstacles ``k`` present at ``t``
  (and the table for the spheres above the base). The spheres contain the capsules, so while the
  robot is clear of an obstacle this never exceeds the capsules' true distance (sound) and falls
  short of it by at most the cover's margin (tight). It is negative whenever a capsule penetrates
  (a point inside the obstacle lies in some sphere); its value then is the deepest *sphere's*
  depth, which can be less than the capsules' penetration depth (a long link through an obstacle
  needs a longer push than any one of its spheres), so in penetration only its sign is exact;
* ``joint``, ``velocity``, ``torque``: see :mod:`cadp_gym.safety.limits`;

and the composite :math:`B = \min(B_{col}, B_{joint}, B_{vel}, B_{dyn})`. The units differ (m, rad,
rad^2/s^2, N^2 m^2): only the signs are compared across barriers.

Gradients (analytic) of the configuration barriers: :math:`\nabla_q B_{col} = J_s(q)^T
\nabla_p d_k(c_s)` at the closest (sphere, obstacle) pair, and :math:`\nabla_q B_{joint} = \pm e_j`
at the nearest limit. The torch twins in :mod:`cadp_gym.safety.torch_barriers` differentiate all
four barriers through the finite differences by autograd.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cadp_gym.robot import fr3
from cadp_gym.safety._jit import barrier_pass, closest_pairs, near_pairs
from cadp_gym.safety.field import TABLE, ObstacleField
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel

__all__ = [
    "BARRIER_NAMES",
    "Barriers",
    "BarrierValues",
    "CollisionPairs",
    "finite_differences",
    "joint_barrier",
    "NO_OBSTACLE",
    "torque_barrier",
    "velocity_barrier",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
BARRIER_NAMES = ("collision", "joint", "velocity", "torque")
NO_OBSTACLE = -2  # closest-obstacle index when nothing is in the scene


def finite_differences(
    q: FloatArray, dt: float | FloatArray, qd0: FloatArray | None = None
) -> tuple[FloatArray, FloatArray]:
    r"""Velocities and accelerations at the waypoints: ``q`` ``(B, T, 7)`` -> two ``(B, T, 7)``.

    ``dt`` is a scalar or one period per trajectory, ``(B,)``.

    Central differences inside, one-sided at the ends (``qd0`` ``(B, 7)``, when given, is the
    measured velocity at waypoint 0):

    .. math::
        \dot q_k = \frac{q_{k+1} - q_{k-1}}{2\,dt}, \qquad
        \ddot q_k = \frac{q_{k+1} - 2 q_k + q_{k-1}}{dt^2}, \qquad
        \ddot q_0 = \frac{\dot q_1 - \dot q_0}{dt}, \quad
        \ddot q_{T-1} = \frac{\dot q_{T-1} - \dot q_{T-2}}{dt}.

    ``T = 1``: zero velocity (or ``qd0``) and zero acceleration.
    """
    T = q.shape[1]
    dt = np.asarray(dt, dtype=np.float64).reshape(-1, 1)  # (B or 1, 1), broadcasts over (B, 7)
    dt3 = dt[:, :, None]
    qd = np.zeros_like(q)
    qdd = np.zeros_like(q)
    if T >= 2:
        qd[:, 1:-1] = (q[:, 2:] - q[:, :-2]) / (2 * dt3)
        qd[:, 0] = (q[:, 1] - q[:, 0]) / dt
        qd[:, -1] = (q[:, -1] - q[:, -2]) / dt
    if qd0 is not None:
        qd[:, 0] = qd0
    if T >= 3:
        qdd[:, 1:-1] = (q[:, 2:] - 2 * q[:, 1:-1] + q[:, :-2]) / dt3**2
    if T >= 2:
        qdd[:, 0] = (qd[:, 1] - qd[:, 0]) / dt
        qdd[:, -1] = (qd[:, -1] - qd[:, -2]) / dt
    return qd, qdd


def joint_barrier(q: FloatArray, limits: SafetyLimits) -> FloatArray:
    r""":math:`B_{joint} = \min_j \min(q_j - q^{min}_j, q^{max}_j - q_j) - m_q`: ``(..., 7)`` -> ``(...)``."""
    return np.minimum(q - limits.q_min, limits.q_max - q).min(axis=-1) - limits.joint_margin


def velocity_barrier(qd: FloatArray, limits: SafetyLimits, tcp: FloatArray | None = None) -> FloatArray:
    r""":math:`B_{vel} = \min(v_{max}(q)^2 - \lVert \dot q \rVert^2, \min_j (\dot q^{max 2}_j - \dot q_j^2))`:
    ``(..., 7)`` -> ``(...)``; ``tcp`` ``(..., 3)`` places the speed zones (ignored without any)."""
    v_lim = limits.speed_limit(tcp) if (limits.speed_zones and tcp is not None) else limits.v_max
    return np.minimum(v_lim**2 - (qd * qd).sum(axis=-1), (limits.qd_max**2 - qd**2).min(axis=-1))


def torque_barrier(tau: FloatArray, limits: SafetyLimits) -> FloatArray:
    r""":math:`B_{dyn} = \min_j (\tau^{max 2}_j - \tau_j^2)`: ``(..., 7)`` -> ``(...)``."""
    return (limits.tau_max**2 - tau**2).min(axis=-1)


@dataclass(frozen=True, eq=False)
class BarrierValues:
    """Barriers of ``B`` trajectories of ``T`` waypoints (waypoints before ``start``: ``+inf``).

    ``values``: name -> ``(B, T)``; ``sdf`` ``(B, T)`` the sphere-model distance (m);
    ``closest_sphere``, ``closest_obstacle`` ``(B, T)`` the pair that attains it (obstacle
    ``TABLE`` = -1 for the table, ``NO_OBSTACLE`` = -2 for none); ``qd``, ``qdd``, ``tau``
    ``(B, T, 7)``; ``finite`` ``(B, T)`` whether the waypoint was a finite number.
    """

    values: dict[str, FloatArray]
    sdf: FloatArray
    closest_sphere: IntArray
    closest_obstacle: IntArray
    qd: FloatArray
    qdd: FloatArray
    tau: FloatArray
    finite: NDArray[np.bool_]
    start: int

    @property
    def min_barrier(self) -> FloatArray:
        """Composite :math:`B = \\min_i B_i`, ``(B, T)``; ``-inf`` at non-finite waypoints."""
        b = np.minimum.reduce([self.values[n] for n in BARRIER_NAMES])
        return np.where(self.finite, b, -np.inf)


@dataclass(frozen=True, eq=False)
class CollisionPairs:
    """Linearisations of near (sphere, obstacle) pairs, one row each (``P`` rows).

    ``waypoint`` ``(P,)`` flat index into ``(B * T)``; ``distance`` ``(P,)`` the sphere's signed
    distance (m); ``gradient`` ``(P, 7)`` its gradient with respect to that waypoint's ``q``.
    """

    waypoint: IntArray
    sphere: IntArray
    obstacle: IntArray
    distance: FloatArray
    gradient: FloatArray


_STATIC_ARGS: dict[tuple[int, int], tuple[RobotModel, SafetyLimits, tuple[Any, ...], tuple[Any, ...]]] = {}


def _robot_and_limit_args(m: RobotModel, lim: SafetyLimits) -> tuple[tuple[Any, ...], tuple[Any, ...]]:
    """The robot's and the limits' arrays of the barrier pass, as :func:`_plain` copies: built once
    per (model, limits) pair (the wrapper builds a Barriers for every new scene, with the same
    model and limits; the entry holds both objects, so that their ids stay theirs)."""
    key = (id(m), id(lim))
    hit = _STATIC_ARGS.get(key)
    if hit is not None and hit[0] is m and hit[1] is lim:
        return hit[2], hit[3]
    zones = lim.speed_zones
    arrays = (m.cover.link, m.cover.centers, m.cover.radii, m.table_spheres, *m.kinematics_arrays())
    robot = tuple(_plain(x) for x in (*arrays, *m.dynamics_arrays(), m.damping))
    limits = tuple(
        _plain(x)
        for x in (
            lim.q_min,
            lim.q_max,
            float(lim.joint_margin),
            float(lim.v_max),
            lim.qd_max,
            lim.tau_max,
            float(lim.delta_safe),
            np.array([z.center for z in zones], dtype=np.float64).reshape(-1, 3),
            np.array([z.half_extents for z in zones], dtype=np.float64).reshape(-1, 3),
            np.array([z.v_max for z in zones], dtype=np.float64),
            float(fr3.FLANGE_D + fr3.TCP_OFFSET),
        )
    )
    if len(_STATIC_ARGS) > 32:
        _STATIC_ARGS.clear()
    _STATIC_ARGS[key] = (m, lim, robot, limits)
    return robot, limits


def _plain(x: Any) -> Any:
    """``x`` as a fresh C-ordered writable array (int64 for integers, float64 for other
    numbers, bool kept); scalars as they are."""
    if isinstance(x, float):
        return x
    a = np.asarray(x)
    dtype = np.bool_ if a.dtype == np.bool_ else (np.int64 if np.issubdtype(a.dtype, np.integer) else np.float64)
    return np.array(a, dtype=dtype, order="C", copy=True)


class Barriers:
    """Evaluate the barriers of :mod:`cadp_gym.safety.limits` for a robot model in a scene."""

    def __init__(self, model: RobotModel, field: ObstacleField, limits: SafetyLimits) -> None:
        self.model = model
        self.field = field
        self.limits = limits
        self._pass_args: tuple[Any, ...] | None = None
        self._near_args: tuple[Any, ...] | None = None
        self._field_cache: tuple[Any, ...] | None = None
        # evaluate finite waypoints by the compiled pass (False: the numpy reference)
        self.compiled = True

    def _compiled_args(self) -> tuple[Any, ...]:
        """The model, scene and limit arrays of :func:`~cadp_gym.safety._jit.barrier_pass` (built
        once: a Barriers' model, field and limits do not change)."""
        if self._pass_args is None:
            robot, limits = _robot_and_limit_args(self.model, self.limits)
            self._pass_args = (*robot[:4], *self._field_args(), *robot[4:], *limits)
        return self._pass_args

    def _field_args(self) -> tuple[Any, ...]:
        """The table height (``nan``: none, or not checked) and the obstacle field's arrays of the
        compiled passes, as fresh, writable, C-ordered copies of one dtype each (numba compiles one
        specialisation per combination of array layouts and flags); built once."""
        if self._field_cache is None:
            f, lim = self.field, self.limits
            h = f.table_height if (f.table_height is not None and lim.check_table) else math.nan
            field = (f.kinds, f.pos, f.vel, f.rot, f.sizes, f.appear, f.radius, f.reach)
            self._field_cache = (float(h), *(_plain(x) for x in field))
        return self._field_cache

    # ------------------------------------------------------------------ distances
    def sphere_distances(self, centers: FloatArray, times: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Signed distances of the spheres: ``centers`` (N, S, 3), ``times`` (N,) ->
        obstacles ``(N, S, n)`` and table ``(N, S)`` (``+inf`` where not checked)."""
        n_pts, s = centers.shape[:2]
        r = self.model.cover.radii
        d_obs = self.field.signed_distances(centers.reshape(-1, 3), np.repeat(times, s))
        d_obs = d_obs.reshape(n_pts, s, self.field.n)
        d_obs -= r[None, :, None]
        d_tab = np.full((n_pts, s), np.inf)
        h = self.field.table_height
        if h is not None and self.limits.check_table:
            m = self.model.table_spheres
            d_tab[:, m] = centers[:, m, 2] - r[m] - h
        return d_obs, d_tab

    def sdf(self, q: ArrayLike, times: ArrayLike | float = 0.0) -> tuple[FloatArray, IntArray, IntArray]:
        """``SDF(q, t)`` of configurations ``(N, 7)`` at ``times`` (N,) -> value ``(N,)``, closest
        sphere ``(N,)`` and obstacle ``(N,)`` (``TABLE``, or ``NO_OBSTACLE`` if there is none)."""
        q = np.asarray(q, dtype=np.float64).reshape(-1, 7)
        t = np.broadcast_to(np.asarray(times, dtype=np.float64), (q.shape[0],))
        centers = self.model.sphere_centers(self.model.frames(q))
        return self.closest(centers, t)

    def closest(self, centers: FloatArray, times: FloatArray) -> tuple[FloatArray, IntArray, IntArray]:
        """``SDF`` of sphere centres ``(N, S, 3)`` at ``times`` ``(N,)``: value, closest sphere and
        obstacle ``(N,)``, by the compiled loop of :mod:`cadp_gym.safety._jit` (equal to
        ``_closest(*sphere_distances(...))``, the numpy reference kept for the tests, without its
        ``(N, S, n)`` temporaries)."""
        f = self.field
        h = f.table_height if (f.table_height is not None and self.limits.check_table) else math.nan
        value, sphere, obstacle = closest_pairs(
            np.ascontiguousarray(centers),
            np.ascontiguousarray(times, dtype=np.float64),
            self.model.cover.radii,
            self.model.table_spheres,
            float(h),
            f.kinds.astype(np.int64),
            f.pos,
            f.vel,
            f.rot,
            f.sizes,
            f.appear,
            f.radius,
            f.reach,
        )
        return value, sphere.astype(np.intp), obstacle.astype(np.intp)

    @staticmethod
    def _closest(d_obs: FloatArray, d_tab: FloatArray) -> tuple[FloatArray, IntArray, IntArray]:
        n_pts, _, k = d_obs.shape
        both = np.concatenate([d_obs, d_tab[:, :, None]], axis=2).reshape(n_pts, -1)  # (N, S*(n+1))
        flat = np.argmin(both, axis=1)
        value = both[np.arange(n_pts), flat]
        sphere, col = np.divmod(flat, k + 1)
        obstacle = np.where(col == k, TABLE, col)
        obstacle = np.where(np.isinf(value), NO_OBSTACLE, obstacle)
        return value, sphere.astype(np.intp), obstacle.astype(np.intp)

    # ------------------------------------------------------------------ all barriers
    def evaluate(
        self,
        q: FloatArray,
        dt: float | FloatArray,
        t0: float = 0.0,
        qd0: FloatArray | None = None,
        start: int = 0,
    ) -> BarrierValues:
        """All barriers of ``q`` ``(B, T, 7)`` with period ``dt`` (scalar or ``(B,)``); finite
        differences over the whole trajectory, barriers from waypoint ``start`` on."""
        finite = np.all(np.isfinite(q), axis=2)  # (B, T)
        if finite.all() and self.compiled:
            return self._evaluate_compiled(q, dt, t0, qd0, start, finite)
        return self._evaluate_numpy(q, dt, t0, qd0, start, finite)

    def _evaluate_numpy(
        self,
        q: FloatArray,
        dt: float | FloatArray,
        t0: float,
        qd0: FloatArray | None,
        start: int,
        finite: NDArray[np.bool_],
    ) -> BarrierValues:
        """:meth:`evaluate` in numpy: the reference of the compiled pass, and the path of
        non-finite waypoints (zeroed for the arithmetic, then marked ``-inf``)."""
        lim, model = self.limits, self.model
        b, T, _ = q.shape
        qs = np.where(finite[:, :, None], q, 0.0) if not finite.all() else q
        qd, qdd = finite_differences(qs, dt, qd0)
        sl = slice(start, T)
        n_t = T - start
        dtb = np.broadcast_to(np.asarray(dt, dtype=np.float64).reshape(-1), (b,))
        times = (t0 + dtb[:, None] * np.arange(start, T)[None, :]).reshape(-1)  # (B * (T - start),)
        qq = qs[:, sl].reshape(-1, 7)
        frames = model.frames(qq)  # (N, 8, 4, 4)
        centers = model.sphere_centers(frames)  # (N, S, 3)
        sdf, sphere, obstacle = self.closest(centers, times)
        joint = joint_barrier(qq, lim)
        v = qd[:, sl].reshape(-1, 7)
        a = qdd[:, sl].reshape(-1, 7)
        vel = velocity_barrier(v, lim, model.tcp(frames) if lim.speed_zones else None)
        tau = model.rnea(qq, v, a, frames=frames) + model.damping * v
        trq = torque_barrier(tau, lim)

        def full(x: NDArray[Any], fill: float) -> NDArray[Any]:
            if start == 0:  # every waypoint checked: the values as they are (each a fresh array)
                return x.reshape(b, T, *x.shape[1:])
            out = np.full((b, T, *x.shape[1:]), fill, dtype=x.dtype)
            out[:, sl] = x.reshape(b, n_t, *x.shape[1:])
            return out

        values = {
            "collision": full(sdf - lim.delta_safe, np.inf),
            "joint": full(joint, np.inf),
            "velocity": full(vel, np.inf),
            "torque": full(trq, np.inf),
        }
        if not finite.all():
            for name in BARRIER_NAMES:
                values[name][~finite] = -np.inf
        return BarrierValues(
            values=values,
            sdf=full(sdf, np.inf),
            closest_sphere=full(sphere, -1),
            closest_obstacle=full(obstacle, NO_OBSTACLE),
            qd=qd,
            qdd=qdd,
            tau=full(tau, 0.0),
            finite=finite,
            start=start,
        )

    def _evaluate_compiled(
        self,
        q: FloatArray,
        dt: float | FloatArray,
        t0: float,
        qd0: FloatArray | None,
        start: int,
        finite: NDArray[np.bool_],
    ) -> BarrierValues:
        """:meth:`evaluate` of finite waypoints by one compiled pass (the numpy path above is the
        reference it is tested against, and handles non-finite waypoints)."""
        b = q.shape[0]
        # every array C-ordered and writable (one compiled specialisation)
        dtb = np.array(np.broadcast_to(np.asarray(dt, dtype=np.float64).reshape(-1), (b,)), order="C")
        v0 = np.zeros((b, 7)) if qd0 is None else np.array(np.broadcast_to(qd0, (b, 7)), dtype=np.float64, order="C")
        col, joint, vel, trq, sdf, sphere, obstacle, qd, qdd, tau = barrier_pass(
            np.require(q, np.float64, ["C", "W"]),
            dtb,
            v0,
            qd0 is not None,
            int(start),
            float(t0),
            *self._compiled_args(),
        )
        return BarrierValues(
            values={"collision": col, "joint": joint, "velocity": vel, "torque": trq},
            sdf=sdf,
            closest_sphere=sphere.astype(np.intp),
            closest_obstacle=obstacle.astype(np.intp),
            qd=qd,
            qdd=qdd,
            tau=tau,
            finite=finite,
            start=start,
        )

    # ------------------------------------------------------------------ gradients
    def collision_gradient(self, q: ArrayLike, times: ArrayLike | float = 0.0) -> tuple[FloatArray, FloatArray]:
        """``B_col`` and its gradient at configurations ``(N, 7)``: ``(N,)``, ``(N, 7)``.

        The gradient is that of the closest pair (a subgradient where two pairs tie); zero when
        nothing is in the scene."""
        q = np.asarray(q, dtype=np.float64).reshape(-1, 7)
        t = np.broadcast_to(np.asarray(times, dtype=np.float64), (q.shape[0],))
        frames = self.model.frames(q)
        centers = self.model.sphere_centers(frames)
        value, sphere, obstacle = self.closest(centers, t)
        grad = np.zeros_like(q)
        ok = obstacle != NO_OBSTACLE
        if np.any(ok):
            idx = np.flatnonzero(ok)
            grad[idx] = self._pair_gradients(frames[idx], centers[idx, sphere[idx]], t[idx], sphere[idx], obstacle[idx])
        return value - self.limits.delta_safe, grad

    def _pair_gradients(
        self, frames: FloatArray, points: FloatArray, times: FloatArray, sphere: IntArray, obstacle: IntArray
    ) -> FloatArray:
        n = self.field.gradients(points, times, obstacle)  # (P, 3)
        J = self.model.point_jacobians(frames, points, sphere)  # (P, 3, 7)
        return np.einsum("pi,pij->pj", n, J)

    def joint_gradient(self, q: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """``B_joint`` and its gradient: ``(N, 7)`` -> ``(N,)``, ``(N, 7)`` (``+-e_j`` at the
        nearest limit)."""
        q = np.asarray(q, dtype=np.float64).reshape(-1, 7)
        lim = self.limits
        lo, hi = q - lim.q_min, lim.q_max - q
        m = np.minimum(lo, hi)
        j = np.argmin(m, axis=1)
        rows = np.arange(q.shape[0])
        grad = np.zeros_like(q)
        grad[rows, j] = np.where(lo[rows, j] <= hi[rows, j], 1.0, -1.0)
        return m[rows, j] - lim.joint_margin, grad

    def collision_pairs(self, q: FloatArray, times: FloatArray, cutoff: float, per_waypoint: int) -> CollisionPairs:
        """The up to ``per_waypoint`` closest (sphere, obstacle-or-table) pairs of each
        configuration ``(N, 7)`` at ``times`` ``(N,)`` whose distance is below ``cutoff`` (m),
        linearised: per configuration, closest first, by one compiled pass
        (:func:`cadp_gym.safety._jit.near_pairs`; finite ``q``) or by
        :meth:`collision_pairs_reference`, of which it is the same set (tested)."""
        q = np.asarray(q, dtype=np.float64).reshape(-1, 7)
        if not (self.compiled and np.all(np.isfinite(q))):
            return self.collision_pairs_reference(q, times, cutoff, per_waypoint)
        if self._near_args is None:
            robot, _ = _robot_and_limit_args(self.model, self.limits)
            h, *field = self._field_args()
            self._near_args = (*robot[:4], h, _plain(self.model.chain), *field, *robot[4:8])
        t = np.ascontiguousarray(np.broadcast_to(np.asarray(times, dtype=np.float64), (q.shape[0],)))
        wp, sphere, obstacle, dist, grad = near_pairs(
            np.ascontiguousarray(q), t, float(cutoff), int(per_waypoint), *self._near_args
        )
        return CollisionPairs(wp.astype(np.intp), sphere.astype(np.intp), obstacle.astype(np.intp), dist, grad)

    def collision_pairs_reference(
        self, q: FloatArray, times: FloatArray, cutoff: float, per_waypoint: int
    ) -> CollisionPairs:
        """:meth:`collision_pairs` in numpy (the reference of the compiled pass; the pairs of one
        configuration in no particular order)."""
        frames = self.model.frames(q)
        centers = self.model.sphere_centers(frames)
        d_obs, d_tab = self.sphere_distances(centers, times)
        n_pts, _, k = d_obs.shape
        both = np.concatenate([d_obs, d_tab[:, :, None]], axis=2).reshape(n_pts, -1)
        m = min(per_waypoint, both.shape[1])
        part = np.argpartition(both, m - 1, axis=1)[:, :m] if m < both.shape[1] else np.tile(np.arange(m), (n_pts, 1))
        dist = np.take_along_axis(both, part, axis=1)
        keep = dist < cutoff
        wp = np.nonzero(keep)[0]
        flat = part[keep]
        sphere, col = np.divmod(flat, k + 1)
        obstacle = np.where(col == k, TABLE, col).astype(np.intp)
        grad = self._pair_gradients(frames[wp], centers[wp, sphere], times[wp], sphere, obstacle)
        return CollisionPairs(wp.astype(np.intp), sphere.astype(np.intp), obstacle, dist[keep], grad)
