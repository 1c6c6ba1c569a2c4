r"""Stand-in demonstration sets until the Minari datasets exist: synthetic and expert-planner ones.

* :func:`synthetic_demonstrations`: minimum-jerk joint-space motions
  :math:`q(s) = q_0 + (q_1 - q_0)(10 s^3 - 15 s^4 + 6 s^5)` from the home posture's
  neighbourhood, held at the end, in a scene of spheres placed near the motion (each kept only
  if the sphere-cover SDF along the whole plan stays :math:`\ge \delta_{safe}`). Fast (ms per
  demonstration): for tests and quick experiments.
* :func:`planner_demonstrations`: the expert planner
  (:func:`policies.expert.planner.plan_problem`) on layouts of a registered env's resets
  (seconds per demonstration); failures are skipped.

Both return :class:`Demonstration` objects (the :class:`~policies.diffusion.data.DemonstrationLike`
attributes), deterministic for a seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cadp_gym.envs.config import FR3EnvConfig
from cadp_gym.robot import fr3
from cadp_gym.robot.kinematics import tcp_position
from cadp_gym.safety.barriers import Barriers
from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel
from cadp_gym.scene import Obstacle, Scene

__all__ = ["Demonstration", "planner_demonstrations", "synthetic_demonstrations"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Demonstration:
    """One demonstration: ``plan`` ``(L, 7)`` at 0.1 s, its ``scene``, ``goal`` TCP ``(3,)``,
    the ``seed`` that made it and the ``env_id`` (or a synthetic tag)."""

    plan: FloatArray
    scene: Scene
    goal: FloatArray
    seed: int
    env_id: str


def _min_jerk(q0: FloatArray, q1: FloatArray, n_move: int, length: int) -> FloatArray:
    s = np.clip(np.arange(length) / n_move, 0.0, 1.0)[:, None]
    return q0 + (q1 - q0) * (10 * s**3 - 15 * s**4 + 6 * s**5)


def synthetic_demonstrations(
    n: int,
    seed: int = 0,
    length: int = 60,
    n_obstacles: int = 3,
    v_peak: float = 0.8,
    dt: float = FR3EnvConfig().dt,
    model: RobotModel | None = None,
    limits: SafetyLimits | None = None,
) -> list[Demonstration]:
    """``n`` synthetic demonstrations of ``length`` waypoints (module docstring). The peak joint
    speed (norm) is at most ``v_peak`` rad/s (minimum jerk peaks at 1.875 times the mean)."""
    if n < 1 or length < 2:
        raise ValueError(f"need n >= 1 and length >= 2, got n={n}, length={length}")
    model = RobotModel.fr3() if model is None else model
    limits = SafetyLimits() if limits is None else limits
    rng = np.random.default_rng(seed)
    out: list[Demonstration] = []
    span = np.array([0.9, 0.5, 0.6, 0.5, 0.6, 0.5, 0.8])
    for i in range(n):
        q0 = fr3.Q_HOME + rng.uniform(-span, span)
        q1 = fr3.Q_HOME + rng.uniform(-span, span)
        dist = float(np.linalg.norm(q1 - q0))
        n_move = int(np.clip(np.ceil(1.875 * dist / (v_peak * dt)), 2, length - 1))
        q1 = q0 + (q1 - q0) * min(1.0, v_peak * dt * n_move / (1.875 * max(dist, 1e-9)))
        plan = _min_jerk(q0, q1, n_move, length)
        tcp = tcp_position(plan)  # (L, 3)
        obstacles: list[Obstacle] = []
        for j in range(n_obstacles):
            for _ in range(20):
                r = float(rng.uniform(0.04, 0.08))
                d = rng.normal(size=3)
                d /= np.linalg.norm(d)
                c = tcp[rng.integers(length)] + d * (r + rng.uniform(0.08, 0.25))
                cand = Obstacle("sphere", c, [r, 0, 0], name=f"s{j}")
                scene = Scene([*obstacles, cand], table_height=0.0)
                sdf, _, _ = Barriers(model, ObstacleField(scene), limits).sdf(plan)
                if float(sdf.min()) >= limits.delta_safe:
                    obstacles.append(cand)
                    break
        scene = Scene(obstacles, table_height=0.0)
        if float(Barriers(model, ObstacleField(scene), limits).sdf(plan)[0].min()) < limits.delta_safe:
            scene = Scene([], table_height=None)  # the motion itself touches the table: drop it
        out.append(Demonstration(plan, scene, tcp[-1].copy(), seed * 1_000_003 + i, "synthetic-minjerk"))
    return out


def planner_demonstrations(
    n: int, seed: int = 0, env_id: str = "CADP-Cluttered-v0", max_tries: int | None = None
) -> list[Demonstration]:
    """Up to ``n`` expert-planner demonstrations on ``env_id``'s layouts of resets with seeds
    ``seed, seed + 1, ...`` (at most ``max_tries`` = ``3 n`` resets)."""
    import gymnasium as gym

    import cadp_gym  # noqa: F401  (registers the ids)
    from policies.expert.planner import plan_problem

    env = gym.make(env_id)
    out: list[Demonstration] = []
    try:
        for s in range(seed, seed + (3 * n if max_tries is None else max_tries)):
            if len(out) >= n:
                break
            env.reset(seed=s)
            u = env.unwrapped
            lay = u.layout  # type: ignore[attr-defined]
            res = plan_problem(lay.scene, u.safety_limits, lay.q_start, lay.goal, rng=s)  # type: ignore[attr-defined]
            if res.success and res.plan is not None:
                out.append(Demonstration(np.array(res.plan), lay.scene, np.array(lay.goal), s, env_id))
    finally:
        env.close()
    return out
