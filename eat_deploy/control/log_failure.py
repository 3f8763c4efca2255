"""``run --log``: a write error stops the log, never the robot.

A full disk (or any write error) closes the log where it failed; ``run`` warns and keeps walking, or,
with ``--log-required``, ends with the soft stop.  Either way the summary has ``log_error`` and the exit
code is ``LOG_FAILED`` unless another stop (a safety event, Ctrl-C) already said why it ended.
"""

from __future__ import annotations

from collections.abc import Callable

from eat_deploy.exit_codes import ExitCode


def watch_log(ctrl, recorder, required: bool, warn: Callable[[str], None]) -> None:
    """On ``recorder``'s first write error: ``warn`` once, and with ``required`` the soft stop of ``ctrl``."""

    def failed(exc: OSError) -> None:
        why = f"the log {recorder.path} failed ({exc.strerror or exc})"
        if required:
            ctrl.request_stop(ExitCode.LOG_FAILED, f"{why}; --log-required: soft stop")
            warn(f"{why}; --log-required: soft stop")
        else:
            warn(f"warning: {why} and stopped; the robot keeps walking (--log-required would stop it)")

    recorder.on_error = failed


def log_outcome(summary: dict, recorder) -> dict:
    """``summary`` with ``log_error`` (None: the log is whole), and exit ``LOG_FAILED`` where it ended well."""
    error = None if recorder is None else recorder.error
    summary["log_error"] = None if error is None else (error.strerror or str(error))
    if error is not None and summary["exit_code"] == ExitCode.OK:
        summary["exit_code"] = int(ExitCode.LOG_FAILED)
        summary["stop_reason"] = f"{summary['stop_reason'] or 'done'}; the log failed ({summary['log_error']})"
    return summary
