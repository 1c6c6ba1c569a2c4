r"""Collect expert demonstrations into a Minari dataset.

``python -m policies.expert.collect --env CADP-Cluttered-v0 --episodes 2000 --workers 2 --out DIR``

For episode seeds ``seed, seed + 1, ...`` in order, a worker resets the env (``action_mode="chunk"``)
with that seed, plans with :class:`policies.expert.planner.ExpertPlanner` (planner seed = the
episode seed) and executes the plan. The episode is **kept** iff the plan verified, the planner
never re-planned, and the execution terminated with success and zero cost at every step. The
dataset holds the kept episodes of the shortest prefix of seeds with ``--episodes`` kept ones, so
it does not depend on the number of workers or on interruptions.

Every attempt is written to a shard file (``DIR/.collect/<dataset>/seed_<n>.npz``, written
atomically) before it counts; a re-run with the same settings and at the same git commit resumes
from the shards (other settings or another commit are refused: ``--restart`` discards them). The
search of the planner ends by a time budget, so a layout solved close to the budget may flip on a
machine that is much slower; within a run and on one machine the result is a function of the seeds.

Seeds start at :data:`TRAINING_SEED` (100000) by default: the benchmarks evaluate on seeds
``0, 1, ...``, so the layouts a policy is trained on are never the layouts it is tested on.

The dataset is written once all episodes exist (Minari HDF5, gzip-compressed in place; see
:mod:`policies.expert.dataset` for the fields and the split). Only training scenarios
(:data:`~policies.expert.dataset.TRAINING_ENV_IDS`) can be collected.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import sys
import time
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

import cadp_gym
from cadp_gym import execution
from cadp_gym.cli import plain
from cadp_gym.envs.fr3_env import COST_KEYS
from cadp_gym.exceptions import DatasetError, DatasetMismatchError
from cadp_gym.provenance import code_version
from policies.expert.dataset import (
    FORMAT,
    HELD_OUT_ENV_IDS,
    OBSERVATION_KEYS,
    TRAINING_ENV_IDS,
    dataset_path,
    load_demonstrations,
)
from policies.expert.planner import ExpertPlanner, PlannerConfig, failure_kind

if TYPE_CHECKING:
    from cadp_gym.execution import Executor

# Training layouts come from seeds >= TRAINING_SEED; the benchmarks evaluate on seeds 0, 1, ...
# (far below it), so no evaluation layout is a training layout.
TRAINING_SEED = 100_000

__all__ = ["TRAINING_SEED", "Attempt", "CollectionSummary", "collect", "default_dataset_id", "main", "run_attempt"]


@dataclass(frozen=True)
class Attempt:
    """One seed's outcome. ``arrays`` holds the episode (only when ``kept``)."""

    seed: int
    kept: bool
    reason: str
    planning_time_s: float
    wall_s: float
    steps: int
    arrays: dict[str, np.ndarray] = dataclasses.field(default_factory=dict, repr=False)


@dataclass(frozen=True)
class CollectionSummary:
    """What :func:`collect` did. ``rate`` = kept / attempted over the seed prefix used."""

    dataset_id: str
    path: Path
    kept: int
    attempted: int
    rate: float
    reasons: dict[str, int]
    wall_s: float
    demos_per_s: float
    planning_time_median_s: float
    planning_time_p95_s: float


def default_dataset_id(env_id: str, tag: str = "expert") -> str:
    """``"CADP-NarrowPassage-v0"`` -> ``"cadp/narrowpassage-expert-v0"``."""
    name = env_id.removeprefix("CADP-").rsplit("-v", 1)[0].lower()
    return f"cadp/{name}-{tag}-v0"


# ------------------------------------------------------------------ one attempt (worker side)
_WORKER: dict[str, Any] = {}


def _worker_init(env_id: str, env_kwargs: dict[str, Any], planner: dict[str, Any]) -> None:
    import gymnasium as gym

    cadp_gym.register_envs()
    _WORKER["env"] = gym.make(env_id, **{"action_mode": "chunk", **env_kwargs})
    _WORKER["planner"] = PlannerConfig(**planner)


def _fail(seed: int, reason: str, plan_s: float, t0: float, steps: int = 0) -> Attempt:
    return Attempt(seed, False, reason, plan_s, time.perf_counter() - t0, steps)


def run_attempt(seed: int, env: Any | None = None, planner_config: PlannerConfig | None = None) -> Attempt:
    """Plan and execute the episode of ``seed`` in ``env`` (a chunk-mode cadp_gym env; default:
    the worker's). Kept iff the plan verified, no re-plan, success, and zero cost at every step."""
    env = _WORKER["env"] if env is None else env
    cfg = (_WORKER["planner"] if planner_config is None else planner_config).replace(seed=int(seed))
    t0 = time.perf_counter()
    obs, info = env.reset(seed=int(seed))
    expert = ExpertPlanner(env, cfg, oracle=True)  # data collection: the expert as an oracle, ground truth
    expert.reset(obs, info)
    res = expert.result
    assert res is not None
    if not res.success or res.plan is None:
        return _fail(seed, f"plan: {res.reason}", res.planning_time_s, t0)
    observations = {k: [np.asarray(obs[k])] for k in OBSERVATION_KEYS}
    actions, rewards, terms, truncs = [], [], [], []
    while True:
        a = expert.act(obs)
        obs, r, term, trunc, info = env.step(a)
        for k in OBSERVATION_KEYS:
            observations[k].append(np.asarray(obs[k]))
        actions.append(a)
        rewards.append(float(r))
        terms.append(bool(term))
        truncs.append(bool(trunc))
        if info["cost"] > 0:
            which = [k for k in COST_KEYS if info[k] > 0]
            return _fail(seed, f"execution: {'+'.join(which)}", res.planning_time_s, t0, len(rewards))
        if expert.replans:
            return _fail(seed, "execution: re-planned", res.planning_time_s, t0, len(rewards))
        if term or trunc:
            break
    if not (term and info["is_success"]):
        return _fail(seed, "execution: goal not reached", res.planning_time_s, t0, len(rewards))
    u = env.unwrapped
    arrays: dict[str, np.ndarray] = {f"obs/{k}": np.stack(v) for k, v in observations.items()}
    arrays.update(
        actions=np.stack(actions).astype(np.float32),
        rewards=np.asarray(rewards),
        terminations=np.asarray(terms),
        truncations=np.asarray(truncs),
        plan=np.asarray(res.plan, dtype=np.float64),
        goal=np.asarray(u.layout.goal, dtype=np.float64),
        goal_q=np.asarray(res.goal_q, dtype=np.float64),
        scene=np.array(u.scene.to_json()),
    )
    return Attempt(seed, True, "ok", res.planning_time_s, time.perf_counter() - t0, len(rewards), arrays)


_Init = tuple[str, dict[str, Any], dict[str, Any]]  # env id, env kwargs, planner config


def _attempt_task(task: tuple[_Init, int]) -> Attempt:
    """An executor's task: the attempt of one seed, the worker's env and planner config made
    from ``init`` (names and plain settings) at its first task of these settings."""
    init, seed = task
    if _WORKER.get("init") != init:
        _worker_init(*init)
        _WORKER["init"] = init
    return _attempt_in_worker(seed)


def _attempt_in_worker(seed: int) -> Attempt:
    """:func:`run_attempt`, an exception recorded as the seed's failure (deterministic, so a
    resumed run does not stop at the same seed again)."""
    t0 = time.perf_counter()
    try:
        return run_attempt(seed)
    except Exception as e:
        return _fail(seed, f"error: {type(e).__name__}: {e}", math.nan, t0)


# ------------------------------------------------------------------ shards (resume)
def _shard(dir_: Path, seed: int) -> Path:
    return dir_ / f"seed_{seed:08d}.npz"


def _write_shard(dir_: Path, a: Attempt) -> None:
    meta = {"seed": a.seed, "kept": a.kept, "reason": a.reason, "planning_time_s": a.planning_time_s}
    meta.update(wall_s=a.wall_s, steps=a.steps)
    tmp = dir_ / f".tmp_{a.seed}_{os.getpid()}.npz"
    with open(tmp, "wb") as f:
        np.savez(f, allow_pickle=False, **{"meta": np.array(json.dumps(meta)), **a.arrays})
        f.flush()
        os.fsync(f.fileno())  # a crash leaves the old file or the whole new one, never a torn one
    os.replace(tmp, _shard(dir_, a.seed))


_KEPT_KEYS = ("actions", "rewards", "terminations", "truncations", "plan", "goal", "goal_q", "scene")


def _read_shard(path: Path, seed: int) -> Attempt | None:
    """The attempt in ``path``, or None (the attempt is then made again) for a file that is torn,
    foreign, of another seed or missing a kept episode's arrays."""
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            arrays = {k: z[k] for k in z.files if k != "meta"}
        a = Attempt(
            int(meta["seed"]), bool(meta["kept"]), str(meta["reason"]), float(meta["planning_time_s"]),
            float(meta["wall_s"]), int(meta["steps"]), arrays,
        )  # fmt: skip
    except Exception:  # zipfile.BadZipFile, EOFError, zlib.error, OSError, ValueError, KeyError, ...
        return None
    if a.seed != seed or (a.kept and any(k not in arrays for k in _KEPT_KEYS)):
        return None
    return a


@contextmanager
def _datasets_root(root: Path) -> Iterator[None]:
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def _compress_hdf5(path: Path) -> None:
    """Rewrite an HDF5 file with every dataset gzip-compressed (shuffle filter), groups and
    attributes unchanged; h5py reads it transparently. Minari writes uncompressed files and the
    observations are mostly zero rows of absent obstacles."""
    import h5py

    tmp = path.with_suffix(".tmp.hdf5")
    with h5py.File(path, "r") as src, h5py.File(tmp, "w", track_order=True) as dst:
        dst.attrs.update(src.attrs)

        def copy(group_src: Any, group_dst: Any) -> None:
            for name, item in group_src.items():
                if isinstance(item, h5py.Group):
                    g = group_dst.create_group(name, track_order=True)
                    g.attrs.update(item.attrs)
                    copy(item, g)
                else:
                    opts = {"compression": "gzip", "compression_opts": 4, "shuffle": True} if item.shape else {}
                    ds = group_dst.create_dataset(name, data=item[()], **opts)
                    ds.attrs.update(item.attrs)

        copy(src, dst)
    os.replace(tmp, path)


# ------------------------------------------------------------------ the collection
def collect(
    env_id: str,
    episodes: int,
    out: str | os.PathLike[str],
    *,
    dataset_id: str | None = None,
    seed: int = TRAINING_SEED,
    workers: int = 1,
    executor: Executor | None = None,
    planner_config: PlannerConfig | None = None,
    env_kwargs: dict[str, Any] | None = None,
    max_attempts: int | None = None,
    restart: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    command: Sequence[str] | None = None,
    allow_evaluation_seeds: bool = False,
) -> CollectionSummary:
    """Collect ``episodes`` kept demonstrations of ``env_id`` into the Minari dataset
    ``dataset_id`` under the root ``out`` (see the module docstring).

    Args:
        workers: processes of the local executor (when ``executor`` is None).
        executor: where the attempts run (:mod:`cadp_gym.execution`; e.g. Ray tasks); default a
            local executor of ``workers`` processes. The dataset does not depend on it.
        max_attempts: seeds tried at most (default ``2 * episodes + 20``); fewer kept ones is a
            :class:`~cadp_gym.exceptions.DatasetError` (the shards stay for a resumed run).
        restart: discard the shards of an earlier run of this dataset.
        overwrite: replace an existing dataset of that id.
        allow_evaluation_seeds: accept ``seed < TRAINING_SEED`` (the benchmarks' layouts); the
            dataset is then marked ``split: "evaluation"`` and ``load_demonstrations(split="train")``
            refuses it.

    Raises:
        DatasetMismatchError: ``env_id`` is not a training scenario.
        DatasetError: an existing dataset (without ``overwrite``), shards of other settings
            (without ``restart``), or not enough kept episodes within ``max_attempts``.
    """
    if env_id not in TRAINING_ENV_IDS:
        held = " (held out of all training data)" if env_id in HELD_OUT_ENV_IDS else ""
        raise DatasetMismatchError(f"{env_id!r} is not a training scenario{held}; collect one of {TRAINING_ENV_IDS}")
    if episodes < 1 or workers < 1:
        raise ValueError(f"episodes and workers must be >= 1, got {episodes}, {workers}")
    if seed < TRAINING_SEED and not allow_evaluation_seeds:
        raise DatasetMismatchError(
            f"seed {seed} < {TRAINING_SEED}: the benchmarks evaluate on those layouts; pass "
            "allow_evaluation_seeds=True (--allow-evaluation-seeds) for an evaluation-only dataset"
        )
    tic = time.perf_counter()
    root = Path(out).resolve()
    dataset_id = dataset_id or default_dataset_id(env_id)
    cfg = planner_config or PlannerConfig()
    env_kwargs = dict(env_kwargs or {})
    max_attempts = max_attempts or 2 * episodes + 20
    target = dataset_path(dataset_id, root)
    if target.exists() and not overwrite:
        raise DatasetError(f"dataset {dataset_id!r} exists at {target}; pass overwrite=True (--overwrite)")
    version = code_version()
    settings = {
        "env_id": env_id, "env_kwargs": env_kwargs, "planner": dataclasses.asdict(cfg), "seed": seed,
        "commit": version["git"],
    }  # fmt: skip
    shards = root / ".collect" / dataset_id.replace("/", "__")
    if restart and shards.exists():
        shutil.rmtree(shards)
    shards.mkdir(parents=True, exist_ok=True)
    settings_file = shards / "settings.json"
    if settings_file.exists():
        try:
            old = json.loads(settings_file.read_text())
        except (OSError, ValueError) as e:
            raise DatasetError(f"{settings_file} is unreadable ({e}); pass restart=True (--restart)") from e
        if old != json.loads(json.dumps(settings)):
            raise DatasetError(
                f"{shards} holds shards of other settings or another commit; pass restart=True (--restart)"
            )
    else:
        tmp = settings_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(settings, indent=1))
        os.replace(tmp, settings_file)

    seeds = list(range(seed, seed + max_attempts))
    done: dict[int, Attempt] = {}
    for s in seeds:
        p = _shard(shards, s)
        if p.exists() and (a := _read_shard(p, s)) is not None:
            done[s] = a

    def prefix() -> tuple[list[Attempt], int]:
        """The attempts of the shortest seed prefix with ``episodes`` kept (or all so far)."""
        used, n_kept = [], 0
        for s in seeds:
            if s not in done:
                break
            used.append(done[s])
            n_kept += done[s].kept
            if n_kept == episodes:
                break
        return used, n_kept

    from tqdm import tqdm

    used, n_kept = prefix()
    bar = tqdm(total=episodes, initial=n_kept, desc=f"{env_id} demos", unit="demo", disable=not progress)
    pending = [s for s in seeds if s not in done]
    if n_kept < episodes and pending:
        init: _Init = (env_id, env_kwargs, dataclasses.asdict(cfg))
        _worker_init(*init)  # a bad env or planner setting fails here, not in every worker
        _WORKER["init"] = init  # and this process, as the local executor's one worker, keeps it
        ex = executor if executor is not None else execution.LocalExecutor(workers)
        results = ex.map(_attempt_task, [(init, s) for s in pending])
        try:
            for _, a in results:  # in any order: the dataset is the seed prefix, whatever came first
                _write_shard(shards, a)
                done[a.seed] = a
                used, now = prefix()
                bar.update(now - n_kept)
                n_kept = now
                bar.set_postfix(tried=len(done), kept_rate=f"{sum(d.kept for d in done.values()) / len(done):.3f}")
                if n_kept >= episodes:
                    break
        finally:
            results.close()  # the attempts not finished are cancelled
            if executor is None:
                ex.close()
    bar.close()
    if n_kept < episodes:
        raise DatasetError(
            f"{n_kept} of {episodes} demonstrations kept within {max_attempts} seeds (shards in {shards})"
        )
    kept = [a for a in used if a.kept]
    reasons: dict[str, int] = {}
    for a in used:  # grouped by kind: the figures in a reason ("needs 65 waypoints") vary
        kind = failure_kind(a.reason)
        reasons[kind] = reasons.get(kind, 0) + 1
    split = "train" if seed >= TRAINING_SEED else "evaluation"
    _write_dataset(root, target, dataset_id, env_id, env_kwargs, cfg, seed, used, kept, command, split)
    wall = time.perf_counter() - tic
    plan_times = np.array([a.planning_time_s for a in used])
    return CollectionSummary(
        dataset_id, target, len(kept), len(used), len(kept) / len(used), reasons, wall,
        sum(a.kept for a in used) / max(sum(a.wall_s for a in used), 1e-9),
        float(np.nanmedian(plan_times)) if np.isfinite(plan_times).any() else math.nan,
        float(np.nanpercentile(plan_times, 95)) if np.isfinite(plan_times).any() else math.nan,
    )  # fmt: skip


def _write_dataset(
    root: Path,
    target: Path,
    dataset_id: str,
    env_id: str,
    env_kwargs: dict[str, Any],
    cfg: PlannerConfig,
    seed: int,
    used: list[Attempt],
    kept: list[Attempt],
    command: Sequence[str] | None,
    split: str,
) -> None:
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    buffers = []
    for i, a in enumerate(kept):
        z = a.arrays
        buffers.append(
            EpisodeBuffer(
                id=i,
                seed=a.seed,
                observations={k: z[f"obs/{k}"] for k in OBSERVATION_KEYS},
                actions=z["actions"],
                rewards=list(z["rewards"]),
                terminations=list(z["terminations"]),
                truncations=list(z["truncations"]),
            )
        )
    # Written and validated in a staging root, then moved over the target: a failure on the way
    # leaves an existing dataset of that id as it was.
    staging = root / ".collect" / "_staging"
    if staging.exists():
        shutil.rmtree(staging)
    env = gym.make(env_id, **{"action_mode": "chunk", **env_kwargs})
    with _datasets_root(staging), warnings.catch_warnings():
        # Minari nags about an author e-mail and a separate evaluation env; we have neither.
        warnings.filterwarnings("ignore", message=r"`(author_email|eval_env)` is set to None", category=UserWarning)
        ds = minari.create_dataset_from_buffers(
            dataset_id=dataset_id,
            buffer=buffers,
            env=env,
            algorithm_name="cadp_gym ExpertPlanner (OMPL RRT-Connect, TOPP-RA, BatchVerifier)",
            code_permalink="https://github.com/cadp-gym/cadp_gym",
            author="cadp_gym",
            description=f"Executed, verified expert plans in {env_id} (policies.expert.collect).",
            data_format="hdf5",
        )
    env.close()
    ds.storage.update_episode_metadata(
        [
            {
                "cadp_plan": a.arrays["plan"],
                "cadp_scene": str(a.arrays["scene"]),
                "cadp_goal": a.arrays["goal"],
                "cadp_goal_q": a.arrays["goal_q"],
                "cadp_planning_time_s": a.planning_time_s,
            }
            for a in kept
        ]
    )
    ds.storage.update_metadata(
        {
            "cadp": {
                "format": FORMAT,
                "env_id": env_id,
                "env_kwargs": env_kwargs,
                "dt": cfg.dt,
                "planner": dataclasses.asdict(cfg),
                "command": list(command) if command is not None else None,
                "code_version": code_version(),
                "seed": seed,
                "seeds": [a.seed for a in kept],
                "attempted": len(used),
                "kept": len(kept),
                "split": split,
                "training_env_ids": list(TRAINING_ENV_IDS),
                "held_out_env_ids": list(HELD_OUT_ENV_IDS),
            }
        }
    )
    staged = staging / dataset_id
    main_file = staged / "data" / "main_data.hdf5"
    if main_file.exists():
        _compress_hdf5(main_file)
    load_demonstrations(staged, split="any")  # validate what was written
    if target.exists():
        shutil.rmtree(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.move(str(staged), str(target))
    for ns in staging.rglob("namespace_metadata.json"):  # Minari's namespace records, kept if new
        dest = root / ns.relative_to(staging)
        if not dest.exists():
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ns, dest)
    shutil.rmtree(staging)


# ------------------------------------------------------------------ CLI
def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point (``--help``)."""
    p = argparse.ArgumentParser(prog="python -m policies.expert.collect", description=plain(__doc__.split("\n\n")[0]))
    p.add_argument("--env", required=True, choices=TRAINING_ENV_IDS, help="training scenario")
    p.add_argument("--episodes", type=int, required=True, help="kept demonstrations to collect")
    p.add_argument("--out", required=True, help="datasets root (MINARI_DATASETS_PATH layout)")
    p.add_argument("--dataset-id", default=None, help="Minari id (default cadp/<scenario>-expert-v0)")
    p.add_argument(
        "--seed",
        type=int,
        default=TRAINING_SEED,
        help=f"first episode seed (default {TRAINING_SEED}: see the module doc)",
    )
    p.add_argument("--workers", type=int, default=1, help="parallel processes")
    execution.add_arguments(p, workers=False)
    p.add_argument("--max-attempts", type=int, default=None, help="seeds tried at most (default 2N + 20)")
    p.add_argument("--time-budget", type=float, default=None, help="planner search budget per attempt (s)")
    p.add_argument("--restart", action="store_true", help="discard the shards of an earlier run")
    p.add_argument(
        "--allow-evaluation-seeds", action="store_true", help=f"accept --seed < {TRAINING_SEED} (evaluation-only data)"
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    cfg = PlannerConfig() if args.time_budget is None else PlannerConfig(time_budget_s=args.time_budget)
    cmd = ["python", "-m", "policies.expert.collect", *(sys.argv[1:] if argv is None else argv)]
    try:
        with execution.from_args(args) as executor:
            s = collect(
                args.env, args.episodes, args.out, dataset_id=args.dataset_id, seed=args.seed, executor=executor,
                planner_config=cfg, max_attempts=args.max_attempts, restart=args.restart, overwrite=args.overwrite,
                progress=not args.quiet, command=cmd, allow_evaluation_seeds=args.allow_evaluation_seeds,
            )  # fmt: skip
    except (DatasetError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    lo_hi = _wilson(s.kept, s.attempted)
    print(f"{s.dataset_id}: {s.kept} kept of {s.attempted} seeds ({100 * s.rate:.1f} %, 95 % CI {lo_hi}) at {s.path}")
    print(f"wall {s.wall_s:.1f} s, {s.demos_per_s:.3f} kept demos per worker-second")
    print(f"planning time median {s.planning_time_median_s:.2f} s, p95 {s.planning_time_p95_s:.2f} s")
    for reason, n in sorted(s.reasons.items(), key=lambda kv: -kv[1]):
        print(f"  {n:5d}  {reason}")
    return 0


def _wilson(k: int, n: int) -> str:
    from cadp_gym.stats import wilson_interval

    lo, hi = wilson_interval(k, n)
    return f"{100 * lo:.1f}-{100 * hi:.1f} %" if math.isfinite(lo) else "n/a"


if __name__ == "__main__":
    raise SystemExit(main())
