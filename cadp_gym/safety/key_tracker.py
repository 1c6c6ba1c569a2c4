r"""The key configurations a shield tracks, and the critical ones of the scene it holds.

:class:`KeyTracker` keeps the key configurations :math:`\bar q^k` ``(K, 7)`` an agent handed on and,
each time the scene is encoded at them (:func:`~cadp_gym.safety.keyconfig.encode_scene`), the
``n_critical`` closest to an obstacle and the smallest signed distance. The shield's decisions do
not depend on them (every plan is checked against the whole scene); a controller that takes them
does (the ``"unified_smc"`` one).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cadp_gym.safety.barriers import Barriers
from cadp_gym.safety.keyconfig import encode_scene

__all__ = ["KeyTracker", "check_keys"]

FloatArray = NDArray[np.float64]


def check_keys(keys: ArrayLike | None, n_critical: int) -> FloatArray | None:
    """Validated key configurations: a copy ``(K, 7)``, or None.

    Raises:
        ValueError: keys not finite ``(K, 7)`` with ``K >= 1``, or ``n_critical`` not an int >= 1.
    """
    if isinstance(n_critical, bool) or not isinstance(n_critical, int) or n_critical < 1:
        raise ValueError(f"n_critical must be an int >= 1, got {n_critical!r}")
    if keys is None:
        return None
    q = np.asarray(keys, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 7 or len(q) == 0 or not np.all(np.isfinite(q)):
        raise ValueError(f"key configurations must be finite (K, 7) with K >= 1, got shape {q.shape}")
    return np.array(q, dtype=np.float64)


class KeyTracker:
    """Key configurations (none at first) and the critical ones of the last encoded scene."""

    def __init__(self) -> None:
        self.keys: FloatArray | None = None
        self.n_critical = 4
        self._critical: NDArray[np.intp] | None = None
        self._critical_sdf = float("nan")

    def set(self, keys: ArrayLike | None, n_critical: int = 4) -> None:
        """Track ``keys`` ``(K, 7)`` (None: none), the ``n_critical`` closest as critical; encode
        the scene at them with :meth:`encode` (raises as :func:`check_keys`)."""
        self.keys = check_keys(keys, n_critical)
        self.n_critical = n_critical

    def encode(self, barriers: Barriers | None, t: float) -> None:
        """Encode the scene of ``barriers`` at time ``t`` at the keys.

        Raises:
            ValueError: ``barriers`` is None while there are keys (without keys it may be).
        """
        if self.keys is None:
            self._critical, self._critical_sdf = None, float("nan")
            return
        if barriers is None:
            raise ValueError("KeyTracker.encode needs the scene's barriers to encode it at the keys")
        enc = encode_scene(self.keys, barriers, t, self.n_critical)
        self._critical = enc.critical
        self._critical_sdf = float(enc.sdf[enc.critical[0]])

    @property
    def critical(self) -> NDArray[np.intp] | None:
        """Indices of the critical key configurations, closest first (None without keys)."""
        return None if self._critical is None else self._critical.copy()

    @property
    def critical_sdf(self) -> float:
        """The smallest signed distance (m) of a key configuration in the scene (NaN without keys)."""
        return self._critical_sdf

    @property
    def critical_configurations(self) -> FloatArray | None:
        """The critical key configurations ``(n, 7)``, closest first (None without keys)."""
        if self.keys is None or self._critical is None:
            return None
        return self.keys[self._critical].copy()
