"""The FR3 collision model: capsules per link, and a sphere cover of them for batched distances.

The capsules are franka_description's coarse self-collision capsules of the FR3
(frankaemika/franka_description ``robots/common/franka_arm.xacro``, macro ``collision_capsule``:
"radius" is the capsule radius, "length" the distance between the two cap centres), each given
here by its segment end points in the link's DH frame, plus our end effector: a capsule of 8 cm
diameter on the flange that ends at the tool centre point. MuJoCo simulates exactly these capsules.

Sphere cover. A capsule with segment ``[p0, p1]`` (length ``L``) and radius ``r`` is covered by
``n`` spheres of radius ``R = r + eps`` centred at evenly spaced points of the segment with spacing
``s <= 2 sqrt(R^2 - r^2)``: a point of the capsule at axial offset ``x`` from the nearest centre
(``|x| <= s/2``) and radial distance ``rho <= r`` lies at ``sqrt(x^2 + rho^2) <=
sqrt(s^2/4 + r^2) <= R`` from it, and the end caps lie in the end spheres. So the union of the
spheres contains the capsule, and a distance measured from the spheres never exceeds the distance
from the capsule (sound), by at most ``eps`` (tight).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cadp_gym.robot import fr3
from cadp_gym.robot.kinematics import link_frames

__all__ = ["Capsule", "CAPSULES", "SphereCover", "sphere_cover", "BASE_LINKS"]

FloatArray = NDArray[np.float64]

# Links that sit on the table (the fixed base and the link that turns about the vertical axis above
# it): their contact with the table is not a collision.
BASE_LINKS = (0, 1)


@dataclass(frozen=True)
class Capsule:
    """A capsule rigidly attached to DH frame ``link`` (0 = base, 7 = the last link)."""

    name: str
    link: int
    p0: tuple[float, float, float]  # segment end, in the link frame (m)
    p1: tuple[float, float, float]
    radius: float  # m

    @property
    def center(self) -> FloatArray:
        return (np.asarray(self.p0) + np.asarray(self.p1)) / 2

    @property
    def half_length(self) -> float:
        return float(np.linalg.norm(np.asarray(self.p1) - np.asarray(self.p0)) / 2)


def _z(name: str, link: int, center: tuple[float, float, float], length: float, r: float) -> Capsule:
    x, y, z = center
    return Capsule(name, link, (x, y, z - length / 2), (x, y, z + length / 2), r)


_C45 = math.cos(math.pi / 4)
_EE_Z0 = fr3.FLANGE_D + fr3.EE_RADIUS  # the EE capsule's segment, in frame 7
_EE_Z1 = fr3.FLANGE_D + fr3.TCP_OFFSET - fr3.EE_RADIUS

CAPSULES: tuple[Capsule, ...] = (
    Capsule("link0", 0, (-0.09, 0.0, 0.06), (-0.06, 0.0, 0.06), 0.06),
    _z("link1", 1, (0.0, 0.0, -0.1915), 0.283, 0.06),
    _z("link2", 2, (0.0, 0.0, 0.0), 0.12, 0.06),
    _z("link3", 3, (0.0, 0.0, -0.145), 0.15, 0.06),
    _z("link4", 4, (0.0, 0.0, 0.0), 0.12, 0.06),
    _z("link5a", 5, (0.0, 0.0, -0.26), 0.10, 0.06),
    _z("link5b", 5, (0.0, 0.08, -0.13), 0.14, 0.025),
    _z("link6", 6, (0.0, 0.0, -0.03), 0.08, 0.05),
    _z("link7a", 7, (0.0, 0.0, 0.01), 0.14, 0.04),
    # The x-direction capsule of link 7, in franka_description's link7_sc frame (rotated pi/4 about z).
    Capsule("link7b", 7, (0.055 * _C45, 0.055 * _C45, 0.082), (0.065 * _C45, 0.065 * _C45, 0.082), 0.03),
    Capsule("ee", 7, (0.0, 0.0, _EE_Z0), (0.0, 0.0, _EE_Z1), fr3.EE_RADIUS),
)


@dataclass(frozen=True)
class SphereCover:
    """Spheres that contain the collision capsules. ``S`` spheres.

    Attributes:
        link: ``(S,)`` the DH frame each sphere is attached to.
        centers: ``(S, 3)`` centres in that frame.
        radii: ``(S,)`` radii.
        capsule: ``(S,)`` index into :data:`CAPSULES` of the capsule each sphere covers.
    """

    link: NDArray[np.int64]
    centers: FloatArray
    radii: FloatArray
    capsule: NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.radii.shape[0])

    def world_centers(self, q: ArrayLike) -> FloatArray:
        """Sphere centres in the base frame: ``(..., 7)`` -> ``(..., S, 3)``."""
        frames = link_frames(q)[..., self.link, :, :]  # (..., S, 4, 4)
        return np.einsum("...sij,sj->...si", frames[..., :3, :3], self.centers) + frames[..., :3, 3]


def sphere_cover(eps: float = 0.01, capsules: tuple[Capsule, ...] = CAPSULES) -> SphereCover:
    """Cover each capsule by spheres of radius ``r + eps`` (see the module docstring)."""
    if not eps > 0:
        raise ValueError(f"eps must be > 0, got {eps}")
    links, centers, radii, owner = [], [], [], []
    for k, cap in enumerate(capsules):
        p0, p1 = np.asarray(cap.p0), np.asarray(cap.p1)
        length = float(np.linalg.norm(p1 - p0))
        big_r = cap.radius + eps
        spacing = 2.0 * math.sqrt(big_r**2 - cap.radius**2)
        n = max(1, math.ceil(length / spacing - 1e-12)) + 1 if length > 0 else 1
        for t in np.linspace(0.0, 1.0, n):
            links.append(cap.link)
            centers.append(p0 + t * (p1 - p0))
            radii.append(big_r)
            owner.append(k)
    return SphereCover(
        link=np.asarray(links, dtype=np.int64),
        centers=np.asarray(centers, dtype=np.float64),
        radii=np.asarray(radii, dtype=np.float64),
        capsule=np.asarray(owner, dtype=np.int64),
    )
