r"""Perception faults: the obstacle rows of an observation noisy, missing or late.

The env's observation shows each obstacle where it is (:func:`~cadp_gym.scene.observation.obstacle_rows`).
Real perception does not. :class:`PerceptionFaults` turns the true rows into observed ones, from
the env's seeded generator, so that a user can run any agent under them:

* ``noise`` (m): each observed position moved by an error drawn uniformly in the ball of that
  radius (a bounded error: a shield that grows every obstacle by ``noise`` covers it);
* ``dropout``: each present obstacle missing from an observation (its mask 0, its row zeros)
  with that probability, independently;
* ``latency`` (decisions): the rows are those of ``latency`` decisions ago (at reset, the
  oldest there are), positions, velocities and presence alike.

Only the obstacle rows change: the joints, the goal and every judgement of the episode (collisions,
limits, success) stay true.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cadp_gym.scene.observation import ROW_POSITION

__all__ = ["ObservedRows", "PerceptionFaults"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PerceptionFaults:
    """The observation's obstacle faults (module docstring)."""

    noise: float = 0.0
    dropout: float = 0.0
    latency: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.noise, bool) or not (math.isfinite(float(self.noise)) and self.noise >= 0):
            raise ValueError(f"PerceptionFaults.noise must be a finite number >= 0 (m), got {self.noise!r}")
        if not 0 <= float(self.dropout) < 1:
            raise ValueError(f"PerceptionFaults.dropout must lie in [0, 1), got {self.dropout!r}")
        if isinstance(self.latency, bool) or not isinstance(self.latency, int) or self.latency < 0:
            raise ValueError(f"PerceptionFaults.latency must be an int >= 0 (decisions), got {self.latency!r}")

    @property
    def active(self) -> bool:
        """Whether any fault is on."""
        return bool(self.noise or self.dropout or self.latency)


class ObservedRows:
    """The rows an env shows, faulted by ``faults`` (from ``rng``): push the true rows of each
    decision (:meth:`observe`), in order from reset (:meth:`reset`)."""

    def __init__(self, faults: PerceptionFaults) -> None:
        self.faults = faults
        self._past: deque[tuple[FloatArray, NDArray[np.int8]]] = deque(maxlen=faults.latency + 1)

    def reset(self) -> None:
        """A new episode: no rows seen."""
        self._past.clear()

    def observe(
        self, rows: FloatArray, mask: NDArray[np.int8], rng: np.random.Generator
    ) -> tuple[FloatArray, NDArray[np.int8]]:
        """The observed ``(rows, mask)`` of this decision from its true ones ``(n, 17)``, ``(n,)``."""
        f = self.faults
        self._past.append((np.array(rows, copy=True), np.array(mask, copy=True)))
        r: FloatArray = np.array(self._past[0][0], copy=True)  # latency decisions ago (or the oldest)
        m: NDArray[np.int8] = np.array(self._past[0][1], copy=True)
        present = np.flatnonzero(m)
        if f.noise and present.size:
            d = rng.normal(size=(present.size, 3))
            d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
            d *= f.noise * rng.uniform(size=(present.size, 1)) ** (1.0 / 3.0)  # uniform in the ball
            r[present, ROW_POSITION] += d
        if f.dropout and present.size:
            gone = present[rng.uniform(size=present.size) < f.dropout]
            r[gone] = 0.0
            m[gone] = 0
        return r, m
