"""The port through which a safety wrapper drives an env: what a cadp_gym FR3 env offers it.

:class:`SafetyPort` is a :class:`typing.Protocol`; :class:`~cadp_gym.envs.fr3_env.FR3Env`
implements it. :func:`check_port` is what a wrapper calls in its ``__init__``: a plain Gymnasium
env that lacks a member raises a ``TypeError`` that names what is missing. The members are looked
up statically (:func:`inspect.getattr_static`), so an env that has not been reset yet, whose
properties raise until then, still passes.
"""

from __future__ import annotations

import inspect
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from cadp_gym.envs.config import FR3EnvConfig
    from cadp_gym.safety.control import Controller
    from cadp_gym.safety.limits import SafetyLimits

__all__ = ["PORT_MEMBERS", "SafetyPort", "check_port"]

FloatArray = NDArray[np.float64]


class SafetyPort(Protocol):
    """What a safety wrapper reads from and does to the env it wraps (``env.unwrapped``)."""

    config: FR3EnvConfig  # the rates, the action mode, the sphere margin
    controller: Controller | None  # called at every control tick instead of the built-in computed torque

    @property
    def reference_state(self) -> tuple[FloatArray, FloatArray]:
        """The reference's position and velocity ``(7,)`` each, where the next segment starts."""
        ...

    @property
    def safety_limits(self) -> SafetyLimits:
        """The limits the env judges its constraints by (set at reset)."""
        ...

    @property
    def time(self) -> float:
        """Episode time (s)."""
        ...

    @property
    def table_height(self) -> float | None:
        """The table top's height (m), part of the fixed geometry the observation does not show."""
        ...

    def override_segment(self, q1: FloatArray, v1: FloatArray) -> None:
        """Make the next step follow the segment to ``(q1, v1)`` instead of the action's."""
        ...

    def reanchor_reference(self, q: FloatArray) -> None:
        """Put the reference at rest at ``q`` (the next segment starts there)."""
        ...


PORT_MEMBERS: tuple[str, ...] = (
    *SafetyPort.__annotations__,
    *(n for n in vars(SafetyPort) if not n.startswith("_")),
)


def check_port(env: Any, who: str) -> SafetyPort:
    """``env`` as a :class:`SafetyPort`.

    Args:
        env: the unwrapped env.
        who: the wrapper's name, for the message.

    Raises:
        TypeError: ``env`` lacks members of the port (all of them named).
    """
    missing = []
    for name in PORT_MEMBERS:
        try:
            inspect.getattr_static(env, name)
        except AttributeError:
            missing.append(name)
    if missing:
        raise TypeError(
            f"{who} needs a cadp_gym FR3 env (the SafetyPort of cadp_gym.wrappers.port); "
            f"{type(env).__name__} lacks {', '.join(repr(m) for m in missing)}"
        )
    return env
