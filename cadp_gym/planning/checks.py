"""The value checks the planning configs (and the expert's, which extends them) validate with."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["finite_number"]


def finite_number(v: object) -> bool:
    """``v`` is a finite real number (a numpy scalar too), not a ``bool``."""
    if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating):
        return False
    return math.isfinite(float(v))
