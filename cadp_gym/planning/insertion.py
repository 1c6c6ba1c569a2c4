r"""Goals inside an opening: the approach corridor and the straight Cartesian insertion.

A goal TCP :math:`p^*` whose point clearance :math:`c(p^*) = \min(\min_o \mathrm{sd}_o(p^*),\
z - z_{table})` is small sits in an opening (a slot, a shelf, a gap between obstacles). Random
joint-space search rarely threads the whole arm into it, and its paths wander inside the opening,
where speed zones make every radian slow. The standard remedy, built here from public scene data
only:

1. :func:`approach_corridor`: the direction :math:`d` (unit, ``(3,)``) from the goal back out to
   free space. Candidate rays :math:`p^* + s\,d`, :math:`s \in [0, L_{max}]`, in the half-space
   :math:`d \cdot (p_{from} - p^*) \ge 0` (towards where the tool comes from) are scored by the
   repulsive potential along the ray up to its exit :math:`s_e(d)` (the first :math:`s` with
   :math:`c \ge c_{free}`),

   .. math::
       J(d) = \sum_{s_k \le s_e(d)} \sum_o \exp\!\big(-\mathrm{sd}_o(p^* + s_k d) / \sigma\big),

   among the rays whose bottleneck :math:`\min_{s \le s_e} c` admits the tool
   (:math:`\ge r_{tool}`); the minimiser of :math:`J` runs down the middle of the opening (a
   symmetric slot balances its walls), found on a Fibonacci sphere and refined by a pattern
   search. The pre-insertion point is :math:`p^* + s_e d`. Directions tilted from it by a few
   degrees are further candidates: a corridor leaves room for a tilt, and the arm's reach may
   need one (the FR3 reaching through a slot near its base does better from slightly above).
2. :func:`insertion_paths`: IK continuation along the segment from the goal out to the
   pre-insertion point, the tool axis kept at :math:`-d` (pointing into the opening) as far as
   the joint limits allow: steps of ``step`` m, each a few iterations of weighted damped least
   squares seeded by the previous solution,

   .. math::
       \Delta q = J_w^\top (J_w J_w^\top + \lambda^2 I)^{-1} e_w, \qquad
       J_w = \begin{bmatrix} J_p \\ w J_z \end{bmatrix}, \quad
       e_w = \begin{bmatrix} p_i - p(q) \\ w (-d - z(q)) \end{bmatrix},

   with the columns of joints at a limit and pushed further out removed (so the others take over)
   and :math:`q` clipped to the box. The small axis weight ``axis_weight`` makes the TCP position
   the priority: the tool tilts only where a joint limit forces it (the FR3 reaching through a
   slot close to its base folds its elbow to the limit), and every waypoint is collision-checked.
   Seeding by the previous solution keeps the roll about the axis, which the task leaves free,
   nearly constant. A candidate is kept while the TCP error stays below ``tolerance``, no joint
   moves more than ``max_joint_step`` per step and every configuration is valid. Batched over
   several goal configurations; the survivors' paths run from the pre-insertion configuration to
   the goal configuration.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cadp_gym.robot import fr3
from cadp_gym.robot._jit import dls
from cadp_gym.robot.kinematics import cross, link_frames
from cadp_gym.scene import Scene

__all__ = ["Corridor", "approach_corridor", "fibonacci_sphere", "insertion_paths", "point_clearance", "track_point"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Corridor:
    """The way out of an opening.

    Attributes:
        direction: ``(3,)`` unit vector from the goal towards free space (the tool axis during the
            insertion is its opposite).
        length: distance (m) from the goal to the pre-insertion point, ``goal + length * direction``.
        bottleneck: smallest point clearance (m) along the corridor.
    """

    direction: FloatArray
    length: float
    bottleneck: float


def _point(value: object, name: str) -> FloatArray:
    """A finite ``(3,)`` vector, or ``ValueError`` naming ``name``."""
    p = np.asarray(value, dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be a finite (3,) vector, got {value!r}")
    return p


def point_clearance(scene: Scene, points: FloatArray, t: float = 0.0) -> FloatArray:
    """Distance of points ``(..., 3)`` to the nearest obstacle present at ``t`` or the table: ``(...)``."""
    p = np.asarray(points, dtype=np.float64)
    c = scene.table_distance(p)
    if scene.obstacles:
        c = np.minimum(c, scene.signed_distances(p, t).min(axis=-1))
    return c


def fibonacci_sphere(n: int) -> FloatArray:
    """``n`` nearly uniform unit vectors ``(n, 3)`` (the golden-angle spiral)."""
    if n < 1:
        raise ValueError(f"fibonacci_sphere needs n >= 1, got {n}")
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(1.0 - z * z)
    phi = math.pi * (3.0 - math.sqrt(5.0)) * k
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _score(
    scene: Scene, goal: FloatArray, dirs: FloatArray, s: FloatArray, free: float, tool: float, sigma: float, t: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Per direction ``(N, 3)``: potential ``J`` (``inf`` if infeasible), exit length, bottleneck."""
    pts = goal + s[None, :, None] * dirs[:, None, :]  # (N, S, 3)
    per = scene.signed_distances(pts, t) if scene.obstacles else np.full((*pts.shape[:2], 0), np.inf)
    table = scene.table_distance(pts)
    c = np.minimum(per.min(axis=-1) if per.shape[-1] else np.inf, table)  # (N, S)
    out = c >= free
    exits = out.any(axis=1)
    first = np.where(exits, np.argmax(out, axis=1), len(s) - 1)  # (N,)
    inside = np.arange(len(s))[None, :] <= first[:, None]  # (N, S)
    bottleneck = np.where(inside, c, np.inf).min(axis=1)
    pot = np.exp(-np.clip(per, 0.0, None) / sigma).sum(axis=-1) + np.exp(-np.clip(table, 0.0, None) / sigma)
    J = np.where(inside, pot, 0.0).sum(axis=1)
    J = np.where(exits & (bottleneck >= tool), J, np.inf)
    return J, s[first], bottleneck


def approach_corridor(
    scene: Scene,
    goal: FloatArray,
    toward: FloatArray,
    t: float = 0.0,
    free_clearance: float = 0.12,
    tool_radius: float = 0.04,
    max_length: float = 0.4,
    step: float = 0.005,
    sigma: float = 0.03,
    n_directions: int = 600,
    tilts: tuple[float, ...] = (),
    n_ring: int = 8,
) -> list[Corridor]:
    """The corridors out of the opening around ``goal`` ``(3,)`` on the side of ``toward``
    ``(3,)`` (see the module docstring), best first: the minimiser of :math:`J`, then for each
    angle of ``tilts`` (degrees) the feasible directions at that angle from it (``n_ring``
    azimuths, by :math:`J`). Empty when no ray within ``max_length`` reaches a point of clearance
    ``free_clearance`` with a bottleneck of at least ``tool_radius``."""
    goal = _point(goal, "goal")
    side = _point(toward, "toward") - goal
    if not (free_clearance > 0 and max_length > 0 and step > 0 and sigma > 0 and n_ring >= 1):
        raise ValueError("approach_corridor needs free_clearance, max_length, step, sigma > 0 and n_ring >= 1")
    if not all(0 < a < 90 for a in tilts):
        raise ValueError(f"approach_corridor: tilts must lie in (0, 90) degrees, got {tilts!r}")
    s = np.arange(0.0, max_length + step / 2, step)
    dirs = fibonacci_sphere(n_directions)
    if np.linalg.norm(side) > 1e-9:
        dirs = dirs[dirs @ side >= 0.0]
    J, length, neck = _score(scene, goal, dirs, s, free_clearance, tool_radius, sigma, t)
    i = int(np.argmin(J))
    if not math.isfinite(J[i]):
        return []
    best, best_J = dirs[i], float(J[i])
    # Pattern search on the sphere: +-h along two tangents, h halved when nothing improves.
    h = 0.1
    while h > 2e-3:
        a = np.cross(best, [0.0, 0.0, 1.0] if abs(best[2]) < 0.9 else [1.0, 0.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(best, a)
        r = math.sqrt(0.5)
        moves = np.array([a, -a, b, -b, r * (a + b), r * (a - b), r * (b - a), -r * (a + b)])
        cand = best + h * moves
        cand /= np.linalg.norm(cand, axis=1, keepdims=True)
        Jc, _, _ = _score(scene, goal, cand, s, free_clearance, tool_radius, sigma, t)
        j = int(np.argmin(Jc))
        if Jc[j] < best_J - 1e-12:
            best, best_J = cand[j], float(Jc[j])
        else:
            h /= 2
    # The optimum, then the feasible directions tilted from it by each angle of ``tilts`` (on a
    # ring of ``n_ring`` azimuths), each ring ordered by its potential.
    dirs_out = [best[None]]
    a = np.cross(best, [0.0, 0.0, 1.0] if abs(best[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(best, a)
    phi = 2 * np.pi * np.arange(n_ring) / n_ring
    for tilt in tilts:
        th = math.radians(tilt)
        ring = math.cos(th) * best + math.sin(th) * (np.cos(phi)[:, None] * a + np.sin(phi)[:, None] * b)
        Jr, _, _ = _score(scene, goal, ring, s, free_clearance, tool_radius, sigma, t)
        keep = np.isfinite(Jr)
        dirs_out.append(ring[keep][np.argsort(Jr[keep])])
    out = np.concatenate(dirs_out)
    _, length, neck = _score(scene, goal, out, s, free_clearance, tool_radius, sigma, t)
    return [Corridor(d, float(n), float(c)) for d, n, c in zip(out, length, neck, strict=True)]


def _tcp_axis_jacobians(q: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """TCP ``p`` ``(B, 3)``, tool axis ``z`` ``(B, 3)`` and their Jacobians ``(B, 3, 7)`` each."""
    frames = link_frames(q)  # (B, 8, 4, 4)
    z = frames[:, -1, :3, 2]
    p = frames[:, -1, :3, 3] + (fr3.FLANGE_D + fr3.TCP_OFFSET) * z
    axes, origins = frames[:, 1:, :3, 2], frames[:, 1:, :3, 3]  # (B, 7, 3)
    jp = np.swapaxes(cross(axes, p[:, None, :] - origins), 1, 2)
    jz = np.swapaxes(cross(axes, z[:, None, :]), 1, 2)
    return p, z, jp, jz


def track_point(
    q: FloatArray,
    target: FloatArray,
    axis: FloatArray,
    q_min: FloatArray,
    q_max: FloatArray,
    iterations: int = 20,
    axis_weight: float = 0.02,
    damping: float = 0.05,
    compiled: bool = True,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Move every row of ``q`` ``(B, 7)`` so that the TCP reaches ``target`` ``(3,)``, the tool
    axis close to ``axis`` ``(3,)`` (the weighted, limit-aware DLS of the module docstring).
    ``compiled``: by the numba kernel (:func:`cadp_gym.robot._jit.dls`, the same
    iteration; about 8x faster on the goal IK's few rows), else in numpy.

    Returns ``(q, position error (B,) m, axis angle (B,) rad)``."""
    q = np.array(q, dtype=np.float64, copy=True)
    if q.ndim != 2 or q.shape[1] != 7:
        raise ValueError(f"track_point: q must have shape (B, 7), got {q.shape}")
    target = _point(target, "target")
    zs = _point(axis, "axis")
    if not np.linalg.norm(zs) > 0:
        raise ValueError("track_point: axis must be non-zero")
    zs = zs / np.linalg.norm(zs)
    if compiled:
        q, p, z = dls(q, target, zs, axis_weight, damping, q_min, q_max, iterations, limit_pass=True)
        return q, np.linalg.norm(target - p, axis=1), np.arccos(np.clip(z @ zs, -1.0, 1.0))
    lo, hi = np.broadcast_to(np.asarray(q_min, np.float64), (7,)), np.broadcast_to(np.asarray(q_max, np.float64), (7,))
    eye = damping**2 * np.eye(6)
    for _ in range(iterations):
        p, z, jp, jz = _tcp_axis_jacobians(q)
        e = np.concatenate([target - p, axis_weight * (zs - z)], axis=1)  # (B, 6)
        J = np.concatenate([jp, axis_weight * jz], axis=1)  # (B, 6, 7)
        for _ in range(2):  # a second pass without the joints that the limits block
            dq = np.einsum("bji,bj->bi", J, np.linalg.solve(J @ np.swapaxes(J, 1, 2) + eye, e[..., None])[..., 0])
            blocked = ((q <= lo + 1e-9) & (dq < 0)) | ((q >= hi - 1e-9) & (dq > 0))
            if not blocked.any():
                break
            J = J * ~blocked[:, None, :]
        q = np.clip(q + dq, lo, hi)
    p, z, _, _ = _tcp_axis_jacobians(q)
    return q, np.linalg.norm(target - p, axis=1), np.arccos(np.clip(z @ zs, -1.0, 1.0))


def insertion_paths(
    goal: FloatArray,
    corridor: Corridor,
    q_goals: FloatArray,
    valid: Callable[[FloatArray], NDArray[np.bool_]],
    q_min: FloatArray,
    q_max: FloatArray,
    step: float = 0.005,
    iterations: int = 20,
    tolerance: float = 1e-3,
    max_joint_step: float = 0.1,
    axis_weight: float = 0.02,
) -> FloatArray:
    r"""IK continuation out of the opening from each goal configuration of ``q_goals`` ``(K, 7)``.

    Waypoint :math:`i` of candidate :math:`k` solves the TCP at :math:`p^* + s_i d`,
    :math:`s_i = i L / n` (:math:`n = \lceil L / \text{step} \rceil`), tool axis near :math:`-d`
    (:func:`track_point`), from the seed :math:`q_{i-1}^{(k)}`. A candidate is dropped at the
    first waypoint whose residual exceeds
    ``tolerance``, whose largest joint step exceeds ``max_joint_step`` (a branch jump), or that
    ``valid`` ``(K', 7) -> (K',)`` rejects.

    Returns ``(K', n + 1, 7)``: the surviving candidates' paths, ordered from the pre-insertion
    configuration (index 0) to the goal configuration (index ``n``); ``K'`` may be 0.
    """
    goal = _point(goal, "goal")
    q = np.array(q_goals, dtype=np.float64, copy=True)
    if q.ndim != 2 or q.shape[1] != 7:
        raise ValueError(f"insertion_paths: q_goals must have shape (K, 7), got {q.shape}")
    if not step > 0:
        raise ValueError(f"insertion_paths: step must be > 0, got {step}")
    d = corridor.direction
    n = max(1, math.ceil(corridor.length / step))
    out = [q]
    for i in range(1, n + 1):
        if not len(q):
            break
        target = goal + (i * corridor.length / n) * d
        q_new, err, _ = track_point(q, target, -d, q_min, q_max, iterations, axis_weight)
        keep = (err <= tolerance) & (np.abs(q_new - q).max(axis=1) <= max_joint_step)
        if keep.any():
            keep[keep] = valid(q_new[keep])
        q = q_new[keep]
        out = [o[keep] for o in out] + [q]
    if len(q) == 0:
        return np.zeros((0, n + 1, 7))
    return np.stack(out, axis=1)[:, ::-1]
