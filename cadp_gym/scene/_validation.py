r"""Checks and conversions shared by :mod:`cadp_gym.scene.primitives`, plus quaternion maths.

The checkers turn user input (lists, tuples, numpy arrays, Python or numpy numbers) into plain
tuples of ``float`` and raise the given error class, with a message naming the field and what
was expected, on anything else. Booleans and strings are refused even though numpy would
happily convert them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from numbers import Real

import numpy as np
from numpy.typing import NDArray

__all__ = ["check_keys", "check_real", "check_vector", "quat_normalize", "quat_to_matrix"]

#: A quaternion whose norm is within this of 1 is left as is, which makes normalisation
#: idempotent (normalising twice gives bit-identical tuples, so serialisation round-trips).
_UNIT_TOL = 1e-13


def _is_real(x: object) -> bool:
    return isinstance(x, Real) and not isinstance(x, (bool, np.bool_))


def check_real(value: object, what: str, error: type[ValueError]) -> float:
    """Return ``value`` as a finite ``float`` or raise ``error`` naming ``what``."""
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value.item()
    if not _is_real(value):
        raise error(f"{what} must be a real number, got {value!r} ({type(value).__name__})")
    out = float(value)  # type: ignore[arg-type]
    if not math.isfinite(out):
        raise error(f"{what} must be finite, got {out!r}")
    return out


def check_vector(value: object, n: int, what: str, error: type[ValueError]) -> tuple[float, ...]:
    """Return ``value`` as a tuple of ``n`` finite floats or raise ``error`` naming ``what``.

    Accepts any non-string sequence or a 1-D numeric numpy array of length ``n``.
    """
    if isinstance(value, np.ndarray):
        if value.shape != (n,) or value.dtype.kind not in "iuf":
            raise error(f"{what} must be {n} real numbers, got an array of shape {value.shape} and dtype {value.dtype}")
        items: Sequence[object] = value.tolist()
        if value.dtype.kind == "f" and bool(np.isfinite(value).all()):  # floats already: as check_real makes them
            return tuple(items)  # type: ignore[arg-type]
    elif isinstance(value, Sequence) and not isinstance(value, (str, bytes)):
        items = value
    else:
        raise error(f"{what} must be a sequence of {n} real numbers, got {value!r}")
    if len(items) != n:
        raise error(f"{what} must have {n} entries, got {len(items)}: {value!r}")
    return tuple(check_real(x, f"{what}[{i}]", error) for i, x in enumerate(items))


def check_keys(
    d: object,
    required: frozenset[str],
    optional: frozenset[str],
    what: str,
    error: type[ValueError],
) -> Mapping[str, object]:
    """Return ``d`` if it is a mapping with all ``required`` keys and no others but ``optional``."""
    if not isinstance(d, Mapping):
        raise error(f"{what} must be a mapping, got {type(d).__name__}: {d!r}")
    keys = set(d)
    if missing := required - keys:
        raise error(
            f"{what} is missing key(s) {sorted(missing)}; required: {sorted(required)}, optional: {sorted(optional)}"
        )
    if unknown := keys - required - optional:
        raise error(f"{what} has unknown key(s) {sorted(map(str, unknown))}; allowed: {sorted(required | optional)}")
    return d


def quat_normalize(q: tuple[float, ...], what: str, error: type[ValueError]) -> tuple[float, float, float, float]:
    """Normalise a quaternion ``(w, x, y, z)``; refuse a zero (or overflowing) norm."""
    norm = math.sqrt(math.fsum(c * c for c in q))
    if not (norm > 0.0 and math.isfinite(norm)):
        raise error(f"{what} must be a nonzero quaternion (w, x, y, z), got {q!r}")
    if abs(norm - 1.0) > _UNIT_TOL:
        q = tuple(c / norm for c in q)
    w, x, y, z = q
    return (w, x, y, z)


def quat_to_matrix(q: Sequence[float]) -> NDArray[np.float64]:
    r"""Rotation matrix (3, 3) of the quaternion :math:`q = (w, x, y, z)` (MuJoCo convention).

    With :math:`s = 2 / \lVert q \rVert^2` (so a slightly non-unit ``q`` still gives a rotation),

    .. math::
        R = \begin{pmatrix}
        1 - s(y^2 + z^2) & s(xy - wz) & s(xz + wy) \\
        s(xy + wz) & 1 - s(x^2 + z^2) & s(yz - wx) \\
        s(xz - wy) & s(yz + wx) & 1 - s(x^2 + y^2)
        \end{pmatrix}.

    The columns of ``R`` are the body's local axes expressed in world coordinates.
    """
    w, x, y, z = (float(c) for c in q)
    s = 2.0 / (w * w + x * x + y * y + z * z)
    return np.array(
        [
            [1.0 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)],
            [s * (x * y + w * z), 1.0 - s * (x * x + z * z), s * (y * z - w * x)],
            [s * (x * z - w * y), s * (y * z + w * x), 1.0 - s * (x * x + y * y)],
        ]
    )
