"""LCM waits under signals: a timer or Ctrl-C during a wait must not surface as OSError."""

from __future__ import annotations

import signal
import time

import lcm
import pytest

from sim_twin import lcm_io


@pytest.fixture
def alarm():
    """Arm SIGALRM in 50 ms with a given handler; restore everything afterwards."""
    old = signal.getsignal(signal.SIGALRM)

    def arm(handler):
        signal.signal(signal.SIGALRM, handler)
        signal.setitimer(signal.ITIMER_REAL, 0.05)

    yield arm
    signal.setitimer(signal.ITIMER_REAL, 0)
    signal.signal(signal.SIGALRM, old)


def test_a_signal_during_a_wait_is_retried(alarm):
    lc = lcm.LCM("memq://")
    seen = []
    alarm(lambda s, f: seen.append(s))
    t0 = time.monotonic()
    assert lcm_io.handle_timeout(lc, 300) == 0  # the bare call raises OSError here (LCM 1.5)
    assert seen == [signal.SIGALRM] and time.monotonic() - t0 >= 0.3  # the wait went on after the signal


def test_a_raising_handler_still_ends_the_wait(alarm):
    """Ctrl-C with Python's default handler: KeyboardInterrupt, not OSError, and not swallowed."""
    lc = lcm.LCM("memq://")

    def interrupt(s, f):
        raise KeyboardInterrupt

    alarm(interrupt)
    with pytest.raises(KeyboardInterrupt):
        lcm_io.handle_timeout(lc, 1000)


def test_drain_dispatches_every_waiting_message():
    lc = lcm.LCM("memq://")
    got = []
    lc.subscribe("x", lambda ch, data: got.append(data))
    for i in range(5):
        lc.publish("x", bytes([i]))
    lcm_io.drain(lc)
    assert got == [bytes([i]) for i in range(5)]
