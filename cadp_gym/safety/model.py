r"""The robot as the safety core sees it: batched kinematics, sphere Jacobians, inverse dynamics.

Everything is numpy and batched over any leading shape ``(...)``; no Python loop runs over the
batch. Frames are the Craig DH frames 0..7 of :mod:`cadp_gym.robot.kinematics`: joint ``j``
(1..7) turns frame ``j`` about its own axis :math:`z_j` through its origin :math:`o_j`.

Sphere Jacobians. A point :math:`p` fixed to frame ``k`` moves with joints ``1..k``:
:math:`\partial p / \partial q_j = z_j \times (p - o_j)` for :math:`j \le k`, else 0.

Inverse dynamics without a loop over the batch. With world-frame vectors and :math:`w_0 = 0`,
:math:`a_{o_1} = -g` (the gravity trick), each joint's recursion is a cumulative sum:

.. math::
    w_i = \sum_{j \le i} \dot q_j z_j, \qquad
    \dot w_i = \sum_{j \le i} \left(\ddot q_j z_j + w_{j-1} \times \dot q_j z_j\right),

.. math::
    a_{o_{i+1}} = a_{o_i} + \dot w_i \times r_i + w_i \times (w_i \times r_i),
    \quad r_i = o_{i+1} - o_i .

Body ``i`` (mass :math:`m_i`, first moment :math:`h_i = m_i R_i c_i`, inertia :math:`I_i` about
:math:`o_i` in world axes) needs the force and the moment about its own origin

.. math::
    F_i = m_i a_{o_i} + \dot w_i \times h_i + w_i \times (w_i \times h_i), \qquad
    N_i = I_i \dot w_i + w_i \times I_i w_i + h_i \times a_{o_i},

and the joint torque is the moment of the whole subtree about the joint axis (reverse sums):

.. math::
    \tau_i = z_i \cdot \Big(\sum_{k \ge i} N_k + o_k \times F_k \;-\; o_i \times \sum_{k \ge i} F_k\Big)
    + \text{armature}_i \, \ddot q_i .

This equals Pinocchio's ``rnea`` (tested to 1e-9); the tool is lumped into link 7.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from cadp_gym.robot import fr3
from cadp_gym.robot.collision import BASE_LINKS, SphereCover, sphere_cover
from cadp_gym.robot.dynamics import pinocchio_model
from cadp_gym.robot.kinematics import cross, link_frames
from cadp_gym.safety._jit import link_frames_batch, rnea_batch, sphere_centers_batch

__all__ = ["RobotModel", "GRAVITY"]

FloatArray = NDArray[np.float64]
GRAVITY = np.array([0.0, 0.0, -9.81])  # m/s^2, MuJoCo's and Pinocchio's default
_CA = np.round(np.cos(fr3.DH_ALPHA), 15)  # the twists' cos and sin, their zeros exact
_SA = np.round(np.sin(fr3.DH_ALPHA), 15)


@functools.lru_cache(maxsize=1)
def _pin() -> tuple[pin.Model, pin.Data]:
    model = pinocchio_model()
    return model, model.createData()


def _lumped_inertials() -> tuple[FloatArray, FloatArray, FloatArray]:
    """Mass ``(7,)``, first moment ``m c`` ``(7, 3)`` and inertia about the frame origin
    ``(7, 3, 3)`` of links 1..7 in their DH frames, the tool lumped into link 7."""
    mass = np.zeros(7)
    first = np.zeros((7, 3))
    inertia = np.zeros((7, 3, 3))
    bodies = [(i, fr3.LINK_INERTIALS[i + 1], np.zeros(3)) for i in range(7)]
    bodies.append((6, fr3.EE_INERTIAL, np.array([0.0, 0.0, fr3.FLANGE_D])))
    for i, body, offset in bodies:
        c = np.asarray(body.com) + offset
        mass[i] += body.mass
        first[i] += body.mass * c
        inertia[i] += body.inertia_matrix() + body.mass * (c @ c * np.eye(3) - np.outer(c, c))  # parallel axis
    return mass, first, inertia


@dataclass(frozen=True, eq=False)
class RobotModel:
    """Batched FR3 kinematics and dynamics for the barriers, plus the collision spheres.

    Attributes:
        cover: the sphere cover of the collision capsules (``S`` spheres).
        table_spheres: ``(S,)`` bool, the spheres that must clear the table (not on the base links).
        armature: ``(7,)`` rotor inertia added to the diagonal of ``M``.
        damping: ``(7,)`` viscous joint damping (N m s/rad), not part of :meth:`inverse_dynamics`.
        gravity: ``(3,)`` m/s^2.
    """

    cover: SphereCover
    table_spheres: NDArray[np.bool_]
    armature: FloatArray
    damping: FloatArray
    gravity: FloatArray
    _mass: FloatArray
    _first: FloatArray
    _inertia: FloatArray
    _chain: NDArray[np.bool_]  # (S, 7): joint j moves sphere s

    @classmethod
    def fr3(cls, sphere_eps: float = 0.01, cover: SphereCover | None = None) -> RobotModel:
        """The FR3 of :mod:`cadp_gym.robot` with a sphere cover of margin ``sphere_eps`` (m)."""
        cov = sphere_cover(sphere_eps) if cover is None else cover
        mass, first, inertia = _lumped_inertials()
        chain = np.arange(1, 8)[None, :] <= cov.link[:, None]
        return cls(
            cover=cov,
            table_spheres=~np.isin(cov.link, BASE_LINKS),
            armature=fr3.JOINT_ARMATURE.copy(),
            damping=fr3.JOINT_DAMPING.copy(),
            gravity=GRAVITY.copy(),
            _mass=mass,
            _first=first,
            _inertia=inertia,
            _chain=chain,
        )

    @property
    def n_spheres(self) -> int:
        return len(self.cover)

    @property
    def chain(self) -> NDArray[np.bool_]:
        """``(S, 7)``: whether joint ``j`` moves sphere ``s`` (read-only view)."""
        v = self._chain.view()
        v.setflags(write=False)
        return v

    # ------------------------------------------------------------------ kinematics
    @staticmethod
    def frames(q: ArrayLike) -> FloatArray:
        """Frames 0..7 in the base: ``(..., 7)`` -> ``(..., 8, 4, 4)`` (the compiled loop of
        :func:`cadp_gym.safety._jit.link_frames_batch`, equal to
        :func:`cadp_gym.robot.kinematics.link_frames`)."""
        qa = np.asarray(q, dtype=np.float64)
        if qa.shape[-1] != 7:
            raise ValueError(f"q must have shape (..., 7), got {qa.shape}")
        flat = np.ascontiguousarray(qa.reshape(-1, 7))
        return link_frames_batch(flat, _CA, _SA, fr3.DH_A, fr3.DH_D).reshape(*qa.shape[:-1], 8, 4, 4)

    def sphere_centers(self, frames: FloatArray) -> FloatArray:
        r"""Sphere centres in the base from :meth:`frames`: ``(..., 8, 4, 4)`` -> ``(..., S, 3)``,
        :math:`c_s = T_{k(s)} (\bar c_s, 1)` (the compiled loop of
        :func:`cadp_gym.safety._jit.sphere_centers_batch`)."""
        f = np.ascontiguousarray(frames, dtype=np.float64)
        cov = self.cover
        out = sphere_centers_batch(f.reshape(-1, 8, 4, 4), cov.link, cov.centers)
        return out.reshape(*f.shape[:-3], len(cov), 3)

    @staticmethod
    def tcp(frames: FloatArray) -> FloatArray:
        """Tool centre point ``(..., 3)`` from :meth:`frames`."""
        f = frames[..., 7, :3, :]
        return f[..., 3] + (fr3.FLANGE_D + fr3.TCP_OFFSET) * f[..., 2]

    def point_jacobians(self, frames: FloatArray, points: FloatArray, sphere: NDArray[np.intp]) -> FloatArray:
        r"""Positional Jacobians of points fixed to the frames of the given spheres.

        ``frames`` ``(N, 8, 4, 4)``, ``points`` ``(N, 3)``, ``sphere`` ``(N,)`` -> ``(N, 3, 7)``:
        column ``j`` is :math:`z_j \times (p - o_j)` where joint ``j`` moves the sphere, else 0.
        """
        z = frames[:, 1:, :3, 2]  # (N, 7, 3)
        o = frames[:, 1:, :3, 3]
        cols = cross(z, points[:, None, :] - o)  # (N, 7, 3)
        cols *= self._chain[sphere][:, :, None]
        return np.swapaxes(cols, 1, 2)

    @staticmethod
    def kinematics_arrays() -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """The DH arrays of the compiled kinematics: twists' cos and sin, ``a``, ``d`` ``(7,)``."""
        return _CA, _SA, fr3.DH_A, fr3.DH_D

    def dynamics_arrays(self) -> tuple[FloatArray, ...]:
        """The arrays of the compiled inverse dynamics (:func:`~cadp_gym.safety._jit.rnea_batch`):
        link masses, first moments, inertias, armature, gravity."""
        return self._mass, self._first, self._inertia, self.armature, self.gravity

    # ------------------------------------------------------------------ dynamics
    def rnea(self, q: FloatArray, qd: FloatArray, qdd: FloatArray, frames: FloatArray | None = None) -> FloatArray:
        """Inverse dynamics over ``N`` waypoints ``(N, 7)`` x3 -> ``(N, 7)``: the formula of
        :meth:`inverse_dynamics` as a compiled loop (:func:`cadp_gym.safety._jit.rnea_batch`, about
        0.7 us a waypoint; equal to Pinocchio's ``rnea`` to 1e-9, tested). ``frames`` (of ``q``)
        saves the kinematics."""
        f = self.frames(q) if frames is None else frames
        qd = np.ascontiguousarray(qd, dtype=np.float64)
        qdd = np.ascontiguousarray(qdd, dtype=np.float64)
        f = np.ascontiguousarray(f)
        return rnea_batch(f, qd, qdd, self._mass, self._first, self._inertia, self.armature, self.gravity)

    def rnea_pinocchio(self, q: FloatArray, qd: FloatArray, qdd: FloatArray) -> FloatArray:
        """Pinocchio's C++ ``rnea`` waypoint by waypoint (the reference; about 1.6 us a waypoint
        with the Python call)."""
        model, data = _pin()
        out = np.empty_like(q)
        for i in range(q.shape[0]):
            out[i] = pin.rnea(model, data, q[i], qd[i], qdd[i])
        return out

    def inverse_dynamics(
        self, q: ArrayLike, qd: ArrayLike, qdd: ArrayLike, frames: FloatArray | None = None
    ) -> FloatArray:
        """:math:`\\tau = M(q)\\ddot q + C(q, \\dot q)\\dot q + g(q)`: three ``(..., 7)`` -> ``(..., 7)``.

        ``frames`` (from :meth:`frames` of the same ``q``) saves recomputing the kinematics.
        """
        q = np.asarray(q, dtype=np.float64)
        qd = np.asarray(qd, dtype=np.float64)
        qdd = np.asarray(qdd, dtype=np.float64)
        f = link_frames(q) if frames is None else frames
        R = f[..., 1:, :3, :3]  # (..., 7, 3, 3)
        z = R[..., 2]  # (..., 7, 3): third column = joint axis
        o = f[..., 1:, :3, 3]  # (..., 7, 3)
        wz = qd[..., None] * z  # (..., 7, 3)
        w = np.cumsum(wz, axis=-2)  # (..., 7, 3)
        w_prev = np.concatenate([np.zeros_like(w[..., :1, :]), w[..., :-1, :]], axis=-2)
        dw = np.cumsum(qdd[..., None] * z + cross(w_prev, wz), axis=-2)
        r = o[..., 1:, :] - o[..., :-1, :]  # (..., 6, 3)
        inc = cross(dw[..., :-1, :], r) + cross(w[..., :-1, :], cross(w[..., :-1, :], r))
        a = np.concatenate([np.broadcast_to(-self.gravity, inc[..., :1, :].shape), inc], axis=-2)
        a = np.cumsum(a, axis=-2)  # (..., 7, 3): acceleration of each origin
        h = (R @ self._first[:, :, None])[..., 0]  # (..., 7, 3)
        Rt = np.swapaxes(R, -1, -2)
        inertia = R @ self._inertia @ Rt  # (..., 7, 3, 3), about o_i in world axes
        Iw = (inertia @ w[..., None])[..., 0]
        F = self._mass[:, None] * a + cross(dw, h) + cross(w, cross(w, h))
        N = (inertia @ dw[..., None])[..., 0] + cross(w, Iw) + cross(h, a)
        Fsub = np.flip(np.cumsum(np.flip(F, -2), axis=-2), -2)  # sum over k >= i
        Nsub = np.flip(np.cumsum(np.flip(N + cross(o, F), -2), axis=-2), -2)
        moment = Nsub - cross(o, Fsub)
        return (z * moment).sum(axis=-1) + self.armature * qdd
