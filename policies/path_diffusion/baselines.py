r"""The paper's diffusion baselines on the CADP agent's path diffusion backbone.

The same network, goal configuration (IK once per episode), smoothing, TOPP-RA retiming and
re-planning triggers as :class:`~policies.path_diffusion.agent.PathDiffusionAgent`; what differs
is how a plan is made (:meth:`BaselinePathAgent._make_plan`): ``n_samples`` paths (default 1) are
sampled pinned at the current configuration :math:`q_s` and :math:`q_g`, and the **first** is
retimed, with no screening and no choice by the barriers. Then, by :class:`BaselineConfig`:

* ``filter=None``, ``guidance=None``: **Vanilla Diffusion**, the retimed path as it is;
* ``filter="sequential"``: **Diffusion+CBF**, the retimed plan through the post-hoc filter of
  sequential CBF evaluation (:class:`cadp_gym.safety.sequential.SequentialVerifier`'s
  ``enforce``: per-waypoint exact distances, per-waypoint projection QPs, time scaling; a
  stretched period re-sampled at the env's);
* ``guidance=GuidanceConfig(...)``: **CoDiG**, barrier-gradient (classifier) guidance of the last
  DDIM steps (:class:`PathGuidance`, :meth:`PathDiffusionPolicy.sample_residuals_guided
  <policies.path_diffusion.policy.PathDiffusionPolicy.sample_residuals_guided>`), no filter;
* ``optimise=OptimiserConfig(...)``: **PRESTO**, the sampled (and smoothed) paths optimised post hoc
  before the retiming (:class:`~policies.path_diffusion.presto.PrestoOptimiser`: gradient descent
  on a collision hinge and second differences, the ends fixed, the joint box kept), no filter; its
  weights are trained with PRESTO's loss (:mod:`policies.path_diffusion.presto`).

CoDiG's cost of a path :math:`P` ``(M, 7)`` is the squared shortfall of the configuration barrier
below a margin :math:`m` over the interior points,

.. math::
    c(P) = \sum_{i=1}^{M-2} \max\big(0,\ m - B_i\big)^2, \qquad
    B_i = \min\big(\mathrm{SDF}(P_i) - \delta_{safe},\ B_{joint}(P_i)\big),

with :math:`B_{joint}(q) = \min_j \min(q_j - q^{min}_j, q^{max}_j - q_j) - m_q` (the barrier of
:mod:`policies.path_diffusion.cbf_loss`, differentiable through
:class:`cadp_gym.safety.torch_barriers.TorchBarriers`), and at each guided step
:math:`\epsilon \leftarrow \epsilon + s \sqrt{1 - \bar\alpha_t}\,\nabla_{x_t} c(\hat P(\hat x_0))`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from cadp_gym.planning import retime_path
from cadp_gym.safety.barriers import Barriers
from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.keyconfig import encode_scene
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel
from cadp_gym.safety.sequential import SequentialVerifier
from cadp_gym.safety.timing import resample
from cadp_gym.safety.torch_barriers import TorchBarriers
from cadp_gym.scene import Scene
from policies.base import Observation
from policies.path_diffusion.agent import AgentConfig, PathDiffusionAgent, PlanRecord
from policies.path_diffusion.checks import is_int, is_number
from policies.path_diffusion.policy import PathSampler
from policies.path_diffusion.presto import OptimiserConfig, PrestoOptimiser
from policies.path_diffusion.representation import smooth_paths

__all__ = ["BaselineConfig", "BaselinePathAgent", "GuidanceConfig", "PathGuidance"]

FloatArray = NDArray[np.float64]
BaselineName = Literal["vanilla", "diffusion_cbf", "codig", "presto"]


@dataclass(frozen=True)
class GuidanceConfig:
    r"""CoDiG's barrier guidance (module docstring).

    Attributes:
        scale: :math:`s > 0`, the weight of :math:`\nabla c` in the noise prediction (1/m^2: the
            cost is in m^2 and rad^2).
        last_steps: guided DDIM steps, the last ones (of the policy's ``num_inference_steps``;
            all of them if more).
        margin: :math:`m \ge 0` (m, rad), the barrier value below which a point is pushed.

    The defaults raise the smallest barrier of the kept CADP policy's paths on every Cluttered
    seed tried, with the paths' length kept; a scale 3x larger pushes some paths through other
    obstacles, and guiding the early, noisy steps throws the paths away.
    """

    scale: float = 300.0
    last_steps: int = 3
    margin: float = 0.05

    def __post_init__(self) -> None:
        if not is_number(self.scale, lo=None):
            raise ValueError(f"GuidanceConfig.scale must be a finite number, got {self.scale!r}")
        if self.scale <= 0:
            raise ValueError(f"GuidanceConfig.scale must be > 0 (no guidance: guidance=None), got {self.scale}")
        if not is_int(self.last_steps) or self.last_steps < 1:
            raise ValueError(f"GuidanceConfig.last_steps must be an int >= 1, got {self.last_steps!r}")
        m = self.margin
        if not is_number(m):
            raise ValueError(f"GuidanceConfig.margin must be a finite number >= 0, got {self.margin!r}")


class PathGuidance:
    r"""CoDiG's cost :math:`c(P) = \sum_i \max(0, m - B_i)^2` in one scene (module docstring), a
    :class:`~policies.path_diffusion.policy.SamplingGuidance`.

    Args:
        scene: the obstacles (at ``t = 0``) and the table.
        limits: :math:`\delta_{safe}`, the joint limits and :math:`m_q`.
        config: scale, guided steps and margin (default :class:`GuidanceConfig`).
        model: the robot's sphere cover (default ``RobotModel.fr3()``).
    """

    def __init__(
        self, scene: Scene, limits: SafetyLimits, config: GuidanceConfig | None = None, model: RobotModel | None = None
    ) -> None:
        self.config = GuidanceConfig() if config is None else config
        if not isinstance(self.config, GuidanceConfig):
            raise TypeError(f"config must be a GuidanceConfig, got {type(config).__name__}")
        self.scene = scene
        self.limits = limits
        self.barriers = TorchBarriers(RobotModel.fr3() if model is None else model, ObstacleField(scene), limits)

    @property
    def scale(self) -> float:
        """:math:`s`."""
        return float(self.config.scale)

    @property
    def last_steps(self) -> int:
        """The guided DDIM steps (the last ones)."""
        return int(self.config.last_steps)

    def barrier(self, paths: Tensor) -> Tensor:
        r"""``paths`` ``(B, M, 7)`` (rad) -> :math:`B_i` ``(B, M - 2)`` of the interior points,
        :math:`\min(\mathrm{SDF}(P_i) - \delta_{safe}, B_{joint}(P_i))` (m, rad; float64,
        differentiable)."""
        tb, lim = self.barriers, self.limits
        q = paths[:, 1:-1].to(tb.dtype)  # (B, M-2, 7)
        b, m, _ = q.shape
        joint = torch.minimum(q - tb.q_min, tb.q_max - q).amin(dim=-1) - lim.joint_margin  # (B, M-2)
        sdf = tb.sdf(q.reshape(-1, 7)).reshape(b, m)
        return torch.minimum(sdf - lim.delta_safe, joint)

    def cost(self, paths: Tensor) -> Tensor:
        r"""``paths`` ``(B, M, 7)`` -> :math:`c(P_b) = \sum_i \max(0, m - B_i)^2` ``(B,)``."""
        return (torch.relu(self.config.margin - self.barrier(paths)) ** 2).sum(dim=1)


@dataclass(frozen=True)
class BaselineConfig:
    """Which baseline, and the agent's settings it shares with the CADP agent.

    Attributes:
        filter: ``None`` (no post-hoc filter) or ``"sequential"`` (Diffusion+CBF: the
            :class:`~cadp_gym.safety.sequential.SequentialVerifier`'s ``enforce``).
        guidance: CoDiG's sampling guidance (``None``: unguided).
        optimise: PRESTO's post-hoc optimisation of the sampled paths (``None``: none).
        n_samples: paths sampled per plan; the first one is executed.
        resample: with the filter, a plan whose period stage 4 stretched (:math:`dt' > dt`:
            after any projection, the acceleration limit) is re-sampled at the env's period along
            its waypoints (:func:`cadp_gym.safety.timing.resample`, as
            :class:`~cadp_gym.wrappers.CADPSafetyWrapper` executes Algorithm 1's output) and
            executed; ``False``: the unfiltered plan is executed instead.
        smoothing: sine modes kept of the sampled path's residual (``None``: as sampled); the
            CADP agent's default.
        tracking_tolerance, replan_every, seed: the re-planning triggers and the seed, as
            :class:`~policies.path_diffusion.agent.AgentConfig`'s (same defaults).
    """

    filter: Literal["sequential"] | None = None
    guidance: GuidanceConfig | None = None
    optimise: OptimiserConfig | None = None
    resample: bool = True
    n_samples: int = 1
    smoothing: int | None = AgentConfig.smoothing
    tracking_tolerance: float = AgentConfig.tracking_tolerance
    replan_every: int | None = AgentConfig.replan_every
    seed: int = AgentConfig.seed

    def __post_init__(self) -> None:
        if self.filter not in (None, "sequential"):
            raise ValueError(f"BaselineConfig.filter must be None or 'sequential', got {self.filter!r}")
        if self.guidance is not None and not isinstance(self.guidance, GuidanceConfig):
            raise ValueError(f"BaselineConfig.guidance must be None or a GuidanceConfig, got {self.guidance!r}")
        if self.optimise is not None and not isinstance(self.optimise, OptimiserConfig):
            raise ValueError(f"BaselineConfig.optimise must be None or an OptimiserConfig, got {self.optimise!r}")
        if not isinstance(self.resample, bool):
            raise ValueError(f"BaselineConfig.resample must be a bool, got {self.resample!r}")
        if not is_int(self.n_samples) or self.n_samples < 1:
            raise ValueError(f"BaselineConfig.n_samples must be an int >= 1, got {self.n_samples!r}")
        if self.smoothing is not None and (not is_int(self.smoothing) or self.smoothing < 1):
            raise ValueError(f"BaselineConfig.smoothing must be None or an int >= 1, got {self.smoothing!r}")
        tol = self.tracking_tolerance
        if not is_number(tol, strict=True):
            raise ValueError(f"BaselineConfig.tracking_tolerance must be finite and > 0, got {tol!r}")
        if self.replan_every is not None and (not is_int(self.replan_every) or self.replan_every < 1):
            raise ValueError(f"BaselineConfig.replan_every must be None or an int >= 1, got {self.replan_every!r}")
        if not is_int(self.seed):
            raise ValueError(f"BaselineConfig.seed must be an int, got {self.seed!r}")

    @classmethod
    def preset(cls, name: BaselineName) -> BaselineConfig:
        """The paper's rows: ``"vanilla"`` (Vanilla Diffusion), ``"diffusion_cbf"`` (Diffusion+CBF,
        the sequential filter), ``"codig"`` (CoDiG, the default :class:`GuidanceConfig`) and
        ``"presto"`` (PRESTO, the default :class:`~policies.path_diffusion.presto.OptimiserConfig`)."""
        if name == "vanilla":
            return cls()
        if name == "diffusion_cbf":
            return cls(filter="sequential")
        if name == "codig":
            return cls(guidance=GuidanceConfig())
        if name == "presto":
            return cls(optimise=OptimiserConfig())
        raise ValueError(f"unknown baseline {name!r}: 'vanilla', 'diffusion_cbf', 'codig' or 'presto'")

    @property
    def label(self) -> str:
        """The paper's name of this baseline (``+`` joins the mechanisms of a combination)."""
        parts = [name for name, on in (("CoDiG", self.guidance), ("PRESTO", self.optimise)) if on is not None]
        if not parts:
            return "Vanilla Diffusion" if self.filter is None else "Diffusion+CBF"
        return "+".join(parts) + ("" if self.filter is None else "+CBF")

    def agent_config(self) -> AgentConfig:
        """The :class:`AgentConfig` of the parent's re-planning triggers, seed and smoothing."""
        return AgentConfig(
            n_samples=self.n_samples,
            smoothing=self.smoothing,
            tracking_tolerance=self.tracking_tolerance,
            replan_every=self.replan_every,
            seed=self.seed,
        )


class BaselinePathAgent(PathDiffusionAgent):
    """A baseline (:class:`BaselineConfig`) as a :class:`policies.base.Planner`: the CADP agent with
    its plan made by sampling, by the config optimising the paths, retiming the first path and, by
    the config, filtering it.

    ``records`` gets one :class:`~policies.path_diffusion.agent.PlanRecord` per plan:
    ``timings_ms`` ``"sample"`` (guidance and smoothing included), ``"optimise"`` (with PRESTO's
    optimisation), ``"retime"`` and ``"filter"`` (with the sequential filter); ``executed``
    ``"candidate"`` (the retimed path), ``"filtered"`` (the filter's output: finite, at the env's
    period) or ``"hold"`` (TOPP-RA found no timing); ``verified`` only where the filter's output
    verified; ``valid`` and ``margin`` (the CADP agent's screening of the
    sampled paths and the executed one's margin) are recorded, not used.
    """

    def __init__(self, policy: PathSampler, env: Any, config: BaselineConfig | None = None) -> None:
        baseline = BaselineConfig() if config is None else config
        if not isinstance(baseline, BaselineConfig):
            raise TypeError(f"config must be a BaselineConfig, got {type(config).__name__}")
        super().__init__(policy, env, baseline.agent_config())
        self.baseline = baseline
        self._guidance: PathGuidance | None = None
        self._optimiser: PrestoOptimiser | None = None

    def _path_guidance(self) -> PathGuidance | None:
        """The scene's :class:`PathGuidance` (built again when the observed scene changes)."""
        g = self.baseline.guidance
        if g is None:
            return None
        assert self._scene is not None
        if self._guidance is None or self._guidance.scene is not self._scene:
            self._guidance = PathGuidance(self._scene, self.limits, g, self.model)
        return self._guidance

    def _path_optimiser(self) -> PrestoOptimiser | None:
        """The scene's :class:`PrestoOptimiser` (built again when the observed scene changes)."""
        o = self.baseline.optimise
        if o is None:
            return None
        assert self._scene is not None
        if self._optimiser is None or self._optimiser.scene is not self._scene:
            self._optimiser = PrestoOptimiser(self._scene, self.limits, o, self.model)
        return self._optimiser

    def _make_plan(self, obs: Observation, reason: str) -> None:
        """Sample ``n_samples`` paths ``(n, M, 7)`` from :math:`q_s` to :math:`q_g` (guided where
        configured), smooth them and optimise them where configured; retime the first (TOPP-RA from
        the observed velocity, the end held at rest: ``(T, 7)`` at the env's period); filter it
        where configured; record it."""
        cfg, lim = self.baseline, self.limits
        assert self._scene is not None
        dt = float(self._u.config.dt)
        if (q := self._start_plan(obs, reason)) is None:
            return
        assert self._goal_q is not None  # _start_plan holds the arm where there is none
        tm: dict[str, float] = {}
        barriers = Barriers(self.model, ObstacleField(self._scene), lim)
        key_sdf = None if self.policy.keys is None else encode_scene(self.policy.keys, barriers, 0.0).sdf
        tic = time.perf_counter()
        paths = self.policy.sample_paths(
            q, self._goal_q, obs["goal"], cfg.n_samples, key_sdf, obs["obstacles"], obs["obstacle_mask"],
            generator=self.generator, guidance=self._path_guidance(),
        )  # fmt: skip
        if cfg.smoothing is not None:
            paths = smooth_paths(paths, cfg.smoothing)
        tm["sample"] = 1e3 * (time.perf_counter() - tic)
        if (optimiser := self._path_optimiser()) is not None:
            tic = time.perf_counter()
            paths = optimiser.optimise(paths)
            tm["optimise"] = 1e3 * (time.perf_counter() - tic)
        margin, inside, _ = self._screen(paths, barriers)  # recorded, not used
        tic = time.perf_counter()
        timed, _ = retime_path(paths[0], lim, self.retime_config(dt), qd0=obs["qvel"])
        tm["retime"] = 1e3 * (time.perf_counter() - tic)
        verified = projected = False
        plan: FloatArray
        if timed is None:
            plan, executed = self._hold(q), "hold"
        else:
            plan, executed = np.concatenate([timed, timed[-1:]]), "candidate"  # ends held: at rest
            if cfg.filter == "sequential":
                plan, executed, verified, projected = self._filter(plan, obs, dt, tm)
        self._plan = plan
        self.records.append(
            PlanRecord(self._decision, reason, int(((margin >= 0) & inside).sum()), 0, verified, projected,
                       executed, float(margin[0]), len(plan), tm)
        )  # fmt: skip

    def _filter(
        self, plan: FloatArray, obs: Observation, dt: float, tm: dict[str, float]
    ) -> tuple[FloatArray, str, bool, bool]:
        """Diffusion+CBF's post-hoc filter on the retimed plan ``(T, 7)`` at the env's period ``dt``:
        the executed plan ``(T', 7)`` at ``dt``, ``"filtered"`` (the filter's output, re-sampled
        at ``dt`` where stage 4 stretched its period) or ``"candidate"`` (the plan as it was: the
        output non-finite, or stretched with ``resample=False``), whether the executed plan
        verified (the filter's output, and a re-sampled one again at ``dt``) and whether the filter
        moved it; adds ``tm["filter"]`` (ms)."""
        assert self._scene is not None
        tic = time.perf_counter()
        verifier = SequentialVerifier(self._scene, limits=self.limits, model=self.model, t0=0.0)
        out = verifier.enforce(plan, dt, qd0=obs["qvel"], fallback=False)
        q, dt_out, ok = out.q[0], float(out.dt[0]), bool(out.ok[0])
        executable = bool(np.all(np.isfinite(q)))
        stretched = executable and abs(dt_out - dt) >= 1e-12
        if stretched and self.baseline.resample:
            held = len(q) > 2 and bool(np.array_equal(q[-1], q[-2]))
            # a held end is held again after the re-sampling (exactly: at rest at the goal)
            q = np.concatenate([resample(q[:-1], dt_out, dt), q[-1:]]) if held else resample(q, dt_out, dt)
        tm["filter"] = 1e3 * (time.perf_counter() - tic)
        if not executable or (stretched and not self.baseline.resample):
            return plan, "candidate", False, False
        if stretched and ok:
            # the per-waypoint projection verified its waypoints at dt'; the segments between them
            # are now waypoints too (not timed: bookkeeping, not the filter's work)
            ok = bool(verifier.verify(q, dt, qd0=obs["qvel"]).safe[0])
        return q, "filtered", ok, bool(out.projected[0])
