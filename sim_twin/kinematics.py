"""Leg kinematics of Cheetah-Software (``computeLegJacobianAndPosition``), batched.

Foot positions are in the hip frame: body-aligned axes, origin at the leg's abad pivot.
These are the formulas the robot uses to fill ``leg_control_data.p`` and ``.v``.
"""

from __future__ import annotations

import numpy as np

from sim_twin import robot


def _split(q: np.ndarray, shanks: np.ndarray):
    q = np.asarray(q, dtype=np.float64).reshape(*np.shape(q)[:-1], 4, 3)
    l1 = robot.ABAD_LINK + robot.KNEE_Y_OFFSET
    l2 = robot.THIGH_LINK
    l3 = np.asarray(shanks, dtype=np.float64)
    return q[..., 0], q[..., 1], q[..., 2], l1 * robot.SIDE_SIGN, l2, l3


def foot_position(q: np.ndarray, shanks: np.ndarray) -> np.ndarray:
    """Foot centres in the hip frames: q (..., 12) robot order, shanks (4,) -> (..., 4, 3)."""
    q1, q2, q3, l1s, l2, l3 = _split(q, shanks)
    s1, c1 = np.sin(q1), np.cos(q1)
    reach = l3 * np.cos(q2 + q3) + l2 * np.cos(q2)
    return np.stack(
        [
            l3 * np.sin(q2 + q3) + l2 * np.sin(q2),
            l1s * c1 + s1 * reach,
            l1s * s1 - c1 * reach,
        ],
        axis=-1,
    )


def foot_jacobian(q: np.ndarray, shanks: np.ndarray) -> np.ndarray:
    """d(foot position)/dq per leg: (..., 12) -> (..., 4, 3, 3), rows x/y/z, columns abad/hip/knee."""
    q1, q2, q3, l1s, l2, l3 = _split(q, shanks)
    s1, c1 = np.sin(q1), np.cos(q1)
    s2, c2 = np.sin(q2), np.cos(q2)
    s23, c23 = np.sin(q2 + q3), np.cos(q2 + q3)
    reach = l3 * c23 + l2 * c2
    zero = np.zeros_like(q1)
    jac = np.stack(
        [
            np.stack([zero, l3 * c23 + l2 * c2, l3 * c23], axis=-1),
            np.stack(
                [-l1s * s1 + c1 * reach, -s1 * (l3 * s23 + l2 * s2), -s1 * l3 * s23], axis=-1
            ),
            np.stack([l1s * c1 + s1 * reach, c1 * (l3 * s23 + l2 * s2), c1 * l3 * s23], axis=-1),
        ],
        axis=-2,
    )
    return jac


def foot_velocity(q: np.ndarray, qd: np.ndarray, shanks: np.ndarray) -> np.ndarray:
    """Foot velocities in the hip frames, J(q) qd: (..., 12) -> (..., 4, 3)."""
    qd = np.asarray(qd, dtype=np.float64).reshape(*np.shape(qd)[:-1], 4, 3)
    return np.einsum("...ij,...j->...i", foot_jacobian(q, shanks), qd)
