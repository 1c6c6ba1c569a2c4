r"""Statistics of episode outcomes: a binomial rate with its 95 % Wilson score interval.

The library's evaluation (:mod:`cadp_gym.evaluation`) reports its rates with these, and the
application's tools (the demonstration collector, the benchmarks) import them from here, without
the roll-out machinery.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

__all__ = ["Rate", "finite_or_none", "wilson_interval"]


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
        return {"k": self.k, "n": self.n, "rate": finite_or_none(self.value), "lo": lo, "hi": hi}

    def percent(self) -> str:
        """``"40.0 [16.8-68.7]"``: the rate and its interval in %; ``"-"`` for ``n = 0``."""
        if not self.n:
            return "-"
        lo, hi = self.interval
        return f"{100 * self.value:.1f} [{100 * lo:.1f}-{100 * hi:.1f}]"


def finite_or_none(x: float | None) -> float | None:
    """JSON has no NaN or infinity: those become ``null``."""
    return None if x is None or not math.isfinite(x) else float(x)
