r"""What the shield assumes an obstacle does between two observations, and what an observation is worth.

The shield verifies every plan against a *model scene*: the observed obstacles, each posed and
moving as the model predicts, and each grown by how far the model says it may be from there
(:class:`~cadp_gym.safety.field.ObstacleField`'s reach: the obstacle swept by a ball of radius
:math:`\iota + \rho t`). Two models, chosen by :attr:`ObstacleModel.kind`:

* ``"constant_velocity"`` (the default, the scenarios' contract): an obstacle keeps the velocity it
  was observed with. An observation up to ``latency`` :math:`L` s old puts it anywhere on the
  segment its velocity covers in :math:`[0, L]`: it is placed at the segment's middle,
  :math:`p + v L / 2`, grown by :math:`|v| L / 2`.
* ``"bounded_speed"``: an obstacle may move in any direction at up to ``speed`` :math:`\bar v` (the
  speed-and-separation monitoring of ISO/TS 15066, which bounds a person's speed, 1.6 m/s walking,
  instead of predicting it). It is held at its observed pose and grown by :math:`\bar v (L + t)`:
  the set it can reach by time :math:`t` after the observation, whatever it does. An obstacle
  observed faster than :math:`\bar v` is grown at its observed speed. With ``moving_only``
  (default) only obstacles observed moving at least once in the episode are bounded, the others
  are static; otherwise every obstacle is.

Under both, ``noise`` (m) grows every obstacle by the observation's position error, and
``memory`` (s) keeps an obstacle that an observation no longer shows (a perception drop-out) for
that long after it was last seen: predicted from its last observation, and under
``"bounded_speed"`` grown for the time since.

What the shield then promises (:mod:`cadp_gym.safety.shield`): every executed motion is the head of
a verified plan that ends at rest, clear of the model scene while it moves. Under
``"constant_velocity"`` the rest is held clear for the shield's horizon, so nothing that moves as
observed comes into contact. Under ``"bounded_speed"`` a rest cannot be held clear of an obstacle
that may come at it: the plans are verified until they are at rest, so the arm moves only while it
is clear of everywhere an obstacle that keeps to the bound could be, and comes to rest before any
such obstacle can reach it. Where one can reach the arm whatever it does (it corners the arm, or
is faster than the arm can get away), the decision says so (``Decision.contact_unavoidable``) and
the arm brakes, or evades along the plan that stays clear longest: the obstacle may then run into
an arm at rest or moving away, never one moving towards it (measured:
``tests/safety/test_safety_obstacle_model.py``, ``docs/results.md``).

That promise needs the obstacle to be *seen* early enough. An obstacle that first shows up closer
than the arm needs to stop leaves no verified plan: ISO 13855 sizes the protective separation as
:math:`S = K T + C`, :math:`K` the approach speed, :math:`T` the time from the intrusion to the
machine at rest, :math:`C` a clearance. Here :math:`T` is :func:`protective_lead`: one decision
period (the obstacle appears between two observations) plus the longest stop at ``a_max`` from
the fastest joint speed the limits allow, :math:`\lVert\dot q\rVert_\infty \le
\lVert\dot q\rVert_2 \le v_{max}`. The env's ``appear_lead`` applies it to obstacles that appear
mid-episode (:class:`~cadp_gym.envs.config.FR3EnvConfig`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, get_args

import numpy as np
from numpy.typing import NDArray

from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.scene import Obstacle, Scene

__all__ = ["ModelScene", "ObstacleMemory", "ObstacleModel", "ObstacleModelKind", "protective_lead"]

FloatArray = NDArray[np.float64]
ObstacleModelKind = Literal["constant_velocity", "bounded_speed"]


@dataclass(frozen=True)
class ObstacleModel:
    """The shield's obstacle model (module docstring): ``kind``; ``speed`` (m/s), the bound of
    ``"bounded_speed"``; ``latency`` (s), how old an observation may be; ``noise`` (m), its
    position error; ``memory`` (s), how long an obstacle an observation no longer shows is kept;
    ``moving_only``, whether ``"bounded_speed"`` bounds only the obstacles observed moving."""

    kind: ObstacleModelKind = "constant_velocity"
    speed: float = 0.0
    latency: float = 0.0
    noise: float = 0.0
    memory: float = 0.0
    moving_only: bool = True

    def __post_init__(self) -> None:
        if self.kind not in get_args(ObstacleModelKind):
            raise ValueError(f"ObstacleModel.kind must be one of {get_args(ObstacleModelKind)}, got {self.kind!r}")
        for name in ("speed", "latency", "noise", "memory"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and v >= 0):
                raise ValueError(f"ObstacleModel.{name} must be a finite number >= 0, got {v!r}")
        if self.kind == "bounded_speed" and self.speed <= 0:
            raise ValueError("ObstacleModel: 'bounded_speed' needs speed > 0 (m/s)")

    @property
    def bounded(self) -> bool:
        """Whether obstacles are bounded in speed rather than predicted (``"bounded_speed"``)."""
        return self.kind == "bounded_speed"

    @property
    def trivial(self) -> bool:
        """The observed scene as it is: constant velocity, no latency, noise or memory."""
        return not self.bounded and self.latency == 0 and self.noise == 0 and self.memory == 0


@dataclass(frozen=True)
class ModelScene:
    """The scene the shield verifies against: obstacles posed and moving as modelled ``scene``,
    each grown by ``inflation + rate t`` (``(n,)`` each, m and m/s), ``t`` from the observation."""

    scene: Scene
    inflation: FloatArray
    rate: FloatArray

    @property
    def grown(self) -> bool:
        """Whether any obstacle is grown (a reach to give the verifier)."""
        return bool(np.any(self.inflation) or np.any(self.rate))


@dataclass
class ObstacleMemory:
    """The model's state over an episode: each named obstacle's last observation and when it was
    made, and which obstacles have been seen moving. :meth:`model_scene` turns an observation into
    the scene the shield verifies against."""

    model: ObstacleModel
    last: dict[str, tuple[Obstacle, float]] = field(default_factory=dict)
    moved: set[str] = field(default_factory=set)

    def reset(self) -> None:
        """Forget the episode (a new one starts)."""
        self.last.clear()
        self.moved.clear()

    def model_scene(self, observed: Scene, t: float) -> ModelScene:
        """The model scene of ``observed``, observed at env time ``t`` (its ``t = 0``): the observed
        obstacles and the remembered ones (``memory``), posed, moving and grown as the model says
        (module docstring). Obstacles are told apart by name (the observation codec names them by
        row)."""
        m = self.model
        for o in observed.obstacles:
            self.last[o.name] = (o, float(t))
            if any(o.velocity):
                self.moved.add(o.name)
        seen = {o.name for o in observed.obstacles}
        kept = [(o, 0.0) for o in observed.obstacles]
        for name, (o, t_seen) in list(self.last.items()):
            if name in seen:
                continue
            if float(t) - t_seen <= m.memory:
                kept.append((o, float(t) - t_seen))
            else:
                del self.last[name]
        obstacles, infl, rate = [], [], []
        for o, age in kept:
            v = np.asarray(o.velocity, dtype=np.float64)
            speed = float(np.linalg.norm(v))
            if m.bounded and (o.name in self.moved or not m.moving_only):
                bound = max(m.speed, speed)
                obstacles.append(_posed(o, o.pos, (0.0, 0.0, 0.0)))
                infl.append(m.noise + bound * (m.latency + age))
                rate.append(bound)
            else:
                obstacles.append(_posed(o, np.asarray(o.pos) + v * (age + m.latency / 2), o.velocity))
                infl.append(m.noise + speed * m.latency / 2)
                rate.append(0.0)
        scene = Scene(obstacles, observed.table_height)
        return ModelScene(scene, np.array(infl, dtype=np.float64), np.array(rate, dtype=np.float64))


def protective_lead(limits: SafetyLimits, dt: float) -> float:
    r"""The time :math:`T` (s) of the protective separation :math:`S = K T + C` (module docstring):
    ``dt`` (the decision period: an obstacle that appears is observed at most that late) plus
    :math:`v_{max} / a_{max}`, the longest stop of :func:`~cadp_gym.safety.segments.stop_segments`
    (each joint decelerated in proportion, the fastest at ``a_max``) from a joint speed inside
    ``limits``. 0.6 s with the paper's limits (1 rad/s, 2 rad/s^2) at 10 Hz."""
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"protective_lead: dt must be a finite number > 0, got {dt!r}")
    return float(dt + limits.v_max / limits.a_max)


def _posed(o: Obstacle, pos: object, velocity: object) -> Obstacle:
    """``o`` at ``pos`` moving at ``velocity`` (its shape, pose and name kept)."""
    return Obstacle(o.type, pos, o.size, o.quat, velocity, o.appear_time, o.name)  # type: ignore[arg-type]
