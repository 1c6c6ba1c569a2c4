r"""Training windows from demonstrations, and the key-configuration candidates they offer.

A demonstration (:class:`DemonstrationLike`) is a plan ``(L, 7)`` of joint positions a period
``dt`` = 0.1 s apart (``L >= 50``), with its scene, goal TCP ``(3,)``, seed and env id. Its
decision ``k`` (at time :math:`t_k = k\,dt`) gives one window:

.. math::
    c_k = [q_k,\ \dot q_k,\ g,\ e(t_k)] \;\longrightarrow\; \xi_k = (q_k, q_{k+1}, \dots, q_{k+H-1}),

with :math:`\dot q_k` the central difference of the plan (:func:`cadp_gym.safety.barriers.finite_differences`,
zero at ``k = 0``: demonstrations start at rest), :math:`e(t)` the key-configuration encoding of
the scene at :math:`t` (:func:`cadp_gym.safety.keyconfig.encode_scene`) and the target padded
with the last waypoint beyond the plan's end (the robot holds the goal).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from cadp_gym.envs.config import FR3EnvConfig
from cadp_gym.safety.barriers import Barriers, finite_differences
from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.keyconfig import KeyConfigurations, encode_scene
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel
from cadp_gym.scene import Scene
from policies.diffusion.config import DiffusionConfig
from policies.diffusion.processing import condition_vector

__all__ = [
    "DemonstrationLike",
    "TrainingWindows",
    "build_windows",
    "demonstration_limits",
    "fingerprint",
    "key_candidates",
]

FloatArray = NDArray[np.float64]


@runtime_checkable
class DemonstrationLike(Protocol):
    """What a demonstration offers (the Minari loader yields objects with these attributes)."""

    plan: NDArray[np.floating]  # (L, 7) joint positions at dt = 0.1 s, L >= 50
    scene: Scene
    goal: NDArray[np.floating]  # (3,) goal TCP position
    seed: int
    env_id: str


@dataclass(frozen=True, eq=False)
class TrainingWindows:
    """All windows of a dataset.

    Attributes:
        conditions: ``(W, D)`` raw (unnormalised) condition vectors.
        targets: ``(W, H, 7)`` target plans (joint positions, rad).
        demo: ``(W,)`` the demonstration of each window.
        decision: ``(W,)`` its decision index ``k`` (the window starts at time ``k dt``).
        scenes: the scene of each demonstration (``demo`` indexes it).
    """

    conditions: FloatArray
    targets: FloatArray
    demo: NDArray[np.intp]
    decision: NDArray[np.intp]
    scenes: tuple[Scene, ...]

    def __len__(self) -> int:
        return int(self.targets.shape[0])


def _check(demos: Sequence[DemonstrationLike], horizon: int) -> list[FloatArray]:
    if len(demos) == 0:
        raise ValueError("no demonstrations")
    plans = []
    for i, d in enumerate(demos):
        for attr in ("plan", "scene", "goal", "seed", "env_id"):
            if not hasattr(d, attr):
                raise TypeError(f"demonstration {i} has no attribute {attr!r} (see DemonstrationLike)")
        p = np.asarray(d.plan, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 7 or p.shape[0] < horizon or not np.all(np.isfinite(p)):
            raise ValueError(f"demonstration {i}: plan must be finite (L, 7) with L >= {horizon}, got {p.shape}")
        if not isinstance(d.scene, Scene):
            raise TypeError(f"demonstration {i}: scene must be a cadp_gym.scene.Scene, got {type(d.scene).__name__}")
        g = np.asarray(d.goal, dtype=np.float64).reshape(-1)
        if g.shape != (3,) or not np.all(np.isfinite(g)):
            raise ValueError(f"demonstration {i}: goal must be a finite (3,) position")
        plans.append(p)
    return plans


def fingerprint(demos: Sequence[DemonstrationLike]) -> str:
    """A content hash ``"sha256:<16 hex>"`` of the demonstrations (plans, goals, scenes, seeds,
    env ids): a dataset identity for data that has no name of its own."""
    h = hashlib.sha256()
    for d in demos:
        h.update(np.ascontiguousarray(np.asarray(d.plan, dtype=np.float64)).tobytes())
        h.update(np.ascontiguousarray(np.asarray(d.goal, dtype=np.float64)).tobytes())
        h.update(d.scene.to_json(sort_keys=True).encode())
        h.update(f"{d.seed}|{d.env_id}".encode())
    return "sha256:" + h.hexdigest()[:16]


def demonstration_limits(demos: Sequence[DemonstrationLike]) -> tuple[SafetyLimits, ...]:
    """The safety limits each demonstration was made and verified under, ``(N,)``.

    For a registered cadp_gym env id: the env's ``safety_limits`` after ``reset(seed=demo.seed)``
    (its ``delta_safe``, ``v_max``, ``a_max`` and the layout's speed zones: the narrow passage has
    ``delta_safe = 0`` and a 0.3 rad/s zone at the slot), used when that reset reproduces the
    demonstration's scene; otherwise the env config's margins without zones. Anything else
    (synthetic demonstrations): ``SafetyLimits()``. One env per id is made (about 0.3 s) and one
    reset per demonstration (about 5 ms).

    The CADP loss must judge a plan by these: judged by the default 5 cm margin, 95 % of the
    narrow-passage demonstration windows "violate" (their clearance in the slot is 0-1 cm), and
    the barrier terms then push the model off its own data.
    """
    import gymnasium as gym

    import cadp_gym  # noqa: F401  (registers the ids)

    envs: dict[str, Any] = {}
    out: list[SafetyLimits] = []
    for d in demos:
        spec = gym.registry.get(d.env_id)
        if spec is None or not str(spec.entry_point).startswith("cadp_gym."):
            out.append(SafetyLimits())
            continue
        if d.env_id not in envs:
            envs[d.env_id] = gym.make(d.env_id)
        u = envs[d.env_id].unwrapped
        u.reset(seed=int(d.seed))
        if u.scene.to_json(sort_keys=True) == d.scene.to_json(sort_keys=True):
            out.append(u.safety_limits)
        else:
            c = u.config
            out.append(SafetyLimits(delta_safe=c.delta_safe, v_max=c.v_max, a_max=c.a_max))
    for e in envs.values():
        e.close()
    return tuple(out)


def _barriers(scene: Scene, model: RobotModel, limits: SafetyLimits) -> Barriers:
    return Barriers(model, ObstacleField(scene), limits)


def key_candidates(
    demos: Sequence[DemonstrationLike],
    model: RobotModel | None = None,
    limits: SafetyLimits | None = None,
    stride: int = 1,
    dt: float = FR3EnvConfig().dt,
) -> tuple[FloatArray, FloatArray, NDArray[np.intp]]:
    """Candidates of :func:`cadp_gym.safety.keyconfig.select_key_configurations`: every
    ``stride``-th waypoint ``(M, 7)``, its SDF ``(M,)`` in its own scene at its own time
    (waypoint ``k`` at ``k dt``), and its demonstration ``(M,)``."""
    model = RobotModel.fr3() if model is None else model
    limits = SafetyLimits() if limits is None else limits
    plans = _check(demos, 1)
    qs, ds, idx = [], [], []
    for i, (d, p) in enumerate(zip(demos, plans, strict=True)):
        k = np.arange(0, p.shape[0], stride)
        value, _, _ = _barriers(d.scene, model, limits).sdf(p[k], k * dt)
        qs.append(p[k])
        ds.append(value)
        idx.append(np.full(k.size, i, dtype=np.intp))
    return np.concatenate(qs), np.concatenate(ds), np.concatenate(idx)


def _static(scene: Scene) -> bool:
    return all(not np.any(np.asarray(o.velocity)) and o.appear_time <= 0 for o in scene.obstacles)


def build_windows(
    demos: Sequence[DemonstrationLike],
    config: DiffusionConfig,
    keys: KeyConfigurations | None,
    model: RobotModel | None = None,
    limits: SafetyLimits | None = None,
    stride: int = 1,
) -> TrainingWindows:
    """Every ``stride``-th decision of every demonstration as a window (module docstring).

    ``keys`` is required when ``config.use_key_configurations`` (and must have
    ``config.n_key_configurations`` rows); it is ignored otherwise.
    """
    H = config.horizon
    plans = _check(demos, H)
    if config.use_key_configurations:
        if keys is None:
            raise ValueError("config.use_key_configurations needs the key configurations")
        if len(keys) != config.n_key_configurations:
            raise ValueError(
                f"{len(keys)} key configurations, config.n_key_configurations = {config.n_key_configurations}"
            )
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise ValueError(f"stride must be an int >= 1, got {stride!r}")
    model = RobotModel.fr3() if model is None else model
    limits = SafetyLimits() if limits is None else limits
    conds, targets, demo_idx, decisions = [], [], [], []
    for i, (d, p) in enumerate(zip(demos, plans, strict=True)):
        L = p.shape[0]
        qd, _ = finite_differences(p[None], config.dt, np.zeros((1, 7)))
        padded = np.concatenate([p, np.repeat(p[-1:], H - 1, axis=0)])  # (L + H - 1, 7)
        bar = _barriers(d.scene, model, limits) if config.use_key_configurations else None
        static = _static(d.scene)
        enc_static = encode_scene(keys, bar, 0.0).sdf if (bar is not None and keys is not None and static) else None
        for k in range(0, L, stride):
            enc = None
            if bar is not None and keys is not None:
                enc = enc_static if enc_static is not None else encode_scene(keys, bar, k * config.dt).sdf
            conds.append(condition_vector(p[k], qd[0, k], d.goal, enc, config.encoding_clip))
            targets.append(padded[k : k + H])
            demo_idx.append(i)
            decisions.append(k)
    return TrainingWindows(
        np.stack(conds),
        np.stack(targets),
        np.asarray(demo_idx, dtype=np.intp),
        np.asarray(decisions, dtype=np.intp),
        tuple(d.scene for d in demos),
    )
