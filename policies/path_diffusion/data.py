r"""Training samples from expert demonstrations: remaining paths to the goal configuration.

Every kept expert episode (:mod:`policies.expert.dataset`) holds its plan ``(L, 7)`` at 10 Hz and
the planner's goal configuration :math:`q_g`. Each ``stride``-th waypoint :math:`k` of the motion
gives one sample: the rest of the plan from :math:`q_k` to :math:`q_g`, resampled to ``M`` points
by arc length (:func:`~policies.path_diffusion.representation.resample_path`) and stored as its
interior residual from the straight line ``(M - 2, 7)``; the condition is
``[q_k, q_g, q_g - q_k, goal, goal - p(q_k)]``, and the scene enters as the episode's observed
obstacle rows ``(12, 17)`` with their mask and its key-configuration SDFs ``(K,)``. A sample from
the middle of a motion is what a re-plan from there sees, so one episode teaches the policy many
starts in the same scene.

:func:`build_samples` returns :class:`PathSamples`, a bundle of arrays (float32 where they are
network inputs); :meth:`PathSamples.save`/:meth:`~PathSamples.load` keep it as one ``.npz``
(it is rebuilt from the datasets by the same seeded command, never committed).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from cadp_gym.safety.barriers import Barriers
from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.keyconfig import KeyConfigurations, KeySelectionSettings, encode_scene, select_key_configurations
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel
from policies.expert.dataset import Demonstration
from policies.path_diffusion.representation import condition_features, path_length, resample_path, to_residual

__all__ = ["PathSamples", "build_samples", "motion_end", "samples_identity", "select_keys"]

F32 = NDArray[np.float32]
# A start whose remaining path is shorter than this (rad) teaches nothing: the line is the path.
MIN_REMAINING = 0.05


@dataclass(frozen=True, eq=False)
class PathSamples:
    """Training samples (``N`` of them, from ``E`` episodes).

    Attributes:
        residual: ``(N, M - 2, 7)`` float32.
        condition: ``(N, 27)`` float32, raw features.
        q_start: ``(N, 7)`` and ``q_goal`` ``(N, 7)`` float64, the pinned ends.
        goal: ``(N, 3)`` float32, the goal TCP; ``start_tcp`` ``(N, 3)`` float32.
        episode: ``(N,)`` int, the episode of each sample (index into the per-episode arrays).
        obstacles: ``(E, 12, 17)`` float32 and ``mask`` ``(E, 12)`` bool, each episode's first observation.
        key_sdf: ``(E, K)`` float32 (``K = 0`` without key configurations).
        identity: the demonstrations' identities it was built from.
    """

    residual: F32
    condition: F32
    q_start: NDArray[np.float64]
    q_goal: NDArray[np.float64]
    goal: F32
    start_tcp: F32
    episode: NDArray[np.int64]
    obstacles: F32
    mask: NDArray[np.bool_]
    key_sdf: F32
    identity: str

    def __len__(self) -> int:
        return int(self.residual.shape[0])

    def save(self, path: str | Path) -> Path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_suffix(".tmp.npz")
        arrays = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "identity"}
        np.savez(tmp, identity=np.array(self.identity), **arrays)
        tmp.replace(p)
        return p

    @classmethod
    def load(cls, path: str | Path) -> PathSamples:
        with np.load(path, allow_pickle=False) as z:
            kw = {k: z[k] for k in z.files if k != "identity"}
            return cls(identity=str(z["identity"]), **kw)


def motion_end(plan: NDArray[np.float64], goal_q: NDArray[np.float64], tol: float = 1e-6) -> int:
    """The index of the plan's first waypoint from which it holds the goal configuration (the
    plan's tail repeats it); ``len(plan) - 1`` where it never gets there within ``tol``."""
    near = np.all(np.abs(plan - goal_q) <= tol, axis=1)
    if not near[-1]:
        return len(plan) - 1
    # the last run of waypoints at the goal
    k = len(plan) - 1
    while k > 0 and near[k - 1]:
        k -= 1
    return k


def _barriers(demo: Demonstration, model: RobotModel, limits: SafetyLimits) -> Barriers:
    return Barriers(model, ObstacleField(demo.scene), limits)


def select_keys(
    demos: Sequence[Demonstration], k: int, identity: str, max_episodes: int = 2000, seed: int = 0
) -> KeyConfigurations:
    """Eq. 4-5's key configurations from the waypoints of (at most ``max_episodes`` of) ``demos``,
    each scored by its SDF in its own scene (:func:`cadp_gym.safety.keyconfig.select_key_configurations`)."""
    model, limits = RobotModel.fr3(), SafetyLimits()
    qs, sdf, idx = [], [], []
    for i, d in enumerate(tqdm(demos[:max_episodes], desc="key configurations", unit="episode", leave=False)):
        q = d.plan[: motion_end(d.plan, d.goal_q) + 1]
        qs.append(q)
        sdf.append(_barriers(d, model, limits).sdf(q, 0.0)[0])
        idx.append(np.full(len(q), i))
    return select_key_configurations(
        np.concatenate(qs), np.concatenate(sdf), np.concatenate(idx), identity,
        KeySelectionSettings(k=k, seed=seed),
    )  # fmt: skip


def build_samples(
    demos: Sequence[Demonstration],
    support_points: int,
    keys: KeyConfigurations | None,
    identity: str,
    stride: int = 2,
    progress: bool = True,
) -> PathSamples:
    """The samples of ``demos`` (module docstring): every ``stride``-th waypoint of each motion
    whose remaining path is at least ``MIN_REMAINING`` rad long."""
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    model, limits = RobotModel.fr3(), SafetyLimits()
    res, qs_all, qg_all, goal_all, ep_all = [], [], [], [], []
    obstacles, masks, key_sdf = [], [], []
    for e, d in enumerate(tqdm(demos, desc="path samples", unit="episode", disable=not progress)):
        end = motion_end(d.plan, d.goal_q)
        motion = np.concatenate([d.plan[: end + 1], d.goal_q[None]])
        for k in range(0, max(end, 1), stride):
            rest = motion[k:]
            if path_length(rest) < MIN_REMAINING:
                break
            p = resample_path(rest, support_points)
            res.append(to_residual(p, rest[0], d.goal_q))
            qs_all.append(rest[0])
            qg_all.append(d.goal_q)
            goal_all.append(d.goal)
            ep_all.append(e)
        obstacles.append(np.asarray(d.observations["obstacles"][0], dtype=np.float32))
        masks.append(np.asarray(d.observations["obstacle_mask"][0]).astype(bool))
        if keys is not None:
            key_sdf.append(encode_scene(keys, _barriers(d, model, limits), 0.0).sdf)
    if not res:
        raise ValueError("no samples: every demonstration's motion is shorter than MIN_REMAINING")
    q_start, q_goal, goal = np.stack(qs_all), np.stack(qg_all), np.stack(goal_all)
    cond = condition_features(q_start, q_goal, goal)
    n_keys = 0 if keys is None else len(keys)
    return PathSamples(
        residual=np.stack(res).astype(np.float32),
        condition=cond.astype(np.float32),
        q_start=q_start,
        q_goal=q_goal,
        goal=goal.astype(np.float32),
        start_tcp=(cond[:, 24:27] * -1 + goal).astype(np.float32),
        episode=np.asarray(ep_all, dtype=np.int64),
        obstacles=np.stack(obstacles),
        mask=np.stack(masks),
        key_sdf=(np.stack(key_sdf) if keys is not None else np.zeros((len(demos), n_keys))).astype(np.float32),
        identity=identity,
    )


def samples_identity(
    identities: Sequence[str], support_points: int, keys: KeyConfigurations | None, stride: int
) -> str:
    """A short hash of what a :class:`PathSamples` is built from (the cache file's name)."""
    key_part = "none" if keys is None else hashlib.sha256(keys.q.tobytes()).hexdigest()[:12]
    text = "|".join([*identities, str(support_points), key_part, str(stride)])
    return hashlib.sha256(text.encode()).hexdigest()[:16]
