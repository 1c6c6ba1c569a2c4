r"""The CADP diffusion policy: DDIM sampling of 50-waypoint plans, and its Policy adapter.

:class:`DiffusionPolicy` bundles the noise network (and its EMA copy, used for sampling), the
normalisers, the key configurations and the config. A plan is sampled by diffusers'
``DDIMScheduler`` (deterministic, :math:`\eta = 0`) from :math:`\xi^{(T)} \sim \mathcal{N}(0, I)`
``(T_{pad}, 7)``:

.. math::
    \xi^{(t_{i+1})} = \sqrt{\bar\alpha_{t_{i+1}}}\,\hat\xi^{(0)}_i + \sqrt{1 - \bar\alpha_{t_{i+1}}}\,
    \epsilon_\theta(\xi^{(t_i)}, t_i, c), \qquad
    \hat\xi^{(0)}_i = \frac{\xi^{(t_i)} - \sqrt{1 - \bar\alpha_{t_i}}\,\epsilon_\theta}{\sqrt{\bar\alpha_{t_i}}},

over ``num_inference_steps`` steps; the first ``H`` waypoints, unnormalised and taken out of the
plan frame (plus the current configuration for ``plan_frame="relative"``, after subtracting the
sampled waypoint-0 offset if ``anchor_start``), are the plan
``(H, 7)``. The same initial noise gives the same plan (pass ``noise``).

:class:`DiffusionAgent` is the :class:`policies.base.Planner` for a cadp_gym env: at reset (and
whenever the observed obstacles change) it encodes the scene the observation shows (never the
env's ground truth) by the key configurations and samples a plan from ``obs["qpos"]``, ``obs["qvel"]``, ``obs["goal"]``;
``act`` then returns the plan's next waypoints like :class:`policies.expert.ExpertPlanner`.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from diffusers import DDIMScheduler, DDPMScheduler
from numpy.typing import ArrayLike, NDArray
from torch import Tensor
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from cadp_gym.safety.barriers import Barriers
from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.keyconfig import KeyConfigurations, encode_scene
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel
from cadp_gym.scene.observation import scene_from_observation
from policies.base import plan_action
from policies.diffusion.config import DiffusionConfig
from policies.diffusion.model import ConditionalUnet1D
from policies.diffusion.processing import DiffusionProcessor, condition_vector, from_plan_frame

__all__ = ["REPLAN_EVERY", "DiffusionAgent", "DiffusionPolicy", "make_schedulers"]

# Decisions between plans (receding horizon) where the benchmarks and the evaluation CLI run a
# DiffusionAgent: every 5 (0.5 s of a 5 s plan), which collided less often than re-planning more
# rarely (docs/performance.md, "Tuning notes").
REPLAN_EVERY = 5

FloatArray = NDArray[np.float64]
Observation = Mapping[str, Any]


def make_schedulers(config: DiffusionConfig) -> tuple[Any, Any]:
    """diffusers' ``DDPMScheduler``/``DDIMScheduler`` (typed ``Any``: diffusers' lazy module has no
    stubs). DDPM (training: ``add_noise``, ``alphas_cumprod``) and DDIM (sampling) schedulers
    of one beta schedule; the DDIM one has its ``num_inference_steps`` set."""
    ddpm: Any = DDPMScheduler(
        num_train_timesteps=config.num_train_timesteps,
        beta_schedule=config.beta_schedule,
        prediction_type=config.prediction_type,
        clip_sample=config.clip_sample,
    )
    # "trailing" spacing: the first DDIM step is at t = T - 1 (pure noise, as sampled), not at the
    # "leading" default's T - T/n (there sqrt(abar) = 0.14 for T = 100, n = 10).
    ddim: Any = DDIMScheduler.from_config(ddpm.config, timestep_spacing="trailing")
    ddim.set_timesteps(config.num_inference_steps)
    return ddpm, ddim


def make_ema(net: torch.nn.Module, decay: float) -> AveragedModel:
    """torch's EMA of ``net``: :math:`\\bar\\theta \\leftarrow d\\,\\bar\\theta + (1 - d)\\,\\theta` per update."""
    return AveragedModel(net, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=True)


class _Denoise(torch.nn.Module):
    """``net.denoise`` as a module's forward (what ``torch.jit.trace`` traces)."""

    def __init__(self, net: ConditionalUnet1D) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: Tensor, t: Tensor, condition: Tensor) -> Tensor:
        return self.net.denoise(x, t, condition)


class DiffusionPolicy:
    """A trained (or untrained) CADP diffusion policy.

    Args:
        config: the policy's :class:`DiffusionConfig`.
        processor: the fitted normalisers.
        keys: the key configurations (``config.n_key_configurations`` of them; ``None`` only when
            ``config.use_key_configurations`` is False).
        dataset_id: identity of the training data.
        net: the noise network (a fresh one if ``None``); ``ema`` its EMA copy (made from ``net``
            if ``None``). Sampling uses ``ema.module``.
        seed: seed of the generator that draws the initial noise when none is passed.
        jit: sample through a ``torch.jit.trace`` of the network (the same operations; outputs
            equal to the eager network's to float32 rounding, about 1e-6), about half the time
            per DDIM step on a CPU.
    """

    def __init__(
        self,
        config: DiffusionConfig,
        processor: DiffusionProcessor,
        keys: KeyConfigurations | None,
        dataset_id: str,
        net: ConditionalUnet1D | None = None,
        ema: AveragedModel | None = None,
        seed: int = 0,
        jit: bool = True,
    ) -> None:
        if not isinstance(config, DiffusionConfig):
            raise TypeError(f"config must be a DiffusionConfig, got {type(config).__name__}")
        if not isinstance(processor, DiffusionProcessor):
            raise TypeError(f"processor must be a DiffusionProcessor, got {type(processor).__name__}")
        traj_dim = 7 * config.horizon if config.trajectory_normalization == "per_waypoint" else 7
        if processor.condition.dim != config.condition_dim or processor.trajectory.dim != traj_dim:
            raise ValueError(
                f"processor fits {processor.condition.dim} condition and {processor.trajectory.dim} plan features, "
                f"config needs {config.condition_dim} and {traj_dim}"
            )
        if config.use_key_configurations:
            if not isinstance(keys, KeyConfigurations) or len(keys) != config.n_key_configurations:
                raise ValueError(f"config needs {config.n_key_configurations} KeyConfigurations, got {keys!r}")
        self.config = config
        self.processor = processor
        self.keys = keys if config.use_key_configurations else None
        self.dataset_id = dataset_id
        self.net = ConditionalUnet1D(config) if net is None else net
        self.ema = make_ema(self.net, config.ema_decay) if ema is None else ema
        self.ddpm: Any
        self.ddim: Any
        self.ddpm, self.ddim = make_schedulers(config)
        self.generator = torch.Generator().manual_seed(seed)
        self.jit = jit
        self._traced: dict[tuple[Any, ...], Any] = {}

    # ------------------------------------------------------------------ conditions
    def condition(self, qpos: ArrayLike, qvel: ArrayLike, goal: ArrayLike, key_sdf: ArrayLike | None) -> FloatArray:
        """The raw condition vector ``(D,)`` of one decision (see :mod:`policies.diffusion.processing`)."""
        if self.config.use_key_configurations and key_sdf is None:
            raise ValueError("this policy conditions on the key-configuration encoding: pass key_sdf (K,)")
        enc = key_sdf if self.config.use_key_configurations else None
        if enc is not None and np.asarray(enc).size != self.config.n_key_configurations:
            raise ValueError(
                f"key_sdf must have {self.config.n_key_configurations} entries, got {np.asarray(enc).size}"
            )
        return condition_vector(qpos, qvel, goal, enc, self.config.encoding_clip)

    def encode(self, barriers: Barriers, t: float = 0.0) -> FloatArray | None:
        """The key-configuration encoding ``(K,)`` of the scene of ``barriers`` at time ``t``
        (``None`` for a policy without key configurations)."""
        if self.keys is None:
            return None
        return encode_scene(self.keys, barriers, t).sdf

    # ------------------------------------------------------------------ sampling
    def _noise(self, noise: ArrayLike | Tensor | None, batch: int) -> Tensor:
        shape = (batch, self.config.sequence_length, 7)
        if noise is None:
            return torch.randn(shape, generator=self.generator)
        x = torch.as_tensor(noise, dtype=torch.float32)
        if x.ndim == 2:
            x = x[None]
        if tuple(x.shape) != shape or not bool(torch.isfinite(x).all()):
            raise ValueError(f"noise must be finite {shape[1:]} (or {shape}), got {tuple(x.shape)}")
        return x

    @torch.inference_mode()
    def sample(self, condition: Tensor, noise: Tensor, use_ema: bool = True) -> Tensor:
        """DDIM from ``noise`` ``(B, T, 7)`` given normalised ``condition`` ``(B, D)`` -> the
        normalised clean plans ``(B, T, 7)``."""
        net: ConditionalUnet1D = self.ema.module if use_ema else self.net  # type: ignore[assignment]
        was_training = net.training
        if was_training:  # (eval() walks every submodule: not free on this network)
            net.eval()
        x = noise.to(next(net.parameters()).device)
        b = x.shape[0]
        net.check_inputs(x, condition)
        denoise = self._denoiser(net, x, condition) if self.jit else net.denoise
        for t in self.ddim.timesteps:
            eps = denoise(x, t.reshape(1).expand(b).to(x.device), condition)
            x = self.ddim.step(eps, t, x).prev_sample
        if was_training:
            net.train()
        return x

    def _denoiser(self, net: ConditionalUnet1D, x: Tensor, condition: Tensor) -> Any:
        """``torch.jit.trace`` of ``net.denoise`` for this batch shape, made once and reused while the
        network holds the same parameter objects (the trace shares them, so in-place updates, as
        an optimiser step or an EMA update, are seen; a replaced parameter is not, so it re-traces).
        The cache keeps the objects it keys on alive, so their ids cannot be reused."""
        params = tuple(net.parameters())
        key = (id(net), *map(id, params), tuple(x.shape), tuple(condition.shape), x.device)
        hit = self._traced.get(key)
        fn = None if hit is None else hit[0]
        if fn is None:
            self._traced.clear()
            t = self.ddim.timesteps[0].reshape(1).expand(x.shape[0]).to(x.device)
            with warnings.catch_warnings():
                # torch 2.13 deprecates torch.jit in favour of torch.compile, which here compiles
                # for long and then runs slower than the trace (docs/performance.md, "Tuning
                # notes"); jit=False is the eager path for when the trace is gone.
                warnings.simplefilter("ignore", torch.jit.TracerWarning)
                warnings.simplefilter("ignore", DeprecationWarning)
                fn = torch.jit.trace(_Denoise(net), (x, t, condition), check_trace=False)
            self._traced[key] = (fn, net, params)
        return fn

    def predict_action_chunk(self, obs: Observation, noise: ArrayLike | Tensor | None = None) -> FloatArray:
        """The plan ``(H, 7)`` (joint positions, rad; waypoint 0 = now) for one decision.

        ``obs`` holds ``qpos`` (7,), ``qvel`` (7,), ``goal`` (3,) and, for a policy with key
        configurations, ``key_sdf`` (K,) (:meth:`encode`). ``noise`` ``(T, 7)`` is the initial
        :math:`\\xi^{(T)}` (``T`` = ``config.sequence_length``); ``None`` draws it from the
        policy's generator.
        """
        for key in ("qpos", "qvel", "goal"):
            if key not in obs:
                raise KeyError(f"obs needs {key!r}")
        c = self.condition(obs["qpos"], obs["qvel"], obs["goal"], obs.get("key_sdf"))
        dev = next(self.ema.module.parameters()).device
        cond = torch.as_tensor(self.processor.condition.normalize(c), dtype=torch.float32, device=dev)[None]
        x = self.sample(cond, self._noise(noise, 1))
        x_h = self.processor.unnormalize_plan(x[0, : self.config.horizon].double().cpu().numpy())
        q0 = np.asarray(obs["qpos"], np.float64).reshape(7)
        plan: FloatArray = from_plan_frame(x_h, q0, self.config.plan_frame, anchor=self.config.anchor_start)
        return plan

    def copy(self) -> DiffusionPolicy:
        """An independent copy (weights, the noise generator's state and ``jit`` included)."""
        out = DiffusionPolicy(
            self.config,
            self.processor,
            self.keys,
            self.dataset_id,
            copy.deepcopy(self.net),
            copy.deepcopy(self.ema),
            jit=self.jit,
        )
        out.generator.set_state(self.generator.get_state())
        return out


class DiffusionAgent:
    """The :class:`policies.base.Planner` of a :class:`DiffusionPolicy` in a cadp_gym env.

    Sees the obstacles the observation shows
    (:func:`cadp_gym.scene.observation.scene_from_observation`) and reads the env's documented
    ``env.unwrapped.table_height``, ``.safety_limits`` and ``.config`` (``dt``, ``chunk_size``,
    ``action_mode``, ``sphere_eps``, ``max_joint_speed``). ``act`` at decision ``k`` of the
    current plan: ``chunk`` mode, the normalised ``plan[k+1 : k+1+chunk_size]`` padded with its
    last waypoint; ``joint_delta`` mode, ``(plan[k+1] - plan[k]) / (max_joint_speed dt)``
    clipped. It re-plans when ``obs["obstacles"]`` or ``obs["obstacle_mask"]`` change
    (``replan_on_change``), and every ``replan_every`` decisions if that is set (receding
    horizon). ``seed`` reseeds the
    policy's noise generator at every reset, so episodes are reproducible.
    """

    def __init__(
        self,
        policy: DiffusionPolicy,
        env: Any,
        replan_on_change: bool = True,
        replan_every: int | None = None,
        seed: int = 0,
    ) -> None:
        if not isinstance(policy, DiffusionPolicy):
            raise TypeError(f"policy must be a DiffusionPolicy, got {type(policy).__name__}")
        u = getattr(env, "unwrapped", env)
        if not hasattr(u, "config") or not hasattr(type(u), "table_height"):
            raise TypeError(f"DiffusionAgent needs a cadp_gym FR3 env, got {type(env).__name__}")
        if abs(float(u.config.dt) - policy.config.dt) > 1e-12:
            raise ValueError(f"policy dt {policy.config.dt} differs from the env's decision period {u.config.dt}")
        if replan_every is not None and (isinstance(replan_every, bool) or int(replan_every) < 1):
            raise ValueError(f"replan_every must be None or an int >= 1, got {replan_every!r}")
        self.policy = policy
        self.env = env
        self.replan_on_change = replan_on_change
        self.replan_every = replan_every
        self.seed = seed
        self.model = RobotModel.fr3(sphere_eps=float(u.config.sphere_eps))
        self.limits = SafetyLimits()
        self._plan: FloatArray | None = None
        self._k = 0
        self._obstacles: tuple[FloatArray, FloatArray] | None = None
        self.replans = 0

    @property
    def sampled_plan(self) -> FloatArray | None:
        """The plan ``(H, 7)`` of the last sampling (a new array object at every re-plan), or None."""
        return self._plan

    def _replan(self, obs: Observation) -> None:
        u = getattr(self.env, "unwrapped", self.env)
        # the scene the observation shows, posed now (its t = 0): an obstacle that has not appeared is unknown
        scene = scene_from_observation(obs, u.table_height)
        bar = Barriers(self.model, ObstacleField(scene), getattr(u, "safety_limits", self.limits))
        o = {"qpos": obs["qpos"], "qvel": obs["qvel"], "goal": obs["goal"], "key_sdf": self.policy.encode(bar, 0.0)}
        self._plan = self.policy.predict_action_chunk(o)
        self._k = 0
        self._obstacles = (np.array(obs["obstacles"], copy=True), np.array(obs["obstacle_mask"], copy=True))

    def _ensure(self, obs: Observation) -> FloatArray:
        if self._plan is None or self._obstacles is None:
            raise RuntimeError("call reset(obs, info) before act/plan")
        rows, mask = self._obstacles
        changed = not (np.array_equal(rows, obs["obstacles"]) and np.array_equal(mask, obs["obstacle_mask"]))
        due = self.replan_every is not None and self._k >= self.replan_every
        if (self.replan_on_change and changed) or due:
            self.replans += 1
            self._replan(obs)
        assert self._plan is not None
        return self._plan

    def reset(self, obs: Observation, info: dict[str, Any] | None = None) -> None:
        """Reseed the noise and plan the episode's first chunk."""
        self.policy.generator.manual_seed(self.seed)
        self.replans = 0
        self._replan(obs)

    def plan(self, obs: Observation) -> FloatArray:
        """The remaining plan from the current decision, ``(H, 7)`` (padded with its last waypoint)."""
        p = self._ensure(obs)
        rest = p[min(self._k, len(p) - 1) :]
        return np.concatenate([rest, np.repeat(rest[-1:], len(p) - len(rest), axis=0)])

    def act(self, obs: Observation) -> NDArray[np.float32]:
        """The env action of the current decision (then the decision counter advances)."""
        p = self._ensure(obs)
        self._k += 1
        return plan_action(p, self._k - 1, getattr(self.env, "unwrapped", self.env).config)
