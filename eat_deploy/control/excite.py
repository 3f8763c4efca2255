"""``calibrate excite`` on the robot: send the identification excitation over LCM and log it.

The commands come from :func:`calibration.twin_id.excitation` (t, q_des, kp, kd at 50 Hz); each
goes out on ``spi_debug_cmd`` at its time and into the log, with everything the robot sends
back.  Whatever happens, 0.5 s of damping at 50 Hz follows before the log is closed.
"""

from __future__ import annotations

import time
from pathlib import Path

COMMAND = "spi_debug_cmd"
#: damping sent after the excitation (or an interruption) before the log closes, one command per PERIOD_S
DAMPING_S = 0.5
PERIOD_S = 0.02


def _wait_until(lc, t: float) -> None:
    """Handle incoming messages (into the log) until monotonic time ``t``."""
    from sim_twin import lcm_io

    while (wait := t - time.monotonic()) > 0:
        lcm_io.handle_timeout(lc, max(1, int(wait * 1000)))


def excite_live(cmds, log: Path, lc) -> dict:
    """Send ``cmds`` on ``lc`` at their times and log in and out; what was sent and where it went."""
    import numpy as np

    from eat_deploy.control import safety
    from eat_deploy.control.telemetry import LcmRecorder
    from lcm_types.fast import encode_leg_control_command

    zero = np.zeros(12)
    rec = LcmRecorder(log, lc, own_channels=(COMMAND,))
    sent = 0

    def send(q, kp, kd):
        data = encode_leg_control_command(zero, zero, q, zero, zero, zero, zero, zero, kp, kd)
        lc.publish(COMMAND, data)
        rec.write(COMMAND, data)

    t0 = time.monotonic()
    try:
        for t, q, kp, kd in cmds:
            _wait_until(lc, t0 + t)
            send(q, kp, kd)
            sent += 1
    finally:  # at the command rate: a message looped back must not make this loop spin
        kp, kd = safety.damping_gains()
        t1 = time.monotonic()
        for k in range(round(DAMPING_S / PERIOD_S)):
            send(cmds[0][1], kp, kd)
            _wait_until(lc, t1 + (k + 1) * PERIOD_S)
        rec.close()
    return {"log": str(log), "commands": sent, "events": rec.events, "seconds": round(cmds[-1][0] + 0.02, 3)}
