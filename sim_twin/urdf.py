"""The Mini Cheetah of an embodiment as a URDF, for viewers (Foxglove's 3D panel), without MuJoCo.

The kinematic tree is the twin's (:mod:`sim_twin.model`), from the same constants
(:mod:`sim_twin.robot`) and the same embodiment geometry (hip spacing, shanks): link ``trunk``, and
per leg ``{leg}_abad_link``, ``{leg}_thigh``, ``{leg}_shank`` and the fixed ``{leg}_foot`` (the foot
sphere's centre); revolute joints ``{leg}_abad`` (+x), ``{leg}_hip`` and ``{leg}_knee`` (-y), so q is
the robot's q with no remapping.  :func:`joints` is the one table: :func:`urdf` writes it as XML and
the live view (``eat_deploy.live``) turns it into frame transforms, so the link names are the frame ids.

Visual only: the URDF carries no inertias (the twin's physics is the MJCF built by
:mod:`sim_twin.model`); the link radii are drawing sizes.
"""

from __future__ import annotations

from dataclasses import dataclass
from xml.sax.saxutils import quoteattr

import numpy as np

from sim_twin import robot
from sim_twin.embodiment import STOCK, Embodiment

ROBOT_NAME = "mini_cheetah"
TRUNK = "trunk"
#: the abad link is drawn as the abad motor housing [m]; thighs and shanks use the MJCF's capsule radii
ABAD_RADIUS = 0.035
COLOURS = {"trunk": (0.75, 0.15, 0.12, 1.0), "abad": (0.3, 0.3, 0.33, 1.0), "thigh": (0.25, 0.25, 0.28, 1.0),
           "shank": (0.6, 0.6, 0.62, 1.0), "foot": (0.1, 0.1, 0.1, 1.0)}


@dataclass(frozen=True)
class Joint:
    """One joint of the tree: the child frame sits at ``origin`` in the parent frame, rotated by q about ``axis``."""

    name: str
    parent: str
    child: str
    origin: tuple[float, float, float]
    #: unit axis in the parent (= child at q 0) frame; None: a fixed joint
    axis: tuple[float, float, float] | None
    #: index of q in the robot's flat 12-vector (None: fixed)
    index: int | None


def link_names() -> tuple[str, ...]:
    """Every link (frame id), trunk first, then per leg abad link, thigh, shank, foot."""
    return (TRUNK, *(f"{leg}_{part}" for leg in robot.LEGS for part in ("abad_link", "thigh", "shank", "foot")))


def joints(e: Embodiment = STOCK) -> list[Joint]:
    """The joints of a Mini Cheetah of shape ``e``, in robot order per leg (abad, hip, knee), then the foot."""
    out: list[Joint] = []
    hips = e.hip_positions()
    for leg, name in enumerate(robot.LEGS):
        side = float(robot.SIDE_SIGN[leg])
        abad, thigh, shank = f"{name}_abad_link", f"{name}_thigh", f"{name}_shank"
        out += [
            Joint(f"{name}_abad", TRUNK, abad, tuple(float(v) for v in hips[leg]), (1.0, 0.0, 0.0), 3 * leg),
            Joint(f"{name}_hip", abad, thigh, (0.0, side * robot.ABAD_LINK, 0.0), (0.0, -1.0, 0.0), 3 * leg + 1),
            Joint(f"{name}_knee", thigh, shank, (0.0, side * robot.KNEE_Y_OFFSET, -robot.THIGH_LINK),
                  (0.0, -1.0, 0.0), 3 * leg + 2),
            Joint(f"{name}_foot_fixed", shank, f"{name}_foot", (0.0, 0.0, -float(e.shanks[leg])), None, None),
        ]
    return out


def _vec(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def _visual(geometry: str, colour: str, xyz=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0)) -> str:
    rgba = _vec(COLOURS[colour])
    return (f'    <visual><origin xyz="{_vec(xyz)}" rpy="{_vec(rpy)}"/><geometry>{geometry}</geometry>'
            f'<material name="{colour}"><color rgba="{rgba}"/></material></visual>\n')


def _link(name: str, e: Embodiment) -> str:
    if name == TRUNK:
        size = (e.hip_to_hip, robot.BODY_SIZE[1], robot.BODY_SIZE[2])
        body = _visual(f'<box size="{_vec(size)}"/>', "trunk")
    else:
        leg, part = name.split("_", 1)
        shank = float(e.shanks[robot.leg_index(leg)])
        if part == "abad_link":  # the hip motor, its axis along y
            body = _visual(f'<cylinder radius="{ABAD_RADIUS}" length="{2 * robot.ABAD_LINK:.6g}"/>', "abad",
                           rpy=(np.pi / 2, 0.0, 0.0))
        elif part == "thigh":
            body = _visual(f'<cylinder radius="{robot.THIGH_RADIUS}" length="{robot.THIGH_LINK:.6g}"/>', "thigh",
                           xyz=(0.0, 0.0, -robot.THIGH_LINK / 2))
        elif part == "shank":
            length = shank - robot.FOOT_RADIUS
            body = _visual(f'<cylinder radius="{robot.SHANK_RADIUS}" length="{length:.6g}"/>', "shank",
                           xyz=(0.0, 0.0, -length / 2))
        else:
            body = _visual(f'<sphere radius="{robot.FOOT_RADIUS}"/>', "foot")
    return f"  <link name={quoteattr(name)}>\n{body}  </link>\n"


def _joint(j: Joint) -> str:
    head = f"  <joint name={quoteattr(j.name)} type=\"{'fixed' if j.axis is None else 'revolute'}\">\n"
    body = (f"    <parent link={quoteattr(j.parent)}/>\n    <child link={quoteattr(j.child)}/>\n"
            f'    <origin xyz="{_vec(j.origin)}" rpy="0 0 0"/>\n')
    if j.axis is not None:
        i = j.index
        body += (f'    <axis xyz="{_vec(j.axis)}"/>\n'
                 f'    <limit lower="{robot.Q_LOWER[i]:.6g}" upper="{robot.Q_UPPER[i]:.6g}" '
                 f'effort="{robot.SPINE_TORQUE_LIMIT[i]:.6g}" velocity="{robot.NO_LOAD_SPEED[i]:.6g}"/>\n')
    return head + body + "  </joint>\n"


def urdf(e: Embodiment = STOCK) -> str:
    """The URDF text of a Mini Cheetah of shape ``e`` (visual geometry, joint limits of :mod:`sim_twin.robot`)."""
    parts = [f'<?xml version="1.0"?>\n<!-- Mini Cheetah, embodiment {e}; generated by sim_twin.urdf -->\n',
             f"<robot name={quoteattr(ROBOT_NAME)}>\n"]
    parts += [_link(name, e) for name in link_names()]
    parts += [_joint(j) for j in joints(e)]
    parts.append("</robot>\n")
    return "".join(parts)


__all__ = ["Joint", "ROBOT_NAME", "TRUNK", "joints", "link_names", "urdf"]
