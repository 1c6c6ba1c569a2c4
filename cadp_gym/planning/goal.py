r"""The goal configuration of a goal TCP: the rule both planners of the project solve once a plan.

The OMPL expert (:mod:`policies.expert.planner`) plans to it and labelled its datasets'
``cadp_goal_q`` with it; the CADP path agent (:class:`policies.path_diffusion.PathDiffusionAgent`)
samples paths to it. :func:`goal_configuration`:

* **In an opening** (the goal TCP's point clearance below ``opening_clearance``, with ``strategy``
  ``"auto"``; or always with ``"insertion"``): the corridor out of the opening around the goal
  (:func:`cadp_gym.planning.insertion.approach_corridor`), goal configurations with the tool along
  it, and the IK continuation along the straight line out to the pre-insertion point
  (:func:`cadp_gym.planning.insertion.insertion_paths`); the goal configuration of the fastest
  such insertion along the first corridor that has one (corridors tilted by ``insertion_tilts``
  degrees from the best one are tried in turn).
* **Else** (and where no corridor has an insertion, ``"auto"`` only): batched damped-least-squares
  IK (:func:`cadp_gym.robot.ik.solve_ik`) for the goal TCP position :math:`p^*` from
  ``max_ik_seeds`` seeds (the start, perturbations of it, uniform draws in the joint box). A
  solution :math:`q_g` is kept if :math:`\lVert p(q_g) - p^* \rVert \le` ``ik_tolerance`` and it
  is valid (:class:`JointProblem`); the kept one nearest the start,
  :math:`\arg\min \lVert q_g - q_s \rVert_2`, is the goal. Free tool orientation first, then the
  tool axis horizontal and radial, along the approach, straight down; then all of them again from
  four times the seeds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cadp_gym.planning.checks import finite_number
from cadp_gym.planning.insertion import Corridor, approach_corridor, insertion_paths, point_clearance
from cadp_gym.robot import fr3
from cadp_gym.robot.ik import solve_ik
from cadp_gym.robot.kinematics import tcp_position
from cadp_gym.safety.barriers import Barriers
from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel
from cadp_gym.scene import Scene

__all__ = [
    "STRATEGIES",
    "GoalConfig",
    "JointProblem",
    "Strategy",
    "corridor_label",
    "goal_configuration",
    "ik_seeds",
    "insertion_lines",
    "nearest_valid_ik",
]

FloatArray = NDArray[np.float64]
Strategy = Literal["auto", "direct", "insertion"]
STRATEGIES: tuple[str, ...] = ("auto", "direct", "insertion")


@dataclass(frozen=True)
class GoalConfig:
    """The goal IK's settings (the expert's :class:`~policies.expert.PlannerConfig` extends them).

    Attributes:
        clearance: distance (m) demanded from obstacles and the table; ``None`` = the limits'
            ``delta_safe``.
        joint_margin: distance (rad) kept from the joint limits, on top of the limits' own margin.
        max_ik_seeds: IK seeds for the goal configuration (four times as many in a second round).
        ik_iterations: damped-least-squares iterations per IK solve.
        ik_tolerance: largest TCP error (m) of an accepted goal configuration.
        seed: seed of the IK seeds when no generator is given.
        strategy: ``"direct"``: the IK above; ``"insertion"``: the insertion's goal configuration;
            ``"auto"``: the insertion when the goal lies in an opening, else (or where it has none)
            the IK.
        opening_clearance: point clearance (m) of the goal TCP below which ``"auto"`` treats the
            goal as inside an opening.
        free_clearance: point clearance (m) that ends the insertion corridor (the pre-insertion
            point).
        insertion_step: TCP step (m) of the IK continuation along the insertion line.
        insertion_goals: goal configurations (tool along the corridor, the clearest first) from
            which insertions are continued.
        insertion_ik_seeds: IK seeds for those goal configurations.
        insertion_axis_weight: weight (m) of the tool-axis error against the TCP error in the
            continuation.
        insertion_tilts: angles (degrees) by which further corridors are tilted from the best one.
        insertion_corridors: the most corridors tried (the best one included).
    """

    clearance: float | None = None
    joint_margin: float = 0.02
    max_ik_seeds: int = 64
    ik_iterations: int = 100
    ik_tolerance: float = 1e-3
    seed: int = 0
    strategy: Strategy = "auto"
    opening_clearance: float = 0.1
    free_clearance: float = 0.12
    insertion_step: float = 0.005
    insertion_goals: int = 32
    insertion_ik_seeds: int = 256
    insertion_axis_weight: float = 0.02
    insertion_tilts: tuple[float, ...] = (8.0,)
    insertion_corridors: int = 9

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ValueError:  # named by the class: PlannerConfig extends this one
            return ValueError(f"{type(self).__name__}.{name}: {why}, got {getattr(self, name)!r}")

        if self.strategy not in STRATEGIES:
            raise bad("strategy", f"must be one of {list(STRATEGIES)}")
        for name in ("seed", "max_ik_seeds", "ik_iterations", "insertion_goals", "insertion_ik_seeds",
                     "insertion_corridors"):  # fmt: skip
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer):
                raise bad(name, "must be an int")
            object.__setattr__(self, name, int(v))
            if getattr(self, name) < (0 if name == "seed" else 1):
                raise bad(name, f"must be >= {0 if name == 'seed' else 1}")
        for name in ("joint_margin", "ik_tolerance", "opening_clearance", "free_clearance", "insertion_step",
                     "insertion_axis_weight"):  # fmt: skip
            v = getattr(self, name)
            if not finite_number(v):
                raise bad(name, "must be a finite number")
            object.__setattr__(self, name, float(v))
        for name in ("ik_tolerance", "free_clearance", "insertion_step", "insertion_axis_weight"):
            if not getattr(self, name) > 0:
                raise bad(name, "must be > 0")
        if self.joint_margin < 0:
            raise bad("joint_margin", "must be >= 0")
        c = self.clearance
        if c is not None:
            if not finite_number(c):
                raise bad("clearance", "must be None or a finite number")
            object.__setattr__(self, "clearance", float(c))
        tilts = self.insertion_tilts
        if not isinstance(tilts, tuple) or not all(
            isinstance(a, int | float) and not isinstance(a, bool) and 0 < a < 90 for a in tilts
        ):
            raise bad("insertion_tilts", "must be a tuple of angles in (0, 90) degrees")
        object.__setattr__(self, "insertion_tilts", tuple(float(a) for a in tilts))


class JointProblem:
    r"""The joint-space problem of one plan: the box :math:`[q^{min} + m, q^{max} - m]` (``m`` the
    limits' joint margin plus ``cfg.joint_margin``), validity (:math:`\mathrm{SDF}(q, t_0) \ge c`
    + ``padding`` and inside the limits' joint box; ``c`` = ``cfg.clearance``, default
    :math:`\delta_{safe}`) and the batched SDF; ``padding`` is the search's extra room (the
    expert's), which the goal IK does not use."""

    def __init__(
        self,
        scene: Scene,
        limits: SafetyLimits,
        model: RobotModel,
        cfg: GoalConfig,
        t0: float,
        padding: float = 0.0,
    ) -> None:
        self.limits = limits
        self.barriers = Barriers(model, ObstacleField(scene), limits)
        self.clearance = limits.delta_safe if cfg.clearance is None else cfg.clearance
        self.padding = padding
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


def ik_seeds(prob: JointProblem, n: int, q_start: FloatArray, rng: np.random.Generator) -> FloatArray:
    """``(n, 7)`` IK seeds: the start, half of the rest Gaussian around it (0.5 rad), the others
    uniform in the joint box."""
    n_near = (n - 1) // 2
    near = q_start + rng.normal(0.0, 0.5, (n_near, 7))
    far = rng.uniform(prob.lo, prob.hi, (n - 1 - n_near, 7))
    return np.clip(np.concatenate([q_start[None], near, far]), prob.lo, prob.hi)


def nearest_valid_ik(
    prob: JointProblem, cfg: GoalConfig, q_start: FloatArray, goal: FloatArray, rng: np.random.Generator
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
        seeds = ik_seeds(prob, n, q_start, rng)
        for axis in axes:
            q_goal, why = _ik_valid(prob, cfg, q_start, goal, seeds, axis)
            if q_goal is not None:
                return q_goal, why
    return None, why


def _ik_valid(
    prob: JointProblem,
    cfg: GoalConfig,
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


def corridor_label(corridor: Corridor) -> str:
    return f"corridor {np.round(corridor.direction, 3).tolist()}"


def insertion_lines(
    prob: JointProblem,
    cfg: GoalConfig,
    qs: FloatArray,
    goal: FloatArray,
    seeds: FloatArray,
    corridor: Corridor,
) -> tuple[FloatArray | None, str, FloatArray | None]:
    """The insertions along one corridor, the fastest first: ``(lines (K', n, 7) or None, why,
    the clearest goal configuration (7,) or None)``; ``lines[k, 0]`` is a pre-insertion and
    ``lines[k, -1]`` a goal configuration (the tool along the corridor)."""
    where = corridor_label(corridor)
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


def goal_configuration(
    scene: Scene,
    limits: SafetyLimits,
    q_start: ArrayLike,
    goal_tcp: ArrayLike,
    rng: np.random.Generator | int | None = None,
    config: GoalConfig | None = None,
    model: RobotModel | None = None,
    t0: float = 0.0,
) -> FloatArray | None:
    """The goal configuration ``(7,)`` of the goal TCP ``goal_tcp`` from ``q_start`` ``(7,)``, or
    ``None`` where there is none: the one the expert's :func:`~policies.expert.planner.plan_problem`
    plans to, and the rule that labelled the datasets' ``cadp_goal_q``.

    With ``config.strategy`` ``"auto"`` (the default) and the goal TCP ``goal_tcp`` ``(3,)`` in an
    opening (point clearance below ``opening_clearance``), or with ``"insertion"``: the goal
    configuration of the fastest straight insertion along the first corridor that has one (the
    tool along the corridor; the expert then searches to its pre-insertion configuration). Else,
    and where no corridor has an insertion (``"auto"`` only): the valid IK solution
    nearest ``q_start`` (SDF at ``t0`` >= the clearance, inside the joint limits). ``rng``
    (default ``config.seed``) draws the IK seeds."""
    cfg = GoalConfig() if config is None else config
    qs = np.asarray(q_start, dtype=np.float64).reshape(7)
    goal = np.asarray(goal_tcp, dtype=np.float64).reshape(3)
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(cfg.seed if rng is None else rng)
    prob = JointProblem(scene, limits, RobotModel.fr3() if model is None else model, cfg, float(t0))
    insertion = cfg.strategy == "insertion" or (
        cfg.strategy == "auto" and float(point_clearance(scene, goal, prob.t0)) < cfg.opening_clearance
    )
    if insertion:
        corridors = approach_corridor(
            scene, goal, tcp_position(qs), prob.t0, free_clearance=cfg.free_clearance, tool_radius=fr3.EE_RADIUS,
            tilts=cfg.insertion_tilts,
        )  # fmt: skip
        if corridors and corridors[0].length >= cfg.insertion_step:
            seeds = ik_seeds(prob, cfg.insertion_ik_seeds, qs, gen)
            for corridor in corridors[: cfg.insertion_corridors]:
                lines, _, _ = insertion_lines(prob, cfg, qs, goal, seeds, corridor)
                if lines is not None:
                    return lines[0, -1].copy()
        if cfg.strategy == "insertion":
            return None
    q_goal, _ = nearest_valid_ik(prob, cfg, qs, goal, gen)
    return q_goal
