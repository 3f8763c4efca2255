"""``calibrate excite --on-stand`` behind run's safety layer, against a realtime twin process over udpm.

The robot on its stand is a fixed-base twin (``Twin(fixed_base=True)``); the free-base twin of
``eat-deploy twin`` stands on the ground, where the excitation tips it over.  Namespace only::

    scripts/netns-run python -m pytest -q tests/test_excite.py
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import lcm
import numpy as np
import pytest
from conftest import NETNS_URL
from sessions import interrupt_and_wait, wait_for_twin_state
from wire import Wire

from calibration.twin_id import excitation
from eat_deploy.control import safety
from eat_deploy.control.excite import DAMPING_S, PERIOD_S
from eat_deploy.exit_codes import ExitCode
from eat_deploy.replay.reader import scan_log
from lcm_types.channels import COMMAND, LEG_DATA
from lcm_types.fast import decode_leg_control_command, encode_leg_control_command, encode_leg_control_data

URL = NETNS_URL
CLI = [sys.executable, "-m", "eat_deploy.cli"]
pytestmark = pytest.mark.netns
N_DAMPING = round(DAMPING_S / PERIOD_S)
#: a twin process: ``stand`` hangs on its stand (the trunk fixed, the legs free), ``back`` lies on its back
TWIN = ("import lcm, sys\n"
        "from eat_deploy.realtime import set_realtime_priority\n"
        "from sim_twin.embodiment import STOCK\n"
        "from sim_twin.server import TwinServer\n"
        "from sim_twin.twin import Twin\n"
        "set_realtime_priority(10)\n"
        "twin = Twin(STOCK, fixed_base=sys.argv[2] == 'stand')\n"
        "if sys.argv[2] == 'back':\n"
        "    q = twin.data.qpos.copy()\n"
        "    q[2], q[3:7] = 0.15, [0.0, 1.0, 0.0, 0.0]  # rolled half a turn\n"
        "    twin.reset(qpos=q)\n"
        "try:\n"
        "    TwinServer(twin, lcm.LCM(sys.argv[1])).run(seconds=60, pacing='realtime')\n"
        "except KeyboardInterrupt:\n"
        "    pass\n")


def _env() -> dict:
    env = dict(os.environ, TERM="dumb", PYTHONUNBUFFERED="1")
    env.pop("LCM_DEFAULT_URL", None)
    return env


def _start_twin(args: list[str]) -> subprocess.Popen:
    twin = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=_env())
    wait_for_twin_state(URL, twin)
    return twin


@pytest.fixture(scope="module")
def stand_twin():
    twin = _start_twin([sys.executable, "-c", TWIN, URL, "stand"])
    time.sleep(0.5)  # the legs, unpowered, settle hanging
    yield twin
    interrupt_and_wait(twin)


def _excite(log, *args: str) -> subprocess.Popen:
    return subprocess.Popen([*CLI, "calibrate", "excite", "--on-stand", "--lcm-url", URL, "--log", str(log),
                             "--rt-priority", "20", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())


def _excite_through(log, *args: str) -> tuple[subprocess.Popen, str, str]:
    """An excitation to its end; once more after a stale-state stop (a VM stall of the realtime twin, the
    safety layer's right answer, sessions.stopped_on_stale_state) in tests about something else."""
    for attempt in range(2):
        proc = _excite(log, *args)
        out, err = proc.communicate(timeout=60)
        if proc.returncode != ExitCode.STALE or attempt:
            return proc, out, err
    raise AssertionError("unreachable")


def _sent(log) -> list[dict]:
    scan = scan_log(log)
    assert not scan.damage, "the log was not closed cleanly"
    return [decode_leg_control_command(e.data) for e in scan.events if e.channel == COMMAND]


def _kp(cmd: dict) -> float:
    return float(np.max(cmd["kp_joint"]))


def test_the_excitation_starts_with_a_move_applies_the_offsets_and_ends_with_the_soft_stop(stand_twin, tmp_path):
    offsets = np.tile([0.03, -0.02, 0.04], 4)
    f = tmp_path / "joint_offsets.json"
    f.write_text(json.dumps({"offsets": offsets.tolist()}))
    log = tmp_path / "excite.lcmlog"
    wire = Wire(URL, (COMMAND, LEG_DATA))
    try:
        proc, out, err = _excite_through(log, "--joint-offsets", str(f), "--json")
    finally:
        wire.close()
    assert proc.returncode == ExitCode.OK, out + err
    res = json.loads(out)
    cmds = excitation(0)
    assert res["exit_code"] == 0 and res["commands"] == len(cmds) and res["joint_offsets"] is True
    assert res["simulated"] is False and res["lcm_url"] == URL and res["log"] == str(log)
    assert res["events"] == len(scan_log(log).events) and res["sent"] == len(_sent(log))
    sent = _sent(log)
    # the first command holds the measured pose (offsets removed, clamped into the target limits, offsets added)
    t_first, first = wire.of(COMMAND)[0]
    q_wire = [m["q"] for t, m in wire.of(LEG_DATA) if t < t_first][-1]
    q0 = np.clip(q_wire - offsets, safety.JOINT_LOWER, safety.JOINT_UPPER)
    np.testing.assert_allclose(first["q_des"], q0 + offsets, atol=0.03)
    # then a smooth move at the first command's gains to the first target, at least run's 1 s stand-up
    q_ex = np.array([c[1] for c in cmds]) + offsets
    i0 = next(i for i, c in enumerate(sent) if np.array_equal(c["q_des"], q_ex[0].astype(np.float32)))
    move = np.array([c["q_des"] for c in sent[:i0 + 1]])
    assert i0 >= 1.0 / PERIOD_S - 1 and res["move_s"] >= 1.0
    assert np.abs(np.diff(move, axis=0)).max() < 0.03  # rad per 20 ms; the excitation's own steps reach 1 rad
    assert {_kp(c) for c in sent[:i0]} == {float(cmds[0][2][0])}
    # the excitation itself, every command at its place, with the joint offsets added to the targets
    got = sent[i0:i0 + len(cmds)]
    np.testing.assert_allclose([c["q_des"] for c in got], q_ex, atol=1e-5)
    np.testing.assert_allclose([c["kp_joint"] for c in got], [c[2] for c in cmds])
    # the end: the soft stop at the stand gains, then DAMPING_S of damping
    tail = [_kp(c) for c in sent[i0 + len(cmds):]]
    assert tail[0] == safety.STAND_KP and tail[-N_DAMPING:] == [0.0] * N_DAMPING
    assert wire.kp()[-1] == 0.0  # the robot's side heard the damping last


def test_sigterm_soft_stops_then_damps_and_closes_the_log(stand_twin, tmp_path):
    log = tmp_path / "excite.lcmlog"
    wire = Wire(URL)
    try:
        proc = _excite(log, "--json")
        wire.wait_for(lambda: len(wire.kp()) >= 10, 20, proc)  # moving to the first target
        t_signal = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        wire.close()
    assert proc.returncode == ExitCode.INTERRUPTED, err
    res = json.loads(out)
    assert res["exit_code"] == 130 and "interrupted" in res["stop_reason"] and not res["damped_at_once"]
    kps = [_kp(c) for c in _sent(log)]
    assert safety.STAND_KP in kps and kps[-N_DAMPING:] == [0.0] * N_DAMPING
    assert wire.kp()[-1] == 0.0
    stop = [t for t, _ in wire.of(COMMAND) if t > t_signal]  # the soft stop and damping at 50 Hz
    assert len(stop) <= (stop[-1] - t_signal) / PERIOD_S + 2


def test_stale_state_during_the_move_damps_at_once(stand_twin, tmp_path):
    log = tmp_path / "excite.lcmlog"
    wire = Wire(URL, (COMMAND, LEG_DATA))
    try:
        proc = _excite(log, "--json")
        wire.wait_for(lambda: len(wire.kp()) >= 10, 20, proc)
        stand_twin.send_signal(signal.SIGSTOP)  # the robot's side freezes: no more state
        out, err = proc.communicate(timeout=30)
    finally:
        wire.close()
        stand_twin.send_signal(signal.SIGCONT)
    assert proc.returncode == ExitCode.STALE, err
    res = json.loads(out)
    assert res["safety_event"] == "stale state" and res["damped_at_once"]
    t_state = wire.of(LEG_DATA)[-1][0]
    after = [(t, float(np.max(m["kp_joint"]))) for t, m in wire.of(COMMAND) if t > t_state]
    damping = [t for t, kp in after if kp == 0.0]
    driven = [t for t, kp in after if kp > 0.0]  # until the last state is 50 ms old
    assert len(damping) >= N_DAMPING and all(t < damping[0] for t in driven)
    assert damping[0] - t_state < safety.STALE_TIMEOUT_S + 0.05  # woken by the watchdog, plus scheduling


class _Publisher:
    """A second sender in this process: ``channel`` at ``rate`` Hz from an LCM instance of its own."""

    def __init__(self, channel: str, data: bytes, rate: float) -> None:
        self.lc, self.channel, self.data, self.period = lcm.LCM(URL), channel, data, 1.0 / rate
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.wait(self.period):
            self.lc.publish(self.channel, self.data)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)


@pytest.mark.parametrize(("channel", "why"), [(LEG_DATA, "2 publishers of leg_control_data"),
                                              (COMMAND, "another process is already publishing")])
def test_a_second_sender_is_refused_with_nothing_sent(stand_twin, tmp_path, channel, why):
    zero = np.zeros(12)
    data = (encode_leg_control_data(zero, zero, zero, zero, zero) if channel == LEG_DATA else
            encode_leg_control_command(zero, zero, zero, zero, zero, zero, zero, zero, zero, np.ones(12)))
    log = tmp_path / "excite.lcmlog"
    other = _Publisher(channel, data, 100.0)
    try:
        proc = _excite(log)
        out, err = proc.communicate(timeout=30)
    finally:
        other.close()
    assert proc.returncode == ExitCode.REFUSED, err
    lines = err.strip().splitlines()
    assert lines[-1].startswith("error: refusing to start: ") and why in lines[-1] and "nothing was sent" in lines[-1]
    assert _sent(log) == []


def test_on_the_ground_the_excitation_tips_the_twin_over_and_trips_on_tilt(stand_twin, tmp_path):
    """Not on a stand: the legs' steps roll the trunk over; the tilt trip damps at once (no soft stop), exit 5."""
    stand_twin.send_signal(signal.SIGSTOP)  # one state publisher at a time (the other would be refused)
    twin = _start_twin([*CLI, "twin", "--lcm-url", URL, "--quiet", "--rt-priority", "10", "--seconds", "60"])
    try:
        log = tmp_path / "ground.lcmlog"
        proc, out, err = _excite_through(log, "--json")
    finally:
        interrupt_and_wait(twin)
        stand_twin.send_signal(signal.SIGCONT)
    assert proc.returncode == ExitCode.TILT, out + err
    res = json.loads(out)
    assert res["safety_event"] == "tilt" and res["damped_at_once"] and res["commands"] < len(excitation(0))
    sent = _sent(log)
    targets = [c[1] for c in excitation(0)]
    last = max(i for i, c in enumerate(sent) if any(np.allclose(c["q_des"], q, atol=1e-5) for q in targets))
    after = [_kp(c) for c in sent[last + 1:]]  # no soft stop after the last excitation step: damping only
    assert len(after) >= N_DAMPING and set(after) == {0.0}


def test_a_robot_lying_on_its_back_is_refused_with_nothing_sent(stand_twin, tmp_path):
    stand_twin.send_signal(signal.SIGSTOP)
    twin = _start_twin([sys.executable, "-c", TWIN, URL, "back"])
    try:
        proc = _excite(tmp_path / "back.lcmlog")
        _, err = proc.communicate(timeout=30)
    finally:
        interrupt_and_wait(twin)
        stand_twin.send_signal(signal.SIGCONT)
    assert proc.returncode == ExitCode.REFUSED, err
    assert err.strip().splitlines()[-1].startswith("error: refusing to start: tilted: roll ")
    assert _sent(tmp_path / "back.lcmlog") == []
