"""The guard's modes and takeover reasons: the codes of ``eat_guard_status_t`` and what each one does.

Each reason says whether it is a fault (the guard's exit code reports the first fault) and whether
standing is unsafe with it (damping at once instead of the soft stop).  The exit codes are the shared
ones (:mod:`eat_deploy.exit_codes`): every fault is ``TAKEOVER`` (11), the reason itself is in the
guard's ``--json`` and in ``eat_guard_status_t.reason``.
"""

from __future__ import annotations

import enum

from eat_deploy.exit_codes import ExitCode


class Mode(enum.IntEnum):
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


class Reason(enum.IntEnum):
    """``eat_guard_status_t.reason``: why the guard took over."""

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

    @property
    def fault(self) -> bool:
        """A fault of run, the link, the gamepad or the robot (not the operator's or the guard's own end)."""
        return self not in (Reason.NONE, Reason.OPERATOR_STOP, Reason.INTERRUPTED, Reason.END)

    @property
    def damps_at_once(self) -> bool:
        """Standing is unsafe: damping at once, no soft stop."""
        return self in (Reason.TILT, Reason.NONFINITE_STATE)

    @property
    def exit_code(self) -> ExitCode:
        return _EXIT[self]


_EXIT = {
    Reason.NONE: ExitCode.OK,
    Reason.OPERATOR_STOP: ExitCode.OK,
    Reason.END: ExitCode.OK,
    Reason.INTERRUPTED: ExitCode.INTERRUPTED,
    **{r: ExitCode.TAKEOVER for r in Reason if r.fault},
}

__all__ = ["Mode", "Reason"]
