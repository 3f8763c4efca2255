"""The exit codes of every ``eat-deploy`` command: one number, one meaning, everywhere.

docs/robot.md ("Exit codes") shows this table; ``tests/test_cli_conventions.py`` checks that the
two agree.  A command returns ``ExitCode.X`` (``raise typer.Exit(ExitCode.X)`` or
``UserError(msg, ExitCode.X)``), never a bare number.
"""

from __future__ import annotations

import enum


class ExitCode(enum.IntEnum):
    """What a command's exit status says; :attr:`meaning` is the one-line description."""

    OK = 0
    ERROR = 1
    USAGE = 2
    REFUSED = 3
    STALE = 4
    TILT = 5
    BAD_ACTION = 6
    OVERRUN = 7
    DAMAGED_LOG = 8
    POLICY_DIFFERS = 9
    NOTHING_TO_COMPARE = 10
    TAKEOVER = 11
    STALE_IMU = 12
    LOG_FAILED = 13
    SECOND_GAMEPAD = 14
    INTERRUPTED = 130

    @property
    def meaning(self) -> str:
        return MEANINGS[self]


MEANINGS: dict[ExitCode, str] = {
    ExitCode.OK: "done (run and demo: --seconds completed, or a gamepad stop)",
    ExitCode.ERROR: "internal error (a bug); run and demo send damping on the way out",
    ExitCode.USAGE: "usage error or unusable input: a bad option, an unreadable input file, an output that "
                    "cannot be written, a missing extra; nothing was sent or written",
    ExitCode.REFUSED: "run and demo refused to start the policy: no fresh state, robot tilted, embodiment outside "
                      "the policy's range, another command sender, a second state publisher or gamepad, no guard "
                      "(or one that took over), failed warm-up or unusable joint offsets",
    ExitCode.STALE: "run and demo: the robot's state went stale (older than 50 ms) during the run, or the "
                    "guard's status (older than 0.5 s)",
    ExitCode.TILT: "run and demo: the robot left its envelope during the run: the trunk tilted (roll or pitch of "
                   "0.5 rad or more), a joint faster than its no-load speed, or beyond --radius",
    ExitCode.BAD_ACTION: "run and demo: bad action (NaN/Inf, a value above 25, a policy exception, non-finite "
                         "targets)",
    ExitCode.OVERRUN: "run: one policy inference took longer than 50 ms",
    ExitCode.DAMAGED_LOG: "the input log is damaged; its readable part was used",
    ExitCode.POLICY_DIFFERS: "replay --check-policy: the re-run policy differs from the log by more than --tolerance",
    ExitCode.NOTHING_TO_COMPARE: "replay --check-policy, --twin or estimate: the log holds nothing to compare",
    ExitCode.TAKEOVER: "guard: took over with a soft stop (the reason is in --json and eat_guard_status); run: "
                       "stopped because the guard took over",
    ExitCode.STALE_IMU: "run and demo: the IMU stream (microstrain) went stale (older than 50 ms) during the run: the "
                        "own velocity estimate has no IMU",
    ExitCode.LOG_FAILED: "run: writing --log failed (a full disk): the log stopped and the robot kept walking, or "
                         "soft-stopped with --log-required",
    ExitCode.SECOND_GAMEPAD: "run: a second gamepad (two publishers of gamepad_lcmt on interface) appeared during the "
                             "run: the soft stop (before the start: refused, 3)",
    ExitCode.INTERRUPTED: "Ctrl-C, SIGTERM or SIGHUP (run, demo and guard: after the soft stop and damping)",
}
