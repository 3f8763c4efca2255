"""The wire's names: every LCM channel of eat-deploy and the codes its messages carry.

One place for them (docs/protocol.md, "Channels", lists who publishes and subscribes each): every
publisher, subscriber, log reader and test takes the channel names and the mode, event and reason codes
from here.  The codes are the tables in the ``.lcm`` files (``lcm_types/lcm/``); what a code makes a
program do (a guard reason's exit code, a safety event's trip) stays with that program.
"""

from __future__ import annotations

import enum

# -- the robot's channels (Cheetah-Software, robot/src/RobotRunner.cpp), the twin's too -------------
#: joint state, ``leg_control_data_lcmt``, 500 Hz
LEG_DATA = "leg_control_data"
#: the robot's state estimate, ``state_estimator_lcmt``, 500 Hz
STATE_ESTIMATOR = "state_estimator"
#: the IMU, ``microstrain_lcmt``, 1 kHz
IMU = "microstrain"
#: the command actually applied, ``leg_control_command_lcmt``, 500 Hz
APPLIED_COMMAND = "leg_control_command"
#: the joint command the robot executes (``MiniCheetahSpi_Controller``), ``leg_control_command_lcmt``
COMMAND = "spi_debug_cmd"
#: the operator's gamepad, ``gamepad_lcmt`` (Cheetah-Software's ``interface`` channel)
GAMEPAD = "interface"
#: the robot's pose for viewers, ``cheetah_visualization_lcmt``, 60 Hz (the twin)
VISUALIZATION = "main_cheetah_visualization"

# -- eat-deploy's own channels ---------------------------------------------------------------------
#: run's telemetry, ``eat_telemetry_t``, one per policy step
TELEMETRY = "eat_telemetry"
#: run's commands to the guard, ``eat_run_cmd_t``
RUN_COMMAND = "eat_run_cmd"
#: the guard's status, ``eat_guard_status_t``, 10 Hz and at every change
GUARD_STATUS = "eat_guard_status"
#: run's own velocity estimate, ``state_estimator_lcmt``, with each command (logs and viewers)
OWN_ESTIMATE = "eat_estimate"
#: the twin's status (ground truth, fell, paused), ``eat_twin_status_t``, 10 Hz
TWIN_STATUS = "eat_twin_status"
#: commands to the twin (reset, pause, push, embodiment, terrain), ``eat_twin_control_t``
TWIN_CONTROL = "eat_twin_control"


class RunMode(enum.IntEnum):
    """``eat_telemetry_t.mode`` (and ``eat_run_cmd_t.mode``): the controller's mode."""

    WAITING = 0
    STANDING_UP = 1
    READY = 2
    POLICY = 3
    DAMPING = 4
    STOPPED = 5


class SafetyEvent(enum.IntEnum):
    """``eat_telemetry_t.safety_event``: the event that triggered in a step (0: none)."""

    NONE = 0
    STALE_STATE = 1
    TILT = 2
    JOINT_POSITION_LIMIT = 3
    JOINT_VELOCITY_LIMIT = 4
    NON_FINITE = 5
    TARGET_STEP_LIMIT = 6
    INFERENCE_OVERRUN = 7
    OPERATOR_STOP = 8
    SEQUENCE_ERROR = 9
    DISTANCE_LIMIT = 10
    STALE_IMU = 11

    @property
    def label(self) -> str:
        return self.name.lower().replace("_", " ")


class GuardMode(enum.IntEnum):
    """``eat_guard_status_t.mode``."""

    STARTING = 0
    WAITING = 1
    FORWARDING = 2
    SOFT_STOP = 3
    DAMPING = 4
    STOPPED = 5

    @property
    def label(self) -> str:
        return self.name.lower().replace("_", " ")


class GuardReason(enum.IntEnum):
    """``eat_guard_status_t.reason``: why the guard took over (0: it has not)."""

    NONE = 0
    SILENCE = 1
    SEQUENCE = 2
    BAD_COMMAND = 3
    STALE_GAMEPAD = 4
    STALE_STATE = 5
    NONFINITE_STATE = 6
    TILT = 7
    JOINT_VELOCITY = 8
    DISTANCE = 9
    OPERATOR_STOP = 10
    INTERRUPTED = 11
    END = 12

    @property
    def label(self) -> str:
        return self.name.lower()


#: ``eat_run_cmd_t.mode`` of a sender's last command (the controller's *stopped*)
LAST_COMMAND_MODE = int(RunMode.STOPPED)

__all__ = [
    "APPLIED_COMMAND", "COMMAND", "GAMEPAD", "GUARD_STATUS", "IMU", "LAST_COMMAND_MODE", "LEG_DATA",
    "OWN_ESTIMATE", "RUN_COMMAND", "STATE_ESTIMATOR", "TELEMETRY", "TWIN_CONTROL", "TWIN_STATUS",
    "VISUALIZATION", "GuardMode", "GuardReason", "RunMode", "SafetyEvent",
]
