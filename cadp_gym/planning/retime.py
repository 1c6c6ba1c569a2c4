r"""Time-optimal retiming of joint-space paths under the FR3's limits: TOPP-RA, then a check as the env executes it.

Both planners of the project use it, the OMPL expert (:mod:`policies.expert.planner`) and the CADP
path agent (:class:`policies.path_diffusion.PathDiffusionAgent`). A geometric path ``(K, 7)`` is
densified to ``path_step`` rad, made a cubic spline :math:`q(s)` over its chord length, and retimed
by TOPP-RA (Pham and Pham, 2018; the ``toppra`` package), rest to rest, under

.. math::
    \lVert q'(s)\,\dot s \rVert_2 \le \alpha_v\, v_{max}(q(s)), \qquad
    |q'_j(s)\,\dot s| \le \alpha_v\, \dot q^{max}_j, \qquad
    |q'_j(s)\,\ddot s + q''_j(s)\,\dot s^2| \le \alpha_a\, a_{max},

on a grid of ``topp_grid_step`` rad (:math:`\alpha_v, \alpha_a` = ``velocity_scale``,
``acceleration_scale``; :math:`v_{max}(q(s))` the lowest speed-zone limit at the TCP of
:math:`q(\sigma)` for :math:`|\sigma - s| \le 1.5\, dt\, \alpha_v v_{max}`: the zone's speed holds
one waypoint period before the TCP enters and after it leaves, since the waypoints' finite
differences and the env's cubic segments blend neighbouring speeds). The norm bound is exact: it
enters TOPP-RA as the per-joint bounds :math:`\alpha_v v_{max} |q'_j| / \lVert q' \rVert`, which
all give :math:`\dot s \le \alpha_v v_{max} / \lVert q' \rVert`. The trajectory is sampled every
``dt`` (:func:`retime_path`) and checked as the env executes the waypoints (cubic segments
through central-difference velocities, :func:`executed_speed_ratio`); where that breaks the
bound, the bounds are lowered there and the path timed once more, and what remains is removed by
a uniform slow-down (:math:`t \mapsto t / k`, which scales velocities by :math:`1/k` and
accelerations by :math:`1/k^2`).

TOPP-RA's own trajectory object is evaluated here with numpy (:func:`_evaluate`, the same
arithmetic as its ``ParametrizeConstAccel``, bit for bit): its Python loop per time stamp was most
of a retiming's cost.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import minimum_filter1d

from cadp_gym.planning.checks import finite_number
from cadp_gym.robot.kinematics import tcp_position
from cadp_gym.safety.barriers import finite_differences
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.timing import hermite_path

__all__ = [
    "RetimeConfig",
    "TimedSegments",
    "executed_speed_ratio",
    "preload_toppra",
    "retime_path",
    "sample_timed",
    "time_segments",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class RetimeConfig:
    """The retiming's settings (the expert's :class:`~policies.expert.PlannerConfig` extends them).

    Attributes:
        dt: waypoint period (s): the env's decision period (``FR3EnvConfig.dt``).
        velocity_scale, acceleration_scale: fractions of ``v_max`` (norm), ``qd_max`` (per joint)
            and ``a_max`` (per joint) the trajectory may use; the rest is room for the tracking
            controller and the cubic segments between waypoints.
        path_step: densification of the polyline before the spline (rad).
        topp_grid_step: arc length (rad) between TOPP-RA's grid points, where its constraints hold
            (100 to 2,000 points a path); its cost grows with their number.
    """

    dt: float = 0.1
    velocity_scale: float = 0.9
    acceleration_scale: float = 0.9
    path_step: float = 0.05
    topp_grid_step: float = 0.01

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ValueError:  # named by the class: PlannerConfig extends this one
            return ValueError(f"{type(self).__name__}.{name}: {why}, got {getattr(self, name)!r}")

        for name in ("dt", "velocity_scale", "acceleration_scale", "path_step", "topp_grid_step"):
            v = getattr(self, name)
            if not finite_number(v):
                raise bad(name, "must be a finite number")
            if not v > 0:
                raise bad(name, "must be > 0")
            object.__setattr__(self, name, float(v))
        for name in ("velocity_scale", "acceleration_scale"):
            if getattr(self, name) > 1:
                raise bad(name, "must lie in (0, 1]")


def _toppra() -> tuple[Any, Any, Any]:
    try:
        import toppra as ta
        import toppra.algorithm as algo
        import toppra.constraint as constraint
    except ImportError as e:  # pragma: no cover - the environment ships it
        raise ImportError("the retiming needs toppra: pip install toppra") from e
    logging.getLogger("toppra").setLevel(logging.ERROR)
    return ta, algo, constraint


@functools.lru_cache(maxsize=8)
def _acceleration_constraint(a_max: float) -> Any:
    """TOPP-RA's joint acceleration constraint ``|qdd_j| <= a_max``, built once per bound: it holds
    no state of a path, and building it formats its bounds into a description (about 0.5 ms)."""
    _, _, constraint = _toppra()
    return constraint.JointAccelerationConstraint(np.full(7, a_max))


def preload_toppra() -> None:
    """Import toppra now: its first import costs a process 0.5-0.9 s on the project's 2-core
    machine (it pulls in scipy's and matplotlib's modules), which would otherwise fall on the first
    retiming."""
    _toppra()


def _densify(path: FloatArray, step: float) -> FloatArray:
    """Polyline ``(K, 7)`` -> ``(M, 7)``, every segment cut into pieces of at most ``step`` rad
    (segment ``a -> b`` in ``n`` pieces: ``a + (b - a) (j / n)``, ``j = 1..n``)."""
    a, b = path[:-1], path[1:]
    n = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / step)).astype(np.int64)  # (K - 1,)
    seg = np.repeat(np.arange(len(n)), n)
    j = np.arange(len(seg)) - np.repeat(np.cumsum(n) - n, n) + 1  # 1..n within each segment
    frac = j / n[seg]
    return np.concatenate([path[:1], a[seg] + (b[seg] - a[seg]) * frac[:, None]])


def _evaluate(traj: Any, ts: FloatArray, order: int = 0) -> FloatArray:
    r"""``traj(ts, order)`` (order 0 or 1) of TOPP-RA's ``ParametrizeConstAccel``, its per-sample
    Python loop over ``ts`` ``(N,)`` in numpy with the same arithmetic: constant path
    acceleration :math:`u_i` on each grid interval from :math:`(t_i, s_i, \dot s_i)`,
    :math:`s = s_i + \delta \dot s_i + \delta^2 u_i / 2`, :math:`\dot s = \dot s_i + \delta u_i`
    (:math:`\delta = t - t_i`); the path's positions ``(N, 7)`` there, or with ``order=1`` their
    time derivatives :math:`q'(s)\,\dot s`. Equal to ``traj(ts, order)`` bit for bit (tested)."""
    t_grid, us, vel, ss = traj._ts, traj._us, traj._velocities, traj._ss
    ts = np.asarray(ts, dtype=np.float64)
    idx = np.searchsorted(t_grid, ts, side="right") - 1
    idx[idx == len(us)] -= 1
    d = ts - t_grid[idx]
    u = us[idx]
    s = ss[idx] + d * vel[idx] + 0.5 * d**2 * u
    if order == 0:
        out: FloatArray = traj._path(s)
        return out
    return np.multiply(traj._path(s, 1), (vel[idx] + d * u)[:, np.newaxis])


def _arc(path: FloatArray, step: float) -> tuple[FloatArray, FloatArray]:
    """The densified path TOPP-RA times, ``(M, 7)`` without repeated points, and its arc length
    (rad) at each point ``(M,)``."""
    pts = _densify(path, step)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    pts = pts[np.concatenate([[True], seg > 1e-9])]
    return pts, np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])


def _retime(
    path: FloatArray,
    limits: SafetyLimits,
    cfg: RetimeConfig,
    qd0: FloatArray | None = None,
    slow: tuple[FloatArray, FloatArray] | None = None,
) -> tuple[Any, float, str]:
    """TOPP-RA, rest to rest: a trajectory ``traj(t, order)`` and its duration, or ``None``.
    ``qd0`` (rad/s): start with the path speed of its component along the path's initial tangent
    (rest if that is not reachable), to the goal at rest. ``slow``: arc lengths ``(P,)`` and
    factors ``(P,)`` in ``(0, 1]`` that scale the velocity bounds there (interpolated)."""
    ta, algo, constraint = _toppra()
    pts, s = _arc(path, cfg.path_step)
    if len(pts) < 2:
        return None, 0.0, "degenerate path"
    spline = ta.SplineInterpolator(s, pts)
    n_grid = int(np.clip(math.ceil(s[-1] / cfg.topp_grid_step), 100, 2000))
    grid = np.linspace(0.0, s[-1], n_grid + 1)
    v_norm = cfg.velocity_scale * limits.v_max
    qd_max = cfg.velocity_scale * limits.qd_max
    zone_v: FloatArray | None = None
    if limits.speed_zones:
        # The zone limit at s is the lowest one within +-w of s, w = the path length covered in
        # 1.5 waypoint periods at full speed: the waypoints' finite-difference velocities and the
        # env's cubic segments between them blend the speeds of neighbouring waypoints, so the
        # trajectory is at the zone's speed one period before it enters and until it has left.
        fine = np.linspace(0.0, s[-1], max(2, math.ceil(s[-1] / 0.002)) + 1)
        v_fine = limits.speed_limit(tcp_position(np.asarray(spline(fine)).reshape(len(fine), 7)))
        half = math.ceil(1.5 * cfg.dt * v_norm / (fine[1] - fine[0]))
        zone_v = cfg.velocity_scale * minimum_filter1d(v_fine, size=2 * half + 1, mode="nearest")
        zone_s = fine

    # The per-joint velocity bound at each grid point, all at once: TOPP-RA asks for it point by
    # point (a Python call each), and one spline evaluation over the grid is ~20x cheaper.
    d = np.asarray(spline(grid, 1), dtype=np.float64).reshape(len(grid), 7)
    v = np.full(len(grid), v_norm)
    if zone_v is not None:
        j = np.clip(np.searchsorted(zone_s, grid), 0, len(zone_s) - 1)
        lo, hi = np.maximum(0, j - 1), np.minimum(len(zone_s) - 1, j + 1)
        v = np.minimum(np.minimum(zone_v[lo], zone_v[j]), zone_v[hi])
    qd_grid = np.broadcast_to(qd_max, (len(grid), 7))
    if slow is not None:
        f = np.interp(grid, slow[0], slow[1])
        v, qd_grid = v * f, qd_grid * f[:, None]
    n = np.maximum(np.linalg.norm(d, axis=1), 1e-12)
    lim_grid = np.maximum(np.minimum(qd_grid, v[:, None] * np.abs(d) / n[:, None]), 1e-9)  # (n_grid + 1, 7)
    bounds = np.stack([-lim_grid, lim_grid], axis=2)  # (n_grid + 1, 7, 2)
    at = {float(g): i for i, g in enumerate(grid)}  # TOPP-RA asks at exactly the grid points

    def vlim(si: float) -> FloatArray:
        i = at.get(float(si))
        if i is None:  # elsewhere (it does not): the nearest grid point's
            i = min(int(np.searchsorted(grid, si)), len(grid) - 1)
            i -= int(i > 0 and abs(grid[i - 1] - si) < abs(grid[i] - si))
        out: FloatArray = bounds[i]
        return out

    cons = [
        constraint.JointVelocityConstraintVarying(vlim),
        _acceleration_constraint(float(cfg.acceleration_scale * limits.a_max)),
    ]
    inst = algo.TOPPRA(cons, spline, gridpoints=grid, parametrizer="ParametrizeConstAccel")
    sd_start = 0.0
    if qd0 is not None:
        d0 = np.asarray(spline(0.0, 1), dtype=np.float64).reshape(7)
        sd_start = (max(0.0, float(np.dot(qd0, d0))) / max(float(d0 @ d0), 1e-12)) ** 2
    traj = inst.compute_trajectory(sd_start, 0.0)
    if traj is None and sd_start > 0:
        traj = inst.compute_trajectory(0.0, 0.0)
    if traj is None:
        return None, 0.0, "TOPP-RA could not parameterise the path"
    return traj, float(traj.duration), "ok"


class TimedSegments:
    r"""Rest-to-rest segments played one after the other: segment ``i`` is TOPP-RA's trajectory
    ``traj_i`` of duration ``D_i``, slowed by ``k_i`` (:math:`t \mapsto t / k_i`), so it lasts
    :math:`k_i D_i`; after the last one the final configuration is held."""

    def __init__(self, segments: list[tuple[Any, float, float]], q_end: FloatArray) -> None:
        self.segments = segments
        self.q_end = q_end
        self.ends = np.cumsum([k * d for _, d, k in segments])  # (S,) end time of each segment
        self.duration = float(self.ends[-1]) if segments else 0.0

    def __call__(self, times: NDArray[np.floating[Any]]) -> FloatArray:
        """Positions ``(N, 7)`` at ``times`` ``(N,)`` (s from the start)."""
        times = np.asarray(times, dtype=np.float64)
        q = np.repeat(self.q_end[None], len(times), axis=0)
        start = 0.0
        for (traj, d, k), end in zip(self.segments, self.ends, strict=True):
            sel = (times >= start) & (times < end)
            if sel.any():
                tt = np.clip((times[sel] - start) / k, 0.0, d)
                q[sel] = np.asarray(_evaluate(traj, tt), dtype=np.float64).reshape(-1, 7)
            start = float(end)
        return q


def time_segments(
    paths: list[FloatArray],
    limits: SafetyLimits,
    cfg: RetimeConfig,
    qd0: FloatArray | None = None,
    slow: tuple[FloatArray, FloatArray] | None = None,
) -> tuple[TimedSegments | None, str]:
    """Retime every path rest to rest (TOPP-RA, then the dense norm check and uniform slow-down);
    the first one from ``qd0`` and with ``slow`` if given (see :func:`_retime`)."""
    segments = []
    for i, path in enumerate(paths):
        traj, duration, why = _retime(path, limits, cfg, qd0 if i == 0 else None, slow if i == 0 else None)
        if traj is None:
            return None, why
        # The norm bound holds at TOPP-RA's grid points; check it densely and slow down if needed.
        td = np.linspace(0.0, duration, max(200, math.ceil(duration / 0.005)) + 1)
        qd = np.asarray(_evaluate(traj, td, 1)).reshape(len(td), 7)
        q = np.asarray(_evaluate(traj, td)).reshape(len(td), 7)
        v_lim = cfg.velocity_scale * limits.speed_limit(tcp_position(q))
        k = max(1.0, float(np.max(np.linalg.norm(qd, axis=1) / v_lim)))
        segments.append((traj, duration, k))
    return TimedSegments(segments, paths[-1][-1]), "ok"


def retime_path(
    path: ArrayLike, limits: SafetyLimits, config: RetimeConfig | None = None, qd0: ArrayLike | None = None
) -> tuple[FloatArray | None, float]:
    r"""Steps 4-5 of :func:`plan_problem` on their own: a geometric path ``(K, 7)`` (``path[0]``
    the start) retimed by TOPP-RA (rest to rest; see ``qd0``) under ``limits`` (velocity norm and per joint,
    speed zones, acceleration) and sampled every ``config.dt``: the waypoints ``(n, 7)``,
    :math:`n = \lceil D / dt \rceil + 1`, the last one ``path[-1]`` at rest, and the duration
    ``D`` (s); ``(None, nan)`` where TOPP-RA finds no parameterisation. ``n`` is not capped.
    ``qd0`` ``(7,)``: the current joint velocity; the timing then starts at the path speed of its
    component along the path's initial tangent (a re-plan of a moving arm), at rest where that
    is not reachable within the limits.

    The waypoints are checked as the env executes them (cubic segments through central-difference
    velocities, :func:`executed_speed_ratio`), which overshoot the timed speed by up to ~8 % where
    the trajectory accelerates or turns (most inside a speed zone); where they do, the velocity
    bounds are lowered around those samples by the excess and the path is timed once more, and a
    remaining excess is removed by a uniform slow-down (:math:`t \mapsto t / k`). A plan timed
    at the wrapper's limits then passes its dense check."""
    cfg = RetimeConfig() if config is None else config
    p = np.asarray(path, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 7 or len(p) < 1 or not np.all(np.isfinite(p)):
        raise ValueError(f"path must be a finite (K, 7) array, got shape {p.shape}")
    if len(p) == 1 or float(np.abs(p - p[0]).max()) < 1e-9:
        return p[:1].copy(), 0.0
    v0 = None if qd0 is None else np.asarray(qd0, dtype=np.float64).reshape(7)
    pts, arc = _arc(p, cfg.path_step)
    factors = np.ones(len(arc))  # the velocity bounds' local scale along the path (see below)
    for rnd in range(_SLOW_ROUNDS):
        timed, _ = time_segments([p], limits, cfg, v0, slow=(arc, factors) if rnd else None)
        if timed is None:
            return None, math.nan
        plan = sample_timed(timed, p, cfg.dt)
        dense, ratio, speed = _executed_speeds(plan, limits, cfg, v0)
        if ratio[1:].max() <= 1.0:
            return plan, timed.duration
        if rnd == _SLOW_ROUNDS - 1:
            break
        # slow the path down where the executed reference is too fast, 1.5 periods around each
        # such sample (the neighbouring waypoints' velocities shape its cubic)
        over = np.flatnonzero(ratio > 1.0)
        over = over[over > 0]  # the first sample moves at qd0, the arm's own velocity: no timing changes it
        near = np.argmin(((dense[over, None, :] - pts[None, :, :]) ** 2).sum(axis=-1), axis=1)  # nearest path points
        for i, j in zip(over, near, strict=True):
            w = 1.5 * cfg.dt * max(float(speed[i]), 1e-3)
            sel = np.abs(arc - arc[j]) <= w
            factors[sel] = np.maximum(
                np.minimum(factors[sel], factors[sel] / (ratio[i] * (1.0 + _SLOW_MARGIN))), _SLOW_FLOOR
            )
    # still over after the local rounds: the last timing slowed down uniformly (resampled only)
    assert timed is not None
    k, best = 1.0, (plan, timed.duration)
    for _ in range(3):
        k *= float(ratio[1:].max()) * (1.0 + 1e-3)
        if k > _SLOW_UNIFORM:  # more than a few per cent: the timing is not what is wrong
            break
        plan = sample_timed(timed, p, cfg.dt, k)
        ratio = _executed_speeds(plan, limits, cfg, v0)[1]
        best = (plan, k * timed.duration)
        if ratio[1:].max() <= 1.0:
            break
    return best


_SLOW_ROUNDS = 2  # TOPP-RA's timing, then one with the bounds lowered where the executed reference broke them
_SLOW_MARGIN = 5e-3  # each lowering takes this much more than the excess it removes (fewer rounds)
_SLOW_FLOOR = 0.75  # the bounds are never lowered below this share (the overshoot is at most ~8 %)
_SLOW_UNIFORM = 1.1  # nor the timing slowed uniformly by more: beyond, the plan is left as timed


def sample_timed(timed: TimedSegments, path: FloatArray, dt: float, k: float = 1.0) -> FloatArray:
    """Waypoints ``(n, 7)`` of ``timed`` slowed by ``k`` every ``dt``, from ``path[0]`` to ``path[-1]``."""
    n_wp = math.ceil(k * timed.duration / dt - 1e-9) + 1
    plan = timed(np.minimum(np.arange(n_wp) * dt / k, timed.duration))
    plan[0], plan[-1] = path[0], path[-1]
    return plan


def executed_speed_ratio(
    plan: FloatArray, limits: SafetyLimits, config: RetimeConfig, qd0: FloatArray | None = None, substeps: int = 5
) -> float:
    r"""How far the reference an FR3 env executes through the waypoints ``plan`` ``(n, 7)``
    (``config.dt`` apart, from velocity ``qd0`` (rest if None) to rest) exceeds the speeds the
    plan was timed for: the largest of :math:`\lVert \dot q \rVert / (\alpha_v v_{max}(tcp))` and
    :math:`|\dot q_j| / (\alpha_v \dot q^{max}_j)` over ``substeps`` samples a period (the
    verifier's finite differences), :math:`\alpha_v` = ``velocity_scale``, after the first sample
    (whose velocity is ``qd0``, the arm's own, which no timing changes).

    The env's cubic segments through central-difference velocities overshoot the timed
    trajectory's speed by a few per cent where it accelerates: a plan timed at the wrapper's
    limits then fails the wrapper's dense check. A ratio above 1 is the slow-down that removes it
    (to first order)."""
    q = np.asarray(plan, dtype=np.float64)
    if len(q) < 2:
        return 0.0
    return float(_executed_speeds(q, limits, config, qd0, substeps)[1][1:].max())


def _executed_speeds(
    q: FloatArray, limits: SafetyLimits, config: RetimeConfig, qd0: FloatArray | None = None, substeps: int = 5
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The dense executed reference ``(N, 7)`` of :func:`executed_speed_ratio`, its ratio at each
    sample ``(N,)`` and its speed there (norm, rad/s) ``(N,)``."""
    dt = config.dt
    v = np.zeros_like(q)
    v[1:-1] = (q[2:] - q[:-2]) / (2 * dt)
    if qd0 is not None:
        v[0] = qd0
    dense = hermite_path(q, v, dt, substeps)
    qd, _ = finite_differences(dense[None], dt / substeps, None if qd0 is None else np.asarray(qd0)[None])
    qd = qd[0]
    v_lim = limits.speed_limit(tcp_position(dense)) if limits.speed_zones else limits.v_max
    a = config.velocity_scale
    speed = np.linalg.norm(qd, axis=1)
    joint = np.max(np.abs(qd) / (a * limits.qd_max), axis=1)
    return dense, np.maximum(speed / (a * np.asarray(v_lim)), joint), speed
