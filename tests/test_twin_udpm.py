"""The twin as a separate process over udpm, inside the private network namespace."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import time

import lcm
import numpy as np
import pytest

from lcm_types import leg_control_command_lcmt, leg_control_data_lcmt, state_estimator_lcmt
from lcm_types.channels import APPLIED_COMMAND, COMMAND, IMU, LEG_DATA, STATE_ESTIMATOR
from sim_twin import kinematics, robot
from sim_twin.embodiment import STOCK

pytestmark = pytest.mark.netns

# Cheetah-Software's definitions as published (protocol sheet sections 2-3), not our classes:
FINGERPRINTS = {LEG_DATA: 0x4FA4EEB480FBD94F, STATE_ESTIMATOR: 0x86530874C8755CB7,
                IMU: 0xE21531EA1392FAAA, APPLIED_COMMAND: 0x277F792B531376CF}
SIZES = {LEG_DATA: 248, STATE_ESTIMATOR: 96, IMU: 76, APPLIED_COMMAND: 488}


def start_twin(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "eat_deploy.cli", "twin", "--quiet", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def pd_command(kp: float, kd: float) -> bytes:
    msg = leg_control_command_lcmt()
    msg.q_des = robot.DEFAULT_POSE.tolist()
    msg.kp_joint, msg.kd_joint = [kp] * 12, [kd] * 12
    return msg.encode()


class Listener:
    def __init__(self, url: str) -> None:
        self.lc = lcm.LCM(url)
        self.data: list = []
        self.state: list = []
        self.lc.subscribe(LEG_DATA, lambda c, d: self.data.append(leg_control_data_lcmt.decode(d)))
        self.lc.subscribe(STATE_ESTIMATOR, lambda c, d: self.state.append(state_estimator_lcmt.decode(d)))

    def drive(self, seconds: float, command: bytes, proc: subprocess.Popen) -> None:
        """Publish ``command`` at 50 Hz for ``seconds`` while collecting state."""
        end = time.monotonic() + seconds
        while time.monotonic() < end and proc.poll() is None:
            self.lc.publish(COMMAND, command)
            t_next = time.monotonic() + 0.02
            while (remaining := t_next - time.monotonic()) > 0:
                self.lc.handle_timeout(max(1, int(remaining * 1000)))


def wait_for_state(listener: Listener, proc: subprocess.Popen, timeout: float = 20.0) -> None:
    end = time.monotonic() + timeout
    while not listener.state and time.monotonic() < end and proc.poll() is None:
        listener.lc.handle_timeout(100)
    assert listener.state, f"no state from the twin: {proc.stderr.read() if proc.poll() is not None else ''}"


def test_pd_hold_keeps_the_robot_up_for_5_s(netns_url):
    listener = Listener(netns_url)
    proc = start_twin("--realtime", "--seconds", "8")
    try:
        wait_for_state(listener, proc)
        listener.drive(5.5, pd_command(robot.POLICY_KP, robot.POLICY_KD), proc)
    finally:
        proc.terminate()
        proc.wait(10)
    heights = [s.p[2] for s in listener.state]
    assert len(heights) > 2000  # 500 Hz for > 4 s
    assert min(heights[len(heights) // 5:]) > 0.2
    assert max(abs(s.rpy[0]) for s in listener.state) < 0.3
    # published foot positions are the leg formula applied to published joint angles
    for msg in listener.data[-50:]:
        p = kinematics.foot_position(np.array(msg.q), STOCK.shanks).reshape(12)
        np.testing.assert_allclose(msg.p, p, atol=1e-5)


def test_zero_gains_let_it_collapse(netns_url):
    listener = Listener(netns_url)
    proc = start_twin("--realtime", "--seconds", "5")
    try:
        wait_for_state(listener, proc)
        listener.drive(2.5, pd_command(0.0, 0.0), proc)
    finally:
        proc.terminate()
        proc.wait(10)
    assert listener.state[-1].p[2] < 0.12


def decode_with_sheet(channel: str, data: bytes) -> tuple:
    """Decode by Cheetah-Software's published layout: fingerprint, then big-endian fields."""
    (fp,) = struct.unpack(">Q", data[:8])
    assert fp == FINGERPRINTS[channel] and len(data) == SIZES[channel]
    if channel == IMU:
        return struct.unpack(">13f2q", data[8:])
    return struct.unpack(f">{(len(data) - 8) // 4}f", data[8:])


def _wait_until_logging(url: str, log, timeout: float = 20.0) -> None:
    """Publish probes until lcm-logger has written one: a fixed sleep lost the twin's first second
    of traffic once, when a loaded machine started the logger late (the twin needs ~0.3 s wall)."""
    lc = lcm.LCM(url)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        lc.publish("eat_test_probe", b"probe")
        time.sleep(0.05)
        if log.exists() and log.stat().st_size > 0:
            return
    raise AssertionError(f"lcm-logger wrote nothing to {log} within {timeout} s")


def test_acceptance_command_publishes_state_an_independent_listener_decodes(netns_url, tmp_path):
    """The issue's acceptance command, with the real lcm-logger as the independent listener."""
    log = tmp_path / "twin.lcmlog"
    # lcm-logger is a wrapper around a native binary: give it its own process group and stop the
    # whole group with SIGINT so the log is finished and nothing is left running
    # a 4 MB socket buffer (the namespace's rmem_max): the free-running twin publishes in bursts
    # that overflow the default one when the cores are busy (seen once under a training job)
    url = f"{netns_url}&recv_buf_size=4194304"
    logger = subprocess.Popen(["lcm-logger", "-q", "-f", "-l", url, str(log)], start_new_session=True)
    _wait_until_logging(netns_url, log)
    try:
        out = subprocess.run(
            ["eat-deploy", "twin", "--embodiment", "0.30,0.195,0.195", "--free-run", "--seconds", "3",
             "--lcm-url", "udpm://239.255.76.67:7667?ttl=0"], capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        time.sleep(0.5)
    finally:
        os.killpg(logger.pid, signal.SIGINT)
        logger.wait(10)
    counts: dict[str, int] = {}
    for event in lcm.EventLog(str(log), "r"):
        if event.channel in FINGERPRINTS:
            fields = decode_with_sheet(event.channel, event.data)
            assert np.all(np.isfinite(fields))
            counts[event.channel] = counts.get(event.channel, 0) + 1
    # 3 simulated seconds at the robot's rates (the logger may miss a few at start-up)
    assert counts[LEG_DATA] >= 1400 and counts[STATE_ESTIMATOR] >= 1400, counts
    assert counts[IMU] >= 2800 and counts[APPLIED_COMMAND] >= 1400, counts
