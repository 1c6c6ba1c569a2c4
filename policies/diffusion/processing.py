r"""Normalisation outside the network: min-max to ``[-1, 1]``, fitted on the training data.

A :class:`RangeNormalizer` maps each feature :math:`x_j` with fitted range
:math:`[l_j, u_j]` to

.. math::
    \hat x_j = 2 \frac{x_j - l_j}{s_j} - 1, \qquad s_j = \max(u_j - l_j, \epsilon),

and back by :math:`x_j = (\hat x_j + 1) s_j / 2 + l_j` (numpy and, differentiably, torch). A
constant feature (``u = l``) maps to ``-1`` and back exactly. :class:`DiffusionProcessor` holds
one for the trajectories (7 joints, pooled over the waypoints or per waypoint: see the class) and
one for the condition vector; it is saved with the checkpoint (:meth:`DiffusionProcessor.to_dict`).

The condition vector of a decision is ``[q (7), qd (7), g (3), g - p(q) (3), e (K)]`` with ``g``
the goal TCP position, :math:`p(q)` the TCP position at ``q`` (forward kinematics) and ``e`` the
key-configuration encoding clipped to ``encoding_clip`` (m) (:func:`condition_vector`). The
offset :math:`g - p(q)` is redundant in principle but is what the plan has to close; given
explicitly the network need not learn the FR3's forward kinematics from 1,000 demonstrations.

The plan frame (``DiffusionConfig.plan_frame``): ``"absolute"`` models the joint positions
:math:`q_{k+i}`; ``"relative"`` models :math:`q_{k+i} - q_k` (:func:`to_plan_frame`), so a
sampled plan starts at the robot's configuration up to the network's error at waypoint 0 (and
exactly with ``anchor_start``) instead of up to its error on the absolute position (0.1-0.2 rad
with the CPU network).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import Tensor

from cadp_gym.robot.kinematics import tcp_position

__all__ = [
    "DiffusionProcessor",
    "RangeNormalizer",
    "condition_vector",
    "from_plan_frame",
    "observation_of",
    "to_plan_frame",
]

FloatArray = NDArray[np.float64]
_EPS = 1e-6


def condition_vector(
    q: ArrayLike, qd: ArrayLike, goal: ArrayLike, encoding: ArrayLike | None, encoding_clip: float
) -> FloatArray:
    """``[q (7), qd (7), g (3), g - p(q) (3), min(e, clip) (K)]`` -> ``(20 + K,)`` (``encoding``
    ``None``: 20)."""
    qv = np.asarray(q, np.float64).reshape(7)
    g = np.asarray(goal, np.float64).reshape(3)
    parts = [qv, np.asarray(qd, np.float64).reshape(7), g, g - tcp_position(qv)]
    if encoding is not None:
        parts.append(np.minimum(np.asarray(encoding, np.float64).reshape(-1), encoding_clip))
    out = np.concatenate(parts)
    if not np.all(np.isfinite(out)):
        raise ValueError("condition vector has non-finite entries (q, qd, goal or the encoding)")
    return out


def to_plan_frame(plans: Any, q0: Any, frame: str) -> Any:
    """Plans ``(..., H, 7)`` (rad) in the model's frame: ``plans - q0[..., None, :]`` for
    ``"relative"`` (``q0`` ``(..., 7)``, the configuration at the decision), unchanged for
    ``"absolute"``. numpy or torch (differentiable)."""
    if frame == "absolute":
        return plans
    if frame != "relative":
        raise ValueError(f"unknown plan frame {frame!r}")
    return plans - q0[..., None, :]


def from_plan_frame(x: Any, q0: Any, frame: str, anchor: bool = False) -> Any:
    """Inverse of :func:`to_plan_frame`: model-frame plans ``(..., H, 7)`` back to joint positions.
    ``anchor`` (``DiffusionConfig.anchor_start``; relative frame only) first subtracts each plan's
    waypoint-0 offset (0 in every training target), so that the plan starts exactly at ``q0``.
    numpy or torch (differentiable)."""
    if frame == "absolute":
        return x
    if frame != "relative":
        raise ValueError(f"unknown plan frame {frame!r}")
    if anchor:
        x = x - x[..., :1, :]
    return x + q0[..., None, :]


def observation_of(condition: ArrayLike, with_keys: bool = True) -> dict[str, FloatArray | None]:
    """The inverse of :func:`condition_vector` for what :meth:`DiffusionPolicy.predict_action_chunk`
    reads: a raw condition ``(20 + K,)`` -> ``{"qpos", "qvel", "goal", "key_sdf"}`` (``key_sdf``
    ``None`` when ``with_keys`` is False)."""
    c = np.asarray(condition, np.float64).reshape(-1)
    if c.size < 20:
        raise ValueError(f"a condition vector has at least 20 entries, got {c.size}")
    return {"qpos": c[:7], "qvel": c[7:14], "goal": c[14:17], "key_sdf": c[20:] if with_keys else None}


@dataclass(frozen=True, eq=False)
class RangeNormalizer:
    """Per-feature min-max normalisation to ``[-1, 1]``: ``low``, ``high`` ``(F,)``."""

    low: FloatArray
    high: FloatArray

    def __post_init__(self) -> None:
        lo = np.array(self.low, dtype=np.float64).reshape(-1)
        hi = np.array(self.high, dtype=np.float64).reshape(-1)
        if lo.shape != hi.shape or lo.size == 0 or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError(f"RangeNormalizer needs finite low/high of one shape (F,), got {lo.shape}, {hi.shape}")
        if np.any(hi < lo):
            raise ValueError("RangeNormalizer: high < low")
        lo.setflags(write=False)
        hi.setflags(write=False)
        object.__setattr__(self, "low", lo)
        object.__setattr__(self, "high", hi)

    @classmethod
    def fit(cls, x: ArrayLike) -> RangeNormalizer:
        """Fit the range of ``x`` ``(..., F)`` over all leading axes."""
        a = np.asarray(x, dtype=np.float64)
        a = a.reshape(-1, a.shape[-1])
        if a.shape[0] == 0 or not np.all(np.isfinite(a)):
            raise ValueError("RangeNormalizer.fit needs a non-empty finite array")
        return cls(a.min(axis=0), a.max(axis=0))

    @property
    def dim(self) -> int:
        return int(self.low.size)

    @property
    def scale(self) -> FloatArray:
        """:math:`s = u - l`, or 2 where the range is below :math:`\\epsilon` ``(F,)``: a feature
        that was constant in training keeps its value ``-1`` and moves one for one away from it
        (a scale of :math:`\\epsilon` would turn a 1 cm change at test time into 20,000)."""
        r = self.high - self.low
        return np.where(r < _EPS, 2.0, r)

    def _check(self, shape: tuple[int, ...]) -> None:
        if not shape or shape[-1] != self.dim:
            raise ValueError(f"expected (..., {self.dim}) features, got shape {shape}")

    def normalize(self, x: ArrayLike) -> FloatArray:
        """``(..., F)`` -> ``(..., F)`` in ``[-1, 1]`` on the fitted range."""
        a = np.asarray(x, dtype=np.float64)
        self._check(a.shape)
        return 2.0 * (a - self.low) / self.scale - 1.0

    def unnormalize(self, x: ArrayLike) -> FloatArray:
        """Inverse of :meth:`normalize`."""
        a = np.asarray(x, dtype=np.float64)
        self._check(a.shape)
        return (a + 1.0) * 0.5 * self.scale + self.low

    def normalize_torch(self, x: Tensor) -> Tensor:
        """:meth:`normalize` in torch (differentiable, ``x``'s dtype and device)."""
        self._check(tuple(x.shape))
        lo, s = (torch.tensor(np.array(v), dtype=x.dtype, device=x.device) for v in (self.low, self.scale))
        return 2.0 * (x - lo) / s - 1.0

    def unnormalize_torch(self, x: Tensor) -> Tensor:
        """:meth:`unnormalize` in torch (differentiable)."""
        self._check(tuple(x.shape))
        lo, s = (torch.tensor(np.array(v), dtype=x.dtype, device=x.device) for v in (self.low, self.scale))
        return (x + 1.0) * 0.5 * s + lo

    def to_dict(self) -> dict[str, list[float]]:
        return {"low": self.low.tolist(), "high": self.high.tolist()}

    @classmethod
    def from_dict(cls, d: Any) -> RangeNormalizer:
        if not isinstance(d, dict) or "low" not in d or "high" not in d:
            raise ValueError("a RangeNormalizer record needs 'low' and 'high'")
        return cls(np.asarray(d["low"], dtype=np.float64), np.asarray(d["high"], dtype=np.float64))


@dataclass(frozen=True, eq=False)
class DiffusionProcessor:
    """The two normalisers of a policy: ``trajectory`` and ``condition`` (``D`` features).

    ``trajectory`` has 7 features (``"pooled"``: one range per joint over all waypoints) or
    ``7 H`` (``"per_waypoint"``: one range per joint and waypoint index). Per waypoint suits the
    relative plan frame, where the offsets grow from 0 at waypoint 0 to the whole motion at
    ``H - 1``: pooled, a normalised error of 0.05 is 0.1 rad at every waypoint (the range of the
    largest offsets); per waypoint it is 0.05 of what waypoint ``k`` can move. Use
    :meth:`normalize_plan` / :meth:`unnormalize_plan` for plans ``(..., H, 7)`` either way.
    """

    trajectory: RangeNormalizer
    condition: RangeNormalizer

    @classmethod
    def fit(cls, targets: ArrayLike, conditions: ArrayLike, per_waypoint: bool = False) -> DiffusionProcessor:
        """Fit on the training windows: ``targets`` ``(W, H, 7)``, ``conditions`` ``(W, D)``."""
        t = np.asarray(targets, dtype=np.float64)
        if t.ndim != 3 or t.shape[-1] != 7:
            raise ValueError(f"targets must be (W, H, 7), got shape {t.shape}")
        traj = RangeNormalizer.fit(t.reshape(t.shape[0], -1) if per_waypoint else t)
        return cls(traj, RangeNormalizer.fit(conditions))

    @property
    def per_waypoint(self) -> bool:
        """Whether the trajectory ranges are per waypoint index (``7 H`` features)."""
        return self.trajectory.dim != 7

    def _flat(self, shape: tuple[int, ...]) -> tuple[int, ...]:
        if len(shape) < 2 or shape[-1] != 7:
            raise ValueError(f"plans must be (..., H, 7), got shape {shape}")
        if not self.per_waypoint:
            return shape
        if shape[-2] * 7 != self.trajectory.dim:
            raise ValueError(f"plans must have {self.trajectory.dim // 7} waypoints, got shape {shape}")
        return (*shape[:-2], shape[-2] * 7)

    def normalize_plan(self, x: ArrayLike) -> FloatArray:
        """Plans ``(..., H, 7)`` (model frame, rad) -> normalised ``(..., H, 7)``."""
        a = np.asarray(x, dtype=np.float64)
        return self.trajectory.normalize(a.reshape(self._flat(a.shape))).reshape(a.shape)

    def unnormalize_plan(self, x: ArrayLike) -> FloatArray:
        """Inverse of :meth:`normalize_plan`."""
        a = np.asarray(x, dtype=np.float64)
        return self.trajectory.unnormalize(a.reshape(self._flat(a.shape))).reshape(a.shape)

    def unnormalize_plan_torch(self, x: Tensor) -> Tensor:
        """:meth:`unnormalize_plan` in torch (differentiable)."""
        shape = tuple(x.shape)
        return self.trajectory.unnormalize_torch(x.reshape(self._flat(shape))).reshape(shape)

    def to_dict(self) -> dict[str, Any]:
        return {"trajectory": self.trajectory.to_dict(), "condition": self.condition.to_dict()}

    @classmethod
    def from_dict(cls, d: Any) -> DiffusionProcessor:
        if not isinstance(d, dict):
            raise ValueError("a DiffusionProcessor record must be a dict")
        return cls(RangeNormalizer.from_dict(d.get("trajectory")), RangeNormalizer.from_dict(d.get("condition")))
