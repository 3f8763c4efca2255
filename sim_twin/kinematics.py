"""Leg kinematics of Cheetah-Software (``computeLegJacobianAndPosition``), batched.

Foot positions are in the hip frame: body-aligned axes, origin at the leg's abad pivot.
These are the formulas the robot uses to fill ``leg_control_data.p`` and ``.v``.
Symbols: l1 = abad link + knee y-offset (times the side sign), l2 = thigh, l3 = shank.
"""

from __future__ import annotations

import numpy as np

from sim_twin import robot

_L1S = (robot.ABAD_LINK + robot.KNEE_Y_OFFSET) * robot.SIDE_SIGN
_L2 = robot.THIGH_LINK


def _trig(q: np.ndarray):
    q = np.asarray(q, dtype=np.float64).reshape(*np.shape(q)[:-1], 4, 3)
    q1, q2, q3 = q[..., 0], q[..., 1], q[..., 2]
    q23 = q2 + q3
    return np.sin(q1), np.cos(q1), np.sin(q2), np.cos(q2), np.sin(q23), np.cos(q23)


def foot_position(q: np.ndarray, shanks: np.ndarray) -> np.ndarray:
    """Foot centres in the hip frames: q (..., 12) robot order, shanks (4,) -> (..., 4, 3)."""
    s1, c1, s2, c2, s23, c23 = _trig(q)
    l3 = np.asarray(shanks, dtype=np.float64)
    reach = l3 * c23 + _L2 * c2
    out = np.empty((*s1.shape, 3))
    out[..., 0] = l3 * s23 + _L2 * s2
    out[..., 1] = _L1S * c1 + s1 * reach
    out[..., 2] = _L1S * s1 - c1 * reach
    return out


def foot_jacobian(q: np.ndarray, shanks: np.ndarray) -> np.ndarray:
    """d(foot position)/dq per leg: (..., 12) -> (..., 4, 3, 3), rows x/y/z, columns abad/hip/knee."""
    s1, c1, s2, c2, s23, c23 = _trig(q)
    l3 = np.asarray(shanks, dtype=np.float64)
    reach = l3 * c23 + _L2 * c2
    dreach_hip = -(l3 * s23 + _L2 * s2)
    dreach_knee = -l3 * s23
    jac = np.zeros((*s1.shape, 3, 3))
    jac[..., 0, 1] = reach
    jac[..., 0, 2] = l3 * c23
    jac[..., 1, 0] = -_L1S * s1 + c1 * reach
    jac[..., 1, 1] = s1 * dreach_hip
    jac[..., 1, 2] = s1 * dreach_knee
    jac[..., 2, 0] = _L1S * c1 + s1 * reach
    jac[..., 2, 1] = -c1 * dreach_hip
    jac[..., 2, 2] = -c1 * dreach_knee
    return jac


def foot_velocity(q: np.ndarray, qd: np.ndarray, shanks: np.ndarray) -> np.ndarray:
    """Foot velocities in the hip frames, J(q) qd: (..., 12) -> (..., 4, 3)."""
    return foot_state(q, qd, shanks)[1]


def foot_state(q: np.ndarray, qd: np.ndarray, shanks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Foot positions and velocities J(q) qd together, sharing the trigonometry (twin hot path).

    With R = l3 cos(q2 + q3) + l2 cos q2 and p_x = l3 sin(q2 + q3) + l2 sin q2:
    dR = -p_x qd2 - l3 sin(q2 + q3) qd3, so J qd needs no explicit Jacobian.
    """
    q = np.asarray(q, dtype=np.float64).reshape(*np.shape(q)[:-1], 4, 3)
    angles = q.copy()
    angles[..., 2] += q[..., 1]  # (q1, q2, q2 + q3): one sin and one cos call for all
    s, c = np.sin(angles), np.cos(angles)
    s1, s2, s23 = s[..., 0], s[..., 1], s[..., 2]
    c1, c2, c23 = c[..., 0], c[..., 1], c[..., 2]
    qd = np.asarray(qd, dtype=np.float64).reshape(s1.shape + (3,))
    qd1, qd2, qd3 = qd[..., 0], qd[..., 1], qd[..., 2]
    l3 = np.asarray(shanks, dtype=np.float64)
    l3s23, l3c23 = l3 * s23, l3 * c23
    reach = l3c23 + _L2 * c2
    px = l3s23 + _L2 * s2
    py = _L1S * c1 + s1 * reach
    pz = _L1S * s1 - c1 * reach
    dreach = -px * qd2 - l3s23 * qd3
    p = np.empty(s1.shape + (3,))
    v = np.empty(s1.shape + (3,))
    p[..., 0], p[..., 1], p[..., 2] = px, py, pz
    v[..., 0] = (l3c23 + _L2 * c2) * qd2 + l3c23 * qd3
    v[..., 1] = -pz * qd1 + s1 * dreach
    v[..., 2] = py * qd1 - c1 * dreach
    return p, v
