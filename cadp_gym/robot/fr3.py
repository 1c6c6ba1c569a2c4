"""The Franka Research 3 facts: the one source every model in the package is built from.

Everything here is a public figure, with its source beside it. The MuJoCo model
(:mod:`cadp_gym.robot.mjcf`), the Pinocchio model (:mod:`cadp_gym.robot.dynamics`), the batched
forward kinematics (:mod:`cadp_gym.robot.kinematics`) and the collision spheres
(:mod:`cadp_gym.robot.collision`) all read these arrays, so what is verified is what is simulated.

Frames: link ``i`` (i = 1..7) has the Craig (modified) DH frame ``i``; franka_description's URDF
link frames coincide with these, which is why its inertial parameters can be used as they are.
The transform from frame ``i-1`` to frame ``i`` is

    T_i(q_i) = RotX(alpha_i) · TransX(a_i) · RotZ(q_i) · TransZ(d_i).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "NUM_JOINTS",
    "DH_A",
    "DH_D",
    "DH_ALPHA",
    "FLANGE_D",
    "TCP_OFFSET",
    "EE_INERTIAL",
    "Q_MIN",
    "Q_MAX",
    "QD_MAX",
    "TAU_MAX",
    "QDD_MAX",
    "Q_HOME",
    "JOINT_DAMPING",
    "JOINT_ARMATURE",
    "LinkInertial",
    "LINK_INERTIALS",
    "EE_RADIUS",
    "EE_LENGTH",
    "EE_MASS",
]

NUM_JOINTS = 7

# Craig DH table of the FR3 (the same as the Panda's). Source: Franka's robot documentation,
# "Denavit-Hartenberg parameters" (frankaemika.github.io/docs/control_parameters.html).
DH_A = np.array([0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088])
DH_D = np.array([0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0])
DH_ALPHA = np.array([0.0, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2])
# Flange frame: TransZ(0.107) from frame 7 (same source).
FLANGE_D = 0.107

# Joint limits. Source: frankaemika/franka_description robots/fr3/joint_limits.yaml.
# These are the limits the barriers and the costs use (MuJoCo Menagerie's fr3.xml uses wider ranges).
Q_MIN = np.array([-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159])
Q_MAX = np.array([2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159])
QD_MAX = np.array([2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26])  # rad/s
TAU_MAX = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])  # N m
# Joint acceleration limit of the FR3. Source: libfranka include/franka/rate_limiting.h.
QDD_MAX = np.full(NUM_JOINTS, 10.0)  # rad/s^2

# A common "ready" pose of the Franka arms (elbow up, flange pointing down).
Q_HOME = np.array([0.0, 0.0, 0.0, -np.pi / 2, 0.0, np.pi / 2, np.pi / 4])

# Joint damping (N m s/rad) and rotor armature (kg m^2). Source: MuJoCo Menagerie franka_fr3/fr3.xml.
JOINT_DAMPING = np.full(NUM_JOINTS, 0.21)
JOINT_ARMATURE = np.array([0.195, 0.195, 0.195, 0.195, 0.074, 0.074, 0.074])


@dataclass(frozen=True)
class LinkInertial:
    """Mass (kg), centre of mass (m, in the link's DH frame) and inertia about the CoM (kg m^2)."""

    mass: float
    com: tuple[float, float, float]
    # (xx, yy, zz, xy, xz, yz): the order of MuJoCo's ``fullinertia`` attribute.
    inertia: tuple[float, float, float, float, float, float]

    def inertia_matrix(self) -> NDArray[np.float64]:
        """The symmetric 3x3 inertia tensor about the centre of mass."""
        xx, yy, zz, xy, xz, yz = self.inertia
        return np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])


# Source: frankaemika/franka_description robots/fr3/inertials.yaml (links 0-7, URDF link frames).
LINK_INERTIALS: tuple[LinkInertial, ...] = (
    LinkInertial(2.3966, (-0.0172, 0.0004, 0.0745), (0.0090, 0.0115, 0.0085, 0.0, 0.0020, 0.0)),
    LinkInertial(
        2.9274653454,
        (0.0000004128, -0.0181251324, -0.0386035970),
        (
            0.023927316485107913,
            0.0224821613275756,
            0.006350098258530016,
            1.3317903455714081e-05,
            -0.00011404774918616684,
            -0.0019950320628240115,
        ),
    ),
    LinkInertial(
        2.9355370338,
        (0.0031828864, -0.0743221644, 0.0088146084),
        (
            0.041938946257609425,
            0.02514514885014724,
            0.06170214472888839,
            0.00020257331521090626,
            0.004077784227179924,
            -0.0042252158006570156,
        ),
    ),
    LinkInertial(
        2.2449013699,
        (0.0407015686, -0.0048200565, -0.0289730823),
        (
            0.02410142547240885,
            0.01974053266708178,
            0.019044494482244823,
            0.002404694559042109,
            -0.002856269270114313,
            -0.002104212683891874,
        ),
    ),
    LinkInertial(
        2.6155955791,
        (-0.0459100965, 0.0630492960, -0.0085187868),
        (
            0.03452998321913202,
            0.028881621933049058,
            0.04125471171146641,
            0.01322552265982813,
            0.01015142998484113,
            -0.0009762833870704552,
        ),
    ),
    LinkInertial(
        2.3271207594,
        (-0.0016039605, 0.0292536262, -0.0972965990),
        (
            0.051610278463662895,
            0.04787729713371481,
            0.016423625579357254,
            -0.005715173387783472,
            -0.0035673167625872135,
            0.010673985108535986,
        ),
    ),
    LinkInertial(
        1.8170376524,
        (0.0597131221, -0.0410294666, -0.0101692726),
        (
            0.005412333594383447,
            0.014058329545509979,
            0.016080817924212554,
            0.006193456360285834,
            0.0014219289306117652,
            -0.0013140753741120031,
        ),
    ),
    LinkInertial(
        0.6271432862,
        (0.0045225817, 0.0086261921, -0.0161633251),
        (
            0.00021092389150104718,
            0.00017718568002411474,
            5.993190599659971e-05,
            -2.433299114461931e-05,
            4.564480393778983e-05,
            8.744070223226438e-05,
        ),
    ),
)

# The end effector is our own tool, not the Franka Hand: a solid cylinder of 8 cm diameter on the
# flange. Its length puts the tool centre point where the Franka Hand's is, 0.1034 m past the
# flange (franka_description robots/common/franka_hand.xacro, the "tcp" frame).
EE_RADIUS = 0.04
TCP_OFFSET = 0.1034
EE_LENGTH = TCP_OFFSET
EE_MASS = 0.5  # kg; a light aluminium tool, our choice

# The tool as a solid cylinder, in the flange frame (its axis is the flange's z).
EE_INERTIAL = LinkInertial(
    EE_MASS,
    (0.0, 0.0, EE_LENGTH / 2),
    (
        EE_MASS * (3 * EE_RADIUS**2 + EE_LENGTH**2) / 12.0,
        EE_MASS * (3 * EE_RADIUS**2 + EE_LENGTH**2) / 12.0,
        EE_MASS * EE_RADIUS**2 / 2.0,
        0.0,
        0.0,
        0.0,
    ),
)
