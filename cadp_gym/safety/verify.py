r"""Algorithm 1: verify trajectories against all barriers at once, and enforce them when unsafe.

``verify`` is stages 1-2 (all barriers, then the unsafe waypoints); ``enforce`` adds stage 3 (the
projection of :mod:`cadp_gym.safety.projection`, re-linearised until the configuration barriers
hold) and stage 4 (the time scaling of :mod:`cadp_gym.safety.timing`), then verifies its own output:
a result is ``ok`` only if that final verification passes. When it does not, ``ok`` is False, the
reason is given, and ``fallback`` holds a braking trajectory from the start state (verified too).

:class:`Verifier` holds what both verifiers share (input checks, the report, stage 4, the fallback);
:class:`BatchVerifier` evaluates the barriers of all waypoints of all trajectories in one vectorised
pass and projects in one sparse QP; :class:`cadp_gym.safety.sequential.SequentialVerifier` is the
one-waypoint-at-a-time reference.
"""

from __future__ import annotations

import abc
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import cached_property, partial

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cadp_gym.safety._jit import report_reductions
from cadp_gym.safety.barriers import BARRIER_NAMES, Barriers, BarrierValues
from cadp_gym.safety.field import TABLE, ObstacleField
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel
from cadp_gym.safety.projection import ProjectionSettings, build_projection_qp, solve_projection
from cadp_gym.safety.timing import braking_trajectory, time_scale
from cadp_gym.scene import Scene

__all__ = ["Verifier", "BatchVerifier", "VerificationReport", "EnforceResult", "PathProjection"]

FloatArray = NDArray[np.float64]
# The period given to the barriers of a path without time (project_paths): every point then sits at
# (about) the same instant of a moving scene; only the configuration barriers are read.
_NO_TIME = 1e-9
_UNITS = {"collision": "m", "joint": "rad", "velocity": "rad^2/s^2", "torque": "N^2 m^2"}


@dataclass(frozen=True, eq=False)
class VerificationReport:
    """The outcome of :meth:`Verifier.verify` for ``B`` trajectories of ``T`` waypoints.

    Attributes:
        safe: ``(B,)`` every barrier >= 0 at every checked waypoint, and all waypoints finite.
        barriers: name -> ``(B, T)`` (``collision`` m, ``joint`` rad, ``velocity`` rad^2/s^2,
            ``torque`` N^2 m^2); ``+inf`` before ``start``, ``-inf`` at non-finite waypoints.
        min_barrier: ``(B, T)`` the composite ``B = min_i B_i`` (Eq. 6).
        unsafe: ``(B, T)`` the unsafe waypoints (stage 2).
        first_violation: ``(B,)`` index of the first unsafe waypoint, or -1.
        reasons: one tuple of messages per trajectory (empty when safe); written on first access
            (the wrapper's hot loop only needs ``safe`` and the barriers).
        max_acceleration: ``(B,)`` largest ``|qdd|_inf`` from ``start`` on (rad/s^2).
        dt: ``(B,)`` the waypoint periods verified (s).
        start: first waypoint checked.
        elapsed_ms: wall time of the call.
        details: the raw :class:`~cadp_gym.safety.barriers.BarrierValues`.
    """

    safe: NDArray[np.bool_]
    barriers: dict[str, FloatArray]
    min_barrier: FloatArray
    unsafe: NDArray[np.bool_]
    first_violation: NDArray[np.intp]
    max_acceleration: FloatArray
    dt: FloatArray
    start: int
    elapsed_ms: float
    details: BarrierValues = field(repr=False)
    _explain: Callable[[int], tuple[str, ...]] = field(repr=False)

    @cached_property
    def reasons(self) -> tuple[tuple[str, ...], ...]:
        """Per trajectory, what is unsafe where (empty tuples for the safe ones)."""
        return tuple(self._explain(b) for b in range(len(self.safe)))

    @property
    def all_safe(self) -> bool:
        """Whether every trajectory is safe."""
        return bool(np.all(self.safe))


@dataclass(frozen=True, eq=False)
class EnforceResult:
    """The outcome of :meth:`Verifier.enforce` for ``B`` plans.

    Attributes:
        q: ``(B, T, 7)`` the plans after projection (the input where nothing had to change).
        dt: ``(B,)`` their periods after time scaling (>= the input's).
        ok: ``(B,)`` whether ``q`` at ``dt`` passed the final verification. Never True for an
            unsafe plan.
        projected: ``(B,)`` whether stage 3 moved any waypoint; ``time_scaled`` ``(B,)`` whether
            stage 4 stretched the period.
        correction: ``(B,)`` largest joint displacement of the projection (rad).
        reasons: per plan, what was changed and why, or why it failed.
        report: the final :class:`VerificationReport` of ``q`` at ``dt``.
        fallback: ``(B, T, 7)`` braking trajectories from each start state (period: the input
            ``dt``), to execute where ``ok`` is False; ``fallback_safe`` ``(B,)`` their verdicts.
            Both None from ``enforce(..., fallback=False)`` (a caller with its own stop).
        iterations: projection re-linearisations used; ``solver_status``: OSQP's last status.
        elapsed_ms: wall time of the call.
    """

    q: FloatArray
    dt: FloatArray
    ok: NDArray[np.bool_]
    projected: NDArray[np.bool_]
    time_scaled: NDArray[np.bool_]
    correction: FloatArray
    reasons: tuple[tuple[str, ...], ...]
    report: VerificationReport
    fallback: FloatArray | None
    fallback_safe: NDArray[np.bool_] | None
    iterations: int
    solver_status: str
    elapsed_ms: float


@dataclass(frozen=True, eq=False)
class PathProjection:
    """The outcome of :meth:`Verifier.project_paths` for ``B`` geometric paths of ``M`` points.

    Attributes:
        q: ``(B, M, 7)`` the paths after projection (the input where nothing had to change); the
            first and last points are the input's exactly.
        ok: ``(B,)`` the collision and joint barriers hold at every point of ``q``.
        projected: ``(B,)`` whether any point was moved.
        margin: ``(B,)`` the smallest collision barrier of ``q`` (m, SDF less ``delta_safe``).
        iterations: re-linearisations used; ``solver_status``: the solver's last status.
        elapsed_ms: wall time of the call.
    """

    q: FloatArray
    ok: NDArray[np.bool_]
    projected: NDArray[np.bool_]
    margin: FloatArray
    iterations: int
    solver_status: str
    elapsed_ms: float


class Verifier(abc.ABC):
    """The face shared by :class:`BatchVerifier` and ``SequentialVerifier``.

    ``verify(q, dt)`` with ``q`` ``(B, T, 7)`` or ``(T, 7)`` (treated as ``B = 1``), ``dt`` the
    waypoint period (s, scalar or ``(B,)``); waypoint ``k`` is at time ``t0 + k dt``; ``qd0``
    ``(B, 7)`` or ``(7,)`` the measured velocity at waypoint 0 (default: the finite difference).
    """

    def __init__(
        self,
        scene: Scene,
        limits: SafetyLimits | None = None,
        model: RobotModel | None = None,
        t0: float = 0.0,
        projection: ProjectionSettings | None = None,
    ) -> None:
        self.limits = SafetyLimits() if limits is None else limits
        if not isinstance(self.limits, SafetyLimits):
            raise TypeError(f"limits must be SafetyLimits, got {type(limits).__name__}")
        self.model = RobotModel.fr3() if model is None else model
        self.t0 = float(t0)
        self.projection = ProjectionSettings() if projection is None else projection
        self._floors = (0.0, 0.0)
        self.update_scene(scene)

    @property
    def floors(self) -> tuple[float, float]:
        r"""The values ``(f_col, f_joint)`` (<= 0) that the collision and the joint barrier must
        keep above for a waypoint to be safe; ``(0, 0)`` by default (every barrier >= 0).

        A state inside a margin but outside the hard constraint (a start within ``joint_margin``
        of a limit, an obstacle within ``delta_safe``) has a negative barrier :math:`h_0` already,
        and no plan from it is safe under the plain test, not even one that moves away. With
        :math:`f = h_0` a plan is safe if it never goes deeper than where it starts, which admits
        every motion that increases :math:`h` (the set :math:`\{h \ge h_0\}` is kept forward
        invariant, as :math:`\dot h \ge -\alpha(h)` does for :math:`h \ge 0`); the hard
        constraint (:math:`h > -m`) is never broken. :class:`~cadp_gym.safety.shield.Shield`
        sets them at every decision; the velocity and torque barriers always keep 0."""
        return self._floors

    @floors.setter
    def floors(self, value: tuple[float, float]) -> None:
        f = tuple(float(x) for x in value)
        if len(f) != 2 or not all(x <= 0.0 for x in f):  # NaN fails too
            raise ValueError(f"Verifier.floors must be two values <= 0 (collision, joint), got {value!r}")
        self._floors = (f[0], f[1])

    def update_scene(
        self, scene: Scene, t0: float | None = None, inflation: ArrayLike = 0.0, rate: ArrayLike = 0.0
    ) -> None:
        """Use ``scene`` from now on (a moved, new or removed obstacle); ``t0`` updates the time of
        waypoint 0 of later calls; ``inflation`` (m) and ``rate`` (m/s), scalars or per obstacle,
        grow each obstacle by ``inflation + rate t`` (:class:`~cadp_gym.safety.field.ObstacleField`'s
        reach: an obstacle model's uncertainty, :mod:`cadp_gym.safety.obstacle_model`)."""
        if not isinstance(scene, Scene):
            raise TypeError(f"scene must be a cadp_gym.scene.Scene, got {type(scene).__name__}")
        self.scene = scene
        if t0 is not None:
            self.t0 = float(t0)
        self.reach = (inflation, rate)
        self._set_scene(scene)

    def floored_limits(self) -> SafetyLimits:
        """The limits with the margins the :attr:`floors` leave: a floor is a smaller margin,
        :math:`h \\ge f \\iff \\mathrm{sdf} \\ge \\delta_{safe} + f` (the joint margin likewise); the
        projection's constraints use them."""
        if self._floors == (0.0, 0.0):
            return self.limits
        fc, fj = self._floors
        lim = self.limits
        return lim.replace(delta_safe=lim.delta_safe + fc, joint_margin=lim.joint_margin + fj)

    @abc.abstractmethod
    def _set_scene(self, scene: Scene) -> None: ...

    @abc.abstractmethod
    def _evaluate(self, q: FloatArray, dt: FloatArray, t0: float, qd0: FloatArray | None, start: int) -> BarrierValues:
        """Barriers of finite ``(B, T, 7)`` (non-finite waypoints already zeroed)."""

    @abc.abstractmethod
    def _project(
        self,
        q_ref: FloatArray,
        q_lin: FloatArray,
        dt: FloatArray,
        t0: float,
        qd0: FloatArray | None,
        path: ProjectionSettings | None = None,
    ) -> tuple[FloatArray, str]:
        """One projection step of stage 3, linearised at ``q_lin``: new plans and a status.
        ``path``: geometric paths projected with these settings (both ends held, no velocity or
        acceleration rows); ``None``: plans, with the verifier's ``projection``."""

    # ------------------------------------------------------------------ input checks
    @staticmethod
    def _check(
        q: ArrayLike, dt: ArrayLike, qd0: ArrayLike | None, start: int
    ) -> tuple[FloatArray, FloatArray, FloatArray | None, int]:
        a = np.asarray(q, dtype=np.float64)
        if a.ndim == 2:
            a = a[None]
        if a.ndim != 3 or a.shape[2] != 7:
            raise ValueError(f"q must have shape (B, T, 7) or (T, 7), got {np.shape(q)}")
        B, T, _ = a.shape
        if T == 0:
            raise ValueError("q needs at least one waypoint (T >= 1)")
        if isinstance(dt, float | int | np.floating | np.integer) and not isinstance(dt, bool):
            if not (math.isfinite(dt) and dt > 0):
                raise ValueError(f"dt must be finite and > 0, got {dt!r}")
            d = np.full(B, float(dt))
        else:
            d = np.asarray(dt, dtype=np.float64)
            if d.ndim > 1 or (d.ndim == 1 and d.shape[0] not in (1, B)):
                raise ValueError(f"dt must be a scalar or have shape ({B},), got {d.shape}")
            d = np.broadcast_to(d.reshape(-1), (B,)).copy()
            if not np.all(np.isfinite(d)) or np.any(d <= 0):
                raise ValueError(f"dt must be finite and > 0, got {dt!r}")
        v0 = None
        if qd0 is not None:
            v0 = np.asarray(qd0, dtype=np.float64)
            if v0.shape == (7,):
                v0 = np.broadcast_to(v0, (B, 7)).copy()
            if v0.shape != (B, 7):
                raise ValueError(f"qd0 must have shape ({B}, 7) or (7,), got {np.shape(qd0)}")
        if isinstance(start, bool) or not isinstance(start, (int, np.integer)) or not 0 <= start < T:
            raise ValueError(f"start must be an int in [0, {T}), got {start!r}")
        return a, d, v0, int(start)

    # ------------------------------------------------------------------ stages 1-2
    def verify(
        self,
        q: ArrayLike,
        dt: ArrayLike,
        start: int = 0,
        t0: float | None = None,
        qd0: ArrayLike | None = None,
    ) -> VerificationReport:
        """Check every barrier at every waypoint from ``start`` on (stages 1-2 of Algorithm 1)."""
        tic = time.perf_counter()
        a, d, v0, k = self._check(q, dt, qd0, start)
        t = self.t0 if t0 is None else float(t0)
        if a.shape[0] == 0:
            return self._report(_empty_values(a.shape[1], k), d, tic)
        finite = np.all(np.isfinite(a), axis=2)  # (B, T)
        if v0 is not None and not np.all(np.isfinite(v0)):
            finite[~np.all(np.isfinite(v0), axis=1), 0] = False
            v0 = np.where(np.isfinite(v0), v0, 0.0)
        all_finite = bool(finite.all())
        zeroed = a if all_finite else np.where(finite[:, :, None], a, 0.0)
        if not all_finite:  # a waypoint's finite differences use its neighbours: they are undefined too
            finite[:, 1:] &= finite[:, :-1].copy()
            finite[:, :-1] &= np.all(np.isfinite(a[:, 1:]), axis=2)
        vals = self._evaluate(zeroed, d, t, v0, k)
        if not all_finite:
            vals = _mark_nonfinite(vals, finite)
        return self._report(vals, d, tic)

    def _report(self, vals: BarrierValues, dt: FloatArray, tic: float) -> VerificationReport:
        k = vals.start
        c = np.ascontiguousarray
        # one compiled pass for B = min_i B_i (vals.min_barrier), the unsafe waypoints from k on (NaN
        # counts as unsafe), the first of them, and the largest |qdd| from k on
        v = vals.values
        mb, unsafe, safe, first, acc = report_reductions(
            c(v["collision"], np.float64),
            c(v["joint"], np.float64),
            c(v["velocity"], np.float64),
            c(v["torque"], np.float64),
            c(vals.finite, bool),
            c(vals.qdd, np.float64),
            k,
            *self._floors,
        )
        return VerificationReport(
            safe=safe,
            barriers=vals.values,
            min_barrier=mb,
            unsafe=unsafe,
            first_violation=first.astype(np.intp),
            max_acceleration=acc,
            dt=dt,
            start=k,
            elapsed_ms=(time.perf_counter() - tic) * 1e3,
            details=vals,
            _explain=partial(self._reasons, vals, unsafe, scene=self.scene),  # the scene verified, not a later one
        )

    def _reasons(self, vals: BarrierValues, unsafe: NDArray[np.bool_], b: int, *, scene: Scene) -> tuple[str, ...]:
        if not unsafe[b].any():
            return ()
        out = []
        bad = ~vals.finite[b] & unsafe[b]
        if bad.any():
            out.append(f"non-finite waypoint(s) {np.flatnonzero(bad).tolist()[:5]}")
        for name in BARRIER_NAMES:
            v = vals.values[name][b]
            idx = np.flatnonzero((v < 0) & vals.finite[b] & unsafe[b])
            if idx.size == 0:
                continue
            worst = int(idx[np.argmin(v[idx])])
            msg = f"{name}: {idx.size} waypoint(s) from {int(idx[0])}, worst {v[worst]:.4g} {_UNITS[name]} at {worst}"
            if name == "collision":
                msg += f" ({self._describe_pair(vals, b, worst, scene)})"
            out.append(msg)
        return tuple(out)

    @staticmethod
    def _describe_pair(vals: BarrierValues, b: int, k: int, scene: Scene) -> str:
        o = int(vals.closest_obstacle[b, k])
        what = "the table" if o == TABLE else f"obstacle {o} {scene.obstacles[o].name!r}".replace(" ''", "")
        return f"body {int(vals.closest_sphere[b, k])} vs {what}"

    # ------------------------------------------------------------------ stage 3 on a path
    def project_paths(
        self,
        paths: ArrayLike,
        t0: float | None = None,
        iterations: int | None = None,
        settings: ProjectionSettings | None = None,
    ) -> PathProjection:
        r"""Stage 3 of Algorithm 1 on geometric paths ``(B, M, 7)`` (or ``(M, 7)``), before any
        timing: the same QP as :meth:`enforce`'s projection (deviation plus second differences,
        the linearised collision rows, the joint box, the trust region; no velocity rows) with both
        ends held, re-linearised until the collision and joint barriers hold at every point or
        ``iterations`` (default ``projection.max_iterations``) run out. The obstacles are taken
        as they are at ``t0`` (default the verifier's): a path has no time yet. The points should
        be dense (the barriers hold at them, not between them). ``settings`` (default the
        verifier's ``projection``): a path wants a larger ``smoothness_weight`` than a plan
        (:class:`~policies.path_diffusion.PathDiffusionAgent` uses 100: with the plans' 1 the held
        ends let single segments stretch across an obstacle while every point clears it)."""
        tic = time.perf_counter()
        a = np.asarray(paths, dtype=np.float64)
        if a.ndim == 2:
            a = a[None]
        if a.ndim != 3 or a.shape[2] != 7 or a.shape[1] < 2 or not np.all(np.isfinite(a)):
            raise ValueError(f"paths must be finite with shape (B, M, 7) or (M, 7), M >= 2; got {np.shape(paths)}")
        B = a.shape[0]
        t = self.t0 if t0 is None else float(t0)
        st = self.projection if settings is None else settings
        n_it = st.max_iterations if iterations is None else int(iterations)
        if n_it < 0:
            raise ValueError(f"iterations must be >= 0, got {iterations!r}")
        period = np.full(B, _NO_TIME)  # every point at t: a path has no time yet
        out = a.copy()
        status, used = "not needed", 0
        projected = np.zeros(B, bool)
        for it in range(n_it + 1):
            vals = self._evaluate(out, period, t, None, 0).values
            geo = (vals["collision"] < 0) | (vals["joint"] < 0)
            need = geo.any(axis=1) & ~geo[:, 0] & ~geo[:, -1]
            if not need.any() or it == n_it:
                break
            idx = np.flatnonzero(need)
            new, status = self._project(a[idx], out[idx], period[idx], t, None, path=st)
            used += 1
            if status not in ("solved", "solved inaccurate"):
                break
            new[:, 0], new[:, -1] = a[idx, 0], a[idx, -1]  # exactly (the solver's rows hold to its tolerance)
            out[idx] = new
            projected[idx] = True
        vals = self._evaluate(out, period, t, None, 0).values
        ok = np.asarray(~((vals["collision"] < 0) | (vals["joint"] < 0)).any(axis=1), dtype=bool)
        return PathProjection(
            q=out, ok=ok, projected=projected, margin=vals["collision"].min(axis=1), iterations=used,
            solver_status=status, elapsed_ms=(time.perf_counter() - tic) * 1e3,
        )  # fmt: skip

    # ------------------------------------------------------------------ stages 3-4
    def enforce(
        self,
        q: ArrayLike,
        dt: ArrayLike,
        t0: float | None = None,
        qd0: ArrayLike | None = None,
        fallback: bool = True,
        configuration_unsafe: NDArray[np.bool_] | None = None,
    ) -> EnforceResult:
        """Algorithm 1 in full: verify; project the unsafe plans (start waypoint fixed) until the
        configuration barriers hold or the iterations run out; stretch the time where velocity,
        acceleration or torque limits are exceeded; verify the result. ``fallback`` (default) also
        builds and verifies a braking trajectory from each start (``EnforceResult.fallback``).

        ``configuration_unsafe`` ``(B, T)``: where the collision or joint barrier of ``q`` is
        already known to be negative (a denser verification of the same plans, read at their
        waypoints); the first verification, which would only find that, is then skipped."""
        tic = time.perf_counter()
        a, d, v0, _ = self._check(q, dt, qd0, 0)
        t = self.t0 if t0 is None else float(t0)
        B, T, _ = a.shape
        reasons: list[list[str]] = [[] for _ in range(B)]
        out = a.copy()
        finite = np.all(np.isfinite(a), axis=(1, 2))
        if v0 is not None:
            finite &= np.all(np.isfinite(v0), axis=1)
        for b in np.flatnonzero(~finite):
            reasons[b].append("non-finite plan: replaced by the braking fallback")
            out[b] = np.where(np.isfinite(a[b, :1]), a[b, :1], 0.0)
        start_q = np.where(np.isfinite(a[:, 0]), a[:, 0], 0.0)
        iterations, status = 0, "not needed"
        # Stage 3: the configuration barriers (collision, joint) by projection.
        todo = finite.copy()
        projected = np.zeros(B, bool)
        settings = self.projection
        rep: VerificationReport | None = None  # the report on the current ``out`` with ``d``
        if configuration_unsafe is not None and np.shape(configuration_unsafe) != (B, T):
            raise ValueError(f"configuration_unsafe must have shape ({B}, {T}), got {np.shape(configuration_unsafe)}")
        for it in range(settings.max_iterations + 1):
            if it == 0 and configuration_unsafe is not None:
                geo = np.asarray(configuration_unsafe, dtype=bool) | ~np.all(np.isfinite(a), axis=2)
            else:
                rep = self.verify(out, d, 0, t, v0) if B else None
                if rep is None:
                    break
                geo = (rep.barriers["collision"] < self._floors[0]) | (rep.barriers["joint"] < self._floors[1])
            need = todo & geo[:, 1:].any(axis=1) & ~geo[:, 0]
            for b in np.flatnonzero(todo & geo[:, 0]):
                reasons[b].append("the start waypoint violates a configuration barrier; it cannot be moved")
                todo[b] = False
                status = "start unsafe"
            if not need.any() or it == settings.max_iterations:
                break
            idx = np.flatnonzero(need)
            new, status = self._project(a[idx], out[idx], d[idx], t, None if v0 is None else v0[idx])
            iterations += 1
            if status not in ("solved", "solved inaccurate"):
                for b in idx:
                    reasons[b].append(f"projection failed: OSQP status {status!r}")
                todo[idx] = False
                break
            new[:, 0] = a[idx, 0]  # exactly: the solver's equality rows hold only to its tolerance
            out[idx] = new
            projected[idx] = True
        correction = np.abs(out - np.where(np.isfinite(a), a, 0.0)).max(axis=(1, 2), initial=0.0) if T else np.zeros(B)
        for b in np.flatnonzero(projected):
            reasons[b].append(f"projected {iterations} time(s): largest joint correction {correction[b]:.4f} rad")
        # Stage 4: time scaling for velocity, acceleration, torque.
        dt_new = d.copy()
        scaled = np.zeros(B, bool)
        for b in np.flatnonzero(finite):
            v_lim = None
            if self.limits.speed_zones:
                v_lim = self.limits.speed_limit(self.model.tcp(self.model.frames(out[b])))
            k, why = time_scale(self.model, self.limits, out[b], float(d[b]), None if v0 is None else v0[b], v_lim)
            if math.isinf(k):
                reasons[b].append(f"time scaling cannot meet the {why} limit")
                continue
            if k > 1.0:
                k *= 1.0 + 1e-6
                dt_new[b] = d[b] * k
                scaled[b] = True
                reasons[b].append(f"time scaled by {k:.3f} for the {why} limit (dt {d[b]:.4g} -> {dt_new[b]:.4g} s)")
        if not B:
            final = self._report(_empty_values(T, 0), dt_new, tic)
        elif rep is not None and not scaled.any():  # nothing has changed since the last verification
            final = rep
        else:
            final = self.verify(out, dt_new, 0, t, v0)
        acc_ok = final.max_acceleration <= self.limits.a_max * (1 + 1e-6)
        if v0 is not None and B:  # the start acceleration is set by the measured velocity; it cannot scale
            acc_ok = np.abs(final.details.qdd[:, 1:]).max(axis=(1, 2), initial=0.0) <= self.limits.a_max * (1 + 1e-6)
        ok = final.safe & acc_ok & finite
        for b in np.flatnonzero(~ok & finite):
            if not final.safe[b]:
                reasons[b].extend(f"still unsafe: {r}" for r in final.reasons[b])
            if not acc_ok[b]:
                reasons[b].append(f"acceleration {final.max_acceleration[b]:.3g} rad/s^2 above a_max")
        brake: FloatArray | None = None
        fb_safe: NDArray[np.bool_] | None = None
        if fallback:
            brake = np.empty_like(out)
            for i in range(B):
                vb = np.zeros(7) if v0 is None else np.where(np.isfinite(v0[i]), v0[i], 0.0)
                brake[i] = braking_trajectory(
                    start_q[i], vb, float(d[i]), T, self.limits.a_max, self.limits.q_min, self.limits.q_max
                )
            fb_safe = self.verify(brake, d, 0, t, v0).safe if B else np.zeros(0, bool)
        return EnforceResult(
            q=out,
            dt=dt_new,
            ok=ok,
            projected=projected,
            time_scaled=scaled,
            correction=correction,
            reasons=tuple(tuple(r) for r in reasons),
            report=final,
            fallback=brake,
            fallback_safe=fb_safe,
            iterations=iterations,
            solver_status=status,
            elapsed_ms=(time.perf_counter() - tic) * 1e3,
        )


def _empty_values(T: int, start: int) -> BarrierValues:
    z = np.zeros((0, T))
    return BarrierValues(
        values={n: z.copy() for n in BARRIER_NAMES},
        sdf=z.copy(),
        closest_sphere=np.zeros((0, T), np.intp),
        closest_obstacle=np.zeros((0, T), np.intp),
        qd=np.zeros((0, T, 7)),
        qdd=np.zeros((0, T, 7)),
        tau=np.zeros((0, T, 7)),
        finite=np.zeros((0, T), bool),
        start=start,
    )


def _mark_nonfinite(vals: BarrierValues, finite: NDArray[np.bool_]) -> BarrierValues:
    values = {n: np.where(finite, v, -np.inf) for n, v in vals.values.items()}
    return BarrierValues(
        values=values,
        sdf=np.where(finite, vals.sdf, -np.inf),
        closest_sphere=vals.closest_sphere,
        closest_obstacle=vals.closest_obstacle,
        qd=vals.qd,
        qdd=vals.qdd,
        tau=vals.tau,
        finite=finite,
        start=vals.start,
    )


class BatchVerifier(Verifier):
    """Algorithm 1 vectorised: every barrier of every waypoint of every trajectory in one pass
    (batched kinematics, sphere cover against the packed scene), one sparse QP for all projections.
    """

    def _set_scene(self, scene: Scene) -> None:
        self.barriers = Barriers(self.model, ObstacleField(scene, *self.reach), self.limits)

    def _evaluate(self, q: FloatArray, dt: FloatArray, t0: float, qd0: FloatArray | None, start: int) -> BarrierValues:
        return self.barriers.evaluate(q, dt, t0, qd0, start)

    def _project(
        self,
        q_ref: FloatArray,
        q_lin: FloatArray,
        dt: FloatArray,
        t0: float,
        qd0: FloatArray | None,
        path: ProjectionSettings | None = None,
    ) -> tuple[FloatArray, str]:
        st = self.projection if path is None else replace(path, dynamics=False)
        T = q_lin.shape[1]
        times = (t0 + dt[:, None] * np.arange(T)[None, :]).reshape(-1)
        limits = self.floored_limits()
        pairs = self.barriers.collision_pairs(
            q_lin.reshape(-1, 7), times, limits.delta_safe + st.activation, st.pairs_per_waypoint
        )
        v_lim = None
        if self.limits.speed_zones:
            v_lim = self.limits.speed_limit(self.model.tcp(self.model.frames(q_lin)))
        held = path is not None
        qp = build_projection_qp(q_ref, q_lin, pairs, limits, st, dt=dt, qd0=qd0, v_lim=v_lim, pin_end=held)
        return solve_projection(qp, q_lin, st)
