"""One gamepad: a second ``gamepad_lcmt`` publisher on ``interface`` is refused before the start (exit 3) and
stops a run under way with the soft stop (exit 14), as separate processes over udpm.

The second gamepad asks for full forward and a full yaw to the left beside a neutral one; ``run`` steers a
command-conditioned policy from the sticks, without the guard, against ``eat-deploy twin``.  Namespace only::

    scripts/netns-run python -m pytest -q tests/test_one_gamepad.py
"""

from __future__ import annotations

import json
import subprocess
import time

import pytest
from conftest import NETNS_URL

from eat_deploy.exit_codes import ExitCode
from eat_deploy.faults import stack
from eat_deploy.faults.inject import GamepadStream
from eat_deploy.faults.wire import Wire, is_damping, is_policy_command
from lcm_types import gamepad_lcmt
from lcm_types.channels import COMMAND

URL = NETNS_URL
POLICY = "expert-v2-trial"  # command-conditioned: the sticks steer it
netns = pytest.mark.netns


def forward_and_left() -> gamepad_lcmt:
    m = gamepad_lcmt()
    m.leftStickAnalog, m.rightStickAnalog = [0.0, 1.0], [-1.0, 0.0]  # full forward, full yaw left
    return m


def _steered_run(*args: str) -> subprocess.Popen:
    """``run`` steered by the gamepad (no ``--no-gamepad``), without the guard, ``--yes --json``."""
    return stack.start_cli("run", "--lcm-url", URL, "--policy", POLICY, "--embodiment", stack.EMBODIMENT, "--yes",
                           "--json", "--no-guard", "--rt-priority", "0", *args)


@netns
def test_run_refuses_to_start_with_two_gamepads():
    twin = stack.start_twin(URL, "--seconds", "60")
    pads = []
    try:
        stack.wait_for_state(URL, twin)
        pads = [GamepadStream(URL), GamepadStream(URL, message=forward_and_left())]
        run = _steered_run("--seconds", "2", "--wait-timeout", "5")
        out, err = run.communicate(timeout=60)
    finally:
        for p in pads:
            p.stop()
        stack.stop(twin)
    assert run.returncode == ExitCode.REFUSED, err
    s = json.loads(out)
    assert "2 publishers of interface" in s["stop_reason"] and "two gamepads" in s["stop_reason"], s
    assert s["commands_sent"] == 0 and s["policy_steps"] == 0, s
    refusals = [line for line in err.splitlines() if "refused to start" in line]
    assert len(refusals) == 1 and "2 publishers of interface" in refusals[0], err
    assert "Traceback" not in err


@netns
def test_a_second_gamepad_under_way_is_the_soft_stop():
    twin, wire = stack.start_twin(URL, "--seconds", "60"), Wire(URL)
    pads = []
    try:
        stack.wait_for_state(URL, twin)
        pads.append(GamepadStream(URL))
        run = _steered_run("--seconds", "4", "--wait-timeout", "10")
        end = time.monotonic() + 40
        while wire.count(COMMAND, where=is_policy_command) < 25 and run.poll() is None:  # 0.5 s walked
            assert time.monotonic() < end, "the policy did not start"
            time.sleep(0.02)
        second_at = time.monotonic()
        pads.append(GamepadStream(URL, message=forward_and_left()))
        out, err = run.communicate(timeout=60)
    finally:
        for p in pads:
            p.stop()
        stack.stop(twin)
        wire.close()
    assert run.returncode == ExitCode.SECOND_GAMEPAD, err
    s = json.loads(out)
    assert "2 publishers of interface" in s["stop_reason"], s
    assert sum("SAFETY: 2 publishers of interface" in line for line in err.splitlines()) == 1, err
    cmds = wire.of(COMMAND)
    last_policy = max(t for t, c in cmds if is_policy_command(c))
    print(f"second gamepad -> last policy command: {(last_policy - second_at) * 1e3:.0f} ms, "
          f"heading change {s['heading_change_rad']:+.3f} rad")
    assert last_policy - second_at < 0.5  # the policy stopped within a few steps of the second gamepad
    assert any(is_damping(c) for t, c in cmds if t > last_policy)  # the soft stop ended in damping
    assert abs(s["heading_change_rad"]) < 0.1, s  # the second operator's yaw did not turn the robot
