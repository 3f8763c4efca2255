"""``eat-deploy run`` with and without ``eat-deploy guard``, against the twin, as separate processes over udpm.

The udpm tests need the private network namespace (``scripts/netns-run``)::

    scripts/netns-run python -m pytest -q tests/test_run_guard.py
"""

from __future__ import annotations

import json
import signal
import subprocess
import time

import lcm
import numpy as np
import pytest
from conftest import NETNS_URL

from eat_deploy.control import safety
from eat_deploy.control.soft_stop import CROUCH_POSE
from eat_deploy.exit_codes import ExitCode
from eat_deploy.faults import stack
from eat_deploy.faults.wire import Wire
from lcm_types import eat_run_cmd_t
from lcm_types.channels import COMMAND, RUN_COMMAND, TWIN_STATUS

URL = NETNS_URL
CLI = stack.CLI
#: every test here starts udpm processes, or (the refusal test) would if the refusal broke: namespace only
netns = pytest.mark.netns
_env, _cli, _stop = stack.child_env, stack.start_cli, stack.stop


def _twin(*args: str) -> subprocess.Popen:
    return stack.start_twin(URL, "--seconds", "60", *args)


def _guard(*args: str) -> subprocess.Popen:
    return stack.start_guard(URL, *args)


def _run(*args: str) -> subprocess.Popen:
    return stack.start_run(URL, stack.default_policy(), *args)


def _wait_for(proc: subprocess.Popen, wire: Wire, predicate, timeout: float) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end and proc.poll() is None:
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError(f"condition not reached within {timeout} s (exit {proc.poll()})")


@netns
def test_the_twin_refuses_a_network_url_without_allow_network():
    res = subprocess.run([*CLI, "twin", "--lcm-url", "udpm://239.255.76.67:7667?ttl=1", "--seconds", "0.1"],
                         capture_output=True, text=True, env=_env(), timeout=60)
    assert res.returncode == ExitCode.USAGE
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "ttl=1" in lines[0] and "--allow-network" in lines[0], res.stderr


@netns
def test_run_without_a_guard_refuses_in_one_line_and_sends_nothing():
    twin = _twin("--json")
    try:
        stack.wait_for_state(URL, twin)
        run = _run("--seconds", "1", "--wait-timeout", "1")
        out, err = run.communicate(timeout=60)
    finally:
        tout, _ = _stop(twin, signal.SIGTERM)
    assert run.returncode == ExitCode.REFUSED, err
    refusals = [line for line in err.splitlines() if "refused to start" in line]
    assert len(refusals) == 1 and "no guard" in refusals[0] and "--no-guard" in refusals[0], err
    assert json.loads(out)["exit_code"] == 3
    assert json.loads(tout)["commands"] == 0  # nothing reached the robot


@netns
def test_run_refuses_when_two_twins_publish_the_state():
    twins = [_twin(), _twin()]
    try:
        for t in twins:
            stack.wait_for_state(URL, t)
        run = _run("--no-guard", "--seconds", "1", "--wait-timeout", "3")
        out, err = run.communicate(timeout=60)
    finally:
        for t in twins:
            _stop(t)
    assert run.returncode == ExitCode.REFUSED, err
    s = json.loads(out)
    assert "2 publishers of leg_control_data" in s["stop_reason"] and s["commands_sent"] == 0, s


@netns
def test_run_without_guard_ends_in_the_soft_stop():
    twin, wire = _twin(), Wire(URL)
    try:
        stack.wait_for_state(URL, twin)
        run = _run("--no-guard", "--seconds", "1")
        out, err = run.communicate(timeout=60)
    finally:
        _stop(twin)
        wire.close()
    assert run.returncode == ExitCode.OK, err
    cmds = wire.of(COMMAND)
    policy = [i for i, (_, c) in enumerate(cmds) if np.allclose(c["kp_joint"], safety.POLICY_KP)]
    stop = cmds[policy[-1] + 1:]
    held = [(t, c) for t, c in stop if np.allclose(c["kp_joint"], safety.STAND_KP)]
    damping = [(t, c) for t, c in stop if np.all(c["kp_joint"] == 0)]
    assert held and damping and held[-1][0] < damping[0][0]
    assert held[-1][0] - held[0][0] >= 1.2  # stand, hold, then the one-second lowering
    assert np.allclose(held[-1][1]["q_des"], CROUCH_POSE, atol=0.05)
    during = [m for t, m in wire.of(TWIN_STATUS) if held[0][0] <= t <= damping[0][0]]
    assert min(m.base_position[2] for m in during) < 0.17 and not any(m.fell for m in during)  # lowered, not fallen


@netns
def test_run_through_the_guard_walks_and_a_killed_run_is_soft_stopped(tmp_path):
    log = tmp_path / "guarded.lcm"
    twin, wire = _twin(), Wire(URL)
    guard = run = None
    try:
        stack.wait_for_state(URL, twin)
        guard = _guard()
        # first: a clean walk through the guard
        run = _run("--seconds", "2", "--wait-timeout", "10", "--log", str(log))
        out, err = run.communicate(timeout=60)
        assert run.returncode == ExitCode.OK, err
        s = json.loads(out)
        assert s["foreign_commands"] == 0 and s["policy_steps"] >= 95, s
        # the run's own log holds every eat_run_cmd as sent (this listener may drop a packet on a loaded machine)
        logged = [eat_run_cmd_t.decode(e.data) for e in lcm.EventLog(str(log), "r") if e.channel == RUN_COMMAND]
        assert [m.sequence for m in logged] == list(range(1, len(logged) + 1)) and logged[-1].mode == 5
        sent = wire.of(RUN_COMMAND)
        assert len(sent) >= 0.95 * len(logged), (len(sent), len(logged))
        forwarded = {tuple(np.float32(c["q_des"])) for _, c in wire.of(COMMAND)}
        walking = [m for _, m in sent if m.mode == 3]
        seen = sum(tuple(np.float32(m.q_des)) in forwarded for m in walking)  # the guard forwarded them
        assert walking and seen >= 0.95 * len(walking), (seen, len(walking))  # (this listener may drop a packet)
        # then: a second run, killed mid-walk
        n0 = len(wire.events)
        run = _run("--wait-timeout", "10")
        _wait_for(run, wire, lambda: sum(c == RUN_COMMAND and m.mode == 3 for _, c, m in wire.events[n0:]) > 50,
                  timeout=30)
        run.send_signal(signal.SIGKILL)
        run.wait(5)
        time.sleep(2.5)  # the soft stop takes about 1.5 s
        gout, gerr = _stop(guard, signal.SIGINT)
    finally:
        for p in (run, guard, twin):
            if p is not None:
                _stop(p)
        wire.close()
    # the guarded run's log replays: its eat_run_cmd commands are re-computed from its telemetry
    check = subprocess.run([*CLI, "replay", str(log), "--check-policy", "--json"], capture_output=True, text=True,
                           env=_env(), timeout=120)
    assert check.returncode == ExitCode.OK, check.stderr
    replayed = json.loads(check.stdout)
    assert replayed["passed"] and replayed["commands_compared"] >= 95, replayed
    g = json.loads(gout)
    assert g["exit_code"] == ExitCode.TAKEOVER and g["reasons"] == ["silence"], g
    assert g["takeover_latency_ms"] <= 60.0, g
    events = wire.events[n0:]
    last_run = max(t for t, c, _ in events if c == RUN_COMMAND)
    # the guard's own commands: after run's last one, leaving out its forwarded copies of run's commands
    # (forwarding takes a few ms, more on a loaded machine)
    ran = {tuple(np.float32(m.q_des)) for _, c, m in events if c == RUN_COMMAND}
    after = [(t, m) for t, c, m in events
             if c == COMMAND and t > last_run and tuple(np.float32(m["q_des"])) not in ran]
    gap_ms = (after[0][0] - last_run) * 1e3
    print(f"last eat_run_cmd -> first takeover command on the wire: {gap_ms:.1f} ms")
    assert gap_ms <= 60.0 and np.allclose(after[0][1]["kp_joint"], safety.STAND_KP)
    damp_at = next(t for t, m in after if np.all(m["kp_joint"] == 0))
    z = [m.base_position[2] for t, c, m in events if c == TWIN_STATUS and last_run <= t <= damp_at]
    assert z and min(z) > 0.11, z  # above the crouch until the damping: no fall
    assert not any(m.fell for t, c, m in events if c == TWIN_STATUS and last_run <= t <= damp_at)
