"""Helpers shared by the tests that run ``eat-deploy run`` against a realtime twin in another process."""

from __future__ import annotations


def stopped_on_stale_state(run) -> bool:
    """``eat-deploy run`` damped and exited 4 on stale state: the safety layer's answer to a VM stall of the
    realtime twin (seen at 51-57 ms against the 50 ms limit on the 2-core CI machine). Tests about something
    else run one fresh session more when this happens; a second stall still fails them."""
    return run.returncode == 4 and "stale state" in run.stderr
