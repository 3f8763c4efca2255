"""The guard outlives its terminal: a hang-up (an ssh drop) or a closed stderr (a ``| tee`` that died) never
kills it; it finishes the soft stop and damping.  Separate processes over udpm: ``scripts/netns-run`` only."""

from __future__ import annotations

import fcntl
import os
import pty
import signal
import subprocess
import termios
import time

import numpy as np
import pytest
from conftest import NETNS_URL
from wire import Wire

from eat_deploy.exit_codes import ExitCode
from eat_deploy.faults import stack
from lcm_types.channels import COMMAND

URL = NETNS_URL
netns = pytest.mark.netns


def _guard_on_terminal(slave: int) -> subprocess.Popen:
    """The guard (talking, no --json) in a session of its own whose controlling terminal is ``slave``."""

    def own_terminal() -> None:
        os.setsid()
        fcntl.ioctl(slave, termios.TIOCSCTTY, 0)

    return subprocess.Popen([*stack.CLI, "guard", "--lcm-url", URL, "--no-gamepad"], stdin=slave, stdout=slave,
                            stderr=slave, env=stack.child_env(), preexec_fn=own_terminal, pass_fds=(slave,))


def _walking(wire: Wire, since: float, timeout: float = 30.0) -> None:
    wire.wait_for(lambda: sum(t > since for t, _ in wire.of(COMMAND)) > 300, timeout)


def _damped_after(wire: Wire, t0: float) -> bool:
    return any(t > t0 and np.all(m["kp_joint"] == 0) for t, m in wire.of(COMMAND))


@netns
def test_a_terminal_hang_up_ends_in_the_soft_stop_and_damping():
    twin, wire = stack.start_twin(URL, "--seconds", "60"), Wire(URL)
    master, slave = pty.openpty()
    guard = run = None
    try:
        stack.wait_for_state(URL, twin)
        guard = _guard_on_terminal(slave)
        os.close(slave)
        run = stack.start_run(URL, stack.default_policy(), "--wait-timeout", "10")
        _walking(wire, time.monotonic())
        hung_up = time.monotonic()
        os.close(master)  # the terminal hangs up: SIGHUP to the guard, and its writes fail from now on
        master = None
        guard.wait(15)
        assert guard.returncode == ExitCode.INTERRUPTED, guard.returncode
        assert _damped_after(wire, hung_up)
    finally:
        if master is not None:
            os.close(master)
        for p in (run, guard, twin):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(5)
        wire.close()


@netns
def test_a_closed_stderr_never_stops_the_guard():
    twin, wire = stack.start_twin(URL, "--seconds", "60"), Wire(URL)
    guard = run = None
    try:
        stack.wait_for_state(URL, twin)
        guard = subprocess.Popen([*stack.CLI, "guard", "--lcm-url", URL, "--no-gamepad"], stdout=subprocess.DEVNULL,
                                 stderr=subprocess.PIPE, env=stack.child_env())
        guard.stderr.close()  # the reader of its log died: every line it writes now meets EPIPE
        run = stack.start_run(URL, stack.default_policy(), "--wait-timeout", "10")
        _walking(wire, time.monotonic())
        killed = time.monotonic()
        run.kill()  # run dies: the guard takes over, logging the takeover to its dead stderr
        run.wait(5)
        wire.wait_for(lambda: _damped_after(wire, killed), 10, proc=guard)
        assert guard.poll() is None  # still there, still holding the robot in damping
        guard.send_signal(signal.SIGINT)
        guard.wait(10)
        assert guard.returncode == ExitCode.TAKEOVER, guard.returncode
    finally:
        for p in (run, guard, twin):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(5)
        wire.close()
