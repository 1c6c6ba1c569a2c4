r"""The CADP agent of a path diffusion policy: goal IK once, N candidates, Algorithm 1's choice.

At reset the agent builds the scene from the observation
(:func:`cadp_gym.scene.observation.scene_from_observation`: the obstacle rows and their mask, nothing of the
env's internals but its table height and its limits) and solves inverse kinematics for the goal
once (:func:`cadp_gym.planning.goal_configuration`, the rule that labelled the training
data's goal configurations), with the plans' joint margin (``joint_margin``, 0.03 rad: the
wrapper keeps 0.02 rad off the limits, and a goal configuration inside that margin is one it
never lets the arm reach); :math:`q_g` is then kept for the episode, so a re-plan cannot switch
IK branch, unless an obstacle the observation shows later covers it: then the IK is solved
again. A plan is made in four steps:

1. **Sample** ``n_samples`` paths :math:`P^{(n)}` ``(N, M, 7)`` in one batch, pinned at the
   current configuration and :math:`q_g`, and low-pass them (``smoothing`` sine modes of the
   residual: TOPP-RA slows down for every kink of a noisy path) and clip their inner waypoints
   into the joint box (``joint_clip``: the joint barrier's projection); another batch (up to
   ``batches``) while step 2 finds no valid one, or while the shortest valid one is longer than
   ``long_path`` (4 rad: such paths take more than the episode to execute).
2. **Screen** every path at once: the configuration barriers along the path densified to
   ``densify`` rad, :math:`m^{(n)} = \min_s \mathrm{SDF}(P^{(n)}(s)) - c` and the joint limits
   (Algorithm 1, stage 1, on the geometry: one batched SDF call).
3. **Retime** the best one (TOPP-RA, :func:`cadp_gym.planning.retime_path`: velocity norm,
   per joint, speed zones, acceleration; from the observed velocity's component along the path,
   to rest) and **verify** its waypoints with
   :class:`cadp_gym.safety.BatchVerifier` (all four barriers); the next candidate if it fails.
   "Best": the shortest valid path (``selection="length"``, the default: on Cluttered seeds 0-99
   its motions reach the goal in 5.3 s median against 7.3 s), the fastest at the speed limits
   (``"time"``: :math:`\sum_i \lVert P_{i+1} - P_i \rVert / v_i`, :math:`v_i` the velocity-norm
   limit at the segment's TCP, so a path that lingers in a speed zone ranks behind; the same
   order as ``"length"`` where there is no zone) or the largest margin :math:`m^{(n)}`
   (``"margin"``) among the valid candidates; the invalid ones after, by margin.
   Only candidates that pass step 2 are retimed (up to ``retime_tries`` of them): one that fails
   the screening fails the verification's same clearance. Where none passes, the best
   ``path_projection`` of them (by margin) are projected as paths, one QP each, the first by
   ``selection`` first (:meth:`cadp_gym.safety.BatchVerifier.project_paths`, Algorithm 1's stage
   3 before timing, both ends held), and screened again; those that pass are valid candidates.
   One that ranks behind a projected path that passed is not projected (a projection does not
   make a path shorter).
4. If no candidate verifies, **project** the best one (``BatchVerifier.enforce``, Algorithm 1's
   stages 3-4) and execute the result if it verifies; otherwise the best candidate's plan as it
   is (behind :class:`~cadp_gym.wrappers.CADPSafetyWrapper` the wrapper's own verification
   stops it).

Re-planning (from the current configuration, to the same :math:`q_g`): when the tracked
configuration is more than ``tracking_tolerance`` rad from the plan's reference (the wrapper held
or braked the arm), when the observed obstacles change and the rest of the plan no longer
verifies against them, ``hold_retry`` decisions after a plan that holds the arm (no candidate
could be timed), and every ``replan_every`` decisions if set. A plan from a configuration that
already lies inside the agent's joint margin (the wrapper or a tracking error put it there) is
made under the env's own margin: from there no path keeps the wider one. With ``warm_steps`` a
re-plan's first batch starts from the remaining plan (the arm's configuration, then the rest of
the plan) noised to DDIM's last ``warm_steps`` steps, SDEdit-style, instead of from pure noise:
it costs that many network calls and stays near the plan's mode; a later batch, if the first
finds no valid path, starts from noise.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from numpy.typing import NDArray

from cadp_gym.planning import RetimeConfig, goal_configuration, preload_toppra, retime_path
from cadp_gym.safety.barriers import Barriers
from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.keyconfig import encode_scene
from cadp_gym.safety.limits import SafetyLimits, SpeedLimitZone
from cadp_gym.safety.model import RobotModel
from cadp_gym.safety.projection import ProjectionSettings
from cadp_gym.safety.verify import BatchVerifier
from cadp_gym.scene import Scene
from cadp_gym.scene.observation import scene_from_observation
from policies.base import Observation, plan_action
from policies.path_diffusion.checks import is_int, is_number
from policies.path_diffusion.policy import PathSampler
from policies.path_diffusion.representation import smooth_paths

__all__ = ["AgentConfig", "PathDiffusionAgent", "PlanRecord", "clip_to_joint_box", "densify_paths"]

FloatArray = NDArray[np.float64]
# The agent's projections solve the QP with slacks by PIQP: on the narrow passage's dense paths
# OSQP's ADMM runs into its iteration limit where PIQP converges. A path is projected with a
# hundred times the second-difference weight: with the plans' weight (1) the held ends let one
# segment stretch across the obstacle while every point clears it; and to 1 cm above the
# collision margin instead of 3 mm: a path that grazes an obstacle has the wrapper correct the arm
# and the agent re-plan. (The measurements behind each: docs/performance.md, "Tuning notes".)
_PROJECTION = ProjectionSettings(slack_solver="piqp")
_PATH_PROJECTION = ProjectionSettings(slack_solver="piqp", smoothness_weight=100.0, collision_margin=0.01)


@dataclass(frozen=True)
class AgentConfig:
    r"""How the agent samples, chooses and re-plans.

    Attributes:
        n_samples: ``N`` candidates per batch.
        batches: batches sampled at most: another one only while no candidate is valid (or
            while the shortest valid one is longer than ``long_path``).
        joint_margin: rad the plans (and the goal configuration) keep off the joint limits where
            the env's limits keep less (``None``: the env's).
        long_path: rad of joint-space path length above which the shortest valid candidate
            asks for another batch (``None``: any valid candidate ends the sampling), where it
            is also longer than ``long_ratio`` times the straight joint-space distance from the
            start to the goal configuration (``None``: ``long_path`` alone). A Cluttered detour
            of 5-7 rad to a goal 0.5-1.5 rad away asks for more; the narrow passage's 4.4-5.4
            rad paths to goals 3-4.3 rad away do not: there a second and third batch shortened
            the shortest valid path by 1 % median (seeds 1000-1019) at twice the sampling's cost.
        selection: ``"length"`` (shortest valid path), ``"time"`` (fastest at the speed
            limits), ``"margin"`` (largest SDF margin) or ``"duration"`` (the shortest
            ``retime_tries`` retimed, the fastest of them verified first).
        densify: rad between the screened configurations along a path.
        clearance: the screening's SDF threshold (m); ``None`` = the limits' ``delta_safe``.
        retime_tries: valid candidates retimed and verified before projecting (where none is
            valid, the best one alone is retimed, for ``project``).
        path_projection: when no candidate passes the screening, this many of the best (by
            margin) are projected as geometric paths (:meth:`~cadp_gym.safety.BatchVerifier.project_paths`,
            Algorithm 1's stage 3 before timing, both ends held), one QP each, the first by
            ``selection`` first, and a candidate that ranks behind a projected one that passed
            not at all; those that pass the screening again join the valid ones (0: off). One
            QP a path, not one for all: the QP of four costs about five times one path's.
        project: project the best candidate's retimed plan (Algorithm 1) when none verifies.
        tracking_tolerance: rad between the observed configuration and the plan's reference
            that triggers a re-plan.
        replan_every: decisions between re-plans (``None``: only on the triggers).
        hold_retry: decisions a hold (no candidate could be timed, or none had a goal
            configuration) is kept before the agent plans again with fresh noise (``None``: for
            the rest of the episode).
        topp_grid_step: rad of arc length between TOPP-RA's grid points in the retiming
            (:attr:`cadp_gym.planning.RetimeConfig.topp_grid_step`; the expert planner's
            0.01): 0.02 costs the agent's plans 1.4-2x less retiming at the same durations (+-3 %,
            0.0 % mean; ``docs/performance.md``), and the executed speeds are checked densely
            after it either way.
        smoothing: sine modes kept of each sampled path's residual
            (:func:`~policies.path_diffusion.representation.smooth_paths`; ``None``: as sampled).
        joint_clip: clip each sampled (and smoothed) path's inner waypoints into the plan's
            joint box shrunk by this much (rad), :math:`P_i \leftarrow \min(\max(P_i, q_{min} + m
            + \epsilon), q_{max} - m - \epsilon)`: the Euclidean projection onto (a little inside)
            the joint barrier's safe set, before the screening; the box is convex, so the
            densified path stays inside too, and :math:`\epsilon` = 5 mrad holds the retimed
            spline's overshoot where a clipped path turns along a bound (about 1 mrad) off the
            verification's limit. In the narrow passage the goal configuration lies near joint
            4's upper limit and 9 of 10 samples leave the box there; clipped, 15 % of the
            candidates the agent samples pass the screening against 1.7 % (seeds 1000-1019,
            ``docs/performance.md``). The ends are never moved (``None``: no clip).
        warm_steps: warm-start a re-plan's first batch from the remaining plan: its shape
            noised to the last ``warm_steps`` DDIM steps and denoised by them alone
            (:meth:`~policies.path_diffusion.policy.PathDiffusionPolicy.warm_start`), so a
            re-plan costs ``warm_steps`` network calls, not all of them, and keeps the plan's
            mode; the later batches, if any, start from noise (``None``: every batch from noise).
            3 of the 10 steps halve a re-plan's CPU time and raise the wrapped success at N = 500
            (``docs/performance.md``).
        seed: seeds the noise generator and the goal IK at every reset.
        layer_timing: behind a safety layer that publishes the limits it verifies plans against
            (:attr:`cadp_gym.wrappers.CADPSafetyWrapper.planned_limits`), time the plans to its
            speed zones as well as the env's (the wrapper keeps a zone's speed a little beyond
            the zone, :meth:`~cadp_gym.wrappers.WrapperConfig.zone_ladder`), so that the wrapper
            runs them as planned beside a zone instead of refusing them there and shaping their
            first waypoints. Off by default: in the narrow passage (seeds 0-489) it cut those
            refusals from 59 to 13 an episode at the same success (461 against 463 of 490), and
            the plans it times are no faster (``docs/results.md``).
        blind: show the network an empty scene (no obstacle rows; the key SDFs of the table
            alone), while screening and verification still see the observed one: a check of
            whether the network uses what it is shown of the scene (gate G1).
    """

    n_samples: int = 16
    batches: int = 3
    selection: Literal["margin", "length", "time", "duration"] = "length"
    densify: float = 0.02
    clearance: float | None = None
    retime_tries: int = 3
    path_projection: int = 4
    project: bool = True
    tracking_tolerance: float = 0.15
    replan_every: int | None = None
    hold_retry: int | None = 5
    topp_grid_step: float = 0.02
    smoothing: int | None = 10
    joint_clip: float | None = 0.005
    warm_steps: int | None = 3
    seed: int = 0
    blind: bool = False
    long_path: float | None = 4.0
    long_ratio: float | None = 2.0
    joint_margin: float | None = 0.03
    layer_timing: bool = False

    def __post_init__(self) -> None:
        if not is_int(self.n_samples) or self.n_samples < 1:
            raise ValueError(f"AgentConfig.n_samples must be an int >= 1, got {self.n_samples!r}")
        if not is_int(self.batches) or self.batches < 1:
            raise ValueError(f"AgentConfig.batches must be an int >= 1, got {self.batches!r}")
        if self.selection not in ("margin", "length", "time", "duration"):
            raise ValueError(
                f"AgentConfig.selection must be 'margin', 'length', 'time' or 'duration', got {self.selection!r}"
            )
        if not (math.isfinite(self.densify) and self.densify > 0):
            raise ValueError(f"AgentConfig.densify must be > 0, got {self.densify}")
        if self.joint_clip is not None and not (is_number(self.joint_clip) and 0 <= self.joint_clip < 0.1):
            raise ValueError(
                f"AgentConfig.joint_clip must be None or a number in [0, 0.1) rad, got {self.joint_clip!r}"
            )
        pp = self.path_projection
        if not is_int(pp) or pp < 0:
            raise ValueError(f"AgentConfig.path_projection must be an int >= 0, got {self.path_projection!r}")
        if not is_number(self.topp_grid_step, strict=True):
            raise ValueError(f"AgentConfig.topp_grid_step must be a finite number > 0, got {self.topp_grid_step!r}")
        for name in ("long_path", "long_ratio", "joint_margin"):
            v = getattr(self, name)
            if v is not None and not is_number(v):
                raise ValueError(f"AgentConfig.{name} must be None or a finite number >= 0, got {v!r}")
        if self.retime_tries < 1:
            raise ValueError(f"AgentConfig.retime_tries must be >= 1, got {self.retime_tries}")
        for name in ("replan_every", "hold_retry", "warm_steps"):
            v = getattr(self, name)
            if v is not None and (not is_int(v) or v < 1):
                raise ValueError(f"AgentConfig.{name} must be None or an int >= 1, got {v!r}")


@dataclass
class PlanRecord:
    """What one plan cost and how it was chosen (``PathDiffusionAgent.records``)."""

    decision: int
    reason: str
    valid: int  # candidates that passed the screening (of n_samples per batch sampled)
    chosen: int  # index of the executed candidate (-1: none sampled)
    verified: bool  # the executed plan passed BatchVerifier
    projected: bool  # the retimed plan was projected (stage 3-4 after timing)
    executed: str  # "candidate" (a retimed candidate), "projected", or "hold" (none could be retimed)
    margin: float  # the chosen candidate's screening margin (m)
    waypoints: int
    timings_ms: dict[str, float] = field(default_factory=dict)
    path_projected: int = 0  # candidates that passed the screening after the path projection
    chosen_path_projected: bool = False  # the chosen candidate is one of them
    sampled: int = 0  # candidates sampled (n_samples per batch)
    env_margin: bool = False  # planned under the env's joint margin: the start lay inside the agent's
    warm: bool = False  # the first batch was warm-started from the remaining plan (``warm_steps``)
    cpu_ms: float = math.nan  # the process CPU time of the whole plan (ms; on one torch thread, its cost to a core)


def _in_joint_box(q: FloatArray, lim: SafetyLimits) -> NDArray[np.bool_]:
    """Per coordinate of ``q`` ``(..., 7)``: inside ``lim``'s joint limits less its joint margin."""
    return (q >= lim.q_min + lim.joint_margin) & (q <= lim.q_max - lim.joint_margin)


def clip_to_joint_box(paths: FloatArray, lim: SafetyLimits, inset: float = 0.0) -> FloatArray:
    """``(N, M, 7)`` -> the same with every inner waypoint ``paths[:, 1:-1]`` clipped into ``lim``'s
    joint limits less its joint margin (the box :func:`_in_joint_box` tests) and less ``inset``
    (rad): the nearest configuration inside that box. The ends ``paths[:, 0]`` and
    ``paths[:, -1]`` stay as they are."""
    m = lim.joint_margin + inset
    out = np.array(paths, dtype=np.float64, copy=True)
    out[:, 1:-1] = np.clip(out[:, 1:-1], lim.q_min + m, lim.q_max - m)
    return out


def densify_paths(paths: FloatArray, step: float, max_factor: int = 16) -> FloatArray:
    """``(N, M, 7)`` -> ``(N, (M - 1) f + 1, 7)``: each segment cut into ``f`` equal pieces, ``f``
    the smallest integer that makes every piece at most ``step`` rad long (over all paths), at
    most ``max_factor`` (a path whose segments are longer than that allows is far from any
    demonstration; its screening is then coarser)."""
    seg = np.linalg.norm(np.diff(paths, axis=1), axis=-1)
    f = int(np.clip(math.ceil(float(seg.max(initial=0.0)) / step), 1, max_factor))
    w = (np.arange(f) / f)[None, None, :, None]
    a, b = paths[:, :-1, None, :], paths[:, 1:, None, :]
    dense = (a + w * (b - a)).reshape(paths.shape[0], -1, 7)
    return np.concatenate([dense, paths[:, -1:]], axis=1)


class PathDiffusionAgent:
    """The :class:`policies.base.Planner` of a :class:`~policies.path_diffusion.PathDiffusionPolicy`
    (or any :class:`~policies.path_diffusion.policy.PathSampler`; module docstring).

    Reads of the env only its ``config`` (``dt``, ``action_mode``, ``chunk_size``, ``sphere_eps``,
    ``max_joint_speed``), its ``safety_limits`` and its ``table_height``; the obstacles come from
    the observation.
    """

    def __init__(self, policy: PathSampler, env: Any, config: AgentConfig | None = None) -> None:
        if not isinstance(policy, PathSampler):
            raise TypeError(f"policy must be a PathSampler (a PathDiffusionPolicy), got {type(policy).__name__}")
        u = getattr(env, "unwrapped", env)
        for attr in ("config", "table_height"):  # safety_limits: set at reset
            if not (hasattr(type(u), attr) or attr in vars(u)):
                raise TypeError(
                    f"PathDiffusionAgent needs a cadp_gym FR3 env (missing {attr!r}), got {type(u).__name__}"
                )
        self.policy = policy
        self.env = env
        self.config = AgentConfig() if config is None else config
        self.model = RobotModel.fr3(sphere_eps=float(u.config.sphere_eps))
        self.records: list[PlanRecord] = []
        self.generator = torch.Generator()
        self._plan: FloatArray | None = None
        self._k = 0
        self._decision = 0
        self._since = 0
        self._goal_q: FloatArray | None = None
        self._obs_scene: tuple[FloatArray, FloatArray] | None = None
        self._scene: Scene | None = None
        self._layer_zones: tuple[SpeedLimitZone, ...] = ()
        preload_toppra()  # TOPP-RA's import: not a cost of the first plan

    def warm_up(self, obs: Observation, info: dict[str, Any] | None = None) -> float:
        """Make one plan from ``obs`` (an observation of the env, e.g. its first reset's) and
        discard it: the one-off costs of a process (the numba kernels loaded from their disk
        cache, torch's and TOPP-RA's first calls) are paid here, not by the first timed plan.
        Leaves the agent as constructed (call :meth:`reset` next); returns the wall time (ms)."""
        tic = time.perf_counter()
        self.reset(obs, info)
        self.records, self._plan, self._goal_q = [], None, None
        return 1e3 * (time.perf_counter() - tic)

    # ------------------------------------------------------------------ env facts
    @property
    def _u(self) -> Any:
        return getattr(self.env, "unwrapped", self.env)

    @property
    def limits(self) -> SafetyLimits:
        """The env's safety limits, their joint margin raised to ``AgentConfig.joint_margin``."""
        lim: SafetyLimits = self._u.safety_limits
        if self.config.joint_margin is not None and self.config.joint_margin > lim.joint_margin:
            lim = lim.replace(joint_margin=self.config.joint_margin)
        return lim

    def timing_limits(self, lim: SafetyLimits, pcfg: RetimeConfig) -> SafetyLimits:
        """``lim`` with the safety layer's speed zones added (``AgentConfig.layer_timing``; read at
        reset), their speeds divided by ``pcfg.velocity_scale`` so that TOPP-RA's scaled bound
        is the layer's own: the limits a plan is timed to."""
        if not self._layer_zones:
            return lim
        a = float(pcfg.velocity_scale)
        layer = tuple(SpeedLimitZone(z.center, z.half_extents, z.v_max / a) for z in self._layer_zones)
        return lim.replace(speed_zones=lim.speed_zones + layer)

    def _read_layer(self) -> None:
        """The speed zones of the safety layer the env is wrapped in, if it publishes them."""
        self._layer_zones = ()
        if not self.config.layer_timing:
            return
        try:
            planned = self.env.get_wrapper_attr("planned_limits")
        except AttributeError:
            planned = getattr(self.env, "planned_limits", None)
        if isinstance(planned, SafetyLimits):
            self._layer_zones = planned.speed_zones

    @property
    def goal_configuration(self) -> FloatArray | None:
        """The episode's goal configuration ``(7,)`` (``None`` before reset or without an IK solution)."""
        return self._goal_q

    @property
    def sampled_plan(self) -> FloatArray | None:
        """The current plan ``(T, 7)`` at the env's period (a new array at every re-plan)."""
        return self._plan

    # ------------------------------------------------------------------ planning
    def _set_scene(self, obs: Observation) -> None:
        self._scene = scene_from_observation(obs, self._u.table_height)
        self._obs_scene = (np.array(obs["obstacles"], copy=True), np.array(obs["obstacle_mask"], copy=True))

    def _hold(self, q: FloatArray) -> FloatArray:
        return np.repeat(q[None], 2, axis=0)

    def _candidates(
        self,
        obs: Observation,
        q: FloatArray,
        barriers: Barriers,
        tm: dict[str, float],
        init: FloatArray | None = None,
    ) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
        """Steps 1-2: the sampled paths ``(n, M, 7)``, their screening margins ``(n,)`` (m) and
        whether each stays inside the joint limits ``(n,)``; ``n_samples`` per batch, another batch
        while none is valid, up to ``batches``; the first one warm-started from ``init``
        ``(K, 7)`` if given (``warm_steps``). The margins of failing paths are bounds except
        where steps 2-3 use them (:meth:`_screen`, :meth:`_refine`). Adds the times to ``tm`` (ms)."""
        cfg, lim = self.config, barriers.limits
        assert self._scene is not None and self._goal_q is not None
        shown = Barriers(self.model, ObstacleField(Scene([], self._scene.table_height)), lim) if cfg.blind else barriers
        key_sdf = None if self.policy.keys is None else encode_scene(self.policy.keys, shown, 0.0).sdf
        mask = np.zeros_like(obs["obstacle_mask"]) if cfg.blind else obs["obstacle_mask"]
        out: list[tuple[FloatArray, FloatArray, NDArray[np.bool_], NDArray[np.bool_], FloatArray]] = []
        for b in range(cfg.batches):
            tic = time.perf_counter()
            warm = init is not None and b == 0  # init is None unless warm_steps is set (_warm_path)
            paths = self.policy.sample_paths(
                q, self._goal_q, obs["goal"], cfg.n_samples, key_sdf, obs["obstacles"], mask,
                generator=self.generator, init=init if warm else None, init_steps=cfg.warm_steps or 3,
            )  # fmt: skip
            if cfg.smoothing is not None:
                paths = smooth_paths(paths, cfg.smoothing)
            if cfg.joint_clip is not None:
                paths = clip_to_joint_box(paths, lim, cfg.joint_clip)
            tm["sample"] += 1e3 * (time.perf_counter() - tic)
            tic = time.perf_counter()
            dense = densify_paths(paths, cfg.densify)  # each batch at its own step, as screened
            out.append((paths, *self._screen(paths, barriers, lazy=True, dense=dense), dense))
            tm["screen"] += 1e3 * (time.perf_counter() - tic)
            cands = np.concatenate([x[0] for x in out])
            ok = np.concatenate([(x[1] >= 0) & x[2] for x in out])
            if ok.any() and not self._long(cands[ok], q):
                break
        margin: FloatArray = np.concatenate([x[1] for x in out])
        inside: NDArray[np.bool_] = np.concatenate([x[2] for x in out])
        exact: NDArray[np.bool_] = np.concatenate([x[3] for x in out])
        if not ok.any():
            tic = time.perf_counter()
            self._refine([d for x in out for d in x[4]], margin, inside, exact, barriers)
            tm["screen"] += 1e3 * (time.perf_counter() - tic)
        return cands, margin, inside

    @staticmethod
    def _shortest(paths: FloatArray) -> float:
        """The joint-space length (rad) of the shortest of ``paths`` ``(n, M, 7)``."""
        return float(np.linalg.norm(np.diff(paths, axis=1), axis=-1).sum(axis=1).min())

    def _long(self, paths: FloatArray, q: FloatArray) -> bool:
        """Whether the shortest of the valid ``paths`` ``(n, M, 7)`` from ``q`` ``(7,)`` is a detour
        worth another batch: longer than ``long_path`` rad and than ``long_ratio`` times the
        straight distance to the goal configuration."""
        cfg = self.config
        if cfg.long_path is None:
            return False
        limit = cfg.long_path
        if cfg.long_ratio is not None and self._goal_q is not None:
            limit = max(limit, cfg.long_ratio * float(np.linalg.norm(self._goal_q - q)))
        return self._shortest(paths) > limit

    def retime_config(self, dt: float) -> RetimeConfig:
        """The retiming's settings of a plan at the decision period ``dt`` (s)."""
        return RetimeConfig(dt=dt, topp_grid_step=self.config.topp_grid_step)

    def _screen(
        self, paths: FloatArray, barriers: Barriers, lazy: bool = False, dense: FloatArray | None = None
    ) -> tuple[FloatArray, NDArray[np.bool_], NDArray[np.bool_]]:
        r"""Step 2 on paths ``(n, M, 7)``: densified to ``densify`` rad, their margins ``(n,)``
        :math:`\min_s \mathrm{SDF} - c` (m; the start is where the arm is: not a choice),
        whether each stays inside the joint limits of ``barriers.limits`` ``(n,)``, and which
        margins are exact ``(n,)``; ``dense``: the paths already densified (``densify_paths``).

        With ``lazy`` the dense SDF is taken only for the paths that can pass: the waypoints'
        least clearance :math:`\bar m \ge m` comes first (the dense points include them), then
        the dense margin of every path with :math:`\bar m \ge 0`. The others keep the bound
        :math:`\bar m` (they fail either way); :meth:`_refine` makes the best of them exact
        where the plan needs them (no path passes)."""
        cfg, lim = self.config, barriers.limits  # the plan's limits (:meth:`_plan_limits`)
        dense = densify_paths(paths, cfg.densify) if dense is None else dense
        inside = np.all(_in_joint_box(dense, lim), axis=(1, 2))
        n = len(paths)
        if not lazy or paths.shape[1] < 2:
            return self._dense_margins(list(dense), np.arange(n), barriers), inside, np.ones(n, bool)
        f = (dense.shape[1] - 1) // (paths.shape[1] - 1)  # dense[:, ::f] are the waypoints
        wp = dense[:, f::f]
        margin = barriers.sdf(wp.reshape(-1, 7), 0.0)[0].reshape(wp.shape[:2]).min(axis=1) - self._clearance(lim)
        can = np.flatnonzero(margin >= 0)  # a failing bound fails the path: its margin is below it
        margin[can] = self._dense_margins(list(dense), can, barriers)
        exact = np.zeros(n, bool)
        exact[can] = True
        return margin, inside, exact

    def _clearance(self, lim: SafetyLimits) -> float:
        return lim.delta_safe if self.config.clearance is None else float(self.config.clearance)

    def _dense_margins(self, dense: list[FloatArray], idx: NDArray[np.intp], barriers: Barriers) -> FloatArray:
        """The margins (m) of the densified paths ``dense[i]`` ``(D_i, 7)`` for ``i`` in ``idx``:
        one SDF call over all their points (each point's distance is its own)."""
        if not len(idx):
            return np.empty(0)
        rows = [dense[int(i)] for i in idx]
        sdf = barriers.sdf(np.concatenate(rows), 0.0)[0]
        lengths = np.array([len(r) for r in rows])
        ends = np.cumsum(lengths)
        starts = ends - lengths
        out: FloatArray = np.array([sdf[a + 1 : b].min() for a, b in zip(starts, ends, strict=True)])
        return out - self._clearance(barriers.limits)

    def _refine(
        self,
        dense: list[FloatArray],
        margin: FloatArray,
        inside: NDArray[np.bool_],
        exact: NDArray[np.bool_],
        barriers: Barriers,
    ) -> None:
        """Where no path passed the lazy screening (:meth:`_screen`): the dense margins, in place,
        of the densified paths ``dense`` (each ``(D_i, 7)``, as its batch was screened) that fail
        best by their bound until the ``path_projection`` best (at least 1)
        and the best inside the joint limits are exact; every other bound lies below those. The
        order steps 2-3 take (the paths projected, the one retimed) and the chosen margin are then
        the same as with every margin dense, for a fraction of the SDF calls."""
        k = max(1, self.config.path_projection)
        while True:
            done, rest = np.flatnonzero(exact), np.flatnonzero(~exact)
            top = np.sort(margin[done])[::-1]
            kth = top[k - 1] if len(top) >= k else -np.inf
            best_in = margin[done[inside[done]]].max(initial=-np.inf)
            # a bound that could still rank among the k best, or be the best inside
            could = rest[(margin[rest] >= kth) | (inside[rest] & (margin[rest] >= best_in))]
            if not could.size:
                return
            todo = could[np.argsort(-margin[could], kind="stable")][:k]
            margin[todo], exact[todo] = self._dense_margins(dense, todo, barriers), True

    def _project_path(
        self, path: FloatArray, verifier: BatchVerifier, barriers: Barriers
    ) -> tuple[FloatArray, float] | None:
        """Step 2's fallback on one candidate ``(M, 7)``: densified to ``densify`` rad and projected
        as a path (:meth:`~cadp_gym.safety.BatchVerifier.project_paths`, both ends held), then
        screened again as densely as the samples (the projection holds the barriers at its
        points, and it may have lengthened a segment between them). Returns the projected path
        ``(M', 7)`` (denser than the candidate) and its margin (m), or ``None`` where it does not
        pass (one that passes is inside the joint box: the screening's own test)."""
        dense = densify_paths(path[None], self.config.densify)
        res = verifier.project_paths(dense, settings=_PATH_PROJECTION)
        if res.ok[0]:
            m, ok, _ = self._screen(res.q[:1], barriers)
            if m[0] >= 0 and ok[0]:
                return res.q[0], float(m[0])
        return None

    def _path_time(self, path: FloatArray, lim: SafetyLimits | None) -> float:
        """``(M, 7)`` -> its time at the velocity-norm limits (s), each segment at the smaller
        limit of its two ends' TCPs (speed zones); ``lim=None``: its joint-space length (rad)."""
        seg = np.linalg.norm(np.diff(path, axis=0), axis=-1)
        if lim is None:
            return float(seg.sum())
        v = lim.speed_limit(self.model.tcp(self.model.frames(path)))
        return float((seg / np.minimum(v[:-1], v[1:])).sum())

    def _timed(
        self,
        paths: list[FloatArray],
        order: list[int],
        inside: NDArray[np.bool_],
        valid: NDArray[np.bool_],
        obs: Observation,
        pcfg: RetimeConfig,
    ) -> Iterator[tuple[int, FloatArray]]:
        """Step 3's retimed candidates ``(i, plan (T, 7))`` in the order they are verified: the
        first ``retime_tries`` of ``order`` inside the joint limits (never one outside), each
        retimed by TOPP-RA with its end held at rest; lazily in ``order``, or, with
        ``selection="duration"``, all of them first and then the valid ones by duration."""
        # A candidate that fails the screening fails the verification too (the same clearance,
        # checked along the plan): where valid ones exist only they are retimed, and where none
        # exists only the best one, for the projection of step 4.
        ok = [j for j in order if inside[j] and valid[j]]
        cands = ok[: self.config.retime_tries] if ok else [j for j in order if inside[j]][:1]
        timing = self.timing_limits(self.limits, pcfg)

        def timed(i: int) -> FloatArray | None:
            p, _ = retime_path(paths[i], timing, pcfg, qd0=obs["qvel"])
            return None if p is None else np.concatenate([p, p[-1:]])  # at rest at the goal configuration

        if self.config.selection != "duration":
            for i in cands:
                if (p := timed(i)) is not None:
                    yield i, p
            return
        done = [(i, p) for i in cands if (p := timed(i)) is not None]
        yield from sorted(done, key=lambda x: (not valid[x[0]], len(x[1])))

    def _start_plan(self, obs: Observation, reason: str) -> FloatArray | None:
        """A new plan's start: its counters reset; the current configuration ``(7,)``, or ``None``
        where there is no goal configuration (then the plan holds the arm where it is, recorded)."""
        q = np.asarray(obs["qpos"], dtype=np.float64).reshape(7)
        self._k, self._since = 0, 0
        if self._goal_q is None:
            self._plan = self._hold(q)
            self.records.append(PlanRecord(self._decision, reason, 0, -1, False, False, "hold", math.nan, 2))
            return None
        return q

    def _plan_limits(self, q: FloatArray) -> SafetyLimits:
        """The limits a plan from ``q`` ``(7,)`` is made under: :attr:`limits`, or the env's own
        where ``q`` already lies inside the agent's wider joint margin (a tracking error or the
        wrapper put it there): no path from there keeps that margin, so every candidate would fail
        the screening and the arm would be held where it is."""
        lim = self.limits
        if np.all(_in_joint_box(q, lim)):  # the screening's own test, so that a start it passes passes here
            return lim
        env_limits: SafetyLimits = self._u.safety_limits
        return env_limits

    def _warm_path(self, obs: Observation, reason: str) -> FloatArray | None:
        """A re-plan's warm start (``warm_steps``): the current configuration followed by the rest
        of the current plan ``(K, 7)``; ``None`` at a reset, after a hold, or when it is off."""
        if self.config.warm_steps is None or reason == "reset" or self._plan is None:
            return None
        if not self.records or self.records[-1].executed == "hold":
            return None
        q = np.asarray(obs["qpos"], dtype=np.float64).reshape(1, 7)
        return np.concatenate([q, self._plan[min(self._k, len(self._plan) - 1) :]])

    def _make_plan(self, obs: Observation, reason: str) -> None:
        cfg = self.config
        assert self._scene is not None
        dt = float(self._u.config.dt)
        cpu = time.process_time()
        init = self._warm_path(obs, reason)  # before _start_plan resets the plan's counters
        if (q := self._start_plan(obs, reason)) is None:
            return
        lim = self._plan_limits(q)
        tm: dict[str, float] = {"sample": 0.0, "screen": 0.0}
        barriers = Barriers(self.model, ObstacleField(self._scene), lim)
        sampled, margin, inside = self._candidates(obs, q, barriers, tm, init)
        paths: list[FloatArray] = list(sampled)  # (M, 7) each; a projected one is denser
        n = len(paths)
        valid = (margin >= 0) & inside
        screened = int(valid.sum())
        verifier = BatchVerifier(self._scene, limits=lim, model=self.model, t0=0.0, projection=_PROJECTION)
        moved = np.zeros(n, bool)
        pcfg = self.retime_config(dt)
        key = self._keys(paths, margin, lim)
        order = self._order(key, margin, valid)
        if cfg.path_projection and not valid.any():
            # step 2's fallback: the best candidates by margin projected as paths, one QP each (a
            # QP of several costs more than their sum: its re-linearisations run until the last
            # one passes), the first-ranked first; those that pass the screening again join the
            # valid ones. One that ranks behind a projected path that passed is not projected: a
            # projection does not make a path shorter (or faster) than it was.
            tic = time.perf_counter()
            best = math.inf
            for i in sorted(order[: cfg.path_projection], key=lambda j: float(key[j])):
                if cfg.selection != "margin" and key[i] >= best:
                    continue
                if (fixed := self._project_path(sampled[i], verifier, barriers)) is not None:
                    (paths[i], margin[i]), moved[i], inside[i] = fixed, True, True
                    key[i] = self._keys([paths[i]], margin[i : i + 1], lim)[0]
                    best = min(best, float(key[i]))
            valid = valid | moved
            tm["project_paths"] = 1e3 * (time.perf_counter() - tic)
            order = self._order(key, margin, valid)
        tic = time.perf_counter()
        chosen, plan, verified, projected = order[0], None, False, False
        first: FloatArray | None = None  # the first retimed plan: step 4 projects it where none verifies
        for i, p in self._timed(paths, order, inside, valid, obs, pcfg):
            if first is None:
                first, chosen = p, i
            if bool(verifier.verify(p, dt, qd0=obs["qvel"]).safe[0]):
                chosen, plan, verified = i, p, True
                break
        tm["retime_verify"] = 1e3 * (time.perf_counter() - tic)
        if plan is None and first is not None and cfg.project:
            tic = time.perf_counter()
            out = verifier.enforce(first, dt, qd0=obs["qvel"], fallback=False)
            tm["project"] = 1e3 * (time.perf_counter() - tic)
            if bool(out.ok[0]) and abs(float(out.dt[0]) - dt) < 1e-12:
                plan, verified, projected = out.q[0], True, True
        if plan is None:
            plan = first if first is not None else self._hold(q)
        executed = "projected" if projected else ("candidate" if first is not None else "hold")
        self._plan = plan
        self.records.append(
            PlanRecord(self._decision, reason, screened, int(chosen), verified, projected, executed,
                       float(margin[chosen]), len(plan), tm, int(moved.sum()), bool(moved[chosen]), n,
                       lim.joint_margin < self.limits.joint_margin, init is not None,
                       1e3 * (time.process_time() - cpu))
        )  # fmt: skip

    def _keys(self, paths: list[FloatArray], margin: FloatArray, lim: SafetyLimits) -> FloatArray:
        """Each candidate's rank under ``selection`` ``(n,)``, lower first: the negated margin, or the
        path's joint-space length (``"length"``, ``"duration"``) or time at the speed limits (``"time"``)."""
        sel = self.config.selection
        if sel == "margin":
            return -margin
        return np.array([self._path_time(p, lim if sel == "time" else None) for p in paths])

    @staticmethod
    def _order(key: FloatArray, margin: FloatArray, valid: NDArray[np.bool_]) -> list[int]:
        """The candidates' indices in the order step 3 tries them: the valid ones by their ``key``
        (:meth:`_keys`), then the others by margin."""
        return sorted(range(len(key)), key=lambda i: (not valid[i], float(key[i]) if valid[i] else float(-margin[i])))

    def _goal_blocked(self, barriers: Barriers) -> bool:
        """Whether the kept goal configuration is no longer clear of the observed scene (an
        obstacle has appeared on it or moved into it); ``barriers``: the scene's."""
        assert self._goal_q is not None
        lim = self.limits
        clearance = lim.delta_safe if self.config.clearance is None else self.config.clearance
        return bool(barriers.sdf(self._goal_q[None], 0.0)[0][0] < clearance)

    def _replan_reason(self, obs: Observation) -> str | None:
        assert self._plan is not None and self._obs_scene is not None
        cfg = self.config
        ref = self._plan[min(self._k, len(self._plan) - 1)]
        if float(np.max(np.abs(np.asarray(obs["qpos"]) - ref))) > cfg.tracking_tolerance:
            return "tracking"
        rows, mask = self._obs_scene
        changed = not (np.array_equal(rows, obs["obstacles"]) and np.array_equal(mask, obs["obstacle_mask"]))
        if changed:
            self._set_scene(obs)
            assert self._scene is not None
            v = BatchVerifier(self._scene, limits=self.limits, model=self.model, t0=0.0)
            if self._goal_q is not None and self._goal_blocked(v.barriers):
                q = np.asarray(obs["qpos"], dtype=np.float64).reshape(7)
                new = goal_configuration(self._scene, self.limits, q, obs["goal"], rng=cfg.seed, model=self.model)
                if new is not None:
                    self._goal_q = new
                    return "goal"
            rest = self._plan[min(self._k, len(self._plan) - 1) :]
            if len(rest) > 1:
                if not bool(v.verify(rest, float(self._u.config.dt)).safe[0]):
                    return "scene"
        held = bool(self.records) and self.records[-1].executed == "hold"
        if held and cfg.hold_retry is not None and self._since >= cfg.hold_retry:
            return "retry"
        if cfg.replan_every is not None and self._since >= cfg.replan_every:
            return "cadence"
        return None

    # ------------------------------------------------------------------ Planner protocol
    def reset(self, obs: Observation, info: dict[str, Any] | None = None) -> None:
        """Reseed, build the observed scene, solve the goal IK and make the first plan."""
        cfg = self.config
        self.generator.manual_seed(cfg.seed)
        self.records = []
        self._decision = 0
        self._read_layer()
        self._set_scene(obs)
        assert self._scene is not None
        q = np.asarray(obs["qpos"], dtype=np.float64).reshape(7)
        self._goal_q = goal_configuration(self._scene, self.limits, q, obs["goal"], rng=cfg.seed, model=self.model)
        self._make_plan(obs, "reset")

    def _ensure(self, obs: Observation) -> FloatArray:
        if self._plan is None:
            raise RuntimeError("call reset(obs, info) before act/plan")
        why = self._replan_reason(obs)
        if why is not None:
            self._make_plan(obs, why)
        assert self._plan is not None
        return self._plan

    @property
    def replans(self) -> int:
        """Plans made after the first one in this episode."""
        return max(0, len(self.records) - 1)

    def plan(self, obs: Observation) -> FloatArray:
        """The rest of the current plan from this decision ``(T, 7)``."""
        p = self._ensure(obs)
        return p[min(self._k, len(p) - 1) :]

    def act(self, obs: Observation) -> NDArray[np.float32]:
        """The env action of this decision (then the plan's reference advances one period)."""
        p = self._ensure(obs)
        a = plan_action(p, self._k, self._u.config)
        self._k = min(self._k + 1, len(p) - 1)
        self._since += 1
        self._decision += 1
        return a
