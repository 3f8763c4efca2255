"""Gamepad steering: the sticks of ``gamepad_lcmt`` become the policy's (vx, vy, yaw rate) command.

The mapping is Cheetah-Software's ``DesiredStateCommand`` (common/src/Controllers/DesiredStateCommand.cpp,
as its locomotion controllers read it): forward speed from ``leftStickAnalog[1]``, lateral speed from
``-leftStickAnalog[0]``, yaw rate from ``-rightStickAnalog[0]``, with its dead band of 0.075 around
centre.  Each axis is scaled to the policy's command range (stick +1 to the range's top, -1 to its
bottom, linear from the dead band's edge), and the command moves toward the sticks at a limited rate,
so a flicked stick never steps the policy's command.

Modes: *walk* follows the sticks; *stand* holds the zero command (the v2 experts stand still on zero).
The X button toggles them; ``run --yes`` starts in walk.  A gamepad stream older than
:data:`STALE_S` counts as centred sticks: the robot comes to a stand, it does not keep walking on the
last reading.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_twin.policy_io import COMMAND_RANGES
from sim_twin.text import shown

#: DesiredStateCommand's ``deadbandRegion``: stick readings within this of centre are zero
DEAD_ZONE = 0.075
#: a gamepad reading older than this [s] is the zero command
STALE_S = 0.5
#: the command's rate limit per axis: vx, vy [m/s^2], yaw rate [rad/s^2]
RATE_LIMIT = np.array([1.5, 1.5, 3.0])


@dataclass(frozen=True)
class Sticks:
    """One gamepad reading: the analog sticks (x, y each, -1..1) and the stand/walk toggle button (X)."""

    left: tuple[float, float]
    right: tuple[float, float]
    toggle: bool
    received_at: float


def stick_axis(value: float, lo: float, hi: float) -> float:
    """One stick axis (-1..1) as a command in [lo, hi] (lo <= 0 <= hi): zero inside the dead band, then linear
    to ``hi`` at +1 and to ``lo`` at -1."""
    v = float(np.clip(value, -1.0, 1.0))
    if abs(v) <= DEAD_ZONE:
        return 0.0
    s = (abs(v) - DEAD_ZONE) / (1.0 - DEAD_ZONE)
    return s * hi if v > 0 else s * lo


def stick_command(sticks: Sticks, ranges=COMMAND_RANGES) -> np.ndarray:
    """(vx, vy, yaw rate) the sticks ask for, DesiredStateCommand's axes and signs."""
    (vx_lo, vx_hi), (vy_lo, vy_hi), (wz_lo, wz_hi) = ranges
    return np.array([
        stick_axis(sticks.left[1], vx_lo, vx_hi),
        stick_axis(-sticks.left[0], vy_lo, vy_hi),
        stick_axis(-sticks.right[0], wz_lo, wz_hi),
    ])


def check_command(values) -> tuple[float, float, float]:
    """A fixed (vx, vy, yaw rate) command: three finite numbers inside :data:`COMMAND_RANGES`, else ValueError."""
    if len(values) != 3 or not all(np.isfinite(values)):
        raise ValueError("expected three finite numbers vx,vy,yaw (m/s, m/s, rad/s)")
    for v, (lo, hi), name in zip(values, COMMAND_RANGES, ("vx", "vy", "yaw"), strict=True):
        if not lo <= v <= hi:
            raise ValueError(f"{name} {shown(v)} is outside the policies' training range [{lo:g}, {hi:g}]")
    return tuple(float(v) for v in values)


class Steering:
    """The command the policy sees, updated once per policy step from the latest gamepad reading."""

    def __init__(self, ranges=COMMAND_RANGES, walking: bool = True) -> None:
        self.ranges = ranges
        self.walking = walking
        self.command = np.zeros(3)
        self._toggle_held = True  # a button held at start-up is not a press
        self.toggles = 0

    def target(self, sticks: Sticks | None, now: float) -> np.ndarray:
        """What the sticks ask for now: zero when standing, without a reading or with a stale one."""
        if sticks is None or now - sticks.received_at > STALE_S or not self.walking:
            return np.zeros(3)
        return stick_command(sticks, self.ranges)

    def update(self, sticks: Sticks | None, now: float, dt: float) -> np.ndarray:
        """One policy step: the toggle's press edge, then the command moved toward the target."""
        pressed = sticks is not None and sticks.toggle and now - sticks.received_at <= STALE_S
        if pressed and not self._toggle_held:
            self.walking = not self.walking
            self.toggles += 1
        self._toggle_held = pressed
        step = RATE_LIMIT * dt
        self.command = self.command + np.clip(self.target(sticks, now) - self.command, -step, step)
        return self.command.copy()
