r"""An expert motion planner: OMPL in joint space, toppra time parameterisation, verified plans.

Pipeline of :func:`plan_problem` (pure: a scene, limits, a start and a goal TCP in; a plan out).
Two strategies share steps 2-6 (``strategy``; ``"auto"``: ``insertion`` first when the goal's
point clearance is below ``opening_clearance``, i.e. it lies in an opening, then ``direct``):

* ``direct``: a goal configuration (step 1), one joint-space search to it (steps 2-3).
* ``insertion`` (:mod:`cadp_gym.planning.insertion`): the corridor out of the opening around the
  goal (ray scoring on the scene's point distances), goal configurations with the tool along it,
  an IK continuation along the straight line from the goal out to the pre-insertion point, and a
  joint-space search from the start to the continuation's first configuration; the search's path
  and the insertion are retimed one after the other (each rest to rest). Corridors tilted by
  ``insertion_tilts`` degrees from the best one are tried in turn.

1. **Goal configuration**: :func:`cadp_gym.planning.goal_configuration` (batched IK from
   ``max_ik_seeds`` seeds, the valid solution nearest the start; the insertion's goal
   configuration in an opening), the same rule the CADP path agent solves.
2. **Joint-space problem.** The state space is the box
   :math:`[q^{min} + m, q^{max} - m] \subset \mathbb{R}^7` (``m`` = ``joint_margin`` plus the
   limits' own margin; widened to contain the start). A state is valid iff it satisfies the
   verifier's two configuration barriers,

   .. math::
       \mathrm{SDF}(q, t_0) \ge c \quad (c = \text{clearance, default } \delta_{safe}), \qquad
       B_{joint}(q) \ge 0,

   with :math:`\mathrm{SDF}` the batched sphere-cover distance of
   :meth:`cadp_gym.safety.barriers.Barriers.sdf` (a lower bound of the true distance) against the
   obstacles present at the planning time :math:`t_0` and the table. The search demands
   ``padding`` more (less if the start or the goal has less), room for step 4's spline. Motions
   are checked by OMPL's discrete motion validator: states every ``validity_resolution`` times the
   space's maximum extent along the straight segment.
3. **Search** (``planner``, RRT-Connect by default) within ``time_budget_s``, ``attempts`` times
   (each with its own seed), each followed by OMPL's path simplification (vertex reduction,
   shortcutting, B-spline smoothing; every change re-checked); the shortest path is kept.
4. **Time parameterisation**: :func:`cadp_gym.planning.retime.time_segments`, TOPP-RA under
   the velocity-norm (speed zones included), per-joint velocity and acceleration limits, scaled
   by ``velocity_scale`` and ``acceleration_scale``, each path rest to rest.
5. **Sampling.** :math:`q_k = q(k\,dt)`, ``dt`` = 0.1 s, for the :math:`n` waypoints the motion
   needs (:math:`n = \lceil D / dt \rceil + 1`, :math:`D` its duration); then the goal is held up
   to ``horizon`` waypoints: ``T = max(n, horizon)``. A motion with :math:`n >` ``max_waypoints``
   is a failure (reported, never cut).
6. **Verification.** The sampled plan ``(T, 7)`` goes through
   :class:`cadp_gym.safety.BatchVerifier` (all four barriers at every waypoint, at times
   :math:`t_0 + k\,dt`) and must keep :math:`\lVert \ddot q \rVert_\infty \le a_{max}`; the
   continuous trajectory between the waypoints is also checked every ``dense_check_dt`` s for
   :math:`\mathrm{SDF} \ge` ``between_clearance`` (default: the clearance), both the retimed
   spline and the reference the env executes from the waypoints (cubic Hermite segments with
   central-difference velocities, :func:`cadp_gym.safety.timing.hermite_path`). A plan that fails is a
   failure with the reasons (and ``auto`` tries the next strategy).

:class:`ExpertPlanner` is the :class:`policies.base.Planner` adapter for a cadp_gym env in
``action_mode="chunk"`` (or ``"joint_delta"``).
"""

from __future__ import annotations

import dataclasses
import math
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cadp_gym.planning.checks import finite_number
from cadp_gym.planning.goal import (
    GoalConfig,
    JointProblem,
    corridor_label,
    ik_seeds,
    insertion_lines,
    nearest_valid_ik,
)
from cadp_gym.planning.insertion import Corridor, approach_corridor, point_clearance
from cadp_gym.planning.retime import RetimeConfig, TimedSegments, preload_toppra, time_segments
from cadp_gym.robot import fr3
from cadp_gym.robot.kinematics import tcp_position
from cadp_gym.robot.ompl_space import joint_space_setup, solution_path
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel
from cadp_gym.safety.timing import hermite_path
from cadp_gym.safety.verify import BatchVerifier
from cadp_gym.scene import Scene
from cadp_gym.scene.observation import scene_from_observation
from policies.base import plan_action

__all__ = [
    "MAX_WAYPOINTS_WITHOUT_ENV",
    "PLANNERS",
    "SETTLE_DECISIONS",
    "ExpertPlanner",
    "PlanResult",
    "PlannerConfig",
    "failure_kind",
    "plan_problem",
    "preload",
]

FloatArray = NDArray[np.float64]
Observation = dict[str, NDArray[Any]]
# A plan from plan_problem without an env may need at most this many waypoints (100 s at 10 Hz).
MAX_WAYPOINTS_WITHOUT_ENV = 1000
# Decisions an episode keeps after the motion for the arm to settle at the goal (ExpertPlanner's
# default max_waypoints is the env's max_episode_steps minus these).
SETTLE_DECISIONS = 3
PlannerName = Literal["rrtconnect", "rrt", "rrtstar", "informedrrtstar", "prm", "prmstar", "bitstar"]
# name -> OMPL geometric planner class (all work on a bare RealVectorStateSpace: no projection needed).
PLANNERS: dict[str, str] = {
    "rrtconnect": "RRTConnect",
    "rrt": "RRT",
    "rrtstar": "RRTstar",
    "informedrrtstar": "InformedRRTstar",
    "prm": "PRM",
    "prmstar": "PRMstar",
    "bitstar": "BITstar",
}
_EXACT = "Exact solution"


@dataclass(frozen=True)
class PlannerConfig(GoalConfig, RetimeConfig):
    """Settings of :func:`plan_problem` and :class:`ExpertPlanner`, validated on construction: the
    goal configuration's (:class:`~cadp_gym.planning.GoalConfig`: clearance, joint margin, IK
    seeds, iterations and tolerance, the insertion's corridor and continuation, and ``strategy``,
    below), the retiming's (:class:`~cadp_gym.planning.RetimeConfig`: ``dt``, the velocity and
    acceleration scales, the path and TOPP-RA grid steps) and the search's own.

    Attributes:
        strategy: ``"direct"``: search from the start to a goal configuration; ``"insertion"``:
            search to a pre-insertion configuration in front of the opening around the goal, then a
            straight Cartesian insertion (:mod:`cadp_gym.planning.insertion`); ``"auto"``: insertion
            first when the goal lies in an opening (its point clearance below
            ``opening_clearance``), then direct; otherwise direct only.
        planner: OMPL geometric planner (a key of :data:`PLANNERS`). The optimising ones
            (``rrtstar``, ``bitstar``, ...) use their whole budget, so their result
            depends on the machine's speed; RRT-Connect stops at its first solution
            (deterministic for a seed).
        time_budget_s: OMPL's search time limit per attempt (s); simplification has its own.
        attempts: independent searches (each simplified); the shortest path is kept.
        seed: seed of the IK seeds and of OMPL's random numbers when no generator is given.
        validity_resolution: OMPL's motion-checking resolution, a fraction of the state space's
            maximum extent (about 11 rad for the FR3 box: 0.004 checks every ~0.045 rad).
        horizon: the least number of waypoints of a plan (the policy window): a shorter motion
            is padded by holding the goal.
        max_waypoints: the most waypoints a motion may need (its duration is at most
            ``(max_waypoints - 1) dt``); a longer one is a failure, never cut. ``None``: the env's
            episode in :class:`ExpertPlanner` (``max_episode_steps -`` :data:`SETTLE_DECISIONS`),
            :data:`MAX_WAYPOINTS_WITHOUT_ENV` in :func:`plan_problem` without one.
        simplify: run OMPL's path simplification (shortcutting, vertex reduction, smoothing).
        simplify_budget_s: time limit of the simplification (s; 0 = until it converges).
        padding: extra distance (m) the search keeps on top of ``clearance``: room for the
            spline's deviation from the checked polyline (IK goals need only ``clearance``).
        dense_check_dt: period (s) of the collision check of the continuous trajectory between
            waypoints (0 = off).
        between_clearance: SDF (m) demanded by that check; ``None`` = ``clearance`` (0 would
            only demand no contact of the sphere model).
        long_motion: a verified motion longer than this fraction of ``max_waypoints`` does not
            end the strategy's search: its remaining candidates (corridors) are tried too and the
            shortest verified plan is kept, a margin against the length limit (1 = the first
            verified plan always ends it).
        replan_on_change: :class:`ExpertPlanner` re-plans when the observed obstacles change.
        quiet: silence OMPL's console log (process-wide: OMPL's log level is global).
    """

    planner: PlannerName = "rrtconnect"
    time_budget_s: float = 1.0
    attempts: int = 4
    validity_resolution: float = 0.004
    horizon: int = 50
    max_waypoints: int | None = None
    simplify: bool = True
    simplify_budget_s: float = 1.0
    padding: float = 0.002
    dense_check_dt: float = 0.02
    between_clearance: float | None = None
    long_motion: float = 0.9
    replan_on_change: bool = True
    quiet: bool = True

    def __post_init__(self) -> None:
        GoalConfig.__post_init__(self)
        RetimeConfig.__post_init__(self)

        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"PlannerConfig.{name}: {why}, got {getattr(self, name)!r}")

        if self.planner not in PLANNERS:
            raise bad("planner", f"must be one of {sorted(PLANNERS)}")
        mw = self.max_waypoints
        if mw is not None:
            if isinstance(mw, bool) or not isinstance(mw, (int, np.integer)):
                raise bad("max_waypoints", "must be None or an int")
            object.__setattr__(self, "max_waypoints", int(mw))
            if int(mw) < 2:
                raise bad("max_waypoints", "must be >= 2")
        for name in ("horizon", "attempts"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise bad(name, "must be an int")
            object.__setattr__(self, name, int(v))
        if self.horizon < 2:
            raise bad("horizon", "must be >= 2")
        if self.attempts < 1:
            raise bad("attempts", "must be >= 1")
        for name in ("time_budget_s", "validity_resolution", "simplify_budget_s", "dense_check_dt", "padding",
                     "long_motion"):  # fmt: skip
            v = getattr(self, name)
            if not finite_number(v):
                raise bad(name, "must be a finite number")
            object.__setattr__(self, name, float(v))
        for name in ("time_budget_s", "long_motion"):
            if not getattr(self, name) > 0:
                raise bad(name, "must be > 0")
        if not 0 < self.validity_resolution <= 0.1:
            raise bad("validity_resolution", "must lie in (0, 0.1]")
        if not self.long_motion <= 1:
            raise bad("long_motion", "must lie in (0, 1]")
        for name in ("simplify_budget_s", "dense_check_dt", "padding"):
            if getattr(self, name) < 0:
                raise bad(name, "must be >= 0")
        c = self.between_clearance
        if c is not None:
            if not finite_number(c):
                raise bad("between_clearance", "must be None or a finite number")
            object.__setattr__(self, "between_clearance", float(c))
        for name in ("simplify", "replan_on_change", "quiet"):
            if not isinstance(getattr(self, name), bool):
                raise bad(name, "must be a bool")

    def replace(self, **changes: Any) -> PlannerConfig:
        """A validated copy with ``changes``."""
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True, eq=False)
class PlanResult:
    """The outcome of :func:`plan_problem`.

    Attributes:
        success: whether ``plan`` exists and passed the verification.
        plan: ``(T, 7)`` joint positions at ``dt``, ``T = max(horizon, n)`` where the motion needs
            ``n <= max_waypoints`` waypoints (waypoint 0 = the start; the goal held at the end),
            or ``None``.
        planning_time_s: wall time of the whole call (IK, search, simplification, retiming,
            verification; not the one-off import of OMPL and toppra).
        reason: ``"ok"``, or why it failed (``"<strategy>: <why>"`` for each strategy tried).
        path: ``(K, 7)`` the geometric path (after simplification; for ``insertion`` the search's
            path to the pre-insertion configuration, then the insertion), or ``None``.
        goal_q: ``(7,)`` the goal configuration, or ``None`` if IK found none.
        duration_s: the time-parameterised motion's duration (s; ``nan`` without one).
        timings: seconds per stage (``<strategy>_search``: IK, search and simplification;
            ``<strategy>_retime_verify``: TOPP-RA, sampling and verification).
        strategy: the strategy that produced the plan (``"direct"`` or ``"insertion"``; ``""``
            on failure).
    """

    success: bool
    plan: FloatArray | None
    planning_time_s: float
    reason: str
    path: FloatArray | None = None
    goal_q: FloatArray | None = None
    duration_s: float = math.nan
    timings: dict[str, float] = dataclasses.field(default_factory=dict)
    strategy: str = ""


def _frozen(a: FloatArray | None) -> FloatArray | None:
    if a is not None:
        a = np.array(a, dtype=np.float64)
        a.setflags(write=False)
    return a


def preload(ompl: bool = True) -> None:
    """Import toppra (and OMPL's bindings with ``ompl``) now. Their first import costs a process
    0.5-0.9 s on the project's 2-core machine (toppra pulls in scipy's and matplotlib's modules),
    which would otherwise fall on its first retiming; the planners call this before their clocks
    start, and :class:`~policies.path_diffusion.PathDiffusionAgent` at construction."""
    preload_toppra()
    if ompl:
        _ompl()


def _ompl() -> tuple[Any, Any, Any]:
    try:
        from ompl import base as ob
        from ompl import geometric as og
        from ompl import util as ou
    except ImportError as e:  # pragma: no cover - the environment ships it
        raise ImportError("ExpertPlanner needs OMPL's Python bindings: pip install ompl") from e
    return ob, og, ou


def _search_once(
    prob: JointProblem, cfg: PlannerConfig, q_start: FloatArray, q_goal: FloatArray, ompl_seed: int
) -> tuple[FloatArray | None, str, float, float]:
    """One OMPL search (and simplification): ``(K, 7)`` path or ``None``, a reason, the search and
    simplification times."""
    _, og, ou = _ompl()
    if cfg.quiet:
        ou.setLogLevel(ou.LOG_NONE)
    # A fresh seed for OMPL's generator of seeds: every RNG that OMPL creates after this (the
    # planner's sampler, the simplifier's) is then the same for the same seed.
    ou.RNG.setSeed(int(ompl_seed))
    lo = np.minimum(prob.lo, q_start)
    hi = np.maximum(prob.hi, q_start)
    ss = joint_space_setup(lo, hi, lambda q: prob.valid(q, prob.padding)[0], cfg.validity_resolution, q_start, q_goal)
    si = ss.getSpaceInformation()
    ss.setPlanner(getattr(og, PLANNERS[cfg.planner])(si))
    tic = time.perf_counter()
    status = ss.solve(cfg.time_budget_s)
    t_search = time.perf_counter() - tic
    if not ss.haveExactSolutionPath():
        return None, f"{cfg.planner} found no path in {cfg.time_budget_s:.2f} s ({status.asString()})", t_search, 0.0
    tic = time.perf_counter()
    if cfg.simplify:
        ss.simplifySolution(cfg.simplify_budget_s)
    t_simp = time.perf_counter() - tic
    path = solution_path(ss, q_start, q_goal)
    if path is None:
        return None, f"{cfg.planner} returned a path that does not join start and goal", t_search, t_simp
    return path, "ok", t_search, t_simp


def _search(
    prob: JointProblem, cfg: PlannerConfig, q_start: FloatArray, q_goal: FloatArray, rng: np.random.Generator
) -> tuple[FloatArray | None, str, float, float]:
    r"""``attempts`` searches with seeds from ``rng``; the shortest path (joint-space length
    :math:`\sum_k \lVert q_{k+1} - q_k \rVert_2`, which bounds the duration at the norm limit)."""
    best: FloatArray | None = None
    best_len = math.inf
    why = "no attempt"
    t_search = t_simp = 0.0
    for seed in rng.integers(1, 2**31 - 1, size=cfg.attempts):
        path, reason, ts, tsi = _search_once(prob, cfg, q_start, q_goal, int(seed))
        t_search += ts
        t_simp += tsi
        if path is None:
            why = reason
            continue
        length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
        if length < best_len:
            best, best_len = path, length
    if best is None:
        return None, f"{why}, in all {cfg.attempts} attempt(s)", t_search, t_simp
    return best, "ok", t_search, t_simp


@dataclass
class _Candidate:
    """What a strategy hands to the common back end: geometric paths (retimed one by one, each
    rest to rest), their concatenation and the goal configuration; or why it has none."""

    paths: list[FloatArray] | None
    reason: str
    goal_q: FloatArray | None = None

    @property
    def path(self) -> FloatArray | None:
        if not self.paths:
            return None
        return np.concatenate([self.paths[0], *(p[1:] for p in self.paths[1:])])


def _padding(prob: JointProblem, cfg: PlannerConfig, ends: FloatArray) -> float:
    """The search's padding, lowered to what the path's ends ``(2, 7)`` themselves have."""
    sd = prob.sdf(ends, prob.t0)
    return float(np.clip(min(cfg.padding, *(sd - prob.clearance)), 0.0, None))


def _direct(
    prob: JointProblem, cfg: PlannerConfig, qs: FloatArray, goal: FloatArray, gen: np.random.Generator
) -> Iterator[_Candidate]:
    """Strategy ``direct``: a goal configuration, then a joint-space search to it (one candidate)."""
    q_goal, why = nearest_valid_ik(prob, cfg, qs, goal, gen)  # (7,) or None
    if q_goal is None:
        yield _Candidate(None, why)
        return
    if float(np.linalg.norm(q_goal - qs)) < 1e-9:  # already there: hold
        yield _Candidate([], "ok", q_goal)
        return
    prob.padding = _padding(prob, cfg, np.stack([qs, q_goal]))
    path, why, _, _ = _search(prob, cfg, qs, q_goal, gen)
    yield _Candidate(None if path is None else [path], why, q_goal)


def _insertion(
    prob: JointProblem,
    cfg: PlannerConfig,
    scene: Scene,
    qs: FloatArray,
    goal: FloatArray,
    gen: np.random.Generator,
) -> Iterator[_Candidate]:
    """Strategy ``insertion`` (:mod:`cadp_gym.planning.insertion`): for each corridor out of the
    opening (the best, then the tilted ones), goal configurations with the tool along it, IK
    continuation out to the pre-insertion configuration, and a joint-space search from the start
    to it. Yields one candidate per corridor tried (the caller stops at the first that verifies)."""
    corridors = approach_corridor(
        scene, goal, tcp_position(qs), prob.t0, free_clearance=cfg.free_clearance, tool_radius=fr3.EE_RADIUS,
        tilts=cfg.insertion_tilts,
    )  # fmt: skip
    if not corridors:
        yield _Candidate(None, f"no corridor of clearance >= {fr3.EE_RADIUS} m leads out of the goal's surroundings")
        return
    if corridors[0].length < cfg.insertion_step:
        yield _Candidate(None, f"the goal is in no opening (point clearance >= free_clearance {cfg.free_clearance} m)")
        return
    seeds = ik_seeds(prob, cfg.insertion_ik_seeds, qs, gen)
    for corridor in corridors[: cfg.insertion_corridors]:
        yield _insertion_along(prob, cfg, qs, goal, seeds, corridor, gen)


def _insertion_along(
    prob: JointProblem,
    cfg: PlannerConfig,
    qs: FloatArray,
    goal: FloatArray,
    seeds: FloatArray,
    corridor: Corridor,
    gen: np.random.Generator,
) -> _Candidate:
    """The insertion along one corridor (see :func:`_insertion`): a search from the start to the
    pre-insertion configuration of the fastest insertions, the first two tried."""
    lines, why, q0 = insertion_lines(prob, cfg, qs, goal, seeds, corridor)
    if lines is None:
        return _Candidate(None, why, q0)
    for line in lines[:2]:
        pre = line[0]
        prob.padding = _padding(prob, cfg, np.stack([qs, pre]))
        path, why, _, _ = _search(prob, cfg, qs, pre, gen)
        if path is not None:
            return _Candidate([path, line], "ok", line[-1])
    return _Candidate(None, f"{corridor_label(corridor)}: to the pre-insertion configuration: {why}", lines[0, -1])


def plan_problem(
    scene: Scene,
    limits: SafetyLimits,
    q_start: ArrayLike,
    goal_tcp: ArrayLike,
    rng: np.random.Generator | int | None = None,
    config: PlannerConfig | None = None,
    model: RobotModel | None = None,
    t0: float = 0.0,
) -> PlanResult:
    """Plan a verified ``(T, 7)`` motion from ``q_start`` ``(7,)`` to a configuration with the TCP
    at ``goal_tcp`` ``(3,)`` in ``scene`` (see the module docstring for the steps);
    ``T = max(horizon, n)`` with ``n <= max_waypoints`` the waypoints the motion needs.

    Pure: no env. ``rng`` (a generator or a seed; default ``config.seed``) draws the IK seeds and
    OMPL's seed, so the same seed gives the same plan (unless the search runs out of time).
    ``model`` is the robot model (default: the FR3 with a 1 cm sphere cover, the env's);
    ``t0`` the time of waypoint 0 (moving obstacles are planned around as they are at ``t0``
    and verified as they move). Never raises for an unsolvable problem: ``success`` is False and
    ``reason`` says why (per strategy tried); malformed inputs raise ``ValueError``/``TypeError``.
    """
    preload()  # imported once per process (slow): not counted as planning time
    tic = time.perf_counter()
    cfg = PlannerConfig() if config is None else config
    if not isinstance(cfg, PlannerConfig):
        raise TypeError(f"config must be a PlannerConfig, got {type(config).__name__}")
    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be a cadp_gym.scene.Scene, got {type(scene).__name__}")
    if not isinstance(limits, SafetyLimits):
        raise TypeError(f"limits must be SafetyLimits, got {type(limits).__name__}")
    qs = np.asarray(q_start, dtype=np.float64).reshape(-1)
    goal = np.asarray(goal_tcp, dtype=np.float64).reshape(-1)
    if qs.shape != (7,) or not np.all(np.isfinite(qs)):
        raise ValueError(f"q_start must be 7 finite joint angles, got {q_start!r}")
    if goal.shape != (3,) or not np.all(np.isfinite(goal)):
        raise ValueError(f"goal_tcp must be a finite (3,) position, got {goal_tcp!r}")
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(cfg.seed if rng is None else rng)
    model = RobotModel.fr3() if model is None else model
    prob = JointProblem(scene, limits, model, cfg, float(t0), cfg.padding)
    timings: dict[str, float] = {}
    max_wp = MAX_WAYPOINTS_WITHOUT_ENV if cfg.max_waypoints is None else cfg.max_waypoints

    def fail(reason: str, cand: _Candidate | None = None, duration: float = math.nan) -> PlanResult:
        path = None if cand is None else cand.path
        goal_q = None if cand is None else cand.goal_q
        return PlanResult(
            False, None, time.perf_counter() - tic, reason, _frozen(path), _frozen(goal_q), duration, timings
        )

    if not prob.valid(qs)[0]:
        sdf0 = float(prob.sdf(qs[None], prob.t0)[0])
        return fail(f"start configuration invalid: SDF {sdf0:.3f} m (clearance {prob.clearance:.3f}) or joint limits")
    if cfg.strategy == "auto":
        in_opening = float(point_clearance(scene, goal, prob.t0)) < cfg.opening_clearance
        strategies = ["insertion", "direct"] if in_opening else ["direct"]
    else:
        strategies = [cfg.strategy]
    failures: list[str] = []
    last: _Candidate | None = None  # the failed candidate that got furthest, for the result
    last_duration = math.nan
    best: tuple[FloatArray, _Candidate, float, str] | None = None  # the shortest verified plan
    for name in strategies:
        t = time.perf_counter()
        found = (
            _insertion(prob, cfg, scene, qs, goal, gen) if name == "insertion" else _direct(prob, cfg, qs, goal, gen)
        )
        for cand in found:  # one per corridor for insertion, one for direct
            timings[f"{name}_search"] = timings.get(f"{name}_search", 0.0) + time.perf_counter() - t
            if cand.paths is None:
                failures.append(f"{name}: {cand.reason}")
                if last is None or (last.goal_q is None and cand.goal_q is not None):
                    last = cand
                t = time.perf_counter()
                continue
            t = time.perf_counter()
            out, why, duration = _finish(prob, cfg, scene, limits, model, qs, cand, max_wp)
            timings[f"{name}_retime_verify"] = timings.get(f"{name}_retime_verify", 0.0) + time.perf_counter() - t
            if out is not None:
                if best is None or duration < best[2]:
                    best = (out, cand, duration, name)
                if duration <= cfg.long_motion * (max_wp - 1) * cfg.dt:
                    break
                t = time.perf_counter()  # near the length limit: look for a shorter one
                continue
            failures.append(f"{name}: {why}")
            last, last_duration = cand, duration
            t = time.perf_counter()
        if best is not None:
            out, cand, duration, name = best
            return PlanResult(
                True, _frozen(out), time.perf_counter() - tic, "ok", _frozen(cand.path), _frozen(cand.goal_q),
                duration, timings, name,
            )  # fmt: skip
    return fail("; ".join(failures), last, last_duration)


def _finish(
    prob: JointProblem,
    cfg: PlannerConfig,
    scene: Scene,
    limits: SafetyLimits,
    model: RobotModel,
    qs: FloatArray,
    cand: _Candidate,
    max_wp: int,
) -> tuple[FloatArray | None, str, float]:
    """Retime, sample and verify a strategy's paths: ``(plan (T, 7) or None, reason, duration)``."""
    assert cand.paths is not None and cand.goal_q is not None
    timed: TimedSegments | None = None
    if not cand.paths:  # already at the goal: hold
        plan = np.repeat(qs[None], cfg.horizon, axis=0)
        duration = 0.0
    else:
        timed, why = time_segments(cand.paths, limits, cfg)
        if timed is None:
            return None, why, math.nan
        duration = timed.duration
        n_wp = math.ceil(duration / cfg.dt - 1e-9) + 1
        if n_wp > max_wp:
            return None, f"motion needs {n_wp} waypoints ({duration:.2f} s) > max_waypoints {max_wp}", duration
        plan = timed(np.arange(max(n_wp, cfg.horizon)) * cfg.dt)
        plan[0] = qs
    verifier = BatchVerifier(scene, limits=limits, model=model, t0=prob.t0)
    rep = verifier.verify(plan, cfg.dt)
    reasons = list(rep.reasons[0])
    if float(rep.max_acceleration[0]) > limits.a_max * (1 + 1e-9):
        reasons.append(f"acceleration {float(rep.max_acceleration[0]):.3f} rad/s^2 above a_max {limits.a_max}")
    if timed is not None and cfg.dense_check_dt > 0 and not reasons:
        need = prob.clearance if cfg.between_clearance is None else cfg.between_clearance

        def clash(label: str, q: FloatArray, t: FloatArray) -> str | None:
            sd = prob.sdf(q, prob.t0 + t)
            j = int(np.argmin(sd))
            return f"{label}: SDF {float(sd[j]):.4f} m < {need:.4f} m at t = {t[j]:.2f} s" if sd[j] < need else None

        td = np.arange(0.0, duration + cfg.dense_check_dt, cfg.dense_check_dt)
        clashes = clash("between waypoints", timed(td), td)
        if clashes is None:
            # the reference the env executes: cubic Hermite segments through the waypoints with the
            # chunk mode's central-difference velocities (at rest at both ends), a millimetre or so
            # off the retimed spline, which matters where the clearance is zero
            v = np.zeros_like(plan)
            v[1:-1] = (plan[2:] - plan[:-2]) / (2 * cfg.dt)
            n_sub = max(1, math.ceil(cfg.dt / cfg.dense_check_dt - 1e-9))
            qe = hermite_path(plan, v, cfg.dt, n_sub)
            clashes = clash("executed reference", qe, np.arange(len(qe), dtype=np.float64) * (cfg.dt / n_sub))
        if clashes is not None:
            reasons.append(clashes)
    if reasons:
        return None, "verification failed: " + "; ".join(reasons), duration
    return plan, "ok", duration


def failure_kind(reason: str) -> str:
    """A failure reason without its numbers (``"needs 65 waypoints (6.3 s)"`` ->
    ``"needs # waypoints (# s)"``), so that equal causes count together."""
    return re.sub(r"-?\d+(\.\d+)?(e-?\d+)?", "#", reason)


class ExpertPlanner:
    r"""The :class:`policies.base.Planner` of :func:`plan_problem` for a cadp_gym env.

    ``ExpertPlanner(env, config)``, an evaluated agent, plans at every (re-)plan in the scene the
    observation shows (:func:`cadp_gym.scene.observation.scene_from_observation`: an obstacle that
    has not appeared is unknown to it) and reads the env's documented attributes
    ``env.unwrapped.table_height``, ``.safety_limits``, ``.config`` (``dt``, ``chunk_size``,
    ``action_mode``, ``sphere_eps``, ``max_episode_steps``; ``env.spec.max_episode_steps`` when
    set) and ``.time``; start and goal come from the observation (``qpos``, ``goal``).
    ``ExpertPlanner(env, config, oracle=True)`` plans in the env's ground truth
    ``env.unwrapped.scene`` instead: the expert as the oracle of data collection
    (:mod:`policies.expert.collect`), never an evaluated agent. ``ExpertPlanner(config=...)``
    without an env only offers :meth:`plan_problem`.

    Plans are as long as the motion needs: with ``max_waypoints=None`` a (re-)plan at episode
    time :math:`t` may need up to :math:`N - \mathrm{round}(t / dt) -` :data:`SETTLE_DECISIONS`
    waypoints (:math:`N` = ``max_episode_steps``), so that the motion ends inside the episode
    with time to settle; a longer motion is a failure (:attr:`result`'s reason says so).

    * ``reset(obs, info)`` plans from ``obs["qpos"]`` to ``obs["goal"]``; the outcome is
      :attr:`result` (on failure the plan holds the observed configuration).
    * ``act(obs)`` at decision ``k`` after planning: ``chunk`` mode, the normalised waypoints
      ``plan[k+1 : k+1+chunk_size]`` ``(chunk_size, 7)``, padded with the last waypoint (the env
      executes the first one; the second shapes its velocity); ``joint_delta`` mode,
      ``(plan[k+1] - plan[k]) / (max_joint_speed dt)``, clipped to [-1, 1].
    * ``plan(obs)`` the remaining plan ``plan[k:]``, ``(max(horizon, T - k), 7)`` (goal-padded
      when fewer than ``horizon`` waypoints are left).

    Both re-plan first (from ``obs["qpos"]``, at the env's time) when ``replan_on_change`` and
    ``obs["obstacles"]`` or ``obs["obstacle_mask"]`` differ from those at planning time (never in
    a static scene). A re-plan assumes the arm at rest: with moving obstacles it re-plans at every
    decision and is not a dynamic-obstacle planner.
    """

    def __init__(self, env: Any | None = None, config: PlannerConfig | None = None, oracle: bool = False) -> None:
        if isinstance(env, PlannerConfig) and config is None:
            env, config = None, env
        self.config = PlannerConfig() if config is None else config
        if not isinstance(self.config, PlannerConfig):
            raise TypeError(f"config must be a PlannerConfig, got {type(config).__name__}")
        self.env = env
        self.oracle = bool(oracle)
        eps = 0.01
        self.episode_steps = 0  # decisions per episode (the env's; 0 without one)
        if env is not None:
            u = getattr(env, "unwrapped", env)
            if not hasattr(u, "config") or not hasattr(type(u), "scene" if oracle else "table_height"):
                raise TypeError(f"ExpertPlanner needs a cadp_gym FR3 env, got {type(env).__name__}")
            env_dt = float(u.config.dt)
            if abs(env_dt - self.config.dt) > 1e-12:
                raise ValueError(f"PlannerConfig.dt={self.config.dt} differs from the env's decision period {env_dt}")
            eps = float(u.config.sphere_eps)
            spec = getattr(env, "spec", None)
            steps = getattr(spec, "max_episode_steps", None)
            # The episode's length: the TimeLimit that gym.make put around the env, else the config's.
            self.episode_steps = int(steps) if steps else int(u.config.max_episode_steps)
        self.model = RobotModel.fr3(sphere_eps=eps)
        self._rng = np.random.default_rng(self.config.seed)
        self.result: PlanResult | None = None
        self._plan: FloatArray | None = None
        self._k = 0
        self._obstacles: tuple[FloatArray, FloatArray] | None = None
        self.replans = 0

    # ------------------------------------------------------------------ pure planning
    def plan_problem(
        self,
        scene: Scene,
        limits: SafetyLimits,
        q_start: ArrayLike,
        goal_tcp: ArrayLike,
        rng: np.random.Generator | int | None = None,
        t0: float = 0.0,
    ) -> PlanResult:
        """:func:`plan_problem` with this planner's config and robot model."""
        return plan_problem(scene, limits, q_start, goal_tcp, rng, self.config, self.model, t0)

    # ------------------------------------------------------------------ Policy protocol
    def _unwrapped(self) -> Any:
        if self.env is None:
            raise RuntimeError("ExpertPlanner(env, config) needs the env for reset/act/plan")
        return getattr(self.env, "unwrapped", self.env)

    def _replan(self, obs: Observation) -> None:
        u = self._unwrapped()
        q = np.asarray(obs["qpos"], dtype=np.float64)
        # One generator per episode, seeded by the config: the same seed gives the same plans.
        cfg = self.config
        if cfg.max_waypoints is None:
            elapsed = round(float(u.time) / float(u.config.dt))
            cfg = cfg.replace(max_waypoints=max(2, self.episode_steps - elapsed - SETTLE_DECISIONS))
        if self.oracle:  # the ground truth, obstacles yet to appear included (data collection only)
            scene, t0 = u.scene, float(u.time)
        else:  # what the observation shows, posed now (its t = 0)
            scene, t0 = scene_from_observation(obs, u.table_height), 0.0
        self.result = plan_problem(scene, u.safety_limits, q, obs["goal"], self._rng, cfg, self.model, t0)
        if self.result.success and self.result.plan is not None:
            self._plan = np.array(self.result.plan)
        else:
            self._plan = np.repeat(q[None], self.config.horizon, axis=0)
        self._k = 0
        self._obstacles = (np.array(obs["obstacles"], copy=True), np.array(obs["obstacle_mask"], copy=True))

    def _changed(self, obs: Observation) -> bool:
        if self._obstacles is None:
            return True
        rows, mask = self._obstacles
        return not (np.array_equal(rows, obs["obstacles"]) and np.array_equal(mask, obs["obstacle_mask"]))

    def _ensure(self, obs: Observation) -> FloatArray:
        if self._plan is None:
            raise RuntimeError("call reset(obs, info) before act/plan")
        if self.config.replan_on_change and self._changed(obs):
            self.replans += 1
            self._replan(obs)
        assert self._plan is not None
        return self._plan

    def reset(self, obs: Observation, info: dict[str, Any] | None = None) -> None:
        """Plan the episode (see the class docstring)."""
        self._rng = np.random.default_rng(self.config.seed)
        self.replans = 0
        self._replan(obs)

    def plan(self, obs: Observation) -> FloatArray:
        """The remaining plan from the current decision, ``(max(horizon, remaining), 7)``
        (goal-padded)."""
        p = self._ensure(obs)
        rest = p[min(self._k, len(p) - 1) :]
        pad = np.repeat(rest[-1:], max(0, self.config.horizon - len(rest)), axis=0)
        return np.concatenate([rest, pad])[: max(self.config.horizon, len(rest))]

    def act(self, obs: Observation) -> NDArray[np.float32]:
        """The env action of the current decision (then the decision counter advances)."""
        p = self._ensure(obs)
        self._k += 1
        return plan_action(p, self._k - 1, self._unwrapped().config)
