r"""The sequential reference: the same checks one waypoint at a time, with exact distances.

This is the paper's "Diffusion + CBF" filter and the yardstick of the batch speed-up, written the
way a careful engineer would write a per-waypoint safety filter (nothing is slowed on purpose):

* distances: exact signed distances between each link's collision capsule (the geometry MuJoCo
  simulates, not its sphere cover) and each obstacle primitive, from coal (the maintained successor
  of FCL, installed with Pinocchio; GJK/EPA, signed in penetration) or python-fcl
  (``backend="fcl"``: its GJK distance is off by up to 2e-4 m for cylinders, and a penetration
  is measured by its contact's depth). A broad phase visits the pairs in the order of a
  bounding-sphere lower bound and stops as soon as no remaining pair can be closer. The table is a
  half-space, so the distance of a capsule to it is exact in closed form;
* joint, velocity and torque barriers per waypoint (Pinocchio's ``rnea``), the same finite
  differences as the batch verifier;
* projection: one small QP per unsafe waypoint, :math:`\min \lVert q - \hat q_k \rVert^2` subject
  to the linearised distances of the near (capsule, obstacle) pairs, the joint limits and a trust
  region, solved by one OSQP instance whose matrices are updated in place and warm-started from
  the previous waypoint's solution.
"""

from __future__ import annotations

import math
from typing import Any

import coal
import fcl
import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray

from cadp_gym.robot.collision import BASE_LINKS, CAPSULES
from cadp_gym.robot.kinematics import link_frames
from cadp_gym.safety.barriers import (
    BarrierValues,
    finite_differences,
    joint_barrier,
    torque_barrier,
    velocity_barrier,
)
from cadp_gym.safety.field import TABLE
from cadp_gym.safety.projection import ProjectionSettings, osqp_settings
from cadp_gym.safety.verify import Verifier
from cadp_gym.scene import Obstacle, Scene

__all__ = ["SequentialVerifier"]

FloatArray = NDArray[np.float64]
_Hit = tuple[float, FloatArray, FloatArray]  # signed distance, robot witness point, gradient there
_Pair = tuple[float, int, int, FloatArray, FloatArray]  # distance, capsule, obstacle, witness, gradient


def _primitive(lib: Any, o: Obstacle) -> Any:
    """``o`` as a coal or python-fcl shape (the two share the class names; full extents, MuJoCo's
    sizes are halves)."""
    s = o.size
    if o.type == "box":
        return lib.Box(2 * s[0], 2 * s[1], 2 * s[2])
    if o.type == "sphere":
        return lib.Sphere(s[0])
    if o.type == "cylinder":
        return lib.Cylinder(s[0], 2 * s[1])
    return lib.Capsule(s[0], 2 * s[1])


class _Coal:
    """Exact signed distances from coal: ``distance`` -> (d, robot witness point, gradient)."""

    def __init__(self) -> None:
        self.req = coal.DistanceRequest()

    @staticmethod
    def geometry(o: Obstacle) -> Any:
        return _primitive(coal, o)

    @staticmethod
    def capsule(radius: float, length: float) -> Any:
        return coal.Capsule(radius, length)

    def distance(self, g1: Any, R1: FloatArray, p1: FloatArray, g2: Any, R2: FloatArray, p2: FloatArray) -> _Hit:
        res = coal.DistanceResult()
        d = coal.distance(g1, coal.Transform3s(R1, p1), g2, coal.Transform3s(R2, p2), self.req, res)
        return float(d), np.array(res.getNearestPoint1()), -np.array(res.normal)  # normal: from 1 to 2


class _Fcl:
    """The same with python-fcl: GJK distance when apart, the contact's depth when penetrating."""

    def __init__(self) -> None:
        self.dreq = fcl.DistanceRequest(enable_nearest_points=True)
        self.creq = fcl.CollisionRequest(num_max_contacts=1, enable_contact=True)

    @staticmethod
    def geometry(o: Obstacle) -> Any:
        return _primitive(fcl, o)

    @staticmethod
    def capsule(radius: float, length: float) -> Any:
        return fcl.Capsule(radius, length)

    def distance(self, g1: Any, R1: FloatArray, p1: FloatArray, g2: Any, R2: FloatArray, p2: FloatArray) -> _Hit:
        a = fcl.CollisionObject(g1, fcl.Transform(R1, p1))
        b = fcl.CollisionObject(g2, fcl.Transform(R2, p2))
        res = fcl.DistanceResult()
        d = fcl.distance(a, b, self.dreq, res)
        if d > 0:
            w1, w2 = (np.asarray(w) for w in res.nearest_points)
            n = w1 - w2
            return float(d), w1, n / max(float(np.linalg.norm(n)), 1e-12)
        cres = fcl.CollisionResult()
        fcl.collide(a, b, self.creq, cres)
        if not cres.contacts:  # touching
            return 0.0, np.asarray(res.nearest_points[0]), np.array([0.0, 0.0, 1.0])
        ct = cres.contacts[0]
        return -float(ct.penetration_depth), np.asarray(ct.pos), -np.asarray(ct.normal)


def _axis_rotation(axis: FloatArray) -> FloatArray:
    """A rotation whose third column is the unit vector ``axis``."""
    z = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


class SequentialVerifier(Verifier):
    """Per-waypoint verification with exact distances; the face of :class:`Verifier`.

    ``backend``: ``"coal"`` (default) or ``"fcl"`` (python-fcl); other arguments as
    :class:`~cadp_gym.safety.verify.Verifier`.
    """

    def __init__(self, scene: Scene, *args: Any, backend: str = "coal", **kwargs: Any) -> None:
        if backend not in ("coal", "fcl"):
            raise ValueError(f"backend must be 'coal' or 'fcl', got {backend!r}")
        self.backend = backend
        self._geo: _Coal | _Fcl = _Coal() if backend == "coal" else _Fcl()
        super().__init__(scene, *args, **kwargs)

    def _set_scene(self, scene: Scene) -> None:
        if np.any(np.asarray(self.reach[0])) or np.any(np.asarray(self.reach[1])):
            raise ValueError(
                "SequentialVerifier checks exact geometry and cannot grow obstacles with time (an obstacle "
                "model's reach): use the batch verifier"
            )
        self._obs = [self._geo.geometry(o) for o in scene.obstacles]
        self._obs_rot = [o.rotation_matrix() for o in scene.obstacles]
        self._obs_radius = np.array([o.bounding_radius() for o in scene.obstacles])
        self._caps = []
        for c in CAPSULES:
            p0, p1 = np.asarray(c.p0), np.asarray(c.p1)
            length = float(np.linalg.norm(p1 - p0))
            rot = _axis_rotation(p1 - p0) if length > 0 else np.eye(3)
            self._caps.append((c, self._geo.capsule(c.radius, length), rot, (p0 + p1) / 2, length))
        self._cap_bound = np.array([c.radius + length / 2 for c, _, _, _, length in self._caps])
        self._poses: list[tuple[FloatArray, FloatArray]] = []
        self._obs_pos: list[FloatArray] = []
        self._qp: osqp.OSQP | None = None

    # ------------------------------------------------------------------ one waypoint
    def _place(self, q: FloatArray, t: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Pose the capsules at ``q`` and the obstacles at time ``t``; capsule centres ``(C, 3)``,
        segment ends ``(C, 2, 3)``, and the frames ``(8, 4, 4)``."""
        frames = link_frames(q)
        centers = np.empty((len(self._caps), 3))
        ends = np.empty((len(self._caps), 2, 3))
        self._poses = []
        for i, (c, _, rot, mid, _) in enumerate(self._caps):
            F = frames[c.link]
            R, o = F[:3, :3], F[:3, 3]
            centers[i] = R @ mid + o
            ends[i, 0] = R @ np.asarray(c.p0) + o
            ends[i, 1] = R @ np.asarray(c.p1) + o
            self._poses.append((R @ rot, centers[i]))
        self._obs_pos = [o.position_at(t) for o in self.scene.obstacles]
        return centers, ends, frames

    def _pair(self, i: int, j: int) -> _Hit:
        """Exact signed distance of capsule ``i`` to obstacle ``j`` (posed by :meth:`_place`), the
        robot's witness point and the distance's gradient with respect to that point (world)."""
        R, p = self._poses[i]
        return self._geo.distance(self._caps[i][1], R, p, self._obs[j], self._obs_rot[j], self._obs_pos[j])

    def _distances(self, q: FloatArray, t: float, cutoff: float = -math.inf) -> list[_Pair]:
        """``(distance, capsule, obstacle, witness, gradient)`` of the closest pair (first), and of
        every pair closer than ``cutoff`` (m); the table is obstacle ``TABLE``."""
        centers, ends, _ = self._place(q, t)
        found: list[_Pair] = []
        h = self.scene.table_height
        if h is not None and self.limits.check_table:
            for i, (c, _, _, _, _) in enumerate(self._caps):
                if c.link in BASE_LINKS:
                    continue
                e = int(np.argmin(ends[i, :, 2]))
                d = float(ends[i, e, 2] - c.radius - h)
                found.append((d, i, TABLE, ends[i, e] - np.array([0.0, 0.0, c.radius]), np.array([0.0, 0.0, 1.0])))
        present = [j for j, o in enumerate(self.scene.obstacles) if o.exists_at(t)]
        if present:
            oc = np.array([self.scene.obstacles[j].position_at(t) for j in present])
            lb = np.linalg.norm(centers[:, None, :] - oc[None], axis=2)
            lb -= self._cap_bound[:, None] + self._obs_radius[present][None]
            order = np.argsort(lb, axis=None)
            best = min((f[0] for f in found), default=math.inf)
            for flat in order:
                i, jj = divmod(int(flat), len(present))
                if lb[i, jj] >= max(best, cutoff):
                    break  # no remaining pair can be closer than the best (or the cutoff)
                d, p, n = self._pair(i, present[jj])
                found.append((d, i, present[jj], p, n))
                best = min(best, d)
        found.sort(key=lambda f: f[0])
        if not found:
            return []
        return [found[0]] + [f for f in found[1:] if f[0] < cutoff]

    # ------------------------------------------------------------------ Verifier hooks
    def _evaluate(self, q: FloatArray, dt: FloatArray, t0: float, qd0: FloatArray | None, start: int) -> BarrierValues:
        lim, model = self.limits, self.model
        B, T, _ = q.shape
        values = {n: np.full((B, T), np.inf) for n in ("collision", "joint", "velocity", "torque")}
        sdf = np.full((B, T), np.inf)
        body = np.full((B, T), -1, np.intp)
        obst = np.full((B, T), -2, np.intp)
        tau_all = np.zeros((B, T, 7))
        qd_all, qdd_all = np.zeros_like(q), np.zeros_like(q)
        for b in range(B):
            qd, qdd = finite_differences(q[b : b + 1], dt[b], None if qd0 is None else qd0[b : b + 1])
            qd_all[b], qdd_all[b] = qd[0], qdd[0]
            for k in range(start, T):
                qk, vk, ak = q[b, k], qd[0, k], qdd[0, k]
                t = t0 + k * float(dt[b])
                pairs = self._distances(qk, t)
                if pairs:
                    sdf[b, k], body[b, k], obst[b, k] = pairs[0][0], pairs[0][1], pairs[0][2]
                values["collision"][b, k] = sdf[b, k] - lim.delta_safe
                values["joint"][b, k] = joint_barrier(qk, lim)
                tcp = model.tcp(link_frames(qk)) if lim.speed_zones else None
                values["velocity"][b, k] = velocity_barrier(vk, lim, tcp)
                tau = model.rnea_pinocchio(qk[None], vk[None], ak[None])[0] + model.damping * vk
                tau_all[b, k] = tau
                values["torque"][b, k] = torque_barrier(tau, lim)
        return BarrierValues(
            values=values,
            sdf=sdf,
            closest_sphere=body,
            closest_obstacle=obst,
            qd=qd_all,
            qdd=qdd_all,
            tau=tau_all,
            finite=np.ones((B, T), bool),
            start=start,
        )

    def _waypoint_qp(self, m: int) -> osqp.OSQP:
        """One OSQP instance for 7 joints, ``m`` collision rows with slacks (fixed structure)."""
        st = self.projection
        n = 7 + m
        P = sp.block_diag([2 * st.deviation_weight * sp.eye(7), sp.csc_matrix((m, m))], format="csc")
        G = sp.csc_matrix(np.ones((m, 7)))
        A = sp.vstack([sp.eye(n, format="csc"), sp.hstack([G, sp.eye(m)])], format="csc")
        solver = osqp.OSQP()
        solver.setup(P, np.zeros(n), A, np.zeros(n + m), np.ones(n + m), **osqp_settings(st))
        return solver

    def _project(
        self,
        q_ref: FloatArray,
        q_lin: FloatArray,
        dt: FloatArray,
        t0: float,
        qd0: FloatArray | None,
        path: ProjectionSettings | None = None,
    ) -> tuple[FloatArray, str]:
        st, lim = (self.projection if path is None else path), self.floored_limits()
        m = st.pairs_per_waypoint
        if self._qp is None:
            self._qp = self._waypoint_qp(m)
        solver = self._qp
        out = q_lin.copy()
        status = "solved"
        B, T, _ = q_lin.shape
        lo_q = lim.q_min + lim.joint_margin + st.joint_tolerance
        hi_q = lim.q_max - lim.joint_margin - st.joint_tolerance
        for b in range(B):
            for k in range(1, T if path is None else T - 1):  # a path's end is held too
                qk = q_lin[b, k]
                t = t0 + k * float(dt[b])
                cut = lim.delta_safe + st.activation
                pairs = self._distances(qk, t, cutoff=cut)
                joint_bad = np.any(qk < lo_q) or np.any(qk > hi_q)
                if not joint_bad and (not pairs or pairs[0][0] >= lim.delta_safe):
                    continue
                frames = link_frames(qk)
                z, o = frames[1:, :3, 2], frames[1:, :3, 3]
                G = np.zeros((m, 7))
                lo_c = np.full(m, -np.inf)
                for r, (d, i, _, p, n) in enumerate(p for p in pairs[:m] if p[0] < cut):
                    link = self._caps[i][0].link
                    J = np.cross(z, p - o).T  # (3, 7)
                    J[:, link:] = 0.0
                    G[r] = n @ J
                    lo_c[r] = lim.delta_safe + st.collision_margin - d + G[r] @ qk
                lo = np.maximum(lo_q, qk - st.trust_region)
                hi = np.minimum(hi_q, qk + st.trust_region)
                lo, hi = np.minimum(lo, hi), np.maximum(np.minimum(lo, hi), hi)
                data = _dense_block_data(G, m)  # OSQP's pattern: the G block always stores 7 m entries
                solver.update(
                    q=np.concatenate([-2 * st.deviation_weight * q_ref[b, k], np.full(m, st.slack_penalty)]),
                    l=np.concatenate([lo, np.zeros(m), lo_c]),
                    u=np.concatenate([hi, np.full(m, np.inf), np.full(m, np.inf)]),
                    Ax=data,
                )
                res = solver.solve(raise_error=False)
                status = str(res.info.status)
                if status not in ("solved", "solved inaccurate") or res.x is None:
                    return out, status
                out[b, k] = res.x[:7]
        return out, status


def _dense_block_data(G: FloatArray, m: int) -> FloatArray:
    """The CSC data of ``[[I_{7+m}], [G, I_m]]`` with every entry of ``G`` stored (zeros too), in
    the column order OSQP holds for the structure built by ``_waypoint_qp``."""
    cols = []
    for j in range(7):  # column j: identity 1 at row j, then G[:, j] at rows 7+m ..
        cols.append(np.concatenate([[1.0], G[:, j]]))
    cols.extend(np.array([1.0, 1.0]) for _ in range(m))  # slack j: identity at row 7+j, 1 at row 7+m+j
    return np.concatenate(cols)
