"""The soft stop: stand, lower to a crouch, then damp, instead of a damping collapse in place.

Damping alone (kp 0) drops a walking robot from standing height wherever its legs happen to be.
The soft stop first puts all four feet under the trunk in the stand pose, holds it a moment,
lowers the trunk over about a second to a crouch, and only then damps, so the trunk sinks the last
few centimetres onto the ground instead of falling from standing height.

Phases, from the measured pose ``q0`` at the stop (time since the stop began):

=======  ===================================  ====================================================
phase    time                                 targets
=======  ===================================  ====================================================
stand    0 .. T_stand (>= STAND_S)            minimum-jerk from q0 (clamped into the target
                                              limits) to the stand pose ``robot.DEFAULT_POSE``,
                                              at most STAND_RATE rad/s on average per joint
hold     + HOLD_S                             the stand pose
lower    + LOWER_S                            minimum-jerk from the stand pose to CROUCH_POSE
damp     after                                kp 0, kd ``safety.DAMPING_KD``, for good
=======  ===================================  ====================================================

Stand, hold and lower use the stand-up's gains (``safety.stand_gains()``, kp 40, kd 1.0).

**Damping at once** where standing is itself unsafe: the trunk tilted to the tilt limit or
beyond, or a non-finite measured pose or orientation (:func:`unsafe_to_stand`); and where nothing
holds the robot up (the last command was already damping, or none was sent), which the caller
says with ``holding=False``.  A stop that is under way switches to damping at once on the same
conditions (:meth:`SoftStop.damp_now`).

The crouch: hip -1.2, knee 2.4 rad (abad as in the stand pose) keeps each foot under its hip
and brings the trunk from 0.28 m to 0.14 m on the stock shape; from there damping lets it down
onto the ground (measured in the twin, (0.3, 0.2, 0.2): stand 0.276 m, crouch 0.137 m, level
within 0.01 rad; (0.3, 0.15, 0.15): 0.247 m and 0.125 m).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from eat_deploy.control import safety
from sim_twin import robot

#: the crouch the soft stop lowers to: abad as in the stand pose, hip -1.2, knee 2.4 rad
CROUCH_POSE = np.array([v for side in robot.SIDE_SIGN for v in (0.1 * side, -1.2, 2.4)])
#: shortest time to reach the stand pose from the measured pose [s]
STAND_S = 0.3
#: average joint speed limit on the way to the stand pose [rad/s] (a folded robot takes 0.54 s)
STAND_RATE = 2.0
#: the stand is held this long with all feet down [s]
HOLD_S = 0.2
#: the lowering to the crouch [s]
LOWER_S = 1.0


def min_jerk(s: float) -> float:
    """Minimum-jerk profile on [0, 1]: zero speed and acceleration at both ends, monotone."""
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


class Phase(enum.Enum):
    STAND = "stand"
    HOLD = "hold"
    LOWER = "lower"
    DAMP = "damp"


@dataclass(frozen=True)
class Target:
    """One soft-stop command: joint targets [rad], gains, and the phase it belongs to."""

    q_des: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    phase: Phase

    @property
    def damping(self) -> bool:
        return self.phase == Phase.DAMP


def unsafe_to_stand(q: np.ndarray | None, rpy: np.ndarray | None) -> safety.Check:
    """Why standing is unsafe (damp at once): no or non-finite pose, non-finite orientation, tilt."""
    if q is None or rpy is None:
        return safety.Check(safety.SafetyEvent.NON_FINITE, "no measured pose or orientation to stand from")
    finite = safety.check_finite("measured q", q)
    if not finite.ok:
        return finite
    return safety.check_tilt(rpy)


def stand_time(q0: np.ndarray) -> float:
    """How long the stand phase takes from ``q0``: STAND_S, longer when a joint is far from the stand."""
    dist = float(np.max(np.abs(robot.DEFAULT_POSE - np.clip(q0, safety.JOINT_LOWER, safety.JOINT_UPPER))))
    return max(STAND_S, dist / STAND_RATE)


def soft_stop_target(q0: np.ndarray, elapsed: float) -> Target:
    """The soft stop's command ``elapsed`` seconds after it began from the measured pose ``q0``."""
    start = np.clip(np.asarray(q0, dtype=np.float64), safety.JOINT_LOWER, safety.JOINT_UPPER)
    t_stand = stand_time(start)
    kp, kd = safety.stand_gains()
    if elapsed < t_stand:
        q = start + (robot.DEFAULT_POSE - start) * min_jerk(elapsed / t_stand)
        return Target(q, kp, kd, Phase.STAND)
    elapsed -= t_stand
    if elapsed < HOLD_S:
        return Target(robot.DEFAULT_POSE.copy(), kp, kd, Phase.HOLD)
    elapsed -= HOLD_S
    if elapsed < LOWER_S:
        q = robot.DEFAULT_POSE + (CROUCH_POSE - robot.DEFAULT_POSE) * min_jerk(elapsed / LOWER_S)
        return Target(q, kp, kd, Phase.LOWER)
    kp, kd = safety.damping_gains()
    return Target(CROUCH_POSE.copy(), kp, kd, Phase.DAMP)


def duration(q0: np.ndarray) -> float:
    """Seconds from the start of a soft stop from ``q0`` to its damping."""
    return stand_time(np.asarray(q0, dtype=np.float64)) + HOLD_S + LOWER_S


class SoftStop:
    """One soft stop under way: targets by time, and the switch to damping at once."""

    def __init__(self, q0: np.ndarray | None, t0: float, damp_reason: str = "") -> None:
        self.t0 = t0
        self.q0 = None if q0 is None else np.asarray(q0, dtype=np.float64).copy()
        #: why it damps at once ("" while it stands and lowers)
        self.damp_reason = damp_reason
        self._damp_at: float | None = t0 if damp_reason or self.q0 is None else None

    @classmethod
    def begin(cls, q: np.ndarray | None, rpy: np.ndarray | None, t0: float, holding: bool = True) -> SoftStop:
        """Start from the measured pose: damping at once if standing is unsafe or nothing holds the robot up."""
        unsafe = unsafe_to_stand(q, rpy)
        if not unsafe.ok:
            return cls(q, t0, damp_reason=unsafe.detail)
        if not holding:
            return cls(q, t0, damp_reason="nothing holds the robot up: no command with kp > 0 in force")
        return cls(q, t0)

    def damp_now(self, t: float, reason: str) -> None:
        """Standing became unsafe during the stop (tilt, non-finite state): damping from ``t`` on."""
        if self._damp_at is None:
            self._damp_at = t
            self.damp_reason = reason

    @property
    def damped_at_once(self) -> bool:
        return self._damp_at == self.t0

    def damping_from(self) -> float:
        """Time at which damping begins (planned or already switched)."""
        if self._damp_at is not None:
            return self._damp_at
        return self.t0 + duration(self.q0)

    def target(self, t: float) -> Target:
        if self._damp_at is not None and t >= self._damp_at:
            kp, kd = safety.damping_gains()
            q = self.q0 if self.q0 is not None and np.all(np.isfinite(self.q0)) else np.zeros(robot.NUM_JOINTS)
            return Target(q.copy(), kp, kd, Phase.DAMP)
        return soft_stop_target(self.q0, t - self.t0)


__all__ = [
    "CROUCH_POSE",
    "HOLD_S",
    "LOWER_S",
    "Phase",
    "STAND_RATE",
    "STAND_S",
    "SoftStop",
    "Target",
    "duration",
    "min_jerk",
    "soft_stop_target",
    "unsafe_to_stand",
]
