"""A failing ``--log`` (a full disk) stops the log, never the robot: run keeps walking, or soft-stops with
--log-required; the summary and the exit code say so."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from eat_deploy.control.in_process import build_in_process
from eat_deploy.control.log_failure import log_outcome, watch_log
from eat_deploy.control.modes import Mode
from eat_deploy.exit_codes import ExitCode
from eat_deploy.policy.stand import StandPolicy
from sim_twin.embodiment import Embodiment

E = Embodiment(0.30, 0.20, 0.20)
FULL = Path("/dev/full")  # every write fails with ENOSPC, as on a full disk


def _run(required: bool, seconds: float = 1.0):
    loop, ctrl, server, rec = build_in_process(StandPolicy(), E, seconds=seconds, log=FULL)
    warnings: list[str] = []
    watch_log(ctrl, rec, required, warnings.append)
    modes = []
    try:
        while not ctrl.done:
            loop.step()
            modes.append(ctrl.mode)
    finally:
        ctrl.close()
        server.close()
        rec.close()
    return log_outcome(ctrl.summary(), rec), warnings, modes, server


def test_a_full_disk_stops_the_log_and_the_robot_keeps_walking():
    summary, warnings, modes, server = _run(required=False)
    assert summary["stop_reason"].startswith("completed 1 s") and "the log failed" in summary["stop_reason"]
    assert summary["exit_code"] == ExitCode.LOG_FAILED and summary["log_error"] == "No space left on device"
    assert abs(summary["seconds"] - 1.0) < 0.05 and not server.twin.fallen(), summary
    assert len(warnings) == 1 and "keeps walking" in warnings[0], warnings


def test_log_required_soft_stops_on_a_full_disk():
    summary, warnings, modes, server = _run(required=True)
    assert summary["exit_code"] == ExitCode.LOG_FAILED and "--log-required" in summary["stop_reason"], summary
    assert len(warnings) == 1 and not server.twin.fallen()
    assert Mode.POLICY not in modes and modes[-1] == Mode.STOPPED  # the soft stop, before the policy started
    assert summary["seconds"] == 0.0 and summary["fell"] is False


def test_run_refuses_dev_full_as_the_log_in_one_line(monkeypatch, capsys):
    from eat_deploy import cli

    monkeypatch.setattr(sys, "argv", ["eat-deploy", "run", "--no-guard", "--lcm-url", "memq://", "--log", str(FULL)])
    with pytest.raises(SystemExit) as exc:
        cli.main()
    lines = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == ExitCode.USAGE and len(lines) == 1 and "character device" in lines[0], lines
