"""Per-episode records of the paper harness: how one episode of a method is run and stored.

One record per (method, scenario, seed), a flat JSON object (:func:`run_episode`): the outcome
(success, every violation type, collision steps, time to goal, tracking error), what it cost (the
agent's whole time in ``reset`` and ``act``, its sampling and verification, the wrapper's
verification, the controller's time, each summed over the episode in ms) and the QP's ticks and
infeasible ticks where a QP controls the arm. :class:`RecordStore` appends them to one
JSON-lines file as they finish, so an interrupted run resumes where it stopped (the same
command) and nothing finished is lost or counted twice; the tables are computed from the
records only (:mod:`benchmarks.paper.tables`).
"""

from __future__ import annotations

import gzip
import json
import sys
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from benchmarks.methods import METHODS, SharedWeights, build
from cadp_gym.evaluation import evaluate

__all__ = [
    "TIMING_KEYS",
    "RecordStore",
    "code_commit",
    "outcome",
    "read_records",
    "error_record",
    "rerun_label",
    "supersedes",
    "run_built",
    "run_episode",
    "run_episodes",
]

Key = tuple[Any, ...]
# the fields of a record that are measured times: all others are a function of the code, the
# method, the scenario and the seed (whichever executor, worker or machine ran the episode)
TIMING_KEYS = (
    "wall_s", "agent_ms", "sample_ms", "plan_verify_ms", "plan_ms", "wrapper_verify_ms", "control_ms",
    "inference_ms_mean", "inference_ms_max", "inference_ms_median", "reset_ms",
)  # fmt: skip
# the agent's plan timings (PlanRecord.timings_ms keys) that are verification: the screening, the
# retimed plan's verification, the path and plan projections and the post-hoc filter
_VERIFY_KEYS = ("screen", "retime_verify", "project_paths", "project", "filter")


def code_commit() -> str:
    """The commit of the code this process imported (short hash, ``+dirty`` with uncommitted
    changes), stored in every record."""
    global _COMMIT
    if _COMMIT is None:
        from cadp_gym.provenance import short_commit

        _COMMIT = short_commit()
    return _COMMIT


_COMMIT: str | None = None


def outcome(record: dict[str, Any]) -> dict[str, Any]:
    """``record`` without its :data:`TIMING_KEYS`: what the same seed must reproduce exactly."""
    return {k: v for k, v in record.items() if k not in TIMING_KEYS}


def read_records(path: str | Path) -> list[dict[str, Any]]:
    """The records of a JSON-lines file, gzip-compressed where its name ends in ``.gz`` (a line
    that does not parse is skipped)."""
    p = Path(path)
    raw = gzip.decompress(p.read_bytes()).decode() if p.suffix == ".gz" else p.read_text()
    out = []
    for line in raw.splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


class _Clock(gym.Wrapper[Any, Any, Any, Any]):
    """Outermost wrapper that adds up, per episode, the wrapper's verification time and the
    controller's time (ms; the ``last_timings`` of :class:`~cadp_gym.wrappers.CADPSafetyWrapper`,
    else by timing the controller installed in the env). The env's own computed torque (no
    controller installed) is inline in its physics loop and not timed: ``control_ms`` is then
    ``None``."""

    def __init__(self, env: gym.Env[Any, Any]) -> None:
        super().__init__(env)
        self.verification_ms = 0.0
        self.control_ms: float | None = 0.0
        self._own: _TimedController | None = None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self.verification_ms, self.control_ms = 0.0, 0.0
        if "cadp" not in info:
            u: Any = self.env.unwrapped
            if u.controller is None:
                self.control_ms = None
                return obs, info
            if not isinstance(u.controller, _TimedController):
                u.controller = _TimedController(u.controller)
            self._own = u.controller
            self._own.ms = 0.0
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, r, term, trunc, info = self.env.step(action)
        if isinstance(info.get("cadp"), dict):  # behind CADPSafetyWrapper: its own timings of this step
            timings = self.env.get_wrapper_attr("last_timings")
            self.verification_ms += float(timings["verification_ms"])
            self.control_ms = (self.control_ms or 0.0) + float(timings["control_ms"])
        elif self._own is not None:
            self.control_ms = self._own.ms
        return obs, float(r), term, trunc, info


class _TimedController:
    """A controller that adds up the time spent in it (ms)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.ms = 0.0

    def __getattr__(self, name: str) -> Any:  # the inner controller's own attributes (e.g. a QP's ticks)
        return getattr(self.inner, name)

    def reset(self) -> None:
        self.inner.reset()

    def __call__(self, *args: Any) -> Any:
        tic = time.perf_counter()
        out = self.inner(*args)
        self.ms += 1e3 * (time.perf_counter() - tic)
        return out


class _TimedAgent:
    """The agent, its ``reset`` (where a planner makes its first plan) and ``act`` timed (ms)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.ms = 0.0

    def reset(self, obs: Any, info: dict[str, Any]) -> None:
        self.ms = 0.0
        tic = time.perf_counter()
        self.inner.reset(obs, info)
        self.ms += 1e3 * (time.perf_counter() - tic)

    def act(self, obs: Any) -> Any:
        tic = time.perf_counter()
        a = self.inner.act(obs)
        self.ms += 1e3 * (time.perf_counter() - tic)
        return a


def run_episodes(
    method: str,
    env_id: str,
    seeds: Iterable[int],
    max_steps: int | None = None,
    weights: str | Path | SharedWeights | None = None,
    env_kwargs: dict[str, Any] | None = None,
    wrapper_kwargs: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """The records of ``method``'s episodes in ``env_id``, one per seed (the env reset with it),
    the env and agent built once (``weights``, ``env_kwargs``, ``wrapper_kwargs``: those of
    :func:`benchmarks.methods.build`)."""
    env, agent = build(method, env_id, seed=0, weights=weights, env_kwargs=env_kwargs, wrapper_kwargs=wrapper_kwargs)
    return run_built(method, env_id, env, agent, seeds, max_steps)


def run_built(
    method: str,
    env_id: str,
    env: gym.Env[Any, Any],
    agent: Any,
    seeds: Iterable[int],
    max_steps: int | None = None,
    errors: bool = False,
) -> list[dict[str, Any]]:
    """The records of the episodes of ``agent`` in ``env`` (already built, e.g. by
    :func:`benchmarks.methods.build`), one per seed; ``method`` names them. Closes ``env``.

    ``errors``: an episode that raises becomes an :func:`error_record` and the next seed runs
    (the episodes before it are kept); without it the exception propagates."""
    clock = _Clock(env)
    out: list[dict[str, Any]] = []
    try:
        for s in seeds:
            try:
                out.append(run_episode(method, env_id, clock, agent, s, max_steps))
            except Exception as e:
                if not errors:
                    raise
                out.append(error_record(method, env_id, s, e))
        return out
    finally:
        clock.close()


def error_record(method: str, env_id: str, seed: int, error: BaseException) -> dict[str, Any]:
    """The record of an episode that raised ``error``: no success, no violation counted (none was
    observed), ``error`` its type and message; a failure of the pipeline to finish the episode."""
    from cadp_gym.evaluation import CONSTRAINTS

    return {
        "method": method, "env": env_id, "seed": int(seed), "success": False, "any_violation": False,
        "violations": dict.fromkeys(CONSTRAINTS, 0), "steps": 0, "error": f"{type(error).__name__}: {error}",
    }  # fmt: skip


def run_episode(
    method: str, env_id: str, env: _Clock, agent: Any, seed: int, max_steps: int | None = None
) -> dict[str, Any]:
    """One episode's record (module docstring); ``env`` is :func:`run_episodes`'s clocked env."""
    tic = time.perf_counter()
    timed = _TimedAgent(agent)
    e = evaluate(env, timed, 1, seed=seed, max_steps=max_steps).episodes[0]
    plans = list(getattr(agent, "records", []))
    sample = [float(p.timings_ms.get("sample", 0.0)) for p in plans]
    verify = [sum(float(p.timings_ms.get(k, 0.0)) for k in _VERIFY_KEYS) for p in plans]
    plan_total = [float(sum(p.timings_ms.values())) for p in plans]
    ctrl = env.get_wrapper_attr("controller")  # a CADPSafetyWrapper's own, else the one installed in the env
    qp = getattr(ctrl, "inner", ctrl)
    ticks = infeasible = None
    if qp is not None and hasattr(qp, "infeasible"):  # a CLF-CBF-QP controlled the arm (it counts per episode)
        ticks, infeasible = int(qp.ticks), int(qp.infeasible)
    rec = e.to_dict()
    return {
        "method": method,
        "env": env_id,
        **rec,
        "max_steps": max_steps,
        "agent_ms": timed.ms,
        "plans": len(plans),
        "sample_ms": float(np.sum(sample)),
        "plan_verify_ms": float(np.sum(verify)),
        "plan_ms": [round(x, 3) for x in plan_total],
        "wrapper_verify_ms": env.verification_ms,
        "control_ms": env.control_ms,
        "qp_ticks": ticks,
        "qp_infeasible": infeasible,
        "wall_s": time.perf_counter() - tic,
        "code": code_commit(),
    }


def rerun_label(record: dict[str, Any]) -> str:
    """The ``rerun`` label of a record (``""`` for one of a first run)."""
    return str(record.get("rerun") or "")


def supersedes(new: dict[str, Any], old: dict[str, Any]) -> bool:
    """Whether ``new`` replaces ``old`` (the same key): a greater ``rerun`` label."""
    return rerun_label(new) > rerun_label(old)


class RecordStore:
    """The records of one run: a JSON-lines file, appended one record a line as episodes finish.

    A record's key is its values of ``key_fields`` (the paper's: method, scenario, seed). A line
    cut short by a killed process is ignored (and rewritten by the resumed run). A key met twice
    keeps its first record, unless the later one carries a greater ``rerun`` label (a string; none
    counts as ``""``): a re-run of an episode (the harness's ``--rerun LABEL``) then supersedes it,
    in the file's order and in whichever order stores are merged. The superseded line stays in
    the file, as the run's history."""

    def __init__(self, path: str | Path, key_fields: tuple[str, ...] = ("method", "env", "seed")) -> None:
        self.path = Path(path)
        self.key_fields = key_fields
        self._records: dict[Key, dict[str, Any]] = {}
        self._torn = False  # the file ends inside a line (a killed run's last write)
        if self.path.exists():
            text = self.path.read_text()
            self._torn = bool(text) and not text.endswith("\n")
            for line in text.splitlines():
                try:
                    r = json.loads(line)
                except json.JSONDecodeError:
                    continue
                k = self.key(r)
                if k not in self._records or supersedes(r, self._records[k]):
                    self._records[k] = r

    def key(self, record: dict[str, Any]) -> Key:
        """The record's key: its values of ``key_fields`` (a ``ValueError`` naming what is missing
        for a record of another store, e.g. a paper-harness record given to the soak)."""
        missing = [k for k in self.key_fields if k not in record]
        if missing:
            raise ValueError(f"a record without {', '.join(missing)} does not belong in {self.path} "
                             f"(its keys: {', '.join(self.key_fields)})")  # fmt: skip
        return tuple(record[k] for k in self.key_fields)

    def __len__(self) -> int:
        return len(self._records)

    def __contains__(self, key: Key) -> bool:
        return key in self._records

    def get(self, key: Key) -> dict[str, Any]:
        """The record of ``key`` (``KeyError`` where there is none)."""
        return self._records[key]

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return iter(self._records.values())

    def add_files(self, paths: Iterable[str | Path]) -> None:
        """:meth:`add` the records of each file (JSON lines, ``.gz`` too; :func:`read_records`),
        saying on stderr how many of each were new."""
        for path in paths:
            print(f"{self.add(read_records(path))} records added from {path}", file=sys.stderr)

    def add(self, records: Iterable[dict[str, Any]]) -> int:
        """Append the records not stored yet, and those that supersede a stored one (a greater
        ``rerun`` label); returns how many were appended."""
        new: dict[Key, dict[str, Any]] = {}
        for r in records:
            k = self.key(r)
            kept = new.get(k, self._records.get(k))
            if kept is None or supersedes(r, kept):
                new[k] = r
        if not new:
            return 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a") as f:
            if self._torn:
                f.write("\n")  # after the line a killed run left unfinished
                self._torn = False
            for k, r in new.items():
                f.write(json.dumps(r, default=_json_default) + "\n")
                self._records[k] = r
        return len(new)

    def select(self, methods: Iterable[str], envs: Iterable[str], seeds: Iterable[int]) -> list[dict[str, Any]]:
        """The stored records of those methods, scenarios and seeds (missing ones skipped); for a
        store keyed by ``("method", "env", "seed")``, the paper harness's."""
        if self.key_fields != ("method", "env", "seed"):
            raise TypeError(f"select needs a store keyed by method, env and seed, not {self.key_fields}")
        envs, seeds = list(envs), list(seeds)
        return [self._records[k] for m in methods for e in envs for s in seeds if (k := (m, e, s)) in self._records]


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    return str(x)


def known_methods() -> list[str]:
    """The registry's names (for the CLI's choices)."""
    return list(METHODS)
