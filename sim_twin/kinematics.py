"""Leg kinematics of Cheetah-Software (``computeLegJacobianAndPosition``), batched.

Foot positions are in the hip frame: body-aligned axes, origin at the leg's abad pivot.
These are the formulas the robot uses to fill ``leg_control_data.p`` and ``.v``.
Symbols: l1 = abad link + knee y-offset (times the side sign), l2 = thigh, l3 = shank.
"""

from __future__ import annotations

import math

import numpy as np

from sim_twin import robot

_L1S = (robot.ABAD_LINK + robot.KNEE_Y_OFFSET) * robot.SIDE_SIGN
_L2 = robot.THIGH_LINK
_L1S_LIST = _L1S.tolist()


def leg_trig(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sin, cos), each (..., 4, 4): of each leg's abad, hip, knee and hip + knee angles, q (..., 12) robot order.
    One pass for every function here that takes ``trig`` (the training env shares it between them)."""
    q = np.asarray(q, dtype=np.float64).reshape(*np.shape(q)[:-1], 4, 3)
    angles = np.empty((*q.shape[:-1], 4))
    angles[..., :3] = q
    np.add(q[..., 1], q[..., 2], out=angles[..., 3])
    return np.sin(angles), np.cos(angles)


def _trig(q: np.ndarray, trig: tuple[np.ndarray, np.ndarray] | None = None):
    sin, cos = leg_trig(q) if trig is None else trig
    return sin[..., 0], cos[..., 0], sin[..., 1], cos[..., 1], sin[..., 3], cos[..., 3]


def foot_position(q: np.ndarray, shanks: np.ndarray, trig: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Foot centres in the hip frames: q (..., 12) robot order, shanks (4,) -> (..., 4, 3); ``trig``:
    :func:`leg_trig` of q, if already computed."""
    s1, c1, s2, c2, s23, c23 = _trig(q, trig)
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


def foot_velocity(q: np.ndarray, qd: np.ndarray, shanks: np.ndarray,
                  trig: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Foot velocities in the hip frames, J(q) qd: (..., 12) -> (..., 4, 3) (``trig`` as :func:`foot_position`).

    :func:`foot_jacobian`'s rows applied to qd without forming J (the training env calls this for every env
    at every physics step): with R the leg's reach and p_x its forward reach,
    dR = -p_x qd2 - l3 s23 qd3, as in :func:`foot_state`.
    """
    s1, c1, s2, c2, s23, c23 = _trig(q, trig)
    qd = np.reshape(qd, (*np.shape(qd)[:-1], 4, 3))
    d1, d2, d3 = qd[..., 0], qd[..., 1], qd[..., 2]
    l3 = np.asarray(shanks, dtype=np.float64)
    l3s23, l3c23 = l3 * s23, l3 * c23
    reach = l3c23 + _L2 * c2
    px = l3s23 + _L2 * s2
    py = _L1S * c1 + s1 * reach
    pz = _L1S * s1 - c1 * reach
    dreach = -px * d2 - l3s23 * d3
    out = np.empty((*s1.shape, 3))
    out[..., 0] = reach * d2 + l3c23 * d3
    out[..., 1] = -pz * d1 + s1 * dreach
    out[..., 2] = py * d1 - c1 * dreach
    return out


def foot_state(q: np.ndarray, qd: np.ndarray, shanks: np.ndarray) -> tuple[list[float], list[float]]:
    """One robot's foot positions and velocities J(q) qd, as two flat 12-lists (twin hot path).

    The formulas of :func:`foot_position` and :func:`foot_jacobian`, fused and in plain floats:
    for 12 joints NumPy's per-call cost dominates (15 us against 5 us; the twin publishes this
    at 500 Hz).  With R = l3 cos(q2 + q3) + l2 cos q2 and p_x = l3 sin(q2 + q3) + l2 sin q2,
    dR = -p_x qd2 - l3 sin(q2 + q3) qd3, so J qd needs no explicit Jacobian.
    """
    q, qd, l3s = q.tolist(), qd.tolist(), np.asarray(shanks, dtype=np.float64).tolist()
    p: list[float] = []
    v: list[float] = []
    for leg in range(4):
        q1, q2, q3 = q[3 * leg:3 * leg + 3]
        d1, d2, d3 = qd[3 * leg:3 * leg + 3]
        l3, l1 = l3s[leg], _L1S_LIST[leg]
        s1, c1 = math.sin(q1), math.cos(q1)
        s2, c2 = math.sin(q2), math.cos(q2)
        l3s23, l3c23 = l3 * math.sin(q2 + q3), l3 * math.cos(q2 + q3)
        reach, px = l3c23 + _L2 * c2, l3s23 + _L2 * s2
        py, pz = l1 * c1 + s1 * reach, l1 * s1 - c1 * reach
        dreach = -px * d2 - l3s23 * d3
        p += (px, py, pz)
        v += (reach * d2 + l3c23 * d3, -pz * d1 + s1 * dreach, py * d1 - c1 * dreach)
    return p, v
