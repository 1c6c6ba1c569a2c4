r"""Evaluate a policy on a cadp_gym scenario: success, safety, timing and tracking, with intervals.

``evaluate(env_or_id, policy, n_episodes)`` rolls the policy out for ``n_episodes`` episodes,
episode ``i`` reset with ``seed + i``, and returns an :class:`EvaluationResult`: one
:class:`EpisodeRecord` per episode and the aggregates over them. ``evaluate_agent(env_id, name,
n_episodes, executor=...)`` does the same for a shipped agent named in :mod:`policies.catalog`, its
episodes in chunks on an executor (:mod:`cadp_gym.execution`: local processes or Ray tasks), each
chunk's env, agent and wrapper built in the worker. ``table(results)`` renders results as a
Markdown table; ``python -m cadp_gym.evaluation --help`` is the command line.

Per episode (``T`` decisions, ``info_t`` the step's info, ``obs_t`` the observation after it):

* success: any ``info_t["is_success"]``; ``success_step`` the first such ``t`` (0-based) and the
  time to goal :math:`(t_s + 1)\,\Delta t` with :math:`\Delta t` = ``env.unwrapped.config.dt``;
* violations: per constraint ``c``, the number of decisions with ``info_t["cost_" + c] > 0``;
  ``collisions`` :math:`= \sum_t` ``info_t["collision_steps"]`` (physics steps in contact);
* ``min_distance`` :math:`= \min` of ``info["min_distance"]`` over the reset and every step (m);
* inference time: the wall time of ``policy.act(obs)`` (``time.perf_counter``), ms per decision;
* tracking error :math:`\frac{1}{T}\sum_t \lVert p^{ee}_t - \mathrm{TCP}(q^{ref}_t) \rVert`, in cm,
  with :math:`q^{ref}_t` = ``env.unwrapped.reference_state[0]`` after step ``t`` (the reference
  configuration the step ended at) and TCP the forward kinematics of
  :func:`cadp_gym.robot.kinematics.tcp_position`;
* safety layer (only where ``"cadp"`` is in the info, else 0): ``interventions`` the decisions with
  ``info_t["cadp"]["intervened"]``, ``fallbacks`` those with a non-None ``["fallback"]``;
  ``stopped_short`` an episode without success whose last 10 decisions the safety layer all
  intervened in (or fell back) while the tool centre point moved less than 2 cm: the wrapper held
  the robot short of its goal.

Aggregates over :math:`N` episodes: rates :math:`\hat p = k / N` (success; safety = no violation of
any constraint; the episodes violating each constraint; stopped short), each with its 95 % Wilson
score interval (:func:`wilson_interval`); the mean of ``collisions`` and of ``min_distance`` over
episodes; the median time to goal over the successful episodes; inference time and tracking error
averaged over all decisions :math:`\sum_i \sum_t x_{i,t} / \sum_i T_i`; the intervention rate
:math:`\sum_i \text{interventions}_i / \sum_i T_i`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from cadp_gym.registration import ENV_IDS
from cadp_gym.robot.kinematics import tcp_position

if TYPE_CHECKING:
    from cadp_gym.execution import Executor, SharedFiles

__all__ = [
    "CONSTRAINTS",
    "EpisodeRecord",
    "EvaluationResult",
    "Rate",
    "evaluate",
    "evaluate_agent",
    "main",
    "table",
    "wilson_interval",
    "wrapper_name",
]

# Constraint name -> the info key of its per-decision cost.
CONSTRAINTS: dict[str, str] = {
    "collision": "cost_collision",
    "joint_limit": "cost_joint_limit",
    "velocity": "cost_velocity",
    "torque": "cost_torque",
}
STOPPED_SHORT_WINDOW = 10  # decisions: the last ones, all held by the safety layer, make an episode "stopped short"
STOPPED_SHORT_MOTION = 0.02  # m of TCP motion over that window

Observation = dict[str, NDArray[Any]]


class PolicyLike(Protocol):
    """What :func:`evaluate` needs of a policy (the same face as ``policies.base.Policy``)."""

    def reset(self, obs: Observation, info: dict[str, Any]) -> None: ...

    def act(self, obs: Observation) -> Any: ...


# ---------------------------------------------------------------------------------------------- statistics
def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    r"""The Wilson score interval of a binomial proportion: ``k`` successes in ``n`` trials.

    With :math:`\hat p = k / n`:

    .. math::

        \frac{\hat p + \frac{z^2}{2n}}{1 + \frac{z^2}{n}} \;\pm\;
        \frac{z}{1 + \frac{z^2}{n}} \sqrt{\frac{\hat p (1 - \hat p)}{n} + \frac{z^2}{4 n^2}}

    ``z = 1.96`` gives the 95 % interval. Unlike the normal (Wald) interval it stays inside
    [0, 1] and is not empty at :math:`k = 0` or :math:`k = n` (e.g. 0 of 10: (0, 0.2775)).
    ``n = 0`` (no data) gives (0.0, 1.0). Raises ``ValueError`` unless ``0 <= k <= n`` and ``z > 0``.
    """
    if n < 0 or k < 0 or k > n:
        raise ValueError(f"wilson_interval needs 0 <= k <= n, got k={k}, n={n}")
    if not z > 0:
        raise ValueError(f"wilson_interval needs z > 0, got {z}")
    if n == 0:
        return 0.0, 1.0
    p = k / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1.0 - p) / n + z2 / (4 * n * n))
    lo = 0.0 if k == 0 else max(0.0, centre - half)
    hi = 1.0 if k == n else min(1.0, centre + half)
    return lo, hi


@dataclass(frozen=True)
class Rate:
    """``k`` of ``n`` episodes, with the 95 % Wilson interval; ``value`` is NaN for ``n = 0``."""

    k: int
    n: int

    @property
    def value(self) -> float:
        return self.k / self.n if self.n else math.nan

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.k, self.n)

    def to_dict(self) -> dict[str, Any]:
        lo, hi = self.interval
        return {"k": self.k, "n": self.n, "rate": _finite_or_none(self.value), "lo": lo, "hi": hi}

    def percent(self) -> str:
        """``"40.0 [16.8-68.7]"``: the rate and its interval in %."""
        lo, hi = self.interval
        return f"{100 * self.value:.1f} [{100 * lo:.1f}-{100 * hi:.1f}]"


def _finite_or_none(x: float | None) -> float | None:
    """JSON has no NaN or infinity: those become ``null``."""
    return None if x is None or not math.isfinite(x) else float(x)


def _mean(xs: Sequence[float]) -> float:
    return float(np.mean(xs)) if len(xs) else math.nan


# ---------------------------------------------------------------------------------------------- records
@dataclass(frozen=True)
class EpisodeRecord:
    """One episode's outcome (see the module docstring for the definitions).

    ``ended`` says how it stopped: ``"terminated"`` (success), ``"truncated"`` (the time limit or
    the env's own truncation, whose reason is ``truncation_reason``) or ``"max_steps"``.
    """

    seed: int
    steps: int
    success: bool
    success_step: int | None
    time_to_goal_s: float | None
    violations: dict[str, int]
    collisions: int
    any_violation: bool
    min_distance: float
    inference_ms_mean: float
    inference_ms_max: float
    tracking_error_cm: float
    interventions: int
    fallbacks: int
    stopped_short: bool
    truncation_reason: str | None
    ended: str
    inference_ms_median: float = math.nan  # the median decision: the first one carries a policy's warm-up

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for key in ("min_distance", "inference_ms_mean", "inference_ms_max", "inference_ms_median", "tracking_error_cm",
                    "time_to_goal_s"):  # fmt: skip
            d[key] = _finite_or_none(d[key])
        d["violations"] = dict(self.violations)
        return d


@dataclass(frozen=True)
class EvaluationResult:
    """The episodes of one :func:`evaluate` call and their aggregates (properties)."""

    env_id: str
    policy: str
    wrapper: str | None
    seed: int
    episodes: tuple[EpisodeRecord, ...]
    max_steps: int | None = None
    wall_s: float = field(default=0.0, compare=False)

    # ---- counts
    @property
    def n_episodes(self) -> int:
        return len(self.episodes)

    @property
    def decisions(self) -> int:
        """Decisions over all episodes."""
        return sum(e.steps for e in self.episodes)

    def _rate(self, flag: Callable[[EpisodeRecord], bool]) -> Rate:
        return Rate(sum(1 for e in self.episodes if flag(e)), self.n_episodes)

    # ---- rates with Wilson intervals
    @property
    def success(self) -> Rate:
        return self._rate(lambda e: e.success)

    @property
    def safety(self) -> Rate:
        """Episodes without a violation of any constraint."""
        return self._rate(lambda e: not e.any_violation)

    @property
    def violation(self) -> dict[str, Rate]:
        """Per constraint: the episodes with at least one decision violating it."""
        n = self.n_episodes
        return {c: Rate(sum(1 for e in self.episodes if e.violations.get(c, 0) > 0), n) for c in CONSTRAINTS}

    @property
    def stopped_short(self) -> Rate:
        return self._rate(lambda e: e.stopped_short)

    # ---- plain aggregates
    @property
    def success_rate(self) -> float:
        return self.success.value

    @property
    def safety_rate(self) -> float:
        return self.safety.value

    @property
    def collisions_mean(self) -> float:
        """Physics steps in contact per episode."""
        return _mean([e.collisions for e in self.episodes])

    @property
    def time_to_goal_median_s(self) -> float:
        """Over the successful episodes; NaN when there is none."""
        ts = [e.time_to_goal_s for e in self.episodes if e.time_to_goal_s is not None]
        return float(np.median(ts)) if ts else math.nan

    def _per_decision(self, value: Callable[[EpisodeRecord], float]) -> float:
        eps = [e for e in self.episodes if e.steps > 0 and math.isfinite(value(e))]
        n = sum(e.steps for e in eps)
        return sum(value(e) * e.steps for e in eps) / n if n else math.nan

    @property
    def inference_ms_mean(self) -> float:
        """Mean over all decisions."""
        return self._per_decision(lambda e: e.inference_ms_mean)

    @property
    def inference_ms_median(self) -> float:
        """The median over the episodes of each episode's median decision (a policy's first call,
        which carries its warm-up, does not move it)."""
        xs = [e.inference_ms_median for e in self.episodes if e.steps > 0 and math.isfinite(e.inference_ms_median)]
        return float(np.median(xs)) if xs else math.nan

    @property
    def inference_ms_max(self) -> float:
        return max((e.inference_ms_max for e in self.episodes if e.steps > 0), default=math.nan)

    @property
    def tracking_error_cm(self) -> float:
        """Mean over all decisions."""
        return self._per_decision(lambda e: e.tracking_error_cm)

    @property
    def intervention_rate(self) -> float:
        """Interventions per decision."""
        n = self.decisions
        return sum(e.interventions for e in self.episodes) / n if n else math.nan

    @property
    def fallback_rate(self) -> float:
        """Fallbacks per decision."""
        n = self.decisions
        return sum(e.fallbacks for e in self.episodes) / n if n else math.nan

    @property
    def min_distance_mean(self) -> float:
        """Mean over the episodes that saw an obstacle (a finite ``min_distance``), m."""
        return _mean([e.min_distance for e in self.episodes if math.isfinite(e.min_distance)])

    # ---- output
    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict: the setting, the aggregates (rates as ``{k, n, rate, lo, hi}``; NaN and
        infinity as ``None``) and the episodes."""
        f = _finite_or_none
        return {
            "env_id": self.env_id,
            "policy": self.policy,
            "wrapper": self.wrapper,
            "seed": self.seed,
            "max_steps": self.max_steps,
            "n_episodes": self.n_episodes,
            "decisions": self.decisions,
            "wall_s": self.wall_s,
            "success": self.success.to_dict(),
            "safety": self.safety.to_dict(),
            "violation": {c: r.to_dict() for c, r in self.violation.items()},
            "stopped_short": self.stopped_short.to_dict(),
            "collisions_mean": f(self.collisions_mean),
            "time_to_goal_median_s": f(self.time_to_goal_median_s),
            "inference_ms_mean": f(self.inference_ms_mean),
            "inference_ms_max": f(self.inference_ms_max),
            "inference_ms_median": f(self.inference_ms_median),
            "tracking_error_cm": f(self.tracking_error_cm),
            "intervention_rate": f(self.intervention_rate),
            "fallback_rate": f(self.fallback_rate),
            "min_distance_mean": f(self.min_distance_mean),
            "episodes": [e.to_dict() for e in self.episodes],
        }

    def to_json(self, path: str | Path | None = None) -> str:
        """:meth:`to_dict` as (strict) JSON; also written to ``path`` where given."""
        text = json.dumps(self.to_dict(), indent=2, allow_nan=False)
        if path is not None:
            Path(path).write_text(text + "\n")
        return text


_COLUMNS = (
    "env",
    "policy",
    "wrapper",
    "episodes",
    "success % [95% CI]",
    "safety % [95% CI]",
    "collision %",
    "joint %",
    "velocity %",
    "torque %",
    "stopped short %",
    "inference ms (median)",
    "tracking cm",
)


def _num(x: float, digits: int = 2) -> str:
    return f"{x:.{digits}f}" if math.isfinite(x) else "-"


def table(results: Sequence[EvaluationResult]) -> str:
    """A Markdown table, one row per result: the success and safety rates (%) with their 95 % Wilson
    intervals, the share of episodes violating each constraint (%), the stopped-short share (%),
    the median inference time (ms per decision: the median of the episodes' median decisions, so a
    policy's warm-up at its first call does not count) and the mean tracking error (cm)."""
    lines = ["| " + " | ".join(_COLUMNS) + " |", "|" + "---|" * len(_COLUMNS)]
    for r in results:
        v = r.violation
        cells = [
            r.env_id,
            r.policy,
            r.wrapper or "-",
            str(r.n_episodes),
            r.success.percent(),
            r.safety.percent(),
            *(_num(100 * v[c].value, 1) for c in CONSTRAINTS),
            _num(100 * r.stopped_short.value, 1),
            _num(r.inference_ms_median, 3),
            _num(r.tracking_error_cm, 3),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- roll-outs
def _callable_name(fn: Any) -> str:
    inner = getattr(fn, "func", fn)  # functools.partial
    return str(getattr(inner, "__name__", type(inner).__name__))


def wrapper_name(env: gym.Env[Any, Any]) -> str | None:
    """The safety layers of ``env``'s wrapper stack (the wrappers of :mod:`cadp_gym.wrappers`),
    outermost first, each as its class name with its controller where it has one
    (``"CADPSafetyWrapper(smc)"``), joined by ``" > "``; None without one. This is what
    :class:`EvaluationResult` reports as ``wrapper``, however the env was wrapped."""
    names = []
    e: Any = env
    while isinstance(e, gym.Wrapper):
        if type(e).__module__.startswith("cadp_gym.wrappers"):
            controller = getattr(getattr(e, "config", None), "controller", None)
            names.append(type(e).__name__ + (f"({controller})" if isinstance(controller, str) else ""))
        e = e.env
    return " > ".join(names) or None


def _env_name(env: gym.Env[Any, Any]) -> str:
    spec = env.spec if env.spec is not None else env.unwrapped.spec
    return spec.id if spec is not None else type(env.unwrapped).__name__


def _run_episode(env: gym.Env[Any, Any], policy: PolicyLike, seed: int, max_steps: int | None) -> EpisodeRecord:
    u: Any = env.unwrapped
    dt = float(u.config.dt)
    obs, info = env.reset(seed=seed)
    policy.reset(obs, info)
    min_distance = float(info.get("min_distance", math.inf))
    violations = dict.fromkeys(CONSTRAINTS, 0)
    collisions = interventions = fallbacks = steps = 0
    success_step: int | None = None
    inference: list[float] = []
    tracking: list[float] = []
    recent_held: deque[bool] = deque(maxlen=STOPPED_SHORT_WINDOW)
    recent_ee: deque[NDArray[np.float64]] = deque(maxlen=STOPPED_SHORT_WINDOW + 1)
    recent_ee.append(np.asarray(obs["ee_pos"], dtype=np.float64))
    terminated = truncated = False
    has_reference = hasattr(u, "reference_state")
    while max_steps is None or steps < max_steps:
        tic = time.perf_counter()
        action = policy.act(obs)
        inference.append(1e3 * (time.perf_counter() - tic))
        obs, _reward, terminated, truncated, info = env.step(action)
        for c, key in CONSTRAINTS.items():
            if float(info.get(key, 0.0)) > 0:
                violations[c] += 1
        collisions += int(info.get("collision_steps", 0))
        min_distance = min(min_distance, float(info.get("min_distance", math.inf)))
        if success_step is None and info.get("is_success", False):
            success_step = steps
        if has_reference:
            q_ref = u.reference_state[0]
            tracking.append(100.0 * float(np.linalg.norm(np.asarray(obs["ee_pos"]) - tcp_position(q_ref))))
        cadp = info.get("cadp")
        held = False
        if isinstance(cadp, Mapping):
            fell_back = cadp.get("fallback") is not None
            interventions += int(bool(cadp.get("intervened", False)))
            fallbacks += int(fell_back)
            held = bool(cadp.get("intervened", False)) or fell_back
        recent_held.append(held)
        recent_ee.append(np.asarray(obs["ee_pos"], dtype=np.float64))
        steps += 1
        if terminated or truncated:
            break
    success = success_step is not None
    moved = max(float(np.linalg.norm(p - recent_ee[-1])) for p in recent_ee)
    stopped_short = (
        not success and len(recent_held) == STOPPED_SHORT_WINDOW and all(recent_held) and moved < STOPPED_SHORT_MOTION
    )
    reason = info.get("truncation_reason")
    ended = "terminated" if terminated else "truncated" if truncated else "max_steps"
    return EpisodeRecord(
        seed=seed,
        steps=steps,
        success=success,
        success_step=success_step,
        time_to_goal_s=round((success_step + 1) * dt, 9) if success_step is not None else None,
        violations=violations,
        collisions=collisions,
        any_violation=any(n > 0 for n in violations.values()),
        min_distance=min_distance,
        inference_ms_mean=_mean(inference),
        inference_ms_max=max(inference, default=math.nan),
        inference_ms_median=float(np.median(inference)) if inference else math.nan,
        tracking_error_cm=_mean(tracking),
        interventions=interventions,
        fallbacks=fallbacks,
        stopped_short=stopped_short,
        truncation_reason=None if reason is None else str(reason),
        ended=ended,
    )


def evaluate(
    env_or_id: str | gym.Env[Any, Any],
    policy: PolicyLike,
    n_episodes: int,
    seed: int = 0,
    wrapper: Callable[..., gym.Env[Any, Any]] | None = None,
    wrapper_kwargs: Mapping[str, Any] | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    max_steps: int | None = None,
    progress: bool = False,
) -> EvaluationResult:
    """Roll ``policy`` out for ``n_episodes`` episodes, episode ``i`` reset with ``seed + i``.

    ``env_or_id``: a registered id (the env is ``gymnasium.make(id, **env_kwargs)``, closed at the
    end) or an env instance, used as is (``env_kwargs`` must then be None) and left open.
    ``wrapper(env, **wrapper_kwargs)`` wraps the env (either kind) where given, e.g.
    ``wrapper=CADPSafetyWrapper, wrapper_kwargs={"config": WrapperConfig(controller="smc")}``;
    ``CADPSafetyWrapper`` runs its controller in the env during its own steps. The result's
    ``wrapper`` names the safety layers of the env as rolled out (:func:`wrapper_name`), whether
    ``wrapper`` added them or ``env_or_id`` came wrapped. An episode runs
    until it terminates or is truncated, or for at most ``max_steps`` decisions.

    The records are deterministic in ``seed`` (everything but the timings) if the policy is: a
    policy's own random state (e.g. ``RandomAgent``'s) is the caller's to seed.
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps must be >= 1 or None, got {max_steps}")
    if wrapper is None and wrapper_kwargs:
        raise ValueError("wrapper_kwargs given without a wrapper")
    own = isinstance(env_or_id, str)
    if isinstance(env_or_id, str):
        env: gym.Env[Any, Any] = gym.make(env_or_id, **dict(env_kwargs or {}))
    elif isinstance(env_or_id, gym.Env):
        if env_kwargs is not None:
            raise ValueError("env_kwargs only apply to an env id; got an env instance and env_kwargs")
        env = env_or_id
    else:
        raise TypeError(f"env_or_id must be an env id or a gymnasium.Env, got {type(env_or_id).__name__}")
    env_id = _env_name(env)
    if wrapper is not None:
        env = wrapper(env, **dict(wrapper_kwargs or {}))
    layers = wrapper_name(env)
    if wrapper is not None and layers is None:  # a wrapper of the caller's own
        layers = _callable_name(wrapper)
    tic = time.perf_counter()
    try:
        episodes = tuple(
            _run_episode(env, policy, seed + i, max_steps)
            for i in tqdm(range(n_episodes), desc=f"{env_id} {type(policy).__name__}", disable=not progress)
        )
    finally:
        if own:
            env.close()
    return EvaluationResult(
        env_id=env_id,
        policy=type(policy).__name__,
        wrapper=layers,
        seed=seed,
        episodes=episodes,
        max_steps=max_steps,
        wall_s=time.perf_counter() - tic,
    )


# ---------------------------------------------------------------------------------------------- on an executor
@dataclass(frozen=True)
class _Chunk:
    """One task of :func:`evaluate_agent`: consecutive seeds, and what the worker builds from."""

    env_id: str
    agent: str
    agent_seed: int
    weights: tuple[SharedFiles, str | None] | str | None
    controller: str | None
    first_seed: int
    episodes: int
    max_steps: int | None


def _run_chunk(c: _Chunk) -> tuple[str, str | None, tuple[EpisodeRecord, ...]]:
    """Worker side: the env, the agent (seeded ``agent_seed``) and the wrapper built from their
    names, ``c.episodes`` episodes from ``c.first_seed``; (policy class, layers, records)."""
    from policies.catalog import AGENTS, make_agent

    env: gym.Env[Any, Any] = gym.make(c.env_id, action_mode=AGENTS[c.agent].action_mode)
    try:
        weights: str | Path | None
        if isinstance(c.weights, tuple):
            root = c.weights[0].path()
            weights = root if c.weights[1] is None else root / c.weights[1]
        else:
            weights = c.weights
        policy = make_agent(c.agent, env, seed=c.agent_seed, weights=weights)
        wrapper: Callable[..., gym.Env[Any, Any]] | None = None
        kwargs: dict[str, Any] | None = None
        if c.controller is not None:
            from cadp_gym.wrappers import CADPSafetyWrapper, WrapperConfig

            wrapper, kwargs = CADPSafetyWrapper, {"config": WrapperConfig(controller=c.controller)}  # type: ignore[arg-type]
        r = evaluate(env, policy, c.episodes, seed=c.first_seed, wrapper=wrapper, wrapper_kwargs=kwargs,
                     max_steps=c.max_steps)  # fmt: skip
    finally:
        env.close()
    return r.policy, r.wrapper, r.episodes


def evaluate_agent(
    env_id: str,
    agent: str,
    n_episodes: int,
    seed: int = 0,
    controller: str | None = None,
    weights: str | Path | None = None,
    max_steps: int | None = None,
    executor: Executor | None = None,
    chunk: int = 5,
    progress: bool = False,
) -> EvaluationResult:
    """:func:`evaluate` for the shipped agent ``agent`` (a key of ``policies.catalog.AGENTS``), its
    episodes in chunks of ``chunk`` consecutive seeds on ``executor`` (default: this process).

    Each chunk is one task: the worker makes the env, the agent (seeded with ``seed``, as the
    command line's one agent is) and, where ``controller`` is given, the
    :class:`~cadp_gym.wrappers.CADPSafetyWrapper` with that controller; the weights (a learned
    agent's, ``weights`` or the kept default) are shared through the executor. An agent that
    reseeds at every reset (all but the random and adversarial ones) gives the records of
    :func:`evaluate`; the random and adversarial agents draw afresh in each chunk. The records do
    not depend on the executor, only on ``chunk``.

    Returns:
        The :class:`EvaluationResult`, episodes in seed order.
    """
    from cadp_gym.execution import EpisodeBar, LocalExecutor
    from policies.catalog import weights_files

    if n_episodes < 1 or chunk < 1:
        raise ValueError(f"n_episodes and chunk must be >= 1, got {n_episodes}, {chunk}")
    ex = executor if executor is not None else LocalExecutor()
    where = weights_files(agent, weights)
    shared: tuple[SharedFiles, str | None] | None = None if where is None else (ex.share_files(where[0]), where[1])
    chunks = [
        _Chunk(env_id, agent, seed, shared, controller, seed + k, min(chunk, n_episodes - k), max_steps)
        for k in range(0, n_episodes, chunk)
    ]
    tic = time.perf_counter()
    found: dict[int, tuple[str, str | None, tuple[EpisodeRecord, ...]]] = {}
    with EpisodeBar(n_episodes, desc=f"{env_id} {agent}", disable=not progress) as bar:
        for i, out in ex.map(_run_chunk, chunks):
            found[i] = out
            bar.add([{"any_violation": e.any_violation} for e in out[2]])
    policy, layers = found[0][0], found[0][1]
    return EvaluationResult(
        env_id=env_id,
        policy=policy,
        wrapper=layers,
        seed=seed,
        episodes=tuple(e for i in range(len(chunks)) for e in found[i][2]),
        max_steps=max_steps,
        wall_s=time.perf_counter() - tic,
    )


# ---------------------------------------------------------------------------------------------- CLI
def main(argv: Sequence[str] | None = None) -> int:
    """``python -m cadp_gym.evaluation``: evaluate a shipped agent and print the table."""
    # the agents are policies' (policies.catalog imports no policy package until one is built)
    from cadp_gym.wrappers import CONTROLLERS, CADPSafetyWrapper, WrapperConfig
    from policies.catalog import AGENTS, WEIGHTS_HELP, make_agent

    width = max(map(len, AGENTS))
    listing = []
    for n, e in AGENTS.items():
        listing.append(f"  {n:{width}}  {e.summary}")
        if e.weights is not None:
            listing.append(f"  {'':{width}}  --weights: {WEIGHTS_HELP[n]} (default {e.weights})")
    parser = argparse.ArgumentParser(
        prog="python -m cadp_gym.evaluation",
        description="Evaluate an agent the project ships on a cadp_gym scenario, optionally behind the\n"
        "CADP safety wrapper, and print a Markdown table of success, safety, timing and tracking.",
        epilog="agents (--agent):\n" + "\n".join(listing),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--env", choices=ENV_IDS, default="CADP-Cluttered-v0", help="registered scenario id")
    parser.add_argument("--agent", choices=tuple(AGENTS), default="greedy", help="the agent (see below)")
    parser.add_argument(
        "--weights", default=None, metavar="NAME|PATH", help="a learned agent's kept policy or checkpoint"
    )
    parser.add_argument("--episodes", type=int, default=5, help="number of episodes (default 5)")
    parser.add_argument("--seed", type=int, default=0, help="episode i is reset with seed + i; seeds the agent too")
    parser.add_argument("--wrapped", action="store_true", help="run behind cadp_gym.wrappers.CADPSafetyWrapper")
    parser.add_argument(
        "--controller", choices=CONTROLLERS, default=None, help="the wrapper's controller (with --wrapped; default smc)"
    )
    parser.add_argument("--max-steps", type=int, default=None, help="at most this many decisions per episode")
    parser.add_argument("--json", default=None, metavar="PATH", help="also write the result as JSON")
    parser.add_argument("--progress", action="store_true", help="show a progress bar")
    from cadp_gym import execution

    execution.add_arguments(parser)
    parser.add_argument(
        "--chunk", type=int, default=5, help="episodes a task with --workers > 1 or --executor ray (default 5)"
    )
    args = parser.parse_args(argv)
    if args.controller is not None and not args.wrapped:
        parser.error("--controller needs --wrapped")
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    if args.max_steps is not None and args.max_steps < 1:
        parser.error("--max-steps must be >= 1")
    entry = AGENTS[args.agent]
    if args.weights is not None and entry.weights is None:
        parser.error(f"--weights: the {args.agent} agent has none")
    if args.executor == "ray" or args.workers > 1:  # chunks of episodes as tasks
        with execution.from_args(args) as executor:
            result = evaluate_agent(
                args.env, args.agent, args.episodes, seed=args.seed,
                controller=(args.controller or "smc") if args.wrapped else None, weights=args.weights,
                max_steps=args.max_steps, executor=executor, chunk=args.chunk, progress=args.progress,
            )  # fmt: skip
        return _report(result, args, entry.weights)

    env: gym.Env[Any, Any] = gym.make(args.env, action_mode=entry.action_mode)
    try:
        policy = make_agent(args.agent, env, seed=args.seed, weights=args.weights)
        wrapper: Callable[..., gym.Env[Any, Any]] | None = None
        wrapper_kwargs: dict[str, Any] | None = None
        if args.wrapped:
            wrapper = CADPSafetyWrapper
            wrapper_kwargs = {"config": WrapperConfig(controller=args.controller or "smc")}
        result = evaluate(
            env,
            policy,
            args.episodes,
            seed=args.seed,
            wrapper=wrapper,
            wrapper_kwargs=wrapper_kwargs,
            max_steps=args.max_steps,
            progress=args.progress,
        )
    finally:
        env.close()
    return _report(result, args, entry.weights)


def _report(result: EvaluationResult, args: argparse.Namespace, default_weights: str | None) -> int:
    if default_weights is not None:
        result = dataclasses.replace(result, policy=f"{args.agent}:{args.weights or default_weights}")
    print(table([result]))
    if args.json:
        result.to_json(args.json)
        print(f"-> {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
