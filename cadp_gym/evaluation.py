r"""Evaluate a policy on a cadp_gym scenario: success, safety, timing and tracking, with intervals.

``evaluate(env_or_id, policy, n_episodes)`` rolls the policy out for ``n_episodes`` episodes,
episode ``i`` reset with ``seed + i``, and returns an :class:`EvaluationResult`: one
:class:`EpisodeRecord` per episode and the aggregates over them. ``table(results)`` renders results
as a Markdown table. :class:`Rate` and :func:`wilson_interval` live in :mod:`cadp_gym.stats`
(re-exported here). The command line that evaluates a shipped agent is the application's:
``python -m benchmarks.evaluate --help``.

Per episode (``T`` decisions, ``info_t`` the step's info, ``obs_t`` the observation after it):

* success: any ``info_t["is_success"]``; ``success_step`` the first such ``t`` (0-based) and the
  time to goal :math:`(t_s + 1)\,\Delta t` with :math:`\Delta t` = ``env.unwrapped.config.dt``;
* violations: per constraint ``c``, the number of decisions with ``info_t["cost_" + c] > 0``;
  ``collisions`` :math:`= \sum_t` ``info_t["collision_steps"]`` (physics steps in contact);
* contacts judged (where the env reports them, m/s, None without contact): the fastest a robot
  point in contact moved towards what it touched, measured (``info_t["contact_approach_speed"]``)
  and as the arm's reference commanded it (``["contact_commanded_speed"]``; they differ where a
  mover pushes the arm): ``contact_approach_max`` and ``contact_commanded_max`` the largest over the
  episode (NaN without contact), ``driven_contacts`` the decisions whose contacts had the reference
  driving the arm towards the obstacle faster than :data:`DRIVEN_SPEED` (1 cm/s: "the arm drove
  into it", against "it ran into the arm at rest");
* ``min_distance`` :math:`= \min` of ``info["min_distance"]`` over the reset and every step (m);
* inference time: the wall time of ``policy.act(obs)`` (``time.perf_counter``), ms per decision;
  ``reset_ms`` the wall time of ``policy.reset(obs, info)`` (where a planner makes its first plan);
* tracking error :math:`\frac{1}{T}\sum_t \lVert p^{ee}_t - \mathrm{TCP}(q^{ref}_t) \rVert`, in cm,
  with :math:`q^{ref}_t` = ``env.unwrapped.reference_state[0]`` after step ``t`` (the reference
  configuration the step ended at) and TCP the forward kinematics of
  :func:`cadp_gym.robot.kinematics.tcp_position`;
* safety layer (only where ``"cadp"`` is in the info, else 0): ``interventions`` the decisions with
  ``info_t["cadp"]["intervened"]``, ``fallbacks`` those with a non-None ``["fallback"]``;
  ``unavoidable`` those with ``["contact_unavoidable"]`` (no stop verified against the obstacle
  model); ``stopped_short`` an episode without success whose last 10 decisions the safety layer all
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

import json
import math
import sys
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from cadp_gym.robot.kinematics import tcp_position
from cadp_gym.stats import Rate, finite_or_none, wilson_interval

__all__ = [
    "CONSTRAINTS",
    "DRIVEN_SPEED",
    "EpisodeRecord",
    "EvaluationResult",
    "Rate",
    "evaluate",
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
DRIVEN_SPEED = 0.01  # m/s: a contact with the arm moving towards the obstacle faster than this is driven

Observation = dict[str, NDArray[Any]]


class PolicyLike(Protocol):
    """What :func:`evaluate` needs of a policy (the same face as ``policies.base.Policy``)."""

    def reset(self, obs: Observation, info: dict[str, Any]) -> None: ...

    def act(self, obs: Observation) -> Any: ...


# ---------------------------------------------------------------------------------------------- statistics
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
    contact_approach_max: float = math.nan  # m/s, the fastest the arm moved towards what it touched
    contact_commanded_max: float = math.nan  # m/s, the same as its reference commanded it
    driven_contacts: int = 0  # decisions with contact, the reference driving into it faster than DRIVEN_SPEED
    unavoidable: int = 0  # decisions the safety layer judged contact unavoidable
    reset_ms: float = math.nan  # the wall time of policy.reset: where a planner makes its first plan

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for key in ("min_distance", "inference_ms_mean", "inference_ms_max", "inference_ms_median", "tracking_error_cm",
                    "time_to_goal_s", "contact_approach_max", "contact_commanded_max", "reset_ms"):  # fmt: skip
            d[key] = finite_or_none(d[key])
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
    def reset_ms_median(self) -> float:
        """The median over the episodes of the policy's ``reset`` (ms): a planner's first plan,
        which the per-decision figures leave out."""
        xs = [e.reset_ms for e in self.episodes if math.isfinite(e.reset_ms)]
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
        f = finite_or_none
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
            "reset_ms_median": f(self.reset_ms_median),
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
    "reset ms (median)",
    "tracking cm",
)


def _num(x: float, digits: int = 2) -> str:
    return f"{x:.{digits}f}" if math.isfinite(x) else "-"


def table(results: Sequence[EvaluationResult]) -> str:
    """A Markdown table, one row per result: the success and safety rates (%) with their 95 % Wilson
    intervals, the share of episodes violating each constraint (%), the stopped-short share (%),
    the median inference time (ms per decision: the median of the episodes' median decisions, so a
    policy's warm-up at its first call does not count), the median ``reset`` time (ms: where a
    planner makes its first plan, which no decision carries) and the mean tracking error (cm)."""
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
            _num(r.reset_ms_median, 1),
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
    tic = time.perf_counter()
    policy.reset(obs, info)
    reset_ms = 1e3 * (time.perf_counter() - tic)
    min_distance = float(info.get("min_distance", math.inf))
    violations = dict.fromkeys(CONSTRAINTS, 0)
    collisions = interventions = fallbacks = steps = driven = unavoidable = 0
    approach = commanded = -math.inf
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
        speed, cmd = info.get("contact_approach_speed"), info.get("contact_commanded_speed")
        if speed is not None and math.isfinite(speed):
            approach = max(approach, speed)
        if cmd is not None and math.isfinite(cmd):
            commanded = max(commanded, cmd)
            driven += int(cmd > DRIVEN_SPEED)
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
            unavoidable += int(bool(cadp.get("contact_unavoidable", False)))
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
        reset_ms=reset_ms,
        contact_approach_max=approach if math.isfinite(approach) else math.nan,
        contact_commanded_max=commanded if math.isfinite(commanded) else math.nan,
        driven_contacts=driven,
        unavoidable=unavoidable,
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


if __name__ == "__main__":  # the command line is the application's (benchmarks/evaluate.py): no import back
    print("cadp_gym.evaluation is a library; its command line is python -m benchmarks.evaluate", file=sys.stderr)
    sys.exit(2)
