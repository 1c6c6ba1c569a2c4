r"""Differentiable torch twins of the barriers of :mod:`cadp_gym.safety.barriers`.

The same formulas as the numpy code, written with torch operations only, so that a barrier loss on
a batch of trajectories can be differentiated by autograd with respect to the waypoints (for
training a diffusion policy). Nothing here calls ``.numpy()`` or leaves the graph; float64 and
float32, CPU or any device, any batch size (including ``B = 0``) and ``T >= 1`` waypoints.

Shapes. A trajectory batch is ``q`` ``(B, T, 7)`` with period ``dt``: waypoint ``k`` is at time
:math:`t_0 + k\,dt`. Configurations flattened over the batch are ``(N, 7)``; ``S`` is the number of
spheres of the robot's cover and ``n`` the number of obstacles.

* :meth:`TorchBarriers.finite_differences`: central differences inside, one-sided at the ends
  (the numpy :func:`~cadp_gym.safety.barriers.finite_differences`);
* :meth:`TorchBarriers.frames`: Craig DH forward kinematics
  :math:`{}^0T_k = \prod_{i \le k} \mathrm{RotX}(\alpha_i)\,\mathrm{TransX}(a_i)\,\mathrm{RotZ}(q_i)
  \,\mathrm{TransZ}(d_i)`;
* :meth:`TorchBarriers.sdf`: :math:`\mathrm{SDF}(q, t) = \min_{s, k} (d_k(c_s(q), t) - r_s)`, with
  the table :math:`z - r_s - h` for the spheres above the base;
* :meth:`TorchBarriers.inverse_dynamics`: the cumulative-sum RNEA of
  :meth:`~cadp_gym.safety.model.RobotModel.inverse_dynamics`;
* :meth:`TorchBarriers.evaluate`: the four barriers of Eq. 2, ``(B, T)`` each, and
  :meth:`TorchBarriers.composite` their minimum (Eq. 6).

Primitive distances (MuJoCo size conventions, local coordinates :math:`x = R^T (p - c - v t)`, axis
local :math:`z`), as in :mod:`cadp_gym.scene._kernels`:

.. math::
    d_{box} = \lVert e_+ \rVert + \min(\max_i e_i, 0),\ e = |x| - h, \qquad
    d_{sphere} = \lVert x \rVert - r,

.. math::
    d_{cyl} = \lVert (e_r, e_z)_+ \rVert + \min(\max(e_r, e_z), 0),\
    e = (\lVert x_{xy} \rVert - r, |x_z| - a), \qquad
    d_{caps} = \sqrt{x_x^2 + x_y^2 + (|x_z| - a)_+^2} - r.

Every Euclidean norm is :func:`safe_sqrt` of a sum of squares: exact where the sum is positive and
with a zero (sub)gradient where it is 0, so no ``sqrt(0)`` puts a NaN into the gradients. The min
over pairs, joints and barriers is differentiable almost everywhere (its gradient is that of the
active term); the speed-zone membership of the tool centre point is piecewise constant and treated
as such (no gradient).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor

from cadp_gym.robot import fr3
from cadp_gym.safety.barriers import BARRIER_NAMES
from cadp_gym.safety.field import ObstacleField
from cadp_gym.safety.limits import SafetyLimits
from cadp_gym.safety.model import RobotModel

__all__ = [
    "TorchBarriers",
    "box_sdf",
    "capsule_sdf",
    "cross",
    "cylinder_sdf",
    "safe_norm",
    "safe_sqrt",
    "sphere_sdf",
]

_INF = float("inf")


# ---------------------------------------------------------------------- elementwise helpers
def safe_sqrt(x: Tensor) -> Tensor:
    r""":math:`\sqrt{x}` for ``x >= 0``, any shape, with gradient :math:`1 / (2 \sqrt{x})` where
    ``x > 0`` and 0 where ``x == 0`` (plain ``torch.sqrt`` gives ``inf`` there, and ``inf * 0 = NaN``
    downstream). The values are exactly ``torch.sqrt``'s."""
    pos = x > 0
    root = torch.sqrt(torch.where(pos, x, torch.ones_like(x)))
    return torch.where(pos, root, torch.zeros_like(x))


def safe_norm(v: Tensor, dim: int = -1) -> Tensor:
    r"""Euclidean norm along ``dim`` with :func:`safe_sqrt`: ``(..., k, ...)`` -> ``(..., ...)``;
    gradient :math:`v / \lVert v \rVert`, and 0 at :math:`v = 0`."""
    return safe_sqrt((v * v).sum(dim))


def cross(a: Tensor, b: Tensor) -> Tensor:
    """``a x b`` over the last axis (size 3), broadcasting: the formula of
    :func:`cadp_gym.robot.kinematics.cross`."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim=-1)


# ---------------------------------------------------------------------- primitive distances
def box_sdf(x: Tensor, half_extents: Tensor) -> Tensor:
    r"""Box of half-extents ``h`` ``(..., 3)`` at local points ``x`` ``(..., 3)`` -> ``(...)``:
    :math:`\lVert e_+ \rVert + \min(\max_i e_i, 0)`, :math:`e = |x| - h`."""
    e = x.abs() - half_extents
    ex, ey, ez = e[..., 0], e[..., 1], e[..., 2]
    inside = torch.maximum(torch.maximum(ex, ey), ez).clamp(max=0.0)
    px, py, pz = ex.clamp(min=0.0), ey.clamp(min=0.0), ez.clamp(min=0.0)
    return safe_sqrt(px * px + py * py + pz * pz) + inside


def sphere_sdf(x: Tensor, radius: Tensor) -> Tensor:
    r"""Sphere of radius ``r`` ``(...)`` at local points ``x`` ``(..., 3)`` -> ``(...)``:
    :math:`\lVert x \rVert - r`."""
    x0, x1, x2 = x[..., 0], x[..., 1], x[..., 2]
    return safe_sqrt(x0 * x0 + x1 * x1 + x2 * x2) - radius


def cylinder_sdf(x: Tensor, radius: Tensor, half_height: Tensor) -> Tensor:
    r"""Capped cylinder (axis local z) at local points ``x`` ``(..., 3)`` -> ``(...)``: with
    :math:`e = (\lVert x_{xy} \rVert - r, |x_z| - a)`, :math:`\lVert e_+ \rVert + \min(\max(e_r, e_z), 0)`."""
    x0, x1 = x[..., 0], x[..., 1]
    er = safe_sqrt(x0 * x0 + x1 * x1) - radius
    ez = x[..., 2].abs() - half_height
    inside = torch.maximum(er, ez).clamp(max=0.0)
    pr, pz = er.clamp(min=0.0), ez.clamp(min=0.0)
    return safe_sqrt(pr * pr + pz * pz) + inside


def capsule_sdf(x: Tensor, radius: Tensor, half_length: Tensor) -> Tensor:
    r"""Capsule (segment of half-length ``a`` on local z, radius ``r``) at local points ``x``
    ``(..., 3)`` -> ``(...)``: :math:`\sqrt{x_x^2 + x_y^2 + (|x_z| - a)_+^2} - r`."""
    x0, x1 = x[..., 0], x[..., 1]
    ez = (x[..., 2].abs() - half_length).clamp(min=0.0)
    return safe_sqrt(x0 * x0 + x1 * x1 + ez * ez) - radius


# ---------------------------------------------------------------------- the barriers
class _Group:
    """The obstacles of one primitive type, as tensors: ``M`` of them."""

    def __init__(
        self,
        code: int,
        index: Tensor,
        pos: Tensor,
        vel: Tensor | None,
        rot: Tensor,
        sizes: Tensor,
        appear: Tensor,
        reach: Tensor | None = None,
    ) -> None:
        self.code = code
        self.index = index  # (M,) columns in scene order
        self.pos = pos  # (M, 3)
        self.vel = vel  # (M, 3), None when all static
        self.rot = rot  # (M, 3, 3)
        self.sizes = sizes  # (M, 3)
        self.appear = appear if bool((appear > 0).any()) else None  # (M,), None when all present from t = 0
        self.reach = reach  # (M, 2) inflation and rate (ObstacleField.reach), None when all 0


class TorchBarriers:
    """The barriers of :class:`~cadp_gym.safety.barriers.Barriers` in torch, differentiable.

    The constants of ``model`` (DH table, sphere cover, lumped inertials, armature, damping,
    gravity), ``field`` (obstacle kinds, poses, velocities, sizes, appear times, table height) and
    ``limits`` are copied into tensors of ``dtype`` on ``device`` once, here; inputs are converted
    to that dtype and device (differentiably).

    Attributes (tensors): ``kinds`` ``(n,)`` (0 box, 1 sphere, 2 cylinder, 3 capsule), ``pos``,
    ``vel`` ``(n, 3)``, ``rot`` ``(n, 3, 3)``, ``sizes`` ``(n, 3)``, ``appear`` ``(n,)``;
    ``sphere_link`` ``(S,)``, ``sphere_centers_local`` ``(S, 3)``, ``radii`` ``(S,)``,
    ``table_spheres`` ``(S,)`` bool; ``mass`` ``(7,)``, ``first`` ``(7, 3)``, ``inertia``
    ``(7, 3, 3)``, ``armature``, ``damping`` ``(7,)``, ``gravity`` ``(3,)``; ``q_min``, ``q_max``,
    ``qd_max``, ``tau_max`` ``(7,)``.
    """

    def __init__(
        self,
        model: RobotModel,
        field: ObstacleField,
        limits: SafetyLimits,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str = "cpu",
    ) -> None:
        self.model = model
        self.field = field
        self.limits = limits
        self.dtype = dtype
        self.device = torch.device(device)

        def t(a: object) -> Tensor:
            return torch.tensor(np.array(a, dtype=np.float64), dtype=dtype, device=self.device)

        # kinematics (cos/sin of the twists in float64 first, as numpy does)
        self._ca = t(np.cos(fr3.DH_ALPHA))
        self._sa = t(np.sin(fr3.DH_ALPHA))
        self._a = t(fr3.DH_A)
        self._d = t(fr3.DH_D)
        self._tcp_offset = float(fr3.FLANGE_D + fr3.TCP_OFFSET)
        # spheres
        cov = model.cover
        self.sphere_link = torch.as_tensor(np.asarray(cov.link, dtype=np.int64), device=self.device)
        self.sphere_centers_local = t(cov.centers)
        self.radii = t(cov.radii)
        self.table_spheres = torch.as_tensor(np.asarray(model.table_spheres, dtype=bool), device=self.device)
        # dynamics
        self.mass = t(model._mass)
        self.first = t(model._first)
        self.inertia = t(model._inertia)
        self.armature = t(model.armature)
        self.damping = t(model.damping)
        self.gravity = t(model.gravity)
        # obstacles
        self.n_obstacles = int(field.n)
        self.kinds = torch.as_tensor(np.asarray(field.kinds, dtype=np.int64), device=self.device)
        self.pos = t(field.pos)
        self.vel = t(field.vel)
        self.rot = t(field.rot)
        self.sizes = t(field.sizes)
        self.appear = t(field.appear)
        self._groups: list[_Group] = []
        order: list[np.ndarray] = []
        for code in range(4):
            idx = np.flatnonzero(np.asarray(field.kinds) == code)
            if idx.size == 0:
                continue
            order.append(idx)
            vel = field.vel[idx]
            self._groups.append(
                _Group(
                    code,
                    torch.as_tensor(idx, dtype=torch.int64, device=self.device),
                    t(field.pos[idx]),
                    t(vel) if np.any(vel != 0.0) else None,
                    t(field.rot[idx]),
                    t(field.sizes[idx]),
                    t(field.appear[idx]),
                    t(field.reach[idx]) if np.any(field.reach[idx] != 0.0) else None,
                )
            )
        perm = np.concatenate(order) if order else np.zeros(0, dtype=np.int64)
        self._inverse_order = torch.as_tensor(np.argsort(perm), dtype=torch.int64, device=self.device)
        h = field.table_height
        self.table_height: float | None = float(h) if h is not None and limits.check_table else None
        # limits
        self.q_min = t(limits.q_min)
        self.q_max = t(limits.q_max)
        self.qd_max = t(limits.qd_max)
        self.tau_max = t(limits.tau_max)
        self._zones = [(t(z.center), t(z.half_extents), float(z.v_max)) for z in limits.speed_zones]

    # ------------------------------------------------------------------ conversions
    def _as(self, x: Tensor | float) -> Tensor:
        return torch.as_tensor(x, dtype=self.dtype, device=self.device)

    # ------------------------------------------------------------------ finite differences
    def finite_differences(self, q: Tensor, dt: float | Tensor, qd0: Tensor | None = None) -> tuple[Tensor, Tensor]:
        r"""Velocities and accelerations at the waypoints: ``q`` ``(B, T, 7)`` -> two ``(B, T, 7)``.

        ``dt`` is a scalar or one period per trajectory ``(B,)``; ``qd0`` ``(B, 7)`` or ``(7,)``,
        when given, replaces the velocity at waypoint 0:

        .. math::
            \dot q_k = \frac{q_{k+1} - q_{k-1}}{2\,dt}, \quad
            \dot q_0 = \frac{q_1 - q_0}{dt}, \quad \dot q_{T-1} = \frac{q_{T-1} - q_{T-2}}{dt},

        .. math::
            \ddot q_k = \frac{q_{k+1} - 2 q_k + q_{k-1}}{dt^2}, \quad
            \ddot q_0 = \frac{\dot q_1 - \dot q_0}{dt}, \quad
            \ddot q_{T-1} = \frac{\dot q_{T-1} - \dot q_{T-2}}{dt}.

        ``T = 1``: zero velocity (or ``qd0``) and zero acceleration.
        """
        q = self._as(q)
        if q.ndim != 3 or q.shape[-1] != fr3.NUM_JOINTS:
            raise ValueError(f"q must have shape (B, T, {fr3.NUM_JOINTS}), got {tuple(q.shape)}")
        b, T, _ = q.shape
        h = self._as(dt).reshape(-1, 1, 1)  # (B or 1, 1, 1)
        v0 = None if qd0 is None else self._as(qd0).expand(b, fr3.NUM_JOINTS)[:, None, :]  # (B, 1, 7)
        if T == 1:
            qd = torch.zeros_like(q) if v0 is None else v0 + torch.zeros_like(q)
            return qd, torch.zeros_like(q)
        first = (q[:, 1:2] - q[:, 0:1]) / h
        if v0 is not None:
            first = v0 + torch.zeros_like(first)
        mid = (q[:, 2:] - q[:, :-2]) / (2 * h)
        last = (q[:, -1:] - q[:, -2:-1]) / h
        qd = torch.cat([first, mid, last], dim=1)
        a_first = (qd[:, 1:2] - qd[:, 0:1]) / h
        a_mid = (q[:, 2:] - 2 * q[:, 1:-1] + q[:, :-2]) / h**2
        a_last = (qd[:, -1:] - qd[:, -2:-1]) / h
        return qd, torch.cat([a_first, a_mid, a_last], dim=1)

    # ------------------------------------------------------------------ kinematics
    def dh_transforms(self, q: Tensor) -> Tensor:
        r"""The seven joint transforms :math:`T_i(q_i) = \mathrm{RotX}(\alpha_i)\,\mathrm{TransX}(a_i)
        \,\mathrm{RotZ}(q_i)\,\mathrm{TransZ}(d_i)`: ``(..., 7)`` -> ``(..., 7, 4, 4)``."""
        q = self._as(q)
        if q.shape[-1] != fr3.NUM_JOINTS:
            raise ValueError(f"q must have shape (..., {fr3.NUM_JOINTS}), got {tuple(q.shape)}")
        c, s = torch.cos(q), torch.sin(q)
        ca, sa, a, d = self._ca, self._sa, self._a, self._d
        zero, one = torch.zeros_like(c), torch.ones_like(c)

        def row(*entries: Tensor) -> Tensor:
            return torch.stack([e.expand_as(c) for e in entries], dim=-1)

        return torch.stack(
            [
                row(c, -s, zero, a),
                row(s * ca, c * ca, -sa, -sa * d),
                row(s * sa, c * sa, ca, ca * d),
                row(zero, zero, zero, one),
            ],
            dim=-2,
        )

    def frames(self, q: Tensor) -> Tensor:
        """Poses of the DH frames 0..7 in the base: ``(..., 7)`` -> ``(..., 8, 4, 4)``; frame 0 is the
        identity and frame ``k`` is :math:`T_1 \\cdots T_k`
        (:func:`cadp_gym.robot.kinematics.link_frames`)."""
        T = self.dh_transforms(q)
        eye = torch.eye(4, dtype=self.dtype, device=self.device).expand(*T.shape[:-3], 4, 4)
        out = [eye]
        acc = T[..., 0, :, :]
        out.append(acc)
        for i in range(1, fr3.NUM_JOINTS):
            acc = acc @ T[..., i, :, :]
            out.append(acc)
        return torch.stack(out, dim=-3)

    def sphere_centers(self, frames: Tensor) -> Tensor:
        r"""Centres of the cover's spheres in the base, :math:`c_s = R_{k_s} c^{loc}_s + o_{k_s}`:
        ``frames`` ``(..., 8, 4, 4)`` -> ``(..., S, 3)``."""
        f = frames[..., self.sphere_link, :, :]  # (..., S, 4, 4)
        rc = (f[..., :3, :3] @ self.sphere_centers_local[:, :, None])[..., 0]
        return rc + f[..., :3, 3]

    def tcp(self, frames: Tensor) -> Tensor:
        """Tool centre point, ``FLANGE_D + TCP_OFFSET`` along frame 7's z: ``(..., 8, 4, 4)`` -> ``(..., 3)``."""
        f = frames[..., 7, :3, :]
        return f[..., 3] + self._tcp_offset * f[..., 2]

    # ------------------------------------------------------------------ distances
    def obstacle_distances(self, points: Tensor, times: Tensor | float = 0.0) -> Tensor:
        r"""Signed distance of points ``(..., 3)`` at times (broadcast to ``(...)``) to every
        obstacle, in scene order: ``(..., n)``. Obstacle ``k``'s local coordinates are
        :math:`x = R_k^T (p - c_k - v_k t)`; ``+inf`` where :math:`t <` its appear time."""
        p = self._as(points)
        lead = p.shape[:-1]
        t = self._as(times).expand(lead)
        if self.n_obstacles == 0:
            return torch.full((*lead, 0), _INF, dtype=self.dtype, device=self.device)
        parts = []
        for g in self._groups:
            diff = p[..., None, :] - g.pos  # (..., M, 3)
            if g.vel is not None:
                diff = diff - g.vel * t[..., None, None]
            x = (diff[..., None, :] @ g.rot)[..., 0, :]  # (..., M, 3): x_i = sum_j diff_j R_ji
            sz = g.sizes
            if g.code == 0:
                d = box_sdf(x, sz)
            elif g.code == 1:
                d = sphere_sdf(x, sz[:, 0])
            elif g.code == 2:
                d = cylinder_sdf(x, sz[:, 0], sz[:, 1])
            else:
                d = capsule_sdf(x, sz[:, 0], sz[:, 1])
            if g.reach is not None:
                d = d - g.reach[:, 0] - g.reach[:, 1] * t[..., None]
            if g.appear is not None:
                d = torch.where(g.appear > t[..., None], _INF, d)
            parts.append(d)
        return torch.cat(parts, dim=-1)[..., self._inverse_order]

    def sphere_distances(self, centers: Tensor, times: Tensor | float = 0.0) -> tuple[Tensor, Tensor]:
        r"""Distances of the spheres, centres ``(N, S, 3)`` at times ``(N,)`` (or a scalar): to the
        obstacles :math:`d_k(c_s, t) - r_s` ``(N, S, n)``, and to the table :math:`z_s - r_s - h`
        ``(N, S)`` (``+inf`` for the base spheres, and everywhere when the table is not checked)."""
        c = self._as(centers)
        t = self._as(times)
        t = t[..., None] if t.ndim > 0 else t  # (N, 1): broadcasts over the spheres
        d_obs = self.obstacle_distances(c, t) - self.radii[:, None]
        if self.table_height is None:
            d_tab = torch.full(c.shape[:-1], _INF, dtype=self.dtype, device=self.device)
        else:
            d_tab = torch.where(self.table_spheres, c[..., 2] - self.radii - self.table_height, _INF)
        return d_obs, d_tab

    def sdf(self, q: Tensor, times: Tensor | float = 0.0) -> Tensor:
        r""":math:`\mathrm{SDF}(q, t) = \min_{s, k} (d_k(c_s(q), t) - r_s)` (table included) of
        configurations ``(N, 7)`` at times ``(N,)`` or a scalar -> ``(N,)``; ``+inf`` when nothing is
        there. The value of numpy :meth:`~cadp_gym.safety.barriers.Barriers.sdf`'s first output."""
        q = self._as(q).reshape(-1, fr3.NUM_JOINTS)
        t = self._as(times).expand(q.shape[0])
        return self._closest(*self.sphere_distances(self.sphere_centers(self.frames(q)), t))

    @staticmethod
    def _closest(d_obs: Tensor, d_tab: Tensor) -> Tensor:
        both = torch.cat([d_obs, d_tab[..., None]], dim=-1).flatten(-2)  # (N, S * (n + 1))
        return both.min(dim=-1).values

    # ------------------------------------------------------------------ dynamics
    def inverse_dynamics(self, q: Tensor, qd: Tensor, qdd: Tensor, frames: Tensor | None = None) -> Tensor:
        r""":math:`\tau = M(q)\ddot q + C(q, \dot q)\dot q + g(q)`: three ``(..., 7)`` -> ``(..., 7)``.

        The cumulative-sum RNEA of :meth:`~cadp_gym.safety.model.RobotModel.inverse_dynamics`
        (world-frame vectors, :math:`a_{o_1} = -g`):

        .. math::
            w_i = \sum_{j \le i} \dot q_j z_j, \quad
            \dot w_i = \sum_{j \le i} (\ddot q_j z_j + w_{j-1} \times \dot q_j z_j), \quad
            a_{o_{i+1}} = a_{o_i} + \dot w_i \times r_i + w_i \times (w_i \times r_i),

        .. math::
            F_i = m_i a_{o_i} + \dot w_i \times h_i + w_i \times (w_i \times h_i), \quad
            N_i = I_i \dot w_i + w_i \times I_i w_i + h_i \times a_{o_i},

        .. math::
            \tau_i = z_i \cdot \Big(\sum_{k \ge i} N_k + o_k \times F_k - o_i \times \sum_{k \ge i} F_k\Big)
            + \text{armature}_i\, \ddot q_i .

        ``frames`` (:meth:`frames` of the same ``q``) saves the kinematics. No damping term.
        """
        qd, qdd = self._as(qd), self._as(qdd)
        f = self.frames(q) if frames is None else frames
        R = f[..., 1:, :3, :3]  # (..., 7, 3, 3)
        z = R[..., 2]  # (..., 7, 3): the joint axes (third columns)
        o = f[..., 1:, :3, 3]  # (..., 7, 3)
        wz = qd[..., None] * z
        w = torch.cumsum(wz, dim=-2)
        w_prev = torch.cat([torch.zeros_like(w[..., :1, :]), w[..., :-1, :]], dim=-2)
        dw = torch.cumsum(qdd[..., None] * z + cross(w_prev, wz), dim=-2)
        r = o[..., 1:, :] - o[..., :-1, :]  # (..., 6, 3)
        inc = cross(dw[..., :-1, :], r) + cross(w[..., :-1, :], cross(w[..., :-1, :], r))
        a = torch.cumsum(torch.cat([(-self.gravity).expand_as(inc[..., :1, :]), inc], dim=-2), dim=-2)
        h = (R @ self.first[:, :, None])[..., 0]  # (..., 7, 3)
        inertia = R @ self.inertia @ R.transpose(-1, -2)  # about o_i, world axes
        Iw = (inertia @ w[..., None])[..., 0]
        F = self.mass[:, None] * a + cross(dw, h) + cross(w, cross(w, h))
        N = (inertia @ dw[..., None])[..., 0] + cross(w, Iw) + cross(h, a)

        def suffix_sum(x: Tensor) -> Tensor:  # sum over k >= i along the joint axis
            return torch.flip(torch.cumsum(torch.flip(x, dims=(-2,)), dim=-2), dims=(-2,))

        moment = suffix_sum(N + cross(o, F)) - cross(o, suffix_sum(F))
        return (z * moment).sum(dim=-1) + self.armature * qdd

    # ------------------------------------------------------------------ all barriers
    def speed_limit(self, tcp: Tensor) -> Tensor:
        """``v_max`` at tool-centre-point positions ``(..., 3)`` -> ``(...)``, lowered inside the
        speed zones (axis-aligned boxes, boundary included); no gradient (piecewise constant)."""
        v = torch.full(tcp.shape[:-1], self.limits.v_max, dtype=self.dtype, device=self.device)
        p = tcp.detach()
        for center, half, v_zone in self._zones:
            inside = ((p - center).abs() <= half).all(dim=-1)
            v = torch.where(inside, v.clamp(max=v_zone), v)
        return v

    def evaluate(
        self, q: Tensor, dt: float | Tensor, t0: float | Tensor = 0.0, qd0: Tensor | None = None, start: int = 0
    ) -> dict[str, Tensor]:
        r"""The four barriers of ``q`` ``(B, T, 7)`` with period ``dt`` and start time ``t0`` (each a
        scalar or one per trajectory, ``(B,)``): name -> ``(B, T)``, equal to numpy
        :meth:`~cadp_gym.safety.barriers.Barriers.evaluate`'s ``values``.

        .. math::
            B_{col} = \mathrm{SDF}(q_k, t_0 + k\,dt) - \delta_{safe}, \quad
            B_{joint} = \min_j \min(q_j - q^{min}_j, q^{max}_j - q_j) - m_q,

        .. math::
            B_{vel} = \min\big(v_{max}(q)^2 - \lVert \dot q \rVert^2, \min_j (\dot q^{max\,2}_j - \dot q_j^2)\big),
            \quad B_{dyn} = \min_j (\tau^{max\,2}_j - \tau_j^2), \quad \tau = \mathrm{RNEA}(q, \dot q, \ddot q)
            + D \dot q,

        with :math:`\dot q, \ddot q` from :meth:`finite_differences` over the whole trajectory. Waypoints
        before ``start`` read ``+inf``; waypoints with a non-finite entry read ``-inf`` (and are zeroed
        for the differences, as in numpy).
        """
        q = self._as(q)
        if q.ndim != 3 or q.shape[-1] != fr3.NUM_JOINTS:
            raise ValueError(f"q must have shape (B, T, {fr3.NUM_JOINTS}), got {tuple(q.shape)}")
        b, T, _ = q.shape
        if not 0 <= start <= T:
            raise ValueError(f"start must be in [0, {T}], got {start}")
        lim = self.limits
        finite = torch.isfinite(q).all(dim=-1)  # (B, T)
        qs = torch.where(finite[..., None], q, torch.zeros_like(q))
        qd, qdd = self.finite_differences(qs, dt, qd0)
        n_t = T - start
        dtb = self._as(dt).reshape(-1).expand(b)  # (B,)
        k = torch.arange(start, T, dtype=self.dtype, device=self.device)
        t0b = self._as(t0).reshape(-1, 1)  # (B or 1, 1)
        times = (t0b + dtb[:, None] * k[None, :]).reshape(-1)  # (B * n_t,)
        qq = qs[:, start:].reshape(-1, fr3.NUM_JOINTS)
        v = qd[:, start:].reshape(-1, fr3.NUM_JOINTS)
        a = qdd[:, start:].reshape(-1, fr3.NUM_JOINTS)
        frames = self.frames(qq)  # (N, 8, 4, 4)
        sdf = self._closest(*self.sphere_distances(self.sphere_centers(frames), times))
        joint = torch.minimum(qq - self.q_min, self.q_max - qq).amin(dim=-1) - lim.joint_margin
        v_lim: Tensor | float = self.speed_limit(self.tcp(frames)) if self._zones else lim.v_max
        vel = torch.minimum(v_lim**2 - (v * v).sum(dim=-1), (self.qd_max**2 - v**2).amin(dim=-1))
        tau = self.inverse_dynamics(qq, v, a, frames) + self.damping * v
        trq = (self.tau_max**2 - tau**2).amin(dim=-1)

        def full(x: Tensor) -> Tensor:
            x = x.reshape(b, n_t)
            if start > 0:
                x = torch.cat([torch.full((b, start), _INF, dtype=self.dtype, device=self.device), x], dim=1)
            return torch.where(finite, x, -_INF)

        return {
            "collision": full(sdf - lim.delta_safe),
            "joint": full(joint),
            "velocity": full(vel),
            "torque": full(trq),
        }

    @staticmethod
    def composite(values: Mapping[str, Tensor]) -> Tensor:
        r"""Eq. 6, :math:`B = \min(B_{col}, B_{joint}, B_{vel}, B_{dyn})` elementwise: ``(B, T)``."""
        return functools.reduce(torch.minimum, [values[name] for name in BARRIER_NAMES])
