"""Which feet are on the ground, from what the robot sends: the contact detector of the own estimate.

Under the SPI controller the Mini Cheetah never sets a contact phase (Cheetah-Software's
``ContactEstimator`` passes through what the convex MPC's gait schedule sets), so a controller that
wants to trust only its stance feet must detect contact itself.  Two cues, both from
``leg_control_data`` and the IMU, as in Bledt et al., "Contact Model Fusion for Event-Based
Locomotion in Unstructured Terrains" (ICRA 2018), without the gait phase:

* **load**: the ground's normal force on the foot from the joint torques through the leg Jacobian.
  ``tau_est`` on the Mini Cheetah is the commanded torque (feed-forward plus the joint PD on the latest
  encoders), not a measured one; in stance it carries the body's weight all the same.  Hip and knee
  move the foot in the leg's plane (the frame turned by the abad angle), so their two torques give the
  in-plane force through a 2x2 Jacobian with determinant ``l2 l3 sin(q_knee)``; its normal part is the
  ground's normal force within the cosine of the trunk's tilt and the abad angle.
* **height**: the foot's height along the world's up axis relative to the lowest foot; a swinging foot
  is higher than the others.

A foot enters contact when loaded above ``force_on`` *and* within ``height_on`` of the lowest foot, and
leaves it below ``force_off`` *or* above ``height_off`` (hysteresis).  Its trust ramps from 0 to 1 over
``trust_ramp_s`` after touchdown (the role of the source's trust window) and drops to 0 at lift-off.
A foot that is on the ground but slips is the estimator's business (its innovation gate), not this
module's.  Everything is batched over robots: (B, 4) per quantity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_twin import robot

#: the knee's sine is kept at least this far from 0 (a straight knee gives no normal force estimate)
_MIN_SIN_KNEE = 0.1


@dataclass(frozen=True)
class ContactParams:
    """The detector's thresholds (measured in the twin: docs/twin.md, "The own estimate")."""

    force_on: float = 10.0  # normal force for touchdown [N]
    force_off: float = 5.0  # normal force for lift-off [N]
    height_on: float = 0.015  # touchdown within this of the lowest foot [m]
    height_off: float = 0.025  # lift-off above this [m]
    trust_ramp_s: float = 0.03  # trust 0 -> 1 after touchdown [s]


def normal_force(sin: np.ndarray, cos: np.ndarray, tau: np.ndarray, shanks: np.ndarray) -> np.ndarray:
    """(B, 4) the ground's normal force on each foot [N] from the hip and knee torques (module docstring).

    ``sin``, ``cos`` from :func:`sim_twin.kinematics.leg_trig`; ``tau`` (B, 4, 3) joint torques, robot order;
    ``shanks`` (B, 4).
    With ``tau = J^T F`` (F the force the foot applies), the in-plane system is
    ``tau_hip = R Fx + px Fz`` and ``tau_knee = l3 c23 Fx + l3 s23 Fz`` (R = l3 c23 + l2 c2 the leg's reach,
    px = l3 s23 + l2 s2), so the ground's normal force is ``-Fz = (l3 c23 tau_hip - R tau_knee) / (l2 l3 s3)``.
    """
    l3c23 = shanks * cos[:, :, 3]
    reach = l3c23 + robot.THIGH_LINK * cos[:, :, 1]
    s3 = sin[:, :, 2]
    s3 = np.copysign(np.maximum(np.abs(s3), _MIN_SIN_KNEE), s3)
    return (l3c23 * tau[:, :, 1] - reach * tau[:, :, 2]) / (robot.THIGH_LINK * shanks * s3)


class ContactDetector:
    """Per-foot contact with hysteresis and a trust ramp, for B robots updated every ``dt``."""

    def __init__(self, batch: int, dt: float, params: ContactParams = ContactParams()) -> None:
        if not (params.force_off <= params.force_on and params.height_on <= params.height_off):
            raise ValueError("contact hysteresis needs force_off <= force_on and height_on <= height_off")
        self.batch, self.dt, self.params = batch, dt, params
        self._ramp = dt / params.trust_ramp_s
        self.contact = np.zeros((batch, 4), dtype=bool)
        self.trust = np.zeros((batch, 4))
        self.force = np.zeros((batch, 4))

    def reset(self, ids: np.ndarray | None = None) -> None:
        sel = slice(None) if ids is None else ids
        self.contact[sel] = False
        self.trust[sel] = 0.0

    def update(self, force: np.ndarray, height: np.ndarray) -> np.ndarray:
        """Trust (B, 4) from the normal forces [N] and the feet's heights along world up [m] (any origin)."""
        p = self.params
        above = height - height.min(axis=1, keepdims=True)
        on = (force > p.force_on) & (above < p.height_on)
        stay = (force >= p.force_off) & (above <= p.height_off)
        self.contact = on | (self.contact & stay)  # touchdown implies stay: on the thresholds' order
        self.trust = np.minimum(self.trust + self._ramp, 1.0) * self.contact
        self.force = force
        return self.trust


__all__ = ["ContactDetector", "ContactParams", "normal_force"]
