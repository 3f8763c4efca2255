"""Helpers shared by the tests that run ``eat-deploy run`` against a realtime twin in another process."""

from __future__ import annotations

import signal
import subprocess

from lcm_types.channels import LEG_DATA


def stopped_on_stale_state(run) -> bool:
    """``eat-deploy run`` damped and exited 4 on stale state: the safety layer's answer to a VM stall of the
    realtime twin (seen at 51-57 ms against the 50 ms limit on the 2-core CI machine). Tests about something
    else run one fresh session more when this happens; a second stall still fails them."""
    return run.returncode == 4 and "stale state" in run.stderr


def wait_for_twin_state(url: str, twin, timeout: float = 30.0) -> None:
    """Block until the twin process ``twin`` publishes leg_control_data on ``url``.

    ``eat-deploy run`` (and ``calibrate excite``) refuse after 5 s without state; on a slow machine the twin's
    start-up (MuJoCo model compile) can take that long, so tests start their client only once it serves."""
    import time

    import lcm

    lc, seen = lcm.LCM(url), []
    sub = lc.subscribe(LEG_DATA, lambda channel, data: seen.append(channel))
    end = time.monotonic() + timeout
    while not seen and time.monotonic() < end and twin.poll() is None:
        lc.handle_timeout(100)
    lc.unsubscribe(sub)
    died = twin.poll() is not None
    why = twin.stderr.read() if died and twin.stderr is not None else ""
    assert seen, f"no state from the twin within {timeout} s" + (f" (exited {twin.returncode}: {why})" if died else "")


def interrupt_and_wait(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    """End a twin (or any eat-deploy process) as an operator would: resume it if frozen, Ctrl-C, then a kill
    if it has not exited within ``timeout``."""
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGCONT)
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout)
