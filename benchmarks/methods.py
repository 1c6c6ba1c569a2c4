"""The paper's methods as pipelines: backbone + safety mechanism + executor, one registry entry each.

Every learned row runs on the *same* goal-configuration path diffusion backbone
(:mod:`policies.path_diffusion`) and the same env, so that a row differs from CADP only in what the
paper says it differs in:

========================  ===========  =====================================  ====================
method                    weights      mechanism in the agent                 executor
========================  ===========  =====================================  ====================
``vanilla``               vanilla      one sample, none                       computed torque
``diffusion_cbf``         vanilla      one sample, ``SequentialVerifier``     computed torque
                                       post-hoc filter (one QP per unsafe
                                       waypoint)
``codig``                 vanilla      one sample, barrier-gradient guidance  computed torque
                                       in the late denoising steps
``presto``                presto       one sample, post-hoc optimisation      computed torque
                                       (collision hinge + smoothness, 10
                                       gradient steps) before the retiming
``clf_cbf_qp``            vanilla      one sample, none                       CLF-CBF-QP, unverified
``cadp``                  cadp         N = 16, screening, verification,       ``CADPSafetyWrapper``
                                       projection (Algorithm 1)               (verification + SMC)
``cadp_no_keys``          cadp_no_keys as ``cadp``                            as ``cadp``
``cadp_no_cbf_loss``      cadp_no_cbf  as ``cadp``                            as ``cadp``
``cadp_no_smc``           cadp         as ``cadp``                            the wrapper, computed
                                                                              torque in place of SMC
``cadp_no_batch``         cadp         as ``cadp``                            the wrapper with the
                                                                              ``SequentialVerifier``
``vanilla_optimised``     vanilla      as ``presto``                          computed torque
``vanilla_wrapped``       vanilla      as ``cadp``                            as ``cadp``
``expert`` / ``_wrapped`` (OMPL)       RRT-Connect + TOPP-RA                  nominal / the wrapper
``ppo`` / ``_wrapped``    ppo          the SB3 policy                         nominal / the wrapper
========================  ===========  =====================================  ====================

"w/o any coupling" is the vanilla row (Table III). A method whose weights are not kept yet
(:func:`missing_weights`) is listed but not run; the harness says so. A new method is one entry of
:data:`METHODS`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import gymnasium as gym

import cadp_gym  # noqa: F401

if TYPE_CHECKING:
    from cadp_gym.execution import Executor as TaskExecutor
    from cadp_gym.execution import SharedFiles

__all__ = ["METHODS", "Method", "SharedWeights", "build", "missing_weights", "share_weights"]

Executor = Literal["nominal", "wrapped", "qp"]


@dataclass(frozen=True)
class Method:
    """One row of the comparison.

    Attributes:
        name: the registry key (``--methods``).
        label: the paper's row label.
        agent: ``"path"`` (:class:`~policies.path_diffusion.PathDiffusionAgent`), ``"baseline"``
            (:class:`~policies.path_diffusion.baselines.BaselinePathAgent`), ``"expert"``
            (:class:`~policies.expert.ExpertPlanner`) or ``"ppo"`` (the kept SB3 agent).
        weights: the kept path diffusion policy of a learned row (``None`` otherwise).
        agent_config: keyword arguments of the agent's config.
        executor: how the plans reach the robot: ``"nominal"`` (the env's computed torque),
            ``"wrapped"`` (:class:`~cadp_gym.wrappers.CADPSafetyWrapper`) or ``"qp"``
            (:class:`~cadp_gym.wrappers.CLFCBFQPFilter`).
        wrapper: :class:`~cadp_gym.wrappers.WrapperConfig` keyword arguments (``"wrapped"``).
        paper: the paper's row label in each of its tables (Tables II-V, VII), where it has one.
        note: how the row differs from the paper's description.
    """

    name: str
    label: str
    agent: Literal["path", "baseline", "expert", "ppo"]
    weights: str | None = None
    agent_config: Mapping[str, Any] = field(default_factory=dict)
    executor: Executor = "nominal"
    wrapper: Mapping[str, Any] = field(default_factory=dict)
    paper: Mapping[str, str] = field(default_factory=dict)
    note: str = ""


_GUIDED: dict[str, Any] = {"guidance": {}}  # the guidance defaults of policies.path_diffusion.baselines.GuidanceConfig
_OPTIMISED: dict[str, Any] = {"optimise": {}}  # the defaults of policies.path_diffusion.presto.OptimiserConfig
# the paper's CADP planning (AgentConfig): one sample a plan, every re-plan from noise, no screening
# among candidates, no path projection, joint clip or long-path batches
_PAPER_PLANNING: dict[str, Any] = {"n_samples": 1, "batches": 1, "path_projection": 0, "joint_clip": None,
                                   "long_path": None, "warm_steps": None, "retime_tries": 1}  # fmt: skip

METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("vanilla", "Vanilla Diffusion", "baseline", "vanilla",
               paper={"II": "Vanilla Diffusion", "III": "w/o Any Coupling", "IV": "Vanilla Diffusion",
                      "VII": "Vanilla"},
               note="the backbone without key configurations and CBF stage; one sample a plan, executed nominally"),
        Method("diffusion_cbf", "Diffusion+CBF", "baseline", "vanilla", {"filter": "sequential"},
               paper={"II": "Diffusion+CBF", "VII": "Sequential CBF"},
               note="each plan filtered by SequentialVerifier.enforce (exact distances, one QP per unsafe waypoint)"),
        Method("codig", "CoDiG", "baseline", "vanilla", _GUIDED,
               paper={"II": "CoDiG [9]", "V": "CoDiG", "VII": "CoDiG"},
               note="collision and joint barrier gradients on x0_hat guide the late denoising steps"),
        Method("presto", "PRESTO", "baseline", "presto", _OPTIMISED,
               paper={"II": "PRESTO [5]", "IV": "PRESTO"},
               note="its own weights (stage 2 with PRESTO's loss on the steps with abar >= 1/2: collision hinge, "
                    "smoothness, TCP distance to the demonstration); one sample, optimised post hoc "
                    "(PrestoOptimiser), retimed, executed nominally; the backbone's obstacle encoder stands for "
                    "PRESTO's key-configuration collision label; epsilon-, not v-prediction"),
        Method("clf_cbf_qp", "CLF-CBF-QP", "baseline", "vanilla", executor="qp",
               paper={"II": "CLF-CBF-QP [7]", "IV": "CLF-CBF-QP", "V": "CLF-CBF-QP"},
               note="the vanilla plans tracked by the CLF-CBF-QP as the controller, unverified"),
        Method("cadp", "CADP (this project)", "path", "cadp", executor="wrapped",
               paper={"II": "CADP (Ours)", "III": "Full CADP", "IV": "CADP", "V": "CADP", "VII": "CADP (Batch)"},
               note="the project's pipeline: 16-48 candidates a plan screened, paths projected where none passes, "
                    "warm-started re-plans, the wrapper's vector SMC"),
        Method("cadp_paper", "CADP (the paper's pipeline)", "path", "cadp", _PAPER_PLANNING,
               executor="wrapped", wrapper={"controller": "unified_smc"}, paper={"II": "CADP (Ours)"},
               note="as the paper describes CADP: one sample a plan (10 DDIM steps, every re-plan from noise), no "
                    "screening among candidates, no path projection or joint clip; the plan verified and, where "
                    "unsafe, projected by Algorithm 1 (stages 3-4), executed through the wrapper with the "
                    "paper's scalar sliding manifold (unified_smc)"),
        Method("cadp_paper_smc", "CADP, the paper's planning, vector SMC", "path", "cadp", _PAPER_PLANNING,
               executor="wrapped", paper={"II": "CADP (Ours)"},
               note="beyond the paper: cadp_paper's planning (one sample a plan, no screening) through the wrapper "
                    "with this project's vector sliding-mode controller, so that the row isolates the planning"),
        Method("cadp_distilled", "CADP, 2-call student", "path", "cadp_distilled", executor="wrapped",
               paper={"VII": "CADP (Batch)"},
               note="beyond the paper: the agent the project ships, cadp's student distilled to 2 network calls "
                    "a sample (policies.path_diffusion.distill); the same agent and wrapper as cadp"),
        Method("cadp_no_keys", "w/o Key Config", "path", "cadp_no_keys", executor="wrapped",
               paper={"III": "w/o Key Config"}, note="its own weights: the obstacle encoder without the key SDFs"),
        Method("cadp_no_cbf_loss", "w/o CBF Loss", "path", "cadp_no_cbf", executor="wrapped",
               paper={"III": "w/o CBF Loss"}, note="its own weights: stage 2 with the standard loss"),
        Method("cadp_no_smc", "w/o Unified SMC", "path", "cadp", executor="wrapped", wrapper={"controller": "nominal"},
               paper={"III": "w/o Unified SMC"}, note="the wrapper tracks its verified plans by computed torque"),
        Method("cadp_no_batch", "w/o Batch Opt.", "path", "cadp", executor="wrapped",
               wrapper={"verifier": "sequential"}, paper={"III": "w/o Batch Opt."},
               note="the wrapper verifies and projects with the SequentialVerifier"),
        Method("vanilla_optimised", "Vanilla weights, PRESTO's optimiser", "baseline", "vanilla", _OPTIMISED,
               note="beyond the paper: PRESTO's post-hoc optimisation on the vanilla weights, so that PRESTO's "
                    "row splits into what its stage 2 adds and what its optimiser adds"),
        Method("vanilla_wrapped", "Vanilla weights, CADP pipeline", "path", "vanilla", executor="wrapped",
               note="beyond the paper: the vanilla weights through the CADP agent and wrapper"),
        Method("expert", "OMPL expert", "expert", note="beyond the paper: RRT-Connect + TOPP-RA, nominal"),
        Method("expert_wrapped", "OMPL expert, wrapped", "expert", executor="wrapped", note="beyond the paper"),
        Method("ppo", "PPO", "ppo", note="beyond the paper: the kept SB3 agent (trained in Cluttered), nominal"),
        Method("ppo_wrapped", "PPO, wrapped", "ppo", executor="wrapped", note="beyond the paper"),
    )
}  # fmt: skip


def missing_weights(method: Method) -> str | None:
    """Why ``method`` cannot run here (its kept weights are absent), or ``None``."""
    if method.weights is None:
        return None
    from policies.path_diffusion import pretrained_names

    if method.weights in pretrained_names():
        return None
    return f"{method.name}: the kept path diffusion policy {method.weights!r} is not trained yet"


@dataclass(frozen=True)
class SharedWeights:
    """A method's weights as the workers of an executor see them: the shared directory and the
    file in it that the agent loads (``None``: the directory is the checkpoint)."""

    files: SharedFiles
    member: str | None = None

    def path(self) -> Path:
        """On the worker: the checkpoint directory or file."""
        root = self.files.path()
        return root if self.member is None else root / self.member


def _weights_source(m: Method) -> tuple[Path, str | None] | None:
    """Where ``m``'s kept weights are on this machine: (directory, file in it or None)."""
    if m.agent in ("path", "baseline") and m.weights is not None:
        from policies.path_diffusion.pretrained import WEIGHTS

        return WEIGHTS / m.weights, None
    if m.agent == "ppo":
        from policies.rl.agent import CHECKPOINTS

        return CHECKPOINTS, "ppo_cluttered.zip"  # the .zip and the .json of its normalisation beside it
    return None


def share_weights(method: Method | str, executor: TaskExecutor) -> SharedWeights | None:
    """``method``'s kept weights shared with ``executor``'s workers (through Ray's object store
    for the Ray executor), for :func:`build`'s ``weights``; None for a method without weights."""
    m = METHODS[method] if isinstance(method, str) else method
    source = _weights_source(m)
    if source is None or (m.agent != "ppo" and missing_weights(m) is not None):
        return None
    return SharedWeights(executor.share_files(source[0]), source[1])


def build(
    method: Method | str,
    env_id: str,
    seed: int = 0,
    weights: str | Path | SharedWeights | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    wrapper_kwargs: Mapping[str, Any] | None = None,
) -> tuple[gym.Env[Any, Any], Any]:
    """The env (with its executor) and the agent of ``method`` in ``env_id``.

    Args:
        method: a :data:`METHODS` entry or its name.
        env_id: the scenario.
        seed: seeds the path agents (the env is reset by the caller).
        weights: overrides the method's kept weights: a kept name or a checkpoint directory (a
            learned path row), an SB3 ``.zip`` (the PPO rows), or :func:`share_weights`' handle.
        env_kwargs: more keyword arguments of the env (e.g. the faults of ``FR3EnvConfig``).
        wrapper_kwargs: more :class:`~cadp_gym.wrappers.WrapperConfig` arguments of a wrapped row.

    Returns:
        ``(env, agent)``."""
    from cadp_gym.wrappers import CADPSafetyWrapper, CLFCBFQPFilter, WrapperConfig

    m = METHODS[method] if isinstance(method, str) else method
    if isinstance(weights, SharedWeights):
        weights = weights.path()
    chunk = m.agent in ("path", "baseline", "expert")
    if wrapper_kwargs and m.executor != "wrapped":  # before any env is made
        raise ValueError(f"{m.name}: wrapper_kwargs for a method without the wrapper")
    env_kw = dict(env_kwargs or {})
    env: gym.Env[Any, Any] = gym.make(env_id, action_mode="chunk", **env_kw) if chunk else gym.make(env_id, **env_kw)
    inner = env
    if m.executor == "wrapped":
        env = CADPSafetyWrapper(env, WrapperConfig(**{**dict(m.wrapper), **dict(wrapper_kwargs or {})}))
    elif m.executor == "qp":
        env = CLFCBFQPFilter(env)
    agent: Any
    if m.agent in ("path", "baseline"):
        from policies.path_diffusion.pretrained import load_policy

        spec = str(weights) if weights is not None else m.weights
        if spec is None:
            raise ValueError(f"{m.name}: a learned method needs weights")
        if weights is None and (why := missing_weights(m)) is not None:
            raise FileNotFoundError(why)
        policy = load_policy(spec)
        if m.agent == "path":
            from policies.path_diffusion import AgentConfig, PathDiffusionAgent

            agent = PathDiffusionAgent(policy, env, AgentConfig(**{"seed": seed, **dict(m.agent_config)}))
        else:
            from policies.path_diffusion.baselines import BaselineConfig, BaselinePathAgent, GuidanceConfig
            from policies.path_diffusion.presto import OptimiserConfig

            kw = dict(m.agent_config)
            if "guidance" in kw:
                kw["guidance"] = GuidanceConfig(**kw["guidance"])
            if "optimise" in kw:
                kw["optimise"] = OptimiserConfig(**kw["optimise"])
            agent = BaselinePathAgent(policy, env, BaselineConfig(**{"seed": seed, **kw}))
    elif m.agent == "expert":
        from policies.expert import ExpertPlanner

        agent = ExpertPlanner(inner)
    elif weights is not None:
        from policies.rl import SB3Agent

        agent = SB3Agent.load(weights, algo="ppo")
    else:
        from policies.rl import load_pretrained

        agent = load_pretrained("ppo_cluttered")
    return env, agent
