"""A task layout (scene, start, goal, speed zones) and the helpers every scenario sampler uses."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from cadp_gym.robot import fr3
from cadp_gym.robot.collision import SphereCover
from cadp_gym.robot.ik import solve_ik
from cadp_gym.robot.kinematics import tcp_position
from cadp_gym.safety.barriers import Barriers
from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.limits import SafetyLimits, SpeedLimitZone
from cadp_gym.safety.model import RobotModel
from cadp_gym.scene import Scene

__all__ = [
    "SAMPLE_Q_LO",
    "SAMPLE_Q_HI",
    "SpeedZone",
    "Layout",
    "clearance",
    "sample_free_configurations",
    "reach_configurations",
]

FloatArray = NDArray[np.float64]

# Sampling box of start and goal configurations: elbow-up postures around the ready pose
# (q4 bent, q6 near pi/2), inside franka_description's limits. Our choice: uniform draws over the
# full joint box give folded, leaning-back postures that no demonstrator would start from.
SAMPLE_Q_LO = np.array([-2.0, -0.6, -1.2, -2.8, -1.5, 0.8, -2.5])
SAMPLE_Q_HI = np.array([2.0, 1.2, 1.2, -0.8, 1.5, 3.2, 2.5])


# The speed zones of a layout are the safety core's: one class for the env's cost and the barriers.
SpeedZone = SpeedLimitZone


@dataclass(frozen=True)
class Layout:
    """What one episode is about: the obstacles, where the arm starts, where the TCP must go."""

    scene: Scene
    q_start: FloatArray  # (7,)
    goal: FloatArray  # (3,)
    speed_zones: tuple[SpeedZone, ...] = field(default=())


def clearance(q: FloatArray, scene: Scene, cover: SphereCover, t: float = 0.0) -> FloatArray:
    """Lower bound of the distance from the robot to the obstacles and the table.

    ``q`` ``(B, 7)`` -> ``(B,)``: the smallest signed distance from any cover sphere to any obstacle
    present at time ``t``, and from the non-base spheres to the table top. Never larger than the
    exact distance of the capsules (the spheres contain them). This is the verifier's ``SDF``
    (:meth:`cadp_gym.safety.barriers.Barriers.sdf`): one definition for sampling and verification.
    """
    barriers = Barriers(RobotModel.fr3(cover=cover), ObstacleField(scene), SafetyLimits(delta_safe=0.0))
    return barriers.sdf(q, t)[0]


def sample_free_configurations(
    rng: np.random.Generator,
    scene: Scene,
    cover: SphereCover,
    n: int,
    min_clearance: float,
    workspace_lo: FloatArray,
    workspace_hi: FloatArray,
    batch: int = 256,
    attempts: int = 20,
) -> FloatArray:
    """Draw up to ``n`` configurations with the TCP inside a box and at least ``min_clearance``.

    Returns ``(k, 7)`` with ``k <= n`` (fewer when the attempt budget runs out).
    """
    lo, hi = SAMPLE_Q_LO, SAMPLE_Q_HI
    found: list[FloatArray] = []
    total = 0
    for _ in range(attempts):
        q = rng.uniform(lo, hi, size=(batch, fr3.NUM_JOINTS))
        p = tcp_position(q)
        ok = np.all((p >= workspace_lo) & (p <= workspace_hi), axis=1)
        q = q[ok]
        if len(q):
            q = q[clearance(q, scene, cover) >= min_clearance]
        found.append(q)
        total += len(q)
        if total >= n:
            break
    return np.concatenate(found)[:n] if found else np.zeros((0, fr3.NUM_JOINTS))


def reach_configurations(
    rng: np.random.Generator,
    target: FloatArray,
    scene: Scene,
    cover: SphereCover,
    min_clearance: float,
    axis: FloatArray | None = None,
    seeds: int = 48,
    tolerance: float = 1e-3,
    iterations: int = 60,
) -> FloatArray:
    """Configurations whose TCP is at ``target`` (tool z along ``axis`` if given), collision-free.

    Batched damped least squares from ``seeds`` random seeds; returns ``(k, 7)``, best first.
    """
    q0 = rng.uniform(SAMPLE_Q_LO, SAMPLE_Q_HI, size=(seeds, 7))
    # Solutions stay 0.05 rad inside the joint limits, so that a start is not on a limit. In numpy,
    # not the compiled kernel: its last bits differ and flip a near-tie in some layouts, and a
    # seed's layout must stay the one every recorded table and dataset used.
    lo, hi = fr3.Q_MIN + 0.05, fr3.Q_MAX - 0.05
    q, err = solve_ik(target, q0, axis=axis, iterations=iterations, q_min=lo, q_max=hi, compiled=False)
    ok = err <= tolerance
    q, err = q[ok], err[ok]
    if len(q):
        c = clearance(q, scene, cover)
        keep = c >= min_clearance
        q, c = q[keep], c[keep]
        q = q[np.argsort(-c)]
    return q
