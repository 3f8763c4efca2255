"""The guard's modes and takeover reasons: what each code of ``eat_guard_status_t`` makes the guard do.

The codes themselves are the wire's (:class:`lcm_types.channels.GuardMode`, ``GuardReason``), here as
``Mode`` and ``Reason``.  Each reason is a fault or not (the guard's exit code reports the first
fault) and makes standing unsafe or not (damping at once instead of the soft stop).  The exit codes
are the shared ones (:mod:`eat_deploy.exit_codes`): every fault is ``TAKEOVER`` (11), the reason
itself is in the guard's ``--json`` and in ``eat_guard_status_t.reason``.
"""

from __future__ import annotations

from eat_deploy.exit_codes import ExitCode
from lcm_types.channels import GuardMode as Mode
from lcm_types.channels import GuardReason as Reason

#: reasons that are not a fault of run, the link, the gamepad or the robot (the operator's or the guard's own end)
NOT_FAULTS = frozenset({Reason.NONE, Reason.OPERATOR_STOP, Reason.INTERRUPTED, Reason.END})
#: reasons with which standing is unsafe: damping at once, no soft stop
DAMP_AT_ONCE = frozenset({Reason.TILT, Reason.NONFINITE_STATE})


def is_fault(reason: Reason) -> bool:
    return reason not in NOT_FAULTS


def damps_at_once(reason: Reason) -> bool:
    return reason in DAMP_AT_ONCE


def exit_code(reason: Reason) -> ExitCode:
    return _EXIT[reason]


_EXIT = {
    Reason.NONE: ExitCode.OK,
    Reason.OPERATOR_STOP: ExitCode.OK,
    Reason.END: ExitCode.OK,
    Reason.INTERRUPTED: ExitCode.INTERRUPTED,
    **{r: ExitCode.TAKEOVER for r in Reason if is_fault(r)},
}

__all__ = ["DAMP_AT_ONCE", "NOT_FAULTS", "Mode", "Reason", "damps_at_once", "exit_code", "is_fault"]
