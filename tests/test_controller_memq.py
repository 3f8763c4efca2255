"""The controller in-process with the real twin over memq:// (real LCM, real MuJoCo, no mocks).

Each test runs the same Controller as ``eat-deploy run`` against a TwinServer on one memq
instance (InProcessLoop: twin 20 ms, controller step, ...), and watches the wire: what went
out on spi_debug_cmd and eat_telemetry, decoded with the project's own types.
"""

from __future__ import annotations

import os
import time

import lcm
import mujoco
import numpy as np
import pytest

from eat_deploy.control import safety
from eat_deploy.control.bench import TwinThread
from eat_deploy.control.controller import Controller, ControllerConfig, LockstepClock, Mode
from eat_deploy.control.in_process import build_in_process
from eat_deploy.control.runners import run_realtime
from eat_deploy.control.safety import SafetyEvent
from eat_deploy.exit_codes import ExitCode
from eat_deploy.policy.stand import StandPolicy
from eat_deploy.realtime import set_realtime_priority
from lcm_types import eat_telemetry_t, gamepad_lcmt, leg_control_data_lcmt, state_estimator_lcmt
from lcm_types.channels import (
    APPLIED_COMMAND,
    COMMAND,
    GAMEPAD,
    IMU,
    LEG_DATA,
    STATE_ESTIMATOR,
    TELEMETRY,
    TWIN_STATUS,
)
from lcm_types.fast import decode_leg_control_command, encode_microstrain
from sim_twin import robot
from sim_twin.embodiment import STOCK, Embodiment

E = Embodiment(0.30, 0.20, 0.20)


class Wire:
    """Everything the controller sent, decoded (a second subscriber on the same memq instance)."""

    def __init__(self, lc: lcm.LCM) -> None:
        self.commands: list[dict] = []
        self.telemetry: list[eat_telemetry_t] = []
        lc.subscribe(COMMAND, lambda c, d: self.commands.append(decode_leg_control_command(d)))
        lc.subscribe(TELEMETRY, lambda c, d: self.telemetry.append(eat_telemetry_t.decode(d)))

    def modes(self) -> list[int]:
        return [t.mode for t in self.telemetry]

    def damping(self) -> list[dict]:
        return [c for c in self.commands if np.all(c["kp_joint"] == 0) and np.all(c["kd_joint"] > 0)]


def make(policy=None, e=E, seconds=1.0, **overrides):
    loop, ctrl, server, _ = build_in_process(policy or StandPolicy(), e, seconds=seconds, config_overrides=overrides)
    return loop, ctrl, server, Wire(ctrl.lc)


class NaNPolicy(StandPolicy):
    """Walks in place with zeros, then emits NaN (a broken network)."""

    name = "nan-after"

    def __init__(self, after: int, value=np.nan) -> None:
        super().__init__()
        self.after, self.value, self.calls = after, value, 0

    def reset(self, embodiments):
        self.calls = 0  # counted from the go (the controller warms the policy up first)

    def act(self, obs):
        self.calls += 1
        out = np.zeros((obs.shape[0], 12), dtype=np.float32)
        if self.calls > self.after:
            out[:, 4] = self.value
        return out


class RangePolicy(StandPolicy):
    name = "ranged"

    def embodiment_range(self):
        return np.array([0.2, 0.15, 0.15]), np.array([0.4, 0.25, 0.25])


def run_until(loop, predicate, max_steps=2000):
    for _ in range(max_steps):
        if predicate():
            return
        loop.step()
    raise AssertionError("condition not reached")


def test_stand_up_interpolates_smoothly_to_the_default_pose():
    loop, ctrl, server, wire = make(seconds=0.5)
    loop.run()
    assert ctrl.exit_code == ExitCode.OK, ctrl.stop_reason
    modes = wire.modes()
    # modes go forward only: standing up, (ready), policy, damping, stopped
    order = [m for i, m in enumerate(modes) if i == 0 or m != modes[i - 1]]
    assert order == [Mode.STANDING_UP, Mode.POLICY, Mode.DAMPING, Mode.STOPPED], order
    stand = [t for t in wire.telemetry if t.mode == Mode.STANDING_UP]
    q = np.array([t.q_des for t in stand])
    # starts at the measured pose (the twin sagged for one period with legs disabled) ...
    assert np.max(np.abs(q[0] - robot.DEFAULT_POSE)) < 0.2
    # ... ends on the default pose, never overshoots, and moves in small steps
    assert np.allclose(q[-1], robot.DEFAULT_POSE, atol=1e-6)
    steps = np.abs(np.diff(q, axis=0))
    assert steps.max() < 0.05
    lo = np.minimum(q[0], robot.DEFAULT_POSE) - 1e-6
    hi = np.maximum(q[0], robot.DEFAULT_POSE) + 1e-6
    assert np.all((q >= lo) & (q <= hi))
    assert len(stand) * ctrl.config.period >= ctrl.config.stand_min_s - 1e-9
    # the stand-up uses the stiffer stand gains, then every policy command the policy gains, then the
    # soft stop the stand gains again; the last command is damping
    active = [c for c in wire.commands if c["kp_joint"][0] > 0]
    kps = [float(c["kp_joint"][0]) for c in active]
    switch = kps.index(robot.POLICY_KP)
    stop = switch + kps[switch:].index(safety.STAND_KP)
    assert switch > 0 and all(k == safety.STAND_KP for k in kps[:switch] + kps[stop:])
    assert stop - switch == 25 and all(
        np.allclose(c["kp_joint"], robot.POLICY_KP) and np.allclose(c["kd_joint"], robot.POLICY_KD)
        for c in active[switch:stop]
    )
    last = wire.commands[-1]
    assert np.all(last["kp_joint"] == 0) and np.allclose(last["kd_joint"], safety.DAMPING_KD)
    # the twin stood, and the soft stop lowered its trunk before the damping
    assert not server.twin.fallen()
    assert server.twin.base_position[2] < 0.15
    s = ctrl.summary()
    assert s["seconds"] == pytest.approx(0.5) and s["policy_steps"] == 25 and s["safety_events"] == []
    assert s["foreign_commands"] == 0  # our own commands, looped back by memq, are recognised
    # telemetry sequence numbers are monotonic, one per step
    seq = [t.sequence for t in wire.telemetry]
    assert seq == list(range(len(seq)))


def test_damping_on_stale_state():
    loop, ctrl, server, wire = make(seconds=None)
    run_until(loop, lambda: ctrl.mode == Mode.POLICY)
    for _ in range(5):
        loop.step()
    while ctrl.lc.handle_timeout(0) > 0:  # what was sent so far reaches the wire
        pass
    n_before = len(wire.commands)
    steps = 0
    while not ctrl.done and steps < 50:
        loop.step(advance_twin=False)  # the robot stops publishing
        steps += 1
    while ctrl.lc.handle_timeout(0) > 0:
        pass
    assert ctrl.exit_code == ExitCode.STALE
    assert [e.code for e in ctrl.events] == [SafetyEvent.STALE_STATE]
    after = wire.commands[n_before:]
    # 20, 40 ms: still fresh and still the policy; 60 ms > 50 ms: damping from then on
    assert len(after) >= 3
    assert after[0]["kp_joint"][0] > 0 and after[1]["kp_joint"][0] > 0
    assert all(np.all(c["kp_joint"] == 0) for c in after[2:])
    tripped = [t for t in wire.telemetry if t.safety_event == SafetyEvent.STALE_STATE]
    assert tripped and tripped[0].mode == Mode.DAMPING
    assert wire.telemetry[-1].mode == Mode.STOPPED


def test_nan_action_goes_to_damping():
    loop, ctrl, server, wire = make(NaNPolicy(after=10), seconds=5.0)
    loop.run()
    assert ctrl.exit_code == ExitCode.BAD_ACTION
    assert ctrl.events[0].code == SafetyEvent.NON_FINITE and "action" in ctrl.events[0].detail
    # no NaN ever reached the wire, and damping followed at once
    assert all(np.all(np.isfinite(c["q_des"])) for c in wire.commands)
    policy_cmds = [t for t in wire.telemetry if t.mode == Mode.POLICY]
    assert len(policy_cmds) == 10
    assert server.stats.bad_commands == 0
    assert len(wire.damping()) >= 1 and wire.commands[len(wire.commands) - len(wire.damping())]["kp_joint"][0] == 0
    assert ctrl.summary()["safety_events"][0]["name"] == "non finite"


def test_out_of_range_action_goes_to_damping():
    loop, ctrl, _, wire = make(NaNPolicy(after=3, value=1e6), seconds=5.0)
    loop.run()
    assert ctrl.exit_code == ExitCode.BAD_ACTION and "out of range" in ctrl.events[0].detail
    assert np.all(np.abs(np.array([c["q_des"] for c in wire.commands])) < 3.0)


def _tilt(twin, roll: float) -> None:
    q = np.empty(4)
    mujoco.mju_axisAngle2Quat(q, np.array([1.0, 0.0, 0.0]), roll)
    twin.data.qpos[3:7] = q
    twin.data.qpos[2] += 0.05
    mujoco.mj_forward(twin.model, twin.data)


def test_refuses_to_start_tilted():
    loop, ctrl, server, wire = make()
    _tilt(server.twin, 0.7)
    loop.run(max_steps=20)
    assert ctrl.exit_code == ExitCode.REFUSED and "tilted" in ctrl.stop_reason
    assert all(np.all(c["kp_joint"] == 0) for c in wire.commands)  # only damping was ever sent
    assert Mode.STANDING_UP not in wire.modes()


def test_tilt_during_the_run_trips():
    loop, ctrl, server, wire = make(seconds=None)
    run_until(loop, lambda: ctrl.mode == Mode.POLICY)
    _tilt(server.twin, 0.8)
    run_until(loop, lambda: ctrl.done, max_steps=50)
    assert ctrl.exit_code == ExitCode.TILT and ctrl.events[0].code == SafetyEvent.TILT
    assert ctrl.summary()["fell"] is True
    assert any(t.safety_event == SafetyEvent.TILT for t in wire.telemetry)


def test_a_push_that_topples_the_robot_trips_tilt():
    loop, ctrl, server, wire = make(seconds=3.0)
    run_until(loop, lambda: ctrl.mode == Mode.POLICY)
    server.twin.push(np.array([0.0, 3.0, 0.0]))  # a hard sideways shove
    loop.run()
    assert ctrl.exit_code == ExitCode.TILT, ctrl.stop_reason
    assert wire.damping()


def test_malformed_packets_on_every_channel_are_counted_and_ignored():
    loop, ctrl, server, wire = make(seconds=1.0)
    lc = ctrl.lc
    rng = np.random.default_rng(1)
    good = {
        LEG_DATA: leg_control_data_lcmt().encode(),
        STATE_ESTIMATOR: state_estimator_lcmt().encode(),
        GAMEPAD: gamepad_lcmt().encode(),
    }
    wrong = state_estimator_lcmt().encode()  # a valid message of another type
    sent = dict.fromkeys((LEG_DATA, STATE_ESTIMATOR, IMU, GAMEPAD, TWIN_STATUS), 0)
    nan_data = leg_control_data_lcmt()
    nan_data.q = [float("nan")] * 12

    def inject():
        for ch in sent:
            ref = good.get(ch, wrong)
            packets = [
                rng.bytes(int(rng.integers(0, 600))),  # random bytes
                (wrong if ch != STATE_ESTIMATOR else good[LEG_DATA]),  # wrong fingerprint
                ref[: len(ref) // 2],  # truncated
                b"",
            ]
            if ch == LEG_DATA:
                packets.append(nan_data.encode())  # decodes, but not a state
            if ch == IMU:
                packets.append(encode_microstrain([1.0, 0.0, 0.0, 0.0], [0.0] * 3, [np.nan] * 3, [0.0, 0.0, 9.8], 1, 0))
            for p in packets:
                lc.publish(ch, p)
                sent[ch] += 1

    steps = 0
    while not ctrl.done:
        inject()
        loop.step()
        steps += 1
        assert steps < 500
    assert ctrl.exit_code == ExitCode.OK, ctrl.stop_reason
    assert ctrl.events == []
    assert dict(ctrl.state.malformed) == sent
    assert ctrl.summary()["malformed_packets"] == sent
    assert not server.twin.fallen()


def test_embodiment_outside_the_policy_range_is_refused():
    loop, ctrl, server, wire = make(RangePolicy(), e=Embodiment(0.30, 0.30, 0.20))
    assert ctrl.done and ctrl.exit_code == ExitCode.REFUSED and "front_tibia" in ctrl.stop_reason
    loop.step()
    assert wire.commands == []  # nothing was ever sent
    loop, ctrl, server, wire = make(
        RangePolicy(), e=Embodiment(0.30, 0.30, 0.20), seconds=0.2, allow_extrapolation=True
    )
    loop.run()
    assert ctrl.exit_code == ExitCode.OK and ctrl.summary()["extrapolating"] is True


def test_no_state_refuses_after_the_wait_timeout():
    lc = lcm.LCM("memq://")
    ctrl = Controller(lc, StandPolicy(), STOCK, ControllerConfig(wait_timeout=0.2, auto_go=True), clock=LockstepClock())
    wire = Wire(lc)
    for _ in range(30):
        ctrl.step(ctrl.clock.next_tick())
        ctrl.clock.advance()
        while lc.handle_timeout(0) > 0:
            pass
        if ctrl.done:
            break
    assert ctrl.exit_code == ExitCode.REFUSED and "no fresh state" in ctrl.stop_reason
    assert wire.commands and all(np.all(c["kp_joint"] == 0) for c in wire.commands)


def test_gamepad_go_and_stop():
    loop, ctrl, server, wire = make(seconds=None, auto_go=False)
    run_until(loop, lambda: ctrl.mode == Mode.READY)
    for _ in range(10):
        loop.step()
    assert ctrl.mode == Mode.READY  # waits for the operator
    pad = gamepad_lcmt()
    pad.a = 1
    ctrl.lc.publish(GAMEPAD, pad.encode())
    loop.step()
    assert ctrl.mode == Mode.POLICY
    for _ in range(5):
        loop.step()
    pad = gamepad_lcmt()
    pad.b = 1
    ctrl.lc.publish(GAMEPAD, pad.encode())
    run_until(loop, lambda: ctrl.done, max_steps=120)  # the soft stop (about 1.5 s), then 0.2 s of damping
    assert ctrl.exit_code == ExitCode.OK and "operator" in ctrl.stop_reason
    assert ctrl.events[0].code == SafetyEvent.OPERATOR_STOP
    assert wire.damping()


def test_log_holds_every_channel_in_and_out(tmp_path):
    path = tmp_path / "run.lcmlog"
    loop, ctrl, server, rec = build_in_process(StandPolicy(), E, seconds=0.3, log=path)
    loop.run()
    rec.close()
    channels: dict[str, int] = {}
    for ev in lcm.EventLog(str(path), "r"):
        channels[ev.channel] = channels.get(ev.channel, 0) + 1
    for ch in (
        LEG_DATA,
        STATE_ESTIMATOR,
        APPLIED_COMMAND,
        IMU,
        TWIN_STATUS,
        COMMAND,
        TELEMETRY,
    ):
        assert channels.get(ch, 0) > 0, (ch, channels)
    # lcm-logplayer (the standard tool) plays it; onto a private memq:// instance, so no network
    import shutil
    import subprocess

    player = shutil.which("lcm-logplayer")
    if player is not None:
        r = subprocess.run(
            [player, "-v", "-s", "1000", "-l", "memq://", str(path)], capture_output=True, text=True, timeout=60
        )
        assert r.returncode == 0, r.stderr
        assert COMMAND in r.stdout + r.stderr and TELEMETRY in r.stdout + r.stderr
    # our own messages are logged once (when sent), not again when they loop back
    assert channels[COMMAND] == ctrl.commands_sent
    assert channels[TELEMETRY] == ctrl.telemetry.sequence


@pytest.mark.skipif(os.cpu_count() is not None and os.cpu_count() < 2, reason="needs two cores for two threads")
def test_realtime_watchdog_damps_within_60_ms_of_the_last_state():
    """run_realtime (the `run` loop) against the twin in a thread: stop the twin mid-run."""
    import threading

    lc_twin, lc_ctrl = lcm.LCM("memq://"), lcm.LCM("memq://")
    last_state = [0.0]
    first_damping = [None]

    def fwd(c, d):
        last_state[0] = time.monotonic()
        lc_ctrl.publish(c, d)

    for ch in (LEG_DATA, STATE_ESTIMATOR, IMU):
        lc_twin.subscribe(ch, fwd)

    def on_cmd(c, d):
        cmd = decode_leg_control_command(d)
        if first_damping[0] is None and np.all(cmd["kp_joint"] == 0):
            first_damping[0] = time.monotonic()

    lc_ctrl.subscribe(COMMAND, on_cmd)
    lc_ctrl.subscribe(COMMAND, lambda c, d: lc_twin.publish(c, d))
    twin = TwinThread(lc_twin, STOCK)
    twin.rt_priority = 49  # as `bench loop`: real-time priority where permitted (root), else normal
    ctrl = Controller(lc_ctrl, StandPolicy(), STOCK, ControllerConfig(auto_go=True), clock=time.monotonic)
    twin.start()
    killer = threading.Timer(2.0, twin.stop.set)
    killer.start()
    rt_problem = set_realtime_priority(50)
    try:
        run_realtime(ctrl)
    finally:
        if rt_problem is None:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        twin.stop.set()
        killer.cancel()
        twin.join(2.0)
        ctrl.close()
    while lc_ctrl.handle_timeout(0) > 0:
        pass
    assert ctrl.exit_code == ExitCode.STALE
    assert first_damping[0] is not None
    gap = first_damping[0] - last_state[0]
    assert 0.045 < gap < 0.060, gap


# --- the CLI, over memq only (no network) ---------------------------------------------------------
def _cli(*args, **kw):
    import subprocess
    import sys

    env = dict(os.environ, TERM="dumb", PYTHONUNBUFFERED="1")
    env.pop("LCM_DEFAULT_URL", None)
    return subprocess.run(
        [sys.executable, "-m", "eat_deploy.cli", *args], capture_output=True, text=True, env=env, timeout=60, **kw
    )


def test_demo_cli_json():
    import json

    r = _cli("demo", "--seconds", "1", "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    for key in (
        "distance_m",
        "fell",
        "seconds",
        "loop_hz",
        "deadline_misses",
        "inference_p50_ms",
        "inference_p99_ms",
        "state_to_command_p99_ms",
        "safety_events",
        "policy",
        "embodiment",
    ):
        assert key in s, key
    assert s["seconds"] == pytest.approx(1.0) and s["fell"] is False and s["safety_events"] == []


def test_demo_ctrl_c_damps_and_exits_130():
    import signal
    import subprocess
    import sys

    env = dict(os.environ, TERM="dumb", PYTHONUNBUFFERED="1")
    p = subprocess.Popen(
        [sys.executable, "-m", "eat_deploy.cli", "demo", "--seconds", "600", "--json"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:  # wait until the policy runs (its log line on stderr)
        line = p.stderr.readline()
        if not line or "running" in line:
            break
    time.sleep(0.5)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 130, err
    import json

    s = json.loads(out)
    assert s["exit_code"] == 130 and "interrupted" in s["stop_reason"]


def test_run_cli_usage_errors_and_refusal(tmp_path):
    r = _cli("run", "--policy", "stand", "--lcm-url", "memq://")
    assert r.returncode == 2 and "--embodiment" in r.stderr
    r = _cli("run", "--policy", "no-such-policy", "--embodiment", "0.3,0.2,0.2", "--lcm-url", "memq://")
    assert r.returncode == 2 and "no policy named" in r.stderr
    r = _cli("run", "--policy", "stand", "--embodiment", "0.3,0.9,0.2", "--lcm-url", "memq://")
    assert r.returncode == 2 and "outside the physical range" in r.stderr
    r = _cli("run", "--policy", "stand", "--embodiment", "0.3,0.2,0.2", "--lcm-url", "bogus://x")
    assert r.returncode == 2
    r = _cli("run", "--policy", "stand", "--embodiment", "0.3,0.2,0.2", "--morphology", "x.json")
    assert r.returncode == 2 and "not both" in r.stderr
    # nobody publishes on a private memq instance: no fresh state -> refused (3), damping sent
    import json

    r = _cli(
        "run",
        "--policy",
        "stand",
        "--embodiment",
        "0.3,0.2,0.2",
        "--lcm-url",
        "memq://",
        "--yes",
        "--json",
        "--wait-timeout",
        "0.3",
    )
    assert r.returncode == 3, r.stderr
    s = json.loads(r.stdout)
    assert s["exit_code"] == 3 and "no fresh state" in s["stop_reason"]

    # the embodiment can come from a morphology record
    record = tmp_path / "build.json"
    record.write_text(json.dumps({"embodiment": [0.3, 0.25, 0.2], "note": "long front tubes"}))
    r = _cli(
        "run",
        "--policy",
        "stand",
        "--morphology",
        str(record),
        "--lcm-url",
        "memq://",
        "--yes",
        "--json",
        "--wait-timeout",
        "0.2",
    )
    assert r.returncode == 3 and json.loads(r.stdout)["embodiment"] == [0.3, 0.25, 0.2]


class SlowPolicy(StandPolicy):
    name = "slow"

    def act(self, obs):
        time.sleep(0.03)
        return super().act(obs)


def test_slow_inference_trips_in_wall_clock_runs():
    loop, ctrl, _, wire = make(SlowPolicy(), seconds=2.0, inference_limit_s=0.02)
    loop.run()
    assert ctrl.exit_code == ExitCode.OVERRUN and ctrl.events[0].code == SafetyEvent.INFERENCE_OVERRUN
    assert wire.damping()


@pytest.mark.parametrize("velocity", ["robot", "own"])
def test_observation_is_built_from_the_right_fields(velocity):
    """Decode the robot's messages independently (generated classes) and rebuild each observation; the
    velocity block is state_estimator's (``--velocity robot``) or the own estimate as of the leg message before
    the step's newest (that one's update follows the command), recomputed here from the messages."""
    from eat_deploy.policy.expert import ExpertPolicy
    from lcm_types.fast import decode_leg_control_data, decode_microstrain
    from sim_twin.own_estimator import StreamEstimate
    from sim_twin.policy_io import build_observation, projected_gravity

    rng = np.random.default_rng(3)
    layers = [
        (rng.normal(0, 0.2, (32, 45)).astype(np.float32), np.zeros(32, np.float32)),
        (rng.normal(0, 0.1, (12, 32)).astype(np.float32), np.zeros(12, np.float32)),
    ]
    policy = ExpertPolicy(layers, {"kind": "expert-mlp"}, name="rnd")
    loop, ctrl, server, wire = make(policy, seconds=1.0, velocity=velocity)
    latest = {}
    ctrl.lc.subscribe(LEG_DATA, lambda c, d: latest.__setitem__("leg", leg_control_data_lcmt.decode(d)))
    ctrl.lc.subscribe(STATE_ESTIMATOR, lambda c, d: latest.__setitem__("se", state_estimator_lcmt.decode(d)))
    mirror, imu, pending = StreamEstimate(E.hip_positions(), E.shanks), [None], []
    ctrl.lc.subscribe(IMU, lambda c, d: imu.__setitem__(0, decode_microstrain(d)))
    ctrl.lc.subscribe(LEG_DATA, lambda c, d: pending.append((decode_leg_control_data(d), imu[0])))

    def take(items) -> None:
        for m, sample in items:
            if sample is not None:
                mirror.on_imu(sample)
            mirror.on_leg(m)

    expected, last_action, was_policy = [], np.zeros(12), False
    while not ctrl.done:
        loop.step()
        while ctrl.lc.handle_timeout(0) > 0:
            pass
        t = wire.telemetry[-1]
        take(pending[:-1] if was_policy else pending)  # the mode the step began in decides
        own_v = mirror.v_body.copy()
        take(pending[-1:] if was_policy else [])
        pending.clear()
        was_policy = t.mode == Mode.POLICY
        if was_policy:
            leg, se = latest["leg"], latest["se"]
            obs = build_observation(
                np.array(se.vBody) if velocity == "robot" else own_v,
                np.array(se.omegaBody),
                projected_gravity(np.array(se.quat)),
                np.array(leg.q),
                np.array(leg.qd),
                last_action,
            )
            expected.append((obs, np.array(t.observation)))
            last_action = np.array(t.action)
    assert len(expected) == 50
    for mine, theirs in expected:
        assert np.allclose(mine, theirs, atol=1e-5)
    # and the robot really moved (a non-trivial check)
    assert np.ptp(np.array([e[1][9:21] for e in expected])) > 0.02  # joint positions changed


class RaisingPolicy(NaNPolicy):
    name = "raises"

    def act(self, obs):
        self.calls += 1
        if self.after is None or self.calls > self.after:
            raise RuntimeError("CUDA out of memory (simulated)")
        return np.zeros((obs.shape[0], 12), dtype=np.float32)


def test_a_policy_that_cannot_run_is_refused_before_anything_moves():
    loop, ctrl, _, wire = make(RaisingPolicy(after=None))
    assert ctrl.done and ctrl.exit_code == ExitCode.REFUSED and "warm-up" in ctrl.stop_reason
    loop.step()
    assert wire.commands == []


def test_a_policy_exception_mid_run_goes_to_damping():
    loop, ctrl, _, wire = make(RaisingPolicy(after=5), seconds=3.0)
    loop.run()
    assert ctrl.exit_code == ExitCode.BAD_ACTION and "RuntimeError" in ctrl.events[0].detail
    assert wire.damping()


def test_a_second_sender_on_spi_debug_cmd_is_refused_at_start_and_flagged_later():
    from lcm_types import leg_control_command_lcmt

    loop, ctrl, _, wire = make()
    ctrl.lc.publish(COMMAND, leg_control_command_lcmt().encode())  # someone else commands the robot
    loop.run(max_steps=5)
    assert ctrl.exit_code == ExitCode.REFUSED and "another process" in ctrl.stop_reason
    assert len(wire.commands) == 1  # only the foreign one: we sent nothing
    loop, ctrl, _, wire = make(seconds=0.5)
    run_until(loop, lambda: ctrl.mode == Mode.POLICY)
    ctrl.lc.publish(COMMAND, leg_control_command_lcmt().encode())
    loop.run()
    assert ctrl.exit_code == ExitCode.OK and ctrl.summary()["foreign_commands"] == 1
    assert make()[1].foreign_commands == 0  # our own commands coming back are not counted


def test_joint_offsets_are_removed_from_state_and_added_to_commands():
    """An encoder that reads 0.05 rad high: the controller sees the true angle, the robot gets
    targets in its own encoder frame, so the twin (whose encoders are true) ends 0.05 rad off."""
    offsets = np.zeros(12)
    offsets[4] = 0.05  # FL hip
    loop, ctrl, server, wire = make(seconds=0.3, joint_offsets=offsets)
    loop.run()
    assert ctrl.exit_code == ExitCode.OK, ctrl.stop_reason
    standing = [c for c in wire.commands if np.all(c["kp_joint"] > 0)]
    sent = standing[-1]["q_des"]
    logged = wire.telemetry[-1].q_des
    assert sent[4] - logged[4] == pytest.approx(0.05, abs=1e-5)
    assert sent[3] == pytest.approx(logged[3], abs=1e-6)
    leg_q_twin = server.twin.data.qpos[7 + 4]
    assert ctrl.state.leg.q[4] == pytest.approx(leg_q_twin - 0.05, abs=1e-2)  # last message, <= 2 ms old
