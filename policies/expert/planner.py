r"""An expert motion planner: OMPL in joint space, toppra time parameterisation, verified plans.

Pipeline of :func:`plan_problem` (pure: a scene, limits, a start and a goal TCP in; a plan out).
Two strategies share steps 2-6 (``strategy``; ``"auto"``: ``insertion`` first when the goal's
point clearance is below ``opening_clearance``, i.e. it lies in an opening, then ``direct``):

* ``direct``: a goal configuration (step 1), one joint-space search to it (steps 2-3).
* ``insertion`` (:mod:`policies.expert.insertion`): the corridor out of the opening around the
  goal (ray scoring on the scene's point distances), goal configurations with the tool along it,
  an IK continuation along the straight line from the goal out to the pre-insertion point, and a
  joint-space search from the start to the continuation's first configuration; the search's path
  and the insertion are retimed one after the other (each rest to rest). Corridors tilted by
  ``insertion_tilts`` degrees from the best one are tried in turn.

1. **Goal configuration.** Batched damped-least-squares IK (:func:`cadp_gym.robot.ik.solve_ik`)
   for the goal TCP position :math:`p^*` from ``max_ik_seeds`` seeds (the start, perturbations of
   it, uniform draws in the joint box). A solution :math:`q_g` is kept if
   :math:`\lVert p(q_g) - p^* \rVert \le` ``ik_tolerance`` and it is valid (step 2); the kept one
   nearest the start, :math:`\arg\min \lVert q_g - q_s \rVert_2`, is the goal. Free tool
   orientation first, then the tool axis horizontal and radial, along the approach, straight down;
   then all of them again from four times the seeds.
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
4. **Time parameterisation.** The simplified polyline is densified to ``path_step`` rad, made a
   cubic spline :math:`q(s)` over its chord length, and retimed by TOPP-RA, rest to rest, under

   .. math::
       \lVert q'(s)\,\dot s \rVert_2 \le \alpha_v\, v_{max}(q(s)), \qquad
       |q'_j(s)\,\dot s| \le \alpha_v\, \dot q^{max}_j, \qquad
       |q'_j(s)\,\ddot s + q''_j(s)\,\dot s^2| \le \alpha_a\, a_{max},

   (:math:`\alpha_v, \alpha_a` = ``velocity_scale``, ``acceleration_scale``; :math:`v_{max}(q(s))`
   the lowest speed-zone limit at the TCP of :math:`q(\sigma)` for
   :math:`|\sigma - s| \le 1.5\, dt\, \alpha_v v_{max}`: the zone's speed holds one waypoint
   period before the TCP enters and after it leaves, since the waypoints' finite differences and
   the env's cubic segments blend neighbouring speeds). The norm bound is exact: it enters
   TOPP-RA as the per-joint bounds :math:`\alpha_v v_{max} |q'_j| / \lVert q' \rVert`, which all
   give :math:`\dot s \le \alpha_v v_{max} / \lVert q' \rVert`. If the dense samples still exceed
   the norm bound, the whole trajectory is slowed uniformly (:math:`t \mapsto t / k`, which scales
   velocities by :math:`1/k` and accelerations by :math:`1/k^2`).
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
import functools
import logging
import math
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import minimum_filter1d

from cadp_gym.envs.config import FR3EnvConfig
from cadp_gym.robot import fr3
from cadp_gym.robot.ik import solve_ik
from cadp_gym.robot.kinematics import tcp_position
from cadp_gym.robot.ompl_space import joint_space_setup, solution_path
from cadp_gym.safety.barriers import Barriers, finite_differences
from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel
from cadp_gym.safety.timing import hermite_path
from cadp_gym.safety.verify import BatchVerifier
from cadp_gym.scene import Scene
from cadp_gym.scene.observation import scene_from_observation
from policies.base import plan_action
from policies.expert.insertion import Corridor, approach_corridor, insertion_paths, point_clearance

__all__ = [
    "MAX_WAYPOINTS_WITHOUT_ENV",
    "PLANNERS",
    "SETTLE_DECISIONS",
    "STRATEGIES",
    "ExpertPlanner",
    "PlanResult",
    "PlannerConfig",
    "failure_kind",
    "goal_configuration",
    "plan_problem",
    "preload",
    "executed_speed_ratio",
    "retime_path",
]

FloatArray = NDArray[np.float64]
Observation = dict[str, NDArray[Any]]
Strategy = Literal["auto", "direct", "insertion"]
STRATEGIES: tuple[str, ...] = ("auto", "direct", "insertion")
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
class PlannerConfig:
    """Settings of :func:`plan_problem` and :class:`ExpertPlanner`, validated on construction.

    Attributes:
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
        dt: waypoint period (s); the env's decision period.
        simplify: run OMPL's path simplification (shortcutting, vertex reduction, smoothing).
        simplify_budget_s: time limit of the simplification (s; 0 = until it converges).
        clearance: distance (m) demanded from obstacles and the table; ``None`` = the limits'
            ``delta_safe`` (what the verifier checks).
        padding: extra distance (m) the search keeps on top of ``clearance``: room for the
            spline's deviation from the checked polyline (IK goals need only ``clearance``).
        joint_margin: distance (rad) the planner keeps from the joint limits, on top of the
            limits' own ``joint_margin``.
        max_ik_seeds: IK seeds for the goal configuration (four times as many in a second round
            when none of the first gives a valid one).
        ik_iterations: damped-least-squares iterations per IK solve.
        ik_tolerance: largest TCP error (m) of an accepted goal configuration.
        velocity_scale, acceleration_scale: fractions of ``v_max`` (norm), ``qd_max`` (per joint)
            and ``a_max`` (per joint) the trajectory may use; the rest is room for the tracking
            controller and the cubic segments between waypoints.
        path_step: densification of the polyline before the spline (rad).
        topp_grid_step: arc length (rad) between TOPP-RA's grid points, where its constraints
            hold (100 to 2,000 points a path); its cost grows with their number. The executed
            speeds are checked densely after it either way (:func:`retime_path`).
        dense_check_dt: period (s) of the collision check of the continuous trajectory between
            waypoints (0 = off).
        between_clearance: SDF (m) demanded by that check; ``None`` = ``clearance`` (0 would
            only demand no contact of the sphere model).
        strategy: ``"direct"``: search from the start to a goal configuration; ``"insertion"``:
            search to a pre-insertion configuration in front of the opening around the goal, then a
            straight Cartesian insertion (:mod:`policies.expert.insertion`); ``"auto"``: insertion
            first when the goal lies in an opening (its point clearance below
            ``opening_clearance``), then direct; otherwise direct only.
        opening_clearance: point clearance (m) of the goal TCP below which ``"auto"`` treats the
            goal as inside an opening.
        free_clearance: point clearance (m) that ends the insertion corridor (the pre-insertion
            TCP): the tool is out of the opening there.
        insertion_step: TCP step (m) of the IK continuation along the insertion line.
        insertion_goals: goal configurations (tool along the corridor, the clearest first) from
            which the continuation starts.
        insertion_ik_seeds: IK seeds for those goal configurations (the tool axis constraint
            leaves few valid solutions in a tight opening).
        insertion_axis_weight: weight (m) of the tool-axis error against the TCP error in the
            continuation (:func:`policies.expert.insertion.track_point`); small: the position
            has priority and the tool tilts where a joint limit forces it.
        insertion_tilts: angles (degrees) by which further corridors are tilted from the best
            one (:func:`policies.expert.insertion.approach_corridor`), tried in turn when the
            best fails.
        insertion_corridors: the most corridors tried (the best one included).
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
    seed: int = 0
    validity_resolution: float = 0.004
    horizon: int = 50
    max_waypoints: int | None = None
    dt: float = FR3EnvConfig().dt  # the env's decision period
    simplify: bool = True
    simplify_budget_s: float = 1.0
    clearance: float | None = None
    padding: float = 0.002
    joint_margin: float = 0.02
    max_ik_seeds: int = 64
    ik_iterations: int = 100
    ik_tolerance: float = 1e-3
    velocity_scale: float = 0.9
    acceleration_scale: float = 0.9
    path_step: float = 0.05
    topp_grid_step: float = 0.01
    dense_check_dt: float = 0.02
    between_clearance: float | None = None
    strategy: Strategy = "auto"
    opening_clearance: float = 0.1
    free_clearance: float = 0.12
    insertion_step: float = 0.005
    insertion_goals: int = 32
    insertion_ik_seeds: int = 256
    insertion_axis_weight: float = 0.02
    insertion_tilts: tuple[float, ...] = (8.0,)
    insertion_corridors: int = 9
    long_motion: float = 0.9
    replan_on_change: bool = True
    quiet: bool = True

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"PlannerConfig.{name}: {why}, got {getattr(self, name)!r}")

        if self.planner not in PLANNERS:
            raise bad("planner", f"must be one of {sorted(PLANNERS)}")
        if self.strategy not in STRATEGIES:
            raise bad("strategy", f"must be one of {list(STRATEGIES)}")
        mw = self.max_waypoints
        if mw is not None:
            if isinstance(mw, bool) or not isinstance(mw, (int, np.integer)):
                raise bad("max_waypoints", "must be None or an int")
            object.__setattr__(self, "max_waypoints", int(mw))
            if int(mw) < 2:
                raise bad("max_waypoints", "must be >= 2")
        for name in (
            "seed",
            "horizon",
            "attempts",
            "max_ik_seeds",
            "ik_iterations",
            "insertion_goals",
            "insertion_ik_seeds",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise bad(name, "must be an int")
            object.__setattr__(self, name, int(v))
        if self.seed < 0:
            raise bad("seed", "must be >= 0")
        if self.horizon < 2:
            raise bad("horizon", "must be >= 2")
        for name in (
            "attempts",
            "max_ik_seeds",
            "ik_iterations",
            "insertion_goals",
            "insertion_ik_seeds",
            "insertion_corridors",
        ):
            if getattr(self, name) < 1:
                raise bad(name, "must be >= 1")
        floats = (
            "time_budget_s",
            "validity_resolution",
            "dt",
            "simplify_budget_s",
            "joint_margin",
            "ik_tolerance",
            "velocity_scale",
            "acceleration_scale",
            "path_step",
            "topp_grid_step",
            "dense_check_dt",
            "padding",
            "opening_clearance",
            "free_clearance",
            "insertion_step",
            "insertion_axis_weight",
            "long_motion",
        )
        for name in floats:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
                raise bad(name, "must be a finite number")
            object.__setattr__(self, name, float(v))
        for name in (
            "time_budget_s",
            "dt",
            "ik_tolerance",
            "path_step",
            "topp_grid_step",
            "insertion_step",
            "free_clearance",
            "insertion_axis_weight",
            "long_motion",
        ):
            if not getattr(self, name) > 0:
                raise bad(name, "must be > 0")
        if not 0 < self.validity_resolution <= 0.1:
            raise bad("validity_resolution", "must lie in (0, 0.1]")
        for name in ("velocity_scale", "acceleration_scale", "long_motion"):
            if not 0 < getattr(self, name) <= 1:
                raise bad(name, "must lie in (0, 1]")
        for name in ("simplify_budget_s", "joint_margin", "dense_check_dt", "padding"):
            if getattr(self, name) < 0:
                raise bad(name, "must be >= 0")
        for name in ("clearance", "between_clearance"):
            c = getattr(self, name)
            if c is None:
                continue
            if isinstance(c, bool) or not isinstance(c, (int, float, np.integer, np.floating)) or not math.isfinite(c):
                raise bad(name, "must be None or a finite number")
            object.__setattr__(self, name, float(c))
        tilts = self.insertion_tilts
        if not isinstance(tilts, tuple) or not all(
            isinstance(a, (int, float)) and not isinstance(a, bool) and 0 < a < 90 for a in tilts
        ):
            raise bad("insertion_tilts", "must be a tuple of angles in (0, 90) degrees")
        object.__setattr__(self, "insertion_tilts", tuple(float(a) for a in tilts))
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


def _toppra() -> tuple[Any, Any, Any]:
    try:
        import toppra as ta
        import toppra.algorithm as algo
        import toppra.constraint as constraint
    except ImportError as e:  # pragma: no cover - the environment ships it
        raise ImportError("ExpertPlanner needs toppra: pip install toppra") from e
    logging.getLogger("toppra").setLevel(logging.ERROR)
    return ta, algo, constraint


@functools.lru_cache(maxsize=8)
def _acceleration_constraint(a_max: float) -> Any:
    """TOPP-RA's joint acceleration constraint ``|qdd_j| <= a_max``, built once per bound: it holds
    no state of a path, and building it formats its bounds into a description (about 0.5 ms)."""
    _, _, constraint = _toppra()
    return constraint.JointAccelerationConstraint(np.full(7, a_max))


def preload(ompl: bool = True) -> None:
    """Import toppra (and OMPL's bindings with ``ompl``) now. Their first import costs a process
    0.5-0.9 s on the project's 2-core machine (toppra pulls in scipy's and matplotlib's modules),
    which would otherwise fall on its first retiming; the planners call this before their clocks
    start, and :class:`~policies.path_diffusion.PathDiffusionAgent` at construction."""
    _toppra()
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


class _Problem:
    """The joint-space problem of one call: bounds, validity, the batched SDF."""

    def __init__(self, scene: Scene, limits: SafetyLimits, model: RobotModel, cfg: PlannerConfig, t0: float) -> None:
        self.limits = limits
        self.barriers = Barriers(model, ObstacleField(scene), limits)
        self.clearance = limits.delta_safe if cfg.clearance is None else cfg.clearance
        self.padding = cfg.padding
        self.t0 = t0
        m = limits.joint_margin + cfg.joint_margin
        self.lo = limits.q_min + m
        self.hi = limits.q_max - m

    def valid(self, q: FloatArray, padding: float = 0.0) -> NDArray[np.bool_]:
        """``(N, 7)`` -> ``(N,)``: ``SDF(q, t0) >= clearance + padding`` and inside the joint limits
        (``B_joint >= 0``)."""
        q = np.asarray(q, dtype=np.float64).reshape(-1, 7)
        m = self.limits.joint_margin
        inside = np.all((q >= self.limits.q_min + m) & (q <= self.limits.q_max - m), axis=1)
        return inside & (self.barriers.sdf(q, self.t0)[0] >= self.clearance + padding)

    def sdf(self, q: FloatArray, times: FloatArray | float) -> FloatArray:
        return self.barriers.sdf(q, times)[0]


def _ik_seeds(prob: _Problem, n: int, q_start: FloatArray, rng: np.random.Generator) -> FloatArray:
    """``(n, 7)`` IK seeds: the start, half of the rest Gaussian around it (0.5 rad), the others
    uniform in the joint box."""
    n_near = (n - 1) // 2
    near = q_start + rng.normal(0.0, 0.5, (n_near, 7))
    far = rng.uniform(prob.lo, prob.hi, (n - 1 - n_near, 7))
    return np.clip(np.concatenate([q_start[None], near, far]), prob.lo, prob.hi)


def _goal_configuration(
    prob: _Problem, cfg: PlannerConfig, q_start: FloatArray, goal: FloatArray, rng: np.random.Generator
) -> tuple[FloatArray | None, str]:
    """The valid IK solution nearest ``q_start`` (or ``None`` and why).

    Free tool orientation first; if no solution is valid, the tool's axis pointed horizontally
    away from the base, then along the approach from the start TCP (a goal inside an opening, such
    as the narrow passage's slot, is reachable only with the tool along the opening), then
    straight down (a goal just above the table); if none of these gives one, all of them once more
    from four times as many seeds."""
    radial = np.array([goal[0], goal[1], 0.0])
    approach = goal - tcp_position(q_start)
    axes: list[FloatArray | None] = [None]
    for v in (radial, approach, np.array([0.0, 0.0, -1.0])):
        if np.linalg.norm(v) > 1e-6:
            axes.append(v / np.linalg.norm(v))
    why = "no IK solution"
    for n in (cfg.max_ik_seeds, 4 * cfg.max_ik_seeds):
        seeds = _ik_seeds(prob, n, q_start, rng)
        for axis in axes:
            q_goal, why = _ik_valid(prob, cfg, q_start, goal, seeds, axis)
            if q_goal is not None:
                return q_goal, why
    return None, why


def _ik_valid(
    prob: _Problem,
    cfg: PlannerConfig,
    q_start: FloatArray,
    goal: FloatArray,
    seeds: FloatArray,
    axis: FloatArray | None,
) -> tuple[FloatArray | None, str]:
    """IK from ``seeds`` (tool axis ``axis`` if given); the valid solution nearest the start."""
    q, err = solve_ik(goal, seeds, axis=axis, iterations=cfg.ik_iterations, q_min=prob.lo, q_max=prob.hi)
    reach = err <= cfg.ik_tolerance
    if not reach.any():
        return None, f"goal {np.round(goal, 4).tolist()} out of reach: best IK residual {float(err.min()):.3f} m"
    q = q[reach]
    ok = prob.valid(q)
    if not ok.any():
        best = float(prob.sdf(q, prob.t0).max())
        return None, (
            f"goal {np.round(goal, 4).tolist()}: all {len(q)} IK solutions violate the clearance "
            f"{prob.clearance:.3f} m (best SDF {best:.3f} m)"
        )
    q = q[ok]
    return q[int(np.argmin(np.linalg.norm(q - q_start, axis=1)))], "ok"


def _search_once(
    prob: _Problem, cfg: PlannerConfig, q_start: FloatArray, q_goal: FloatArray, ompl_seed: int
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
    prob: _Problem, cfg: PlannerConfig, q_start: FloatArray, q_goal: FloatArray, rng: np.random.Generator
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
    cfg: PlannerConfig,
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


class _Timed:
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


def _time_segments(
    paths: list[FloatArray],
    limits: SafetyLimits,
    cfg: PlannerConfig,
    qd0: FloatArray | None = None,
    slow: tuple[FloatArray, FloatArray] | None = None,
) -> tuple[_Timed | None, str]:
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
    return _Timed(segments, paths[-1][-1]), "ok"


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


def _padding(prob: _Problem, cfg: PlannerConfig, ends: FloatArray) -> float:
    """The search's padding, lowered to what the path's ends ``(2, 7)`` themselves have."""
    sd = prob.sdf(ends, prob.t0)
    return float(np.clip(min(cfg.padding, *(sd - prob.clearance)), 0.0, None))


def _direct(
    prob: _Problem, cfg: PlannerConfig, qs: FloatArray, goal: FloatArray, gen: np.random.Generator
) -> Iterator[_Candidate]:
    """Strategy ``direct``: a goal configuration, then a joint-space search to it (one candidate)."""
    q_goal, why = _goal_configuration(prob, cfg, qs, goal, gen)  # (7,) or None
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
    prob: _Problem,
    cfg: PlannerConfig,
    scene: Scene,
    qs: FloatArray,
    goal: FloatArray,
    gen: np.random.Generator,
) -> Iterator[_Candidate]:
    """Strategy ``insertion`` (:mod:`policies.expert.insertion`): for each corridor out of the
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
    seeds = _ik_seeds(prob, cfg.insertion_ik_seeds, qs, gen)
    for corridor in corridors[: cfg.insertion_corridors]:
        yield _insertion_along(prob, cfg, qs, goal, seeds, corridor, gen)


def _corridor_label(corridor: Corridor) -> str:
    return f"corridor {np.round(corridor.direction, 3).tolist()}"


def _insertion_lines(
    prob: _Problem,
    cfg: PlannerConfig,
    qs: FloatArray,
    goal: FloatArray,
    seeds: FloatArray,
    corridor: Corridor,
) -> tuple[FloatArray | None, str, FloatArray | None]:
    """The insertions along one corridor, the fastest first: ``(lines (K', n, 7) or None, why,
    the clearest goal configuration (7,) or None)``; ``lines[k, 0]`` is a pre-insertion and
    ``lines[k, -1]`` a goal configuration (the tool along the corridor)."""
    where = _corridor_label(corridor)
    q, err = solve_ik(goal, seeds, axis=-corridor.direction, iterations=cfg.ik_iterations, q_min=prob.lo, q_max=prob.hi)
    q = q[err <= cfg.ik_tolerance]
    if len(q):
        sd = prob.sdf(q, prob.t0)
        keep = prob.valid(q)
        q, sd = q[keep], sd[keep]
        q = q[np.argsort(-sd)][: cfg.insertion_goals]
    if not len(q):
        return None, f"{where}: no valid goal configuration with the tool along it", None
    lines = insertion_paths(
        goal, corridor, q, prob.valid, prob.lo, prob.hi, step=cfg.insertion_step, tolerance=cfg.ik_tolerance,
        axis_weight=cfg.insertion_axis_weight,
    )  # fmt: skip
    if not len(lines):
        why = f"{where}: the straight insertion ({corridor.length:.3f} m) fails from all {len(q)} goal configurations"
        return None, why, q[0]
    # The fastest candidates first, by the duration at the speed limits: the straight joint-space
    # distance from the start to the pre-insertion configuration, then the insertion, whose steps
    # inside a speed zone count at the zone's limit (deep in an opening the arm may need much joint
    # motion per centimetre, and that part is slow).
    steps = np.linalg.norm(np.diff(lines, axis=1), axis=2)  # (K', n)
    v = prob.limits.speed_limit(tcp_position(lines[:, 1:]))  # (K', n)
    estimate = np.linalg.norm(lines[:, 0] - qs, axis=1) / prob.limits.v_max + (steps / v).sum(axis=1)
    return lines[np.argsort(estimate)], "ok", None


def _insertion_along(
    prob: _Problem,
    cfg: PlannerConfig,
    qs: FloatArray,
    goal: FloatArray,
    seeds: FloatArray,
    corridor: Corridor,
    gen: np.random.Generator,
) -> _Candidate:
    """The insertion along one corridor (see :func:`_insertion`): a search from the start to the
    pre-insertion configuration of the fastest insertions, the first two tried."""
    lines, why, q0 = _insertion_lines(prob, cfg, qs, goal, seeds, corridor)
    if lines is None:
        return _Candidate(None, why, q0)
    for line in lines[:2]:
        pre = line[0]
        prob.padding = _padding(prob, cfg, np.stack([qs, pre]))
        path, why, _, _ = _search(prob, cfg, qs, pre, gen)
        if path is not None:
            return _Candidate([path, line], "ok", line[-1])
    return _Candidate(None, f"{_corridor_label(corridor)}: to the pre-insertion configuration: {why}", lines[0, -1])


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
    prob = _Problem(scene, limits, model, cfg, float(t0))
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
    prob: _Problem,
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
    timed: _Timed | None = None
    if not cand.paths:  # already at the goal: hold
        plan = np.repeat(qs[None], cfg.horizon, axis=0)
        duration = 0.0
    else:
        timed, why = _time_segments(cand.paths, limits, cfg)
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


def goal_configuration(
    scene: Scene,
    limits: SafetyLimits,
    q_start: ArrayLike,
    goal_tcp: ArrayLike,
    rng: np.random.Generator | int | None = None,
    config: PlannerConfig | None = None,
    model: RobotModel | None = None,
    t0: float = 0.0,
) -> FloatArray | None:
    """The goal configuration ``(7,)`` that :func:`plan_problem` would plan to, on its own (no
    search), or ``None`` where there is none: the rule that labelled the datasets' ``cadp_goal_q``.

    With ``config.strategy`` ``"auto"`` (the default) and the goal TCP ``goal_tcp`` ``(3,)`` in an
    opening (point clearance below ``opening_clearance``), or with ``"insertion"``: the goal
    configuration of the fastest straight insertion along the first corridor that has one (the
    tool along the corridor; the expert then searches to its pre-insertion configuration). Else,
    and where no corridor has an insertion (``"auto"`` only): step 1, the valid IK solution
    nearest ``q_start`` (SDF at ``t0`` >= the clearance, inside the joint limits). ``rng``
    (default ``config.seed``) draws the IK seeds."""
    cfg = PlannerConfig() if config is None else config
    qs = np.asarray(q_start, dtype=np.float64).reshape(7)
    goal = np.asarray(goal_tcp, dtype=np.float64).reshape(3)
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(cfg.seed if rng is None else rng)
    prob = _Problem(scene, limits, RobotModel.fr3() if model is None else model, cfg, float(t0))
    insertion = cfg.strategy == "insertion" or (
        cfg.strategy == "auto" and float(point_clearance(scene, goal, prob.t0)) < cfg.opening_clearance
    )
    if insertion:
        corridors = approach_corridor(
            scene, goal, tcp_position(qs), prob.t0, free_clearance=cfg.free_clearance, tool_radius=fr3.EE_RADIUS,
            tilts=cfg.insertion_tilts,
        )  # fmt: skip
        if corridors and corridors[0].length >= cfg.insertion_step:
            seeds = _ik_seeds(prob, cfg.insertion_ik_seeds, qs, gen)
            for corridor in corridors[: cfg.insertion_corridors]:
                lines, _, _ = _insertion_lines(prob, cfg, qs, goal, seeds, corridor)
                if lines is not None:
                    return lines[0, -1].copy()
        if cfg.strategy == "insertion":
            return None
    q_goal, _ = _goal_configuration(prob, cfg, qs, goal, gen)
    return q_goal


def retime_path(
    path: ArrayLike, limits: SafetyLimits, config: PlannerConfig | None = None, qd0: ArrayLike | None = None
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
    cfg = PlannerConfig() if config is None else config
    p = np.asarray(path, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 7 or len(p) < 1 or not np.all(np.isfinite(p)):
        raise ValueError(f"path must be a finite (K, 7) array, got shape {p.shape}")
    if len(p) == 1 or float(np.abs(p - p[0]).max()) < 1e-9:
        return p[:1].copy(), 0.0
    v0 = None if qd0 is None else np.asarray(qd0, dtype=np.float64).reshape(7)
    pts, arc = _arc(p, cfg.path_step)
    factors = np.ones(len(arc))  # the velocity bounds' local scale along the path (see below)
    for rnd in range(_SLOW_ROUNDS):
        timed, _ = _time_segments([p], limits, cfg, v0, slow=(arc, factors) if rnd else None)
        if timed is None:
            return None, math.nan
        plan = _sample(timed, p, cfg.dt)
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
        plan = _sample(timed, p, cfg.dt, k)
        ratio = _executed_speeds(plan, limits, cfg, v0)[1]
        best = (plan, k * timed.duration)
        if ratio[1:].max() <= 1.0:
            break
    return best


_SLOW_ROUNDS = 2  # TOPP-RA's timing, then one with the bounds lowered where the executed reference broke them
_SLOW_MARGIN = 5e-3  # each lowering takes this much more than the excess it removes (fewer rounds)
_SLOW_FLOOR = 0.75  # the bounds are never lowered below this share (the overshoot is at most ~8 %)
_SLOW_UNIFORM = 1.1  # nor the timing slowed uniformly by more: beyond, the plan is left as timed


def _sample(timed: _Timed, path: FloatArray, dt: float, k: float = 1.0) -> FloatArray:
    """Waypoints ``(n, 7)`` of ``timed`` slowed by ``k`` every ``dt``, from ``path[0]`` to ``path[-1]``."""
    n_wp = math.ceil(k * timed.duration / dt - 1e-9) + 1
    plan = timed(np.minimum(np.arange(n_wp) * dt / k, timed.duration))
    plan[0], plan[-1] = path[0], path[-1]
    return plan


def executed_speed_ratio(
    plan: FloatArray, limits: SafetyLimits, config: PlannerConfig, qd0: FloatArray | None = None, substeps: int = 5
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
    q: FloatArray, limits: SafetyLimits, config: PlannerConfig, qd0: FloatArray | None = None, substeps: int = 5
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
