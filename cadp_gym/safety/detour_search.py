r"""A planned detour: a joint-space path from a stalled arm to the point its agent heads to.

The local detours of :mod:`cadp_gym.safety.detour` try short moves around what blocks a push and
score them by the straight continuation they open; where the way around is longer than they reach
(an arm met by a wall, a pocket of several obstacles, a slot), a local move opens little and the
agent, pushing again, stalls again. :func:`search_detour` plans the whole way instead, to the
intent point :math:`p_I` the agent's targets head to (never the env's goal: the wrapper does not
read it):

* **Where to.** Points :math:`p_s = p + s\,(p_I - p)` along the intent, in the order of
  ``fractions`` (the intent point, then nearer and farther ones in turn, up to twice as far:
  behind what blocks the push); for each, damped least squares IK
  (:func:`cadp_gym.robot.ik.solve_ik`) from ``ik_seeds`` seeds around the arm's configuration
  :math:`q_0`, with a free tool orientation and then with the tool along the intent and
  horizontally away from the base (a slot faces the robot), gives the configurations that reach
  it within ``ik_tolerance``; the nearest to :math:`q_0`, within ``max_distance``, whose collision
  barrier is at least ``goal_clearance`` (m, beyond the shield's margin) and whose joint barrier
  is positive is the goal (a goal near an obstacle is where an agent most often stalls).
* **The path.** In the joint box inside the shield's joint margin, from :math:`q_0` to that
  goal, every state on it (checked at OMPL's ``resolution``) clearing ``clearance``, or, where
  the arm or the goal sits closer (a stall inside a slot), no less than the closer of the two.
  The straight motion where it is free; else OMPL's AORRTC (almost-surely asymptotically
  optimal RRT-Connect; Wilson, Thomason, Kingston and Gammell, IEEE RA-L 10(12), 2025)
  shortening its path until it has made ``search_checks`` state validity checks
  (``planner="aorrtc"``, the default), or the shortest of ``attempts`` RRT-Connect searches
  (Kuffner and LaValle, 2000; ``planner="rrt_connect"``, stopping at the first that finds
  none); then OMPL's shortcutting for ``simplify_checks`` checks. The budgets count checks,
  not seconds, so that a state gets the same path on every machine; ``time_budget_s`` and
  ``simplify_s`` cap them in wall-clock time where a machine is slow. RRT-Connect's first path
  is feasible but rarely short: at the stalls of the greedy and PPO agents in Cluttered (seeds
  0-24; goals 0.5-1.5 rad away) its paths were 2.7-3.4 rad median (3 searches, each
  shortcut), AORRTC's 1.1-1.4 rad (0.2 s); a detour's duration is its length.
* **Its timing.** :func:`time_polyline` gives the path the fastest speed profile inside the
  plan's limits (the norm and per-joint speeds, the speed zones it passes, ``a_max``), slowed at
  each corner to what half a period's acceleration turns, and samples it every decision period;
  the executed cubics round the corners by millimetres, which the verification checks.
* **What it is not.** A path, not a verified plan: the caller (:meth:`DetourPlanner.searched
  <cadp_gym.safety.detour.DetourPlanner.searched>`) times it, ends it at rest and has the shield
  verify it, dense in time, against the moving obstacles' predictions; what does not verify is
  not taken. The search looks at the scene as observed now, so in a moving scene a path
  that was free may be refused by the verification.

OMPL is the ``expert`` extra's dependency (``pip install cadp_gym[expert]``);
:func:`search_available` says whether it imports, and without it the planned detour is skipped
(the local ones still run).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass
from typing import Any, Literal, get_args

import numpy as np
from numpy.typing import NDArray

from cadp_gym.robot.ik import solve_ik
from cadp_gym.robot.ompl_space import joint_space_setup, solution_path
from cadp_gym.safety.model import RobotModel
from cadp_gym.safety.shield_ops import ShieldOps

__all__ = ["SearchConfig", "time_polyline", "search_available", "search_detour"]

FloatArray = NDArray[np.float64]
PlannerName = Literal["aorrtc", "rrt_connect"]


@dataclass(frozen=True)
class SearchConfig:
    """The planned detour's goal, search and budget (module docstring).

    Attributes:
        fractions: the points along the intent tried as goals, as shares of the way to it,
            furthest first.
        ik_seeds: IK seeds per goal point (the arm's configuration and Gaussian ones around it).
        ik_spread: rad; the seeds' standard deviation around the arm's configuration.
        ik_tolerance: m; an IK solution must reach its point this closely.
        clearance: m; the collision barrier (beyond the shield's margin) along the path.
        goal_clearance: m; the same at the goal configuration (and near it along the path).
        max_distance: rad; the goal configuration at most this far (2-norm) from the arm's (a
            farther IK branch is another posture, not a detour).
        resolution: OMPL's state validity checking resolution (a share of the joint box's extent).
        planner: ``"aorrtc"`` (one search that shortens its path for the whole budget) or
            ``"rrt_connect"`` (``attempts`` searches, each done at its first path).
        attempts: RRT-Connect searches (each shortcut); the shortest path is kept, and the
            searching stops at the first that finds none. AORRTC searches once.
        search_checks: each search's budget in state validity checks (AORRTC spends all of it,
            RRT-Connect stops at its first path): a count, not a time, so that the same state
            gets the same path on any machine (8,000 took 0.15 s here, 17 us a check).
        time_budget_s: s; each search's wall-clock cap, reached only on a machine slower than
            the check budget assumes.
        simplify_checks: the shortcutting's budget in checks (0: none).
        simplify_s: s; the shortcutting's wall-clock cap.
        seed: OMPL's random seed (fixed: the same state gets the same path).
    """

    fractions: tuple[float, ...] = (1.0, 0.66, 1.5, 0.33, 2.0)
    ik_seeds: int = 16
    ik_spread: float = 0.4
    ik_tolerance: float = 0.01
    clearance: float = 0.002
    goal_clearance: float = 0.0
    max_distance: float = 1.5
    resolution: float = 0.005
    planner: PlannerName = "aorrtc"
    attempts: int = 3
    search_checks: int = 8000
    time_budget_s: float = 0.3
    simplify_checks: int = 2000
    simplify_s: float = 0.1
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.fractions or not all(0 < f for f in self.fractions):
            raise ValueError(f"SearchConfig.fractions must be shares > 0, got {self.fractions!r}")
        for name in ("ik_seeds", "attempts", "search_checks"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"SearchConfig.{name} must be an int >= 1, got {v!r}")
        if (
            isinstance(self.simplify_checks, bool)
            or not isinstance(self.simplify_checks, int)
            or self.simplify_checks < 0
        ):
            raise ValueError(f"SearchConfig.simplify_checks must be an int >= 0, got {self.simplify_checks!r}")
        for name in ("ik_spread", "ik_tolerance", "clearance", "goal_clearance", "simplify_s", "max_distance"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"SearchConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 < self.resolution < 1:
            raise ValueError(f"SearchConfig.resolution must lie in (0, 1), got {self.resolution!r}")
        if self.planner not in get_args(PlannerName):
            raise ValueError(f"SearchConfig.planner must be one of {get_args(PlannerName)}, got {self.planner!r}")
        if not self.time_budget_s > 0:
            raise ValueError(f"SearchConfig.time_budget_s must be > 0, got {self.time_budget_s!r}")


@functools.cache
def search_available() -> bool:
    """Whether OMPL's Python bindings import (the ``expert`` extra)."""
    try:
        import ompl.base
        import ompl.geometric  # noqa: F401
    except ImportError:
        return False
    return True


def _tcp(q: FloatArray) -> FloatArray:
    return RobotModel.tcp(RobotModel.frames(np.asarray(q, dtype=np.float64)))


def goal_configuration(
    shield: ShieldOps,
    q0: FloatArray,
    point: FloatArray,
    config: SearchConfig,
    rng: np.random.Generator,
    axes: tuple[FloatArray | None, ...] = (None,),
) -> FloatArray | None:
    """The configuration ``(7,)`` nearest ``q0`` (``max_distance`` at most) that puts the TCP
    within ``ik_tolerance`` of ``point`` ``(3,)`` and clears ``goal_clearance`` and the joint
    margin, or None: IK with the tool's axis along each of ``axes`` in turn (None: a free tool
    orientation; a point inside an opening is reached only with the tool along it)."""
    lim = shield.limits
    lo, hi = lim.q_min + lim.joint_margin, lim.q_max - lim.joint_margin
    seeds = q0[None] + rng.normal(0.0, config.ik_spread, (config.ik_seeds, 7))
    seeds[0] = q0
    seeds = np.clip(seeds, lo, hi)
    for axis in axes:
        q, err = solve_ik(point, seeds, axis=axis, q_min=lo, q_max=hi)
        q = q[err <= config.ik_tolerance]
        if not len(q):
            continue
        hc, hj = shield.configuration_barriers(q)
        near = np.linalg.norm(q - q0[None], axis=1) <= config.max_distance
        q = q[(hc >= config.goal_clearance) & (hj > 0) & near]
        if len(q):
            return q[int(np.argmin(np.linalg.norm(q - q0[None], axis=1)))]
    return None


def search_detour(
    shield: ShieldOps, q0: FloatArray, intent: FloatArray, config: SearchConfig | None = None
) -> tuple[FloatArray | None, str]:
    """A path ``(K, 7)`` from ``q0`` ``(7,)`` (its first row) towards the intent point ``intent``
    ``(3,)``, or None, with a sentence on what was found (module docstring).

    Raises:
        ImportError: OMPL does not import (see :func:`search_available`).
    """
    from ompl import util as ou

    c = config or SearchConfig()
    rng = np.random.default_rng(c.seed)
    p0 = _tcp(q0[None])[0]
    goal, share = None, 0.0
    heading = intent - p0
    radial = np.array([intent[0], intent[1], 0.0])
    axes: tuple[FloatArray | None, ...] = (None,)
    for v in (heading, radial):
        if np.linalg.norm(v) > 1e-6:
            axes = (*axes, v / np.linalg.norm(v))
    for share in c.fractions:
        goal = goal_configuration(shield, q0, p0 + share * heading, c, rng, axes)
        if goal is not None:
            break
    if goal is None:
        return None, f"no clear configuration reaches the intent ({len(c.fractions)} points along it)"
    lim = shield.limits
    lo = np.minimum(lim.q_min + lim.joint_margin, q0)
    hi = np.maximum(lim.q_max - lim.joint_margin, q0)
    (hc0, hc1), (hj0, _) = (x.tolist() for x in shield.configuration_barriers(np.stack([q0, goal])))
    # the stalled arm, or the goal, may sit closer than the clearance: the path no closer than they
    need_c, need_j = min(c.clearance, hc0 - 1e-6, hc1 - 1e-6), min(0.0, hj0 - 1e-9)

    ou.setLogLevel(ou.LOG_NONE)
    ou.RNG.setSeed(int(c.seed) + 1)
    checks = [0]  # the state validity checks so far: the searches' budget

    def valid(q: FloatArray) -> bool:
        checks[0] += 1
        hc, hj = shield.configuration_barriers(q[None])
        return bool(hc[0] >= need_c and hj[0] >= need_j)

    if _free_line(q0, goal, valid, c.resolution * float(np.linalg.norm(hi - lo))):
        straight = f"the straight motion, {np.linalg.norm(goal - q0):.2f} rad, to {share:.0%} of the intent"
        return np.stack([q0, goal]), straight

    def stop_after(n: int, cap_s: float) -> Any:
        """OMPL's termination once ``n`` more checks are made, or ``cap_s`` s have passed."""
        from ompl import base as ob

        limit, deadline = checks[0] + n, time.perf_counter() + cap_s
        return ob.PlannerTerminationCondition(lambda: checks[0] >= limit or time.perf_counter() >= deadline)

    ss = joint_space_setup(lo, hi, valid, c.resolution, q0, goal)
    best = (_search_aorrtc if c.planner == "aorrtc" else _search_rrt_connect)(ss, q0, goal, c, stop_after)
    if best is None:
        per = f"{c.search_checks} checks ({c.time_budget_s:.2f} s at most)"
        tried = f"AORRTC in {per}" if c.planner == "aorrtc" else f"{c.attempts} RRT-Connect searches of {per}"
        return None, f"no path by {tried} to {share:.0%} of the intent"
    return best, f"a path of {len(best)} states, {_length(best):.2f} rad, to {share:.0%} of the intent"


def _free_line(a: FloatArray, b: FloatArray, valid: Any, step: float) -> bool:
    """Whether every state on the segment from ``a`` to ``b`` (``(7,)`` each), checked every
    ``step`` rad at most (OMPL's motion check: its resolution times the box's extent), is valid."""
    n = max(1, math.ceil(float(np.linalg.norm(b - a)) / step))
    return all(valid(a + (b - a) * (k / n)) for k in range(1, n + 1))


def _search_aorrtc(ss: Any, q0: FloatArray, goal: FloatArray, c: SearchConfig, stop_after: Any) -> FloatArray | None:
    """One AORRTC search that shortens its path until its budget is spent, shortcut; or None."""
    from ompl import base as ob
    from ompl import geometric as og

    si = ss.getSpaceInformation()
    ss.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))
    ss.setPlanner(og.AORRTC(si))
    ss.solve(stop_after(c.search_checks, c.time_budget_s))
    if not ss.haveExactSolutionPath():
        return None
    if c.simplify_checks > 0:
        ss.simplifySolution(stop_after(c.simplify_checks, c.simplify_s))
    return solution_path(ss, q0, goal)


def _search_rrt_connect(
    ss: Any, q0: FloatArray, goal: FloatArray, c: SearchConfig, stop_after: Any
) -> FloatArray | None:
    """The shortest path of ``attempts`` RRT-Connect searches (each shortcut), stopping at the
    first that finds none within its budget (the others would not either: the budget stays
    bounded); or None."""
    from ompl import geometric as og

    si = ss.getSpaceInformation()
    best: FloatArray | None = None
    for _ in range(c.attempts):
        ss.clear()
        ss.setPlanner(og.RRTConnect(si))
        ss.solve(stop_after(c.search_checks, c.time_budget_s))
        if not ss.haveExactSolutionPath():
            break
        if c.simplify_checks > 0:
            ss.simplifySolution(stop_after(c.simplify_checks, c.simplify_s))
        path = solution_path(ss, q0, goal)
        if path is not None and (best is None or _length(path) < _length(best)):
            best = path
    return best


def _length(path: FloatArray) -> float:
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())


_KEEP = 0.98  # the share of each limit the trapezoids use


def time_polyline(path: FloatArray, limits: Any, dt: float, ds: float = 0.005) -> FloatArray:
    r"""Waypoints ``(K, 2, 7)`` (positions and velocities every ``dt`` s after the start, the last
    at rest at the path's end) of the polyline ``path`` ``(P, 7)`` from rest (module docstring).

    Along the arc length :math:`s` (rad), sampled every ``ds``: on a segment of unit direction
    :math:`d` the path speed is at most :math:`v_s = \min(v_{lim}, \min_j \dot q_{max,j} /
    |d_j|)` (:math:`v_{lim}` the smallest speed-zone limit at the TCP along the segment,
    ``v_max`` outside every zone) and its rate of change at most :math:`a_s = a_{max} / \max_j
    |d_j|`; at a corner from :math:`d` to :math:`d'` the speed is at most :math:`a_{max}\,dt /
    (2 \lVert d' - d \rVert_\infty)` (the turn takes half a period's acceleration, so that the
    velocity changes by at most :math:`1.5\,a_{max}\,dt` in a period); all times 0.98. A
    forward pass (:math:`v_{i+1}^2 \le v_i^2 + 2 a_s\,ds`) and a backward one from rest at
    the end give the fastest such profile; its time :math:`t(s) = \int ds / v` is sampled at
    the periods."""
    path = np.asarray(path, dtype=np.float64)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(path, axis=0), axis=1) > 1e-9])
    path = path[keep]
    if len(path) < 2:
        return np.stack([path[-1], np.zeros(7)])[None]
    seg = np.diff(path, axis=0)
    length = np.linalg.norm(seg, axis=1)
    d = seg / length[:, None]
    big = np.maximum(np.abs(d), 1e-12)
    v_seg = np.empty(len(seg))
    for i in range(len(seg)):
        v_lim = limits.v_max
        if limits.speed_zones:
            t = np.linspace(0.0, 1.0, max(2, math.ceil(length[i] / 0.02) + 1))[:, None]
            v_lim = float(np.min(limits.speed_limit(_tcp(path[i][None] + t * seg[i][None]))))
        v_seg[i] = _KEEP * min(v_lim, float(np.min(limits.qd_max / big[i])))
    a_seg = _KEEP * limits.a_max / np.max(np.abs(d), axis=1)
    # the arc-length grid: every segment cut into pieces of at most ds, corners on the grid
    pieces = np.maximum(1, np.ceil(length / ds).astype(int))
    idx = np.repeat(np.arange(len(seg)), pieces)  # the segment of each piece
    frac = np.concatenate([np.arange(1, n + 1) / n for n in pieces])
    h = (length / pieces)[idx]  # each piece's length
    cap = v_seg[idx].copy()  # the speed at each piece's end
    ends = np.cumsum(pieces) - 1  # the pieces that end at a corner (and the last)
    for i in range(len(seg) - 1):
        turn = float(np.max(np.abs(d[i + 1] - d[i])))
        cap[ends[i]] = min(cap[ends[i]], v_seg[i + 1], 0.5 * _KEEP * limits.a_max * dt / max(turn, 1e-12))
    cap[-1] = 0.0
    acc = a_seg[idx]
    v = np.empty(len(cap) + 1)
    v[0] = 0.0
    for k in range(len(cap)):  # forward: from rest
        v[k + 1] = min(cap[k], math.sqrt(v[k] ** 2 + 2 * acc[k] * h[k]))
    for k in range(len(cap) - 1, -1, -1):  # backward: to rest
        v[k] = min(v[k], math.sqrt(v[k + 1] ** 2 + 2 * acc[k] * h[k]))
    t = np.concatenate([[0.0], np.cumsum(2 * h / np.maximum(v[:-1] + v[1:], 1e-12))])
    n = max(1, math.ceil(t[-1] / dt - 1e-9))
    out = np.zeros((n, 2, 7))
    out[:, 0] = path[-1]
    grid_q = np.concatenate([path[:1], path[idx] + frac[:, None] * seg[idx]])
    for k in range(n - 1):
        tk = dt * (k + 1)
        j = min(int(np.searchsorted(t, tk, side="right")) - 1, len(h) - 1)  # the piece tk falls in
        w = (tk - t[j]) / max(t[j + 1] - t[j], 1e-12)
        out[k, 0] = grid_q[j] + w * (grid_q[j + 1] - grid_q[j])
        out[k, 1] = ((1 - w) * v[j] + w * v[j + 1]) * d[idx[j]]
    return out
