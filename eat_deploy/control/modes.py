"""The controller's modes (``eat_telemetry_t.mode``) and the exit code of each safety event."""

from __future__ import annotations

from eat_deploy.control.safety import SafetyEvent
from eat_deploy.exit_codes import ExitCode
from lcm_types.channels import RunMode as Mode

#: the exit code of a trip on each event (others: ERROR)
EVENT_EXIT = {
    SafetyEvent.STALE_STATE: ExitCode.STALE,
    SafetyEvent.STALE_IMU: ExitCode.STALE_IMU,
    SafetyEvent.TILT: ExitCode.TILT,
    SafetyEvent.NON_FINITE: ExitCode.BAD_ACTION,
    SafetyEvent.JOINT_POSITION_LIMIT: ExitCode.BAD_ACTION,
    SafetyEvent.JOINT_VELOCITY_LIMIT: ExitCode.TILT,
    SafetyEvent.DISTANCE_LIMIT: ExitCode.TILT,
    SafetyEvent.INFERENCE_OVERRUN: ExitCode.OVERRUN,
}


__all__ = ["EVENT_EXIT", "Mode"]
