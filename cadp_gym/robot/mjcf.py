"""The FR3 as MJCF, generated from :mod:`cadp_gym.robot.fr3` and :mod:`cadp_gym.robot.collision`.

Body ``link{i}`` carries DH frame ``i``: its pose in ``link{i-1}`` is the constant part of
``T_i = RotX(alpha_i) TransX(a_i) TransZ(d_i) · RotZ(q_i)``, i.e. position
``(a_i, -sin(alpha_i) d_i, cos(alpha_i) d_i)`` and orientation ``RotX(alpha_i)``, and its hinge
turns about the body's z axis. Body ``tool`` is our end effector on the flange; it holds the sites
``flange`` (the DH flange frame) and ``ee`` (the tool centre point).

Contacts: robot geoms have ``contype=1, conaffinity=0`` and the world's geoms
``contype=0, conaffinity=1``, so MuJoCo makes contacts only between the robot and what is not the
robot (self-collision is not simulated; the base links never collide with the table).
"""

from __future__ import annotations

import math

import numpy as np

from cadp_gym.robot import fr3
from cadp_gym.robot.collision import BASE_LINKS, CAPSULES

__all__ = [
    "ROBOT_CONTYPE",
    "ROBOT_CONAFFINITY",
    "WORLD_CONTYPE",
    "WORLD_CONAFFINITY",
    "MECHANICAL_STOP_MARGIN",
    "robot_default_xml",
    "robot_body_xml",
    "robot_actuator_xml",
    "robot_contact_xml",
    "robot_only_mjcf",
]

ROBOT_CONTYPE, ROBOT_CONAFFINITY = 1, 0
WORLD_CONTYPE, WORLD_CONAFFINITY = 0, 1
# The simulated joints stop this far (rad) beyond franka_description's limits, like the mechanical
# stops of the real arm (Menagerie's fr3.xml ranges are 0.035-0.16 rad wider). Our choice.
MECHANICAL_STOP_MARGIN = 0.1


def _fmt(values: object) -> str:
    return " ".join(f"{float(v):.12g}" for v in np.ravel(np.asarray(values, dtype=float)))


def _inertial_xml(inertial: fr3.LinkInertial) -> str:
    return f'<inertial pos="{_fmt(inertial.com)}" mass="{inertial.mass:.12g}" fullinertia="{_fmt(inertial.inertia)}"/>'


def _capsule_geoms(link: int, offset: float = 0.0, exclude: tuple[str, ...] = ()) -> str:
    out = []
    for cap in CAPSULES:
        if cap.link != link or cap.name in exclude:
            continue
        p0 = np.asarray(cap.p0) - (0, 0, offset)
        p1 = np.asarray(cap.p1) - (0, 0, offset)
        cls = "tool" if cap.name == "ee" else "link"
        out.append(
            f'<geom name="{cap.name}" class="{cls}" type="capsule" '
            f'fromto="{_fmt(p0)} {_fmt(p1)}" size="{cap.radius:.12g}"/>'
        )
    return "".join(out)


def _tool_inertial_xml() -> str:
    return _inertial_xml(fr3.EE_INERTIAL)


def robot_default_xml() -> str:
    """The ``<default>`` classes of the robot (to go inside the model's ``<default>``)."""
    return (
        '<default class="fr3">'
        f'<joint type="hinge" axis="0 0 1" limited="true"/>'
        f'<geom contype="{ROBOT_CONTYPE}" conaffinity="{ROBOT_CONAFFINITY}" group="0"/>'
        '<default class="link"><geom rgba="0.92 0.92 0.95 1"/></default>'
        '<default class="tool"><geom rgba="0.25 0.25 0.3 1"/></default>'
        "</default>"
    )


def robot_body_xml() -> str:
    """The kinematic tree, from ``link0`` (fixed to the world at the origin) to ``tool``."""
    parts = [f'<body name="link0" childclass="fr3">{_inertial_xml(fr3.LINK_INERTIALS[0])}']
    parts.append(_capsule_geoms(0))
    for i in range(fr3.NUM_JOINTS):
        a, d, alpha = fr3.DH_A[i], fr3.DH_D[i], fr3.DH_ALPHA[i]
        pos = (a, -math.sin(alpha) * d, math.cos(alpha) * d)
        quat = (math.cos(alpha / 2), math.sin(alpha / 2), 0.0, 0.0)
        lo = fr3.Q_MIN[i] - MECHANICAL_STOP_MARGIN
        hi = fr3.Q_MAX[i] + MECHANICAL_STOP_MARGIN
        parts.append(
            f'<body name="link{i + 1}" pos="{_fmt(pos)}" quat="{_fmt(quat)}">'
            f"{_inertial_xml(fr3.LINK_INERTIALS[i + 1])}"
            f'<joint name="joint{i + 1}" range="{lo:.12g} {hi:.12g}" '
            f'damping="{fr3.JOINT_DAMPING[i]:.12g}" armature="{fr3.JOINT_ARMATURE[i]:.12g}"/>'
            f"{_capsule_geoms(i + 1, exclude=('ee',))}"
        )
    parts.append(
        f'<body name="tool" pos="0 0 {fr3.FLANGE_D:.12g}">{_tool_inertial_xml()}'
        f"{_capsule_geoms(7, offset=fr3.FLANGE_D, exclude=('link7a', 'link7b'))}"
        '<site name="flange" pos="0 0 0" size="0.005" rgba="1 0 0 1" group="4"/>'
        f'<site name="ee" pos="0 0 {fr3.TCP_OFFSET:.12g}" size="0.005" rgba="0 1 0 1" group="4"/>'
        "</body>"
    )
    parts.append("</body>" * fr3.NUM_JOINTS)
    parts.append("</body>")
    return "".join(parts)


def robot_actuator_xml() -> str:
    """Torque motors on the seven joints, limited to the FR3 torque limits."""
    return "".join(
        f'<motor name="tau{i + 1}" joint="joint{i + 1}" ctrllimited="true" '
        f'ctrlrange="{-fr3.TAU_MAX[i]:.12g} {fr3.TAU_MAX[i]:.12g}"/>'
        for i in range(fr3.NUM_JOINTS)
    )


def robot_contact_xml() -> str:
    """Exclusions: the base links never touch the table (a world geom)."""
    return "".join(f'<exclude body1="world" body2="link{k}"/>' for k in BASE_LINKS)


def robot_only_mjcf(timestep: float = 0.001) -> str:
    """A model with the robot alone (for Pinocchio's MJCF parser, which reads the first body)."""
    return (
        '<mujoco model="fr3">'
        '<compiler angle="radian" autolimits="true"/>'
        f'<option timestep="{timestep:.12g}" integrator="implicitfast"/>'
        f"<default>{robot_default_xml()}</default>"
        f"<worldbody>{robot_body_xml()}</worldbody>"
        f"<actuator>{robot_actuator_xml()}</actuator>"
        "</mujoco>"
    )
