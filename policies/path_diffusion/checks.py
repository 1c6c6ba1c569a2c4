"""The value checks the path diffusion configs validate their fields with (one home for the
agents', baselines' and PRESTO's ``__post_init__``)."""

from __future__ import annotations

import math

__all__ = ["is_int", "is_number"]


def is_int(v: object) -> bool:
    """``v`` is an ``int`` (a ``bool`` is not)."""
    return isinstance(v, int) and not isinstance(v, bool)


def is_number(v: object, lo: float | None = 0.0, strict: bool = False) -> bool:
    """``v`` is a finite ``int`` or ``float`` (not a ``bool``) and at least ``lo`` (above it with
    ``strict``; ``lo=None``: any finite value)."""
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        return False
    if lo is None:
        return True
    return v > lo if strict else v >= lo
