"""``eat-deploy guard`` in-process with the real twin over memq:// (real LCM, real MuJoCo, no mocks).

One memq instance carries the twin (TwinServer), the guard and a scripted sender of ``eat_run_cmd``
that stands in for ``run`` (it holds the stand, or walks with the bundled policy through the one
policy step).  Time is the twin's simulated time, in 2 ms ticks (the robot's 500 Hz): each tick the
sender and the gamepad publish when due, the twin simulates 2 ms (handing every message out), and the
guard ticks.  What reaches the robot is read off ``spi_debug_cmd`` by a second subscriber.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import lcm
import numpy as np
import pytest

from eat_deploy.control import safety, soft_stop
from eat_deploy.control.state import StateStore
from eat_deploy.exit_codes import ExitCode
from eat_deploy.guard.guard import PERIOD_S, Guard, GuardConfig
from eat_deploy.guard.modes import Mode, Reason
from lcm_types import eat_guard_status_t, eat_run_cmd_t, gamepad_lcmt
from lcm_types.channels import COMMAND, GAMEPAD, GUARD_STATUS, LEG_DATA, RUN_COMMAND
from lcm_types.fast import (
    decode_leg_control_command,
    decode_leg_control_data,
    encode_leg_control_command,
    encode_leg_control_data,
)
from sim_twin import lcm_io, robot
from sim_twin.embodiment import Embodiment

pytest.importorskip("mujoco")

from sim_twin.server import TwinServer  # noqa: E402
from sim_twin.twin import TWIN_DT, Twin  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
E = Embodiment(0.30, 0.20, 0.20)
TICK = 0.002
#: the trunk stays above this until the soft stop damps (stand 0.28 m, crouch 0.14 m on this shape)
CROUCH_THRESHOLD_M = 0.11


class Sender:
    """A stand-in for ``run`` on eat_run_cmd at 50 Hz: the stand pose, or the bundled policy after ``walk_from``."""

    def __init__(self, lc: lcm.LCM, clock, policy=None, walk_from: float = 0.4) -> None:
        self.lc, self.clock, self.policy, self.walk_from = lc, clock, policy, walk_from
        self.state = StateStore(lc, clock)
        self.sequence = 0
        self.active = True
        self.next_at = 0.0
        self.q_des = robot.DEFAULT_POSE.copy()
        self.last_action = np.zeros(12, dtype=np.float32)
        self.sent: list[tuple[float, np.ndarray]] = []  # (time, q_des) of every command sent
        #: a fault for the next command: a callable that edits the message
        self.fault = None

    def due(self, t: float) -> bool:
        return self.active and t >= self.next_at - 1e-9

    def targets(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.policy is None or t < self.walk_from or self.state.leg is None:
            kp, kd = safety.policy_gains()
            return robot.DEFAULT_POSE.copy(), kp, kd
        from eat_deploy.control import policy_step
        from eat_deploy.control.policy_step import ObsSpec

        leg, est = self.state.leg, self.state.estimate
        if not hasattr(self, "_spec"):
            self._spec = ObsSpec.of(self.policy)
            self.policy.reset([E])
        obs = self._spec.observe(est.v_body, est.omega_body, est.quat, leg.q, leg.qd, self.last_action)
        r = policy_step.step(self.policy, obs, self.q_des)
        assert r.ok, r.check.detail
        self.last_action = r.action
        kp, kd = safety.policy_gains()
        return r.q_des, kp, kd

    def publish(self, t: float, mode: int = 3) -> None:
        q, kp, kd = self.targets(t)
        self.sequence += 1
        msg = eat_run_cmd_t()
        msg.timestamp_us, msg.sequence, msg.mode = int(t * 1e6), self.sequence, mode
        msg.q_des, msg.kp_joint, msg.kd_joint = q.tolist(), kp.tolist(), kd.tolist()
        if self.fault is not None:
            self.fault(msg)
            self.fault = None
        self.q_des = np.asarray(msg.q_des, dtype=np.float64)
        self.sent.append((t, self.q_des.copy()))
        self.lc.publish(RUN_COMMAND, msg.encode())
        self.next_at += PERIOD_S


class Bench:
    """Twin + guard + sender + gamepad on one memq instance, in 2 ms ticks of simulated time."""

    def __init__(self, policy=None, gamepad: bool = True, pad_publisher: bool = True, **config) -> None:
        self.lc = lcm.LCM("memq://")
        self.server = TwinServer(Twin(E, dt=TWIN_DT), self.lc)
        self.twin = self.server.twin
        self.t = 0.0  # the bench's clock: the twin's time while it runs, on when it is held
        self.clock = lambda: self.t
        self.wire: list[tuple[float, dict]] = []  # (time seen, decoded spi_debug_cmd)
        self.status: list[eat_guard_status_t] = []
        self.lc.subscribe(COMMAND, lambda c, d: self.wire.append((self.clock(), decode_leg_control_command(d))))
        self.lc.subscribe(GUARD_STATUS, lambda c, d: self.status.append(eat_guard_status_t.decode(d)))
        self.guard = Guard(self.lc, GuardConfig(gamepad=gamepad, **config), clock=self.clock)
        self.sender = Sender(self.lc, self.clock, policy)
        self.sender.active = False
        self.pad_active = pad_publisher
        self.pad_next = 0.0
        self.pad_buttons: dict[str, int] = {}
        self.heights: list[tuple[float, float]] = []  # (time, trunk height), every tick

    def start_sender(self, after: float = 0.0) -> None:
        self.sender.active = True
        self.sender.next_at = self.clock() + after

    def tick(self, advance_twin: bool = True) -> None:
        t = self.clock()
        if self.sender.due(t):
            self.sender.publish(t)
        if self.pad_active and t >= self.pad_next - 1e-9:
            pad = gamepad_lcmt()
            for name, value in self.pad_buttons.items():
                setattr(pad, name, value)
            self.lc.publish(GAMEPAD, pad.encode())
            self.pad_next += 0.016  # ~60 Hz, as Cheetah's GUI
        if advance_twin:
            self.server.advance(TICK)  # the twin's messages go out, the guard's reach it
        self.t = round(self.t + TICK, 9)
        lcm_io.drain(self.lc)
        self.guard.tick(self.clock())
        self.heights.append((self.clock(), float(self.twin.base_position[2])))

    def run(self, seconds: float, until=None, advance_twin: bool = True) -> None:
        end = self.clock() + seconds
        while self.clock() < end - 1e-9:
            self.tick(advance_twin)
            if until is not None and until():
                return

    def run_until(self, predicate, seconds: float = 5.0) -> None:
        self.run(seconds, until=predicate)
        assert predicate(), f"not reached within {seconds} s (guard mode {self.guard.mode.label})"

    def forwarding(self) -> None:
        """Start the sender and run until the guard forwards it (the twin stands)."""
        self.run(0.12)  # the guard listens for another sender, then damps while waiting
        assert self.guard.mode == Mode.WAITING, self.guard.stop_reason
        self.start_sender()
        self.run_until(lambda: self.guard.mode == Mode.FORWARDING, 0.1)

    # --- reading the wire -------------------------------------------------------------------------
    def own_commands(self, since: float) -> list[tuple[float, dict]]:
        """Commands on the wire after ``since`` that the sender did not send (kp != the policy's kp)."""
        return [(t, c) for t, c in self.wire if t > since and not np.allclose(c["kp_joint"], safety.POLICY_KP)]

    def last_forwarded_at(self) -> float:
        return max(t for t, c in self.wire if np.allclose(c["kp_joint"], safety.POLICY_KP))


@pytest.fixture(scope="module")
def walker():
    from eat_deploy.control.setup import resolve_policy

    return resolve_policy("eat")


def soft_stop_checks(bench: Bench, takeover_at: float) -> None:
    """From ``takeover_at`` on: stand, hold, lower (trunk above the crouch threshold, level), then damping."""
    own = bench.own_commands(takeover_at - 1e-9)
    phases = []
    for _, c in own:
        phases.append("damp" if np.all(c["kp_joint"] == 0) else "stand-gains")
        assert np.allclose(c["kp_joint"], 0) or np.allclose(c["kp_joint"], safety.STAND_KP)
    assert phases[0] == "stand-gains" and phases[-1] == "damp"
    damp_at = next(t for t, c in own if np.all(c["kp_joint"] == 0))
    assert np.allclose(own[-1][1]["kd_joint"], safety.DAMPING_KD)
    # it took about the soft stop's length to reach damping, and lowered to the crouch on the way
    assert soft_stop.HOLD_S + soft_stop.LOWER_S < damp_at - takeover_at < 2.0
    q_last_held = [c["q_des"] for t, c in own if t < damp_at][-1]
    assert np.allclose(q_last_held, soft_stop.CROUCH_POSE, atol=0.02)
    heights = [h for t, h in bench.heights if takeover_at <= t <= damp_at]
    assert min(heights) > CROUCH_THRESHOLD_M
    # the trunk sank level onto the ground: lying, not fallen over
    roll, pitch = bench.twin.state().rpy[:2]
    assert abs(roll) < 0.2 and abs(pitch) < 0.3


# --- the checks (eat_deploy.control.safety) ---------------------------------------------------------
def test_joint_velocity_limit_is_the_no_load_speed():
    lim = safety.JOINT_VELOCITY_LIMIT
    assert lim[:3] == pytest.approx([40.0, 40.0, 24.0 / (2 * 0.05 * 9.33)])  # V / (2 Kt N)
    assert safety.check_joint_velocity(np.full(12, 19.0)).ok  # the twin's walking peaks
    qd = np.zeros(12)
    qd[5] = -26.0  # FL knee beyond 25.7
    c = safety.check_joint_velocity(qd)
    assert c.event == safety.SafetyEvent.JOINT_VELOCITY_LIMIT and "FL_knee" in c.detail
    qd[5] = np.nan
    assert safety.check_joint_velocity(qd).event == safety.SafetyEvent.NON_FINITE


def test_sequence_check():
    assert safety.check_sequence(None, 17).ok and safety.check_sequence(17, 18).ok
    for prev, cur, word in ((17, 19, "skipped"), (17, 17, "repeated"), (17, 3, "went back")):
        c = safety.check_sequence(prev, cur)
        assert c.event == safety.SafetyEvent.SEQUENCE_ERROR and word in c.detail


def test_distance_check():
    origin = np.array([1.0, 2.0, 0.3])
    assert safety.check_distance(np.array([9.0, 9.0, 0.0]), origin, None).ok  # no radius: off
    assert safety.check_distance(np.array([1.3, 2.4, 0.0]), origin, 0.6).ok  # 0.5 m
    c = safety.check_distance(np.array([1.3, 2.4, 5.0]), origin, 0.4)  # height does not count
    assert c.event == safety.SafetyEvent.DISTANCE_LIMIT and c.detail.startswith("0.50 m")


def test_joint_target_and_gain_limits():
    q = robot.DEFAULT_POSE.copy()
    assert safety.check_joint_targets(q).ok
    q[2] = np.float32(2.7)  # the knee's limit as a float32: within rounding
    assert safety.check_joint_targets(q).ok
    q[2] = 2.71
    assert safety.check_joint_targets(q).event == safety.SafetyEvent.JOINT_POSITION_LIMIT
    assert safety.check_joint_targets(q, active=np.arange(12) != 2).ok  # no stiffness on that joint
    kp, kd = safety.stand_gains()
    assert safety.check_gains(kp, kd) is None and safety.check_gains(*safety.damping_gains()) is None
    assert safety.KP_MAX == pytest.approx(17.0 / 0.4)
    assert "kp FR_hip" in safety.check_gains(np.where(np.arange(12) == 1, 43.0, kp), kd)
    assert "kd" in safety.check_gains(kp, -kd)


# --- silence ---------------------------------------------------------------------------------------
def test_silence_from_a_walk_soft_stops_within_60_ms_and_the_robot_does_not_fall(walker):
    bench = Bench(policy=walker)
    bench.forwarding()
    bench.run(1.4)  # stand 0.4 s, then walk 1 s
    assert bench.guard.mode == Mode.FORWARDING
    assert bench.twin.base_position[0] > 0.1  # it walked forward
    bench.sender.active = False  # run dies (kill -9, a crash, a cut link)
    last = bench.last_forwarded_at()
    n_sent = len(bench.sender.sent)
    bench.run(2.2)
    own = bench.own_commands(last)
    first_at = own[0][0]
    assert first_at - last <= 0.060  # seen on the wire, 2 ms ticks included
    assert first_at - last > safety.STALE_TIMEOUT_S - 1e-9  # not before the silence limit
    soft_stop_checks(bench, first_at)
    t = bench.guard.takeover
    assert t.reason == Reason.SILENCE and not t.damped_at_once and 50.0 <= t.latency_ms <= 52.1
    assert bench.guard.mode == Mode.DAMPING
    # no automatic resume: a sender that comes back is ignored, the robot keeps damping
    bench.start_sender()
    bench.run(0.2)
    assert bench.guard.ignored >= 9
    assert all(np.all(c["kp_joint"] == 0) for t, c in bench.wire if t > first_at + 1.8)
    s = bench.guard.summary()
    assert s["reasons"] == ["silence"] and s["forwarded"] == n_sent and 0 < s["forward_latency_p99_ms"] < 50.0
    assert bench.status[-1].mode == Mode.DAMPING and bench.status[-1].reason == Reason.SILENCE


def test_every_forwarded_command_is_the_one_sent():
    bench = Bench()
    bench.forwarding()
    bench.run(0.3)
    sent = [q for _, q in bench.sender.sent]
    fwd = [c["q_des"] for _, c in bench.wire if np.allclose(c["kp_joint"], safety.POLICY_KP)]
    assert len(fwd) == len(sent) == 16
    assert np.allclose(np.array(fwd), np.array(sent), atol=1e-6)
    assert bench.guard.rate_limited == 0 and bench.guard.takeover is None


# --- bad commands ----------------------------------------------------------------------------------
def _fault_then_run(fault, bench: Bench | None = None) -> tuple[Bench, float]:
    bench = bench or Bench()
    bench.forwarding()
    bench.run(0.2)
    bench.sender.fault = fault
    t_fault = bench.sender.next_at
    bench.run(1.9)
    return bench, t_fault


def _skip_one(msg):
    msg.sequence += 1


@pytest.mark.parametrize(
    "fault, reason",
    [
        (_skip_one, Reason.SEQUENCE),
        (lambda m: m.q_des.__setitem__(4, float("nan")), Reason.BAD_COMMAND),
        (lambda m: m.kd_joint.__setitem__(0, float("inf")), Reason.BAD_COMMAND),
        (lambda m: m.q_des.__setitem__(2, 3.0), Reason.BAD_COMMAND),  # knee beyond 2.7
        (lambda m: m.kp_joint.__setitem__(7, 80.0), Reason.BAD_COMMAND),  # beyond KP_MAX
    ],
    ids=["sequence gap", "NaN target", "Inf gain", "knee out of limits", "kp over the limit"],
)
def test_a_bad_command_is_not_forwarded_and_the_guard_soft_stops_at_once(fault, reason):
    bench, t_fault = _fault_then_run(fault)
    t = bench.guard.takeover
    assert t is not None and t.reason == reason, bench.guard.stop_reason
    assert t.latency_ms < 1.0  # in the same handler as the bad command
    own = bench.own_commands(0.13)
    assert own[0][0] - t_fault <= 0.004  # on the wire within two ticks
    # the bad command never reached the robot: every forwarded one is the sender's stand pose
    forwarded = [c for tt, c in bench.wire if np.allclose(c["kp_joint"], safety.POLICY_KP)]
    assert all(np.allclose(c["q_des"], robot.DEFAULT_POSE, atol=1e-6) for c in forwarded)
    soft_stop_checks(bench, own[0][0])
    assert bench.guard.summary()["exit_code"] == ExitCode.TAKEOVER


def test_a_step_beyond_the_rate_limit_is_limited_not_refused():
    bench = Bench()
    bench.forwarding()
    bench.run(0.1)
    bench.sender.fault = lambda m: m.q_des.__setitem__(1, m.q_des[1] + 0.6)  # hip, inside its limits
    bench.run(0.1)
    assert bench.guard.takeover is None and bench.guard.rate_limited == 1
    hips = [c["q_des"][1] for _, c in bench.wire if np.allclose(c["kp_joint"], safety.POLICY_KP)]
    assert max(hips) == pytest.approx(robot.DEFAULT_POSE[1] + safety.MAX_TARGET_STEP_RAD, abs=1e-6)


# --- the gamepad -----------------------------------------------------------------------------------
def test_a_stale_gamepad_takes_over_within_60_ms():
    bench = Bench()
    bench.forwarding()
    bench.run(0.3)
    bench.pad_active = False  # the GUI died
    last_pad = bench.pad_next - 0.016
    bench.run(2.0)
    t = bench.guard.takeover
    assert t is not None and t.reason == Reason.STALE_GAMEPAD
    own = bench.own_commands(0.13)
    assert own[0][0] - last_pad <= 0.060
    soft_stop_checks(bench, own[0][0])
    assert bench.guard.summary()["exit_code"] == ExitCode.TAKEOVER


def test_no_gamepad_ignores_the_gamepad_stream():
    bench = Bench(gamepad=False, pad_publisher=False)  # --no-gamepad, and no GUI at all
    bench.forwarding()
    bench.run(0.5)
    assert bench.guard.takeover is None and bench.guard.mode == Mode.FORWARDING
    assert bench.guard.forwarded == 26


def test_without_a_gamepad_the_first_command_is_refused():
    bench = Bench(pad_publisher=False)
    bench.run(0.12)
    bench.start_sender()
    bench.run(0.1)
    t = bench.guard.takeover
    assert t.reason == Reason.STALE_GAMEPAD and t.damped_at_once and bench.guard.forwarded == 0
    assert all(np.all(c["kp_joint"] == 0) for _, c in bench.wire)  # nothing but damping reached the robot


def test_the_gamepad_stop_soft_stops():
    bench = Bench()
    bench.forwarding()
    bench.run(0.2)
    bench.pad_buttons["b"] = 1
    bench.run(1.9)
    t = bench.guard.takeover
    assert t.reason == Reason.OPERATOR_STOP and not t.damped_at_once
    soft_stop_checks(bench, bench.own_commands(0.13)[0][0])


# --- the robot's state -----------------------------------------------------------------------------
def test_a_non_finite_state_damps_at_once():
    bench = Bench()
    bench.forwarding()
    bench.run(0.2)
    z = np.zeros(12)
    bad_q = z.copy()
    bad_q[5] = np.nan
    bench.lc.publish(LEG_DATA, encode_leg_control_data(bad_q, z, z, z, z))  # a broken state message
    t_fault = bench.clock()
    bench.run(0.1)
    t = bench.guard.takeover
    assert t.reason == Reason.NONFINITE_STATE and t.damped_at_once
    own = bench.own_commands(0.13)
    assert own[0][0] - t_fault <= 0.006 and all(np.all(c["kp_joint"] == 0) for _, c in own)


def test_stale_state_soft_stops_50_ms_after_the_last_state():
    bench = Bench(gamepad=False)
    bench.forwarding()
    bench.run(0.2)
    t_last = bench.guard.state.state_received_at()
    bench.run(0.1, advance_twin=False)  # the robot's SPI controller stalls: no state, nothing applied
    t = bench.guard.takeover
    assert t.reason == Reason.STALE_STATE and not t.damped_at_once
    assert 0.050 < t.at + bench.guard.t_start - t_last <= 0.052 and 50.0 < t.latency_ms <= 52.0 + 1e-6


def test_a_joint_faster_than_the_motors_can_drive_it_soft_stops():
    bench = Bench()
    bench.forwarding()
    bench.run(0.2)
    qd = np.zeros(12)
    qd[8] = 30.0  # HR knee beyond its 25.7 rad/s no-load speed
    bench.lc.publish(LEG_DATA, encode_leg_control_data(robot.DEFAULT_POSE, qd, np.zeros(12), np.zeros(12),
                                                       np.zeros(12)))
    bench.run(0.1)
    t = bench.guard.takeover
    assert t.reason == Reason.JOINT_VELOCITY and "HR_knee" in t.detail and not t.damped_at_once


def test_the_first_command_to_a_tilted_robot_is_refused():
    bench = Bench()
    qpos = bench.twin.data.qpos.copy()
    qpos[2] = 0.15
    qpos[3:7] = [np.cos(0.6), np.sin(0.6), 0.0, 0.0]  # rolled 1.2 rad, lying on its side
    bench.twin.reset(qpos=qpos)
    bench.run(0.12)
    bench.start_sender()
    bench.run(0.1)
    t = bench.guard.takeover
    assert t.reason == Reason.TILT and t.damped_at_once and bench.guard.forwarded == 0
    assert bench.guard.summary()["exit_code"] == ExitCode.TAKEOVER


def test_the_geofence_soft_stops(walker):
    bench = Bench(policy=walker, radius=0.15)
    bench.forwarding()
    bench.run(2.0, until=lambda: bench.guard.takeover is not None)
    t = bench.guard.takeover
    assert t is not None and t.reason == Reason.DISTANCE, bench.guard.stop_reason
    assert t.detail.endswith("m from the start (radius 0.15 m)") and not t.damped_at_once
    assert float(t.detail.split()[0]) == pytest.approx(0.15, abs=0.01)  # caught as it crossed the radius


# --- starting and ending ---------------------------------------------------------------------------
def test_a_clean_end_of_the_sender_is_no_takeover_and_the_next_sender_is_forwarded():
    bench = Bench()
    bench.forwarding()
    bench.run(0.2)
    bench.sender.active = False
    kp, kd = safety.damping_gains()
    last = eat_run_cmd_t()
    last.sequence, last.mode = bench.sender.sequence + 1, 5
    last.q_des, last.kp_joint, last.kd_joint = robot.DEFAULT_POSE.tolist(), kp.tolist(), kd.tolist()
    bench.lc.publish(RUN_COMMAND, last.encode())
    bench.run(0.3)
    assert bench.guard.takeover is None and bench.guard.mode == Mode.WAITING
    bench.sender.sequence = 1000  # a new run: its own numbering
    bench.start_sender()
    bench.run(0.1)
    assert bench.guard.mode == Mode.FORWARDING and bench.guard.senders == 2 and bench.guard.takeover is None


def test_another_spi_debug_cmd_sender_is_refused_before_anything_is_sent():
    bench = Bench()
    z = np.zeros(12)
    bench.lc.publish(COMMAND, encode_leg_control_command(z, z, robot.DEFAULT_POSE, z, z, z, z, z, z + 20, z + 0.5))
    bench.run(0.2)
    assert bench.guard.done and bench.guard.exit_code == ExitCode.REFUSED
    assert "another process" in bench.guard.refused
    assert len(bench.wire) == 1  # only the other sender's message


def test_the_end_of_seconds_soft_stops_a_forwarded_stream_and_exits_ok():
    bench = Bench()
    bench.forwarding()
    bench.run(0.2)
    bench.guard.end(bench.clock())
    bench.run(2.5, until=lambda: bench.guard.done)
    assert bench.guard.done and bench.guard.exit_code == ExitCode.OK
    assert bench.guard.takeover.reason == Reason.END
    soft_stop_checks(bench, bench.own_commands(0.13)[0][0])
    lcm_io.drain(bench.lc)
    assert bench.status[-1].mode == Mode.STOPPED


def test_ctrl_c_soft_stops_and_a_second_one_damps_at_once():
    bench = Bench()
    bench.forwarding()
    bench.run(0.2)
    bench.guard.interrupt()  # what the SIGINT / SIGTERM handler calls
    bench.run(0.3)
    assert bench.guard.takeover.reason == Reason.INTERRUPTED and bench.guard.mode == Mode.SOFT_STOP
    bench.guard.interrupt()
    bench.run(0.5, until=lambda: bench.guard.done)
    assert bench.guard.done and bench.guard.exit_code == ExitCode.INTERRUPTED
    own = bench.own_commands(0.13)
    damp_at = next(t for t, c in own if np.all(c["kp_joint"] == 0))
    assert damp_at - own[0][0] < 0.35  # the second Ctrl-C cut the stop short
    assert all(np.all(c["kp_joint"] == 0) for t, c in own if t >= damp_at)


# --- the command line ------------------------------------------------------------------------------
#: ``python -c``: the CLI with every optional module blocked (the robot's base install: no torch, no MuJoCo)
BASE_INSTALL_CLI = """
import importlib.abc, sys
from eat_deploy.extras import OPTIONAL_MODULES

class NotInstalled(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in OPTIONAL_MODULES:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)

sys.meta_path.insert(0, NotInstalled())
sys.argv = ["eat-deploy", *sys.argv[1:]]
import eat_deploy.cli
eat_deploy.cli.main()
"""


def test_guard_cli_with_nothing_publishing_refuses_with_exit_3_and_json():
    """On the base install (no optional module at all): the guard is numpy and lcm only."""
    res = subprocess.run([sys.executable, "-c", BASE_INSTALL_CLI, "guard", "--seconds", "1", "--json", "--lcm-url",
                          "memq://"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert res.returncode == ExitCode.REFUSED, res.stderr
    out = json.loads(res.stdout)
    assert out["exit_code"] == 3 and "no fresh state" in out["refused"]
    assert out["takeovers"] == [] and out["forwarded"] == 0 and out["published"] == 0
    assert 1.0 <= out["seconds"] < 1.5


# --- the real-time loop ----------------------------------------------------------------------------
def test_the_realtime_loop_answers_silence_after_50_ms():
    """run_guard on the wall clock: the twin paced in a thread (bench loop's), a sender thread that stops."""
    import threading
    import time

    from eat_deploy.control.bench import TwinThread
    from eat_deploy.guard.runner import run_guard
    from lcm_types.channels import STATE_ESTIMATOR

    lc_twin, lc_guard = lcm.LCM("memq://"), lcm.LCM("memq://")
    for ch in (LEG_DATA, STATE_ESTIMATOR):
        lc_twin.subscribe(ch, lambda c, d: lc_guard.publish(c, d))
    lc_guard.subscribe(COMMAND, lambda c, d: lc_twin.publish(c, d))
    twin = TwinThread(lc_twin, E)
    measured = {}
    lc_twin.subscribe(LEG_DATA, lambda c, d: measured.update(q=decode_leg_control_data(d)["q"]))
    guard = Guard(lc_guard, GuardConfig(gamepad=False))
    kp, kd = safety.stand_gains()

    def sender():  # as run: stand up from the measured pose over 0.5 s, hold 0.1 s, then fall silent
        time.sleep(0.3)
        q0 = measured["q"].astype(np.float64)
        for seq in range(1, 31):
            q = q0 + (robot.DEFAULT_POSE - q0) * soft_stop.min_jerk(seq / 25)
            msg = eat_run_cmd_t()
            msg.sequence, msg.mode = seq, 1
            msg.q_des, msg.kp_joint, msg.kd_joint = q.tolist(), kp.tolist(), kd.tolist()
            lc_guard.publish(RUN_COMMAND, msg.encode())
            time.sleep(PERIOD_S)

    old = sys.getswitchinterval()
    sys.setswitchinterval(0.0002)
    twin.start()
    thread = threading.Thread(target=sender, daemon=True)
    thread.start()
    try:
        run_guard(guard, seconds=2.5)
    finally:
        twin.stop.set()
        twin.join(timeout=2.0)
        sys.setswitchinterval(old)
        guard.close()
    s = guard.summary()
    assert s["forwarded"] == 30 and s["reasons"] == ["silence"], s
    assert 50.0 <= s["takeover_latency_ms"] <= 60.0, s
    assert s["exit_code"] == ExitCode.TAKEOVER and s["mode"] == "stopped"


def test_the_first_status_of_a_takeover_carries_its_reason(walker):
    bench = Bench(policy=walker)
    bench.forwarding()
    bench.run(0.6)
    n = len(bench.status)
    bench.sender.active = False  # run dies: silence
    bench.run(0.3)
    taken = [m for m in bench.status[n:] if m.mode != Mode.FORWARDING]
    assert taken and taken[0].mode == Mode.SOFT_STOP and taken[0].reason == Reason.SILENCE, [
        (m.mode, m.reason) for m in taken]


def test_a_sighup_is_reported_as_a_hang_up_not_ctrl_c(walker):
    import signal

    bench = Bench(policy=walker)
    bench.forwarding()
    bench.run(0.6)
    bench.guard.interrupt(signal.SIGHUP)  # what the signal handler calls on a hang-up
    bench.run(2.0)
    t = bench.guard.takeover
    assert t.reason == Reason.INTERRUPTED and "SIGHUP" in t.detail and "Ctrl-C" not in t.detail, t
    assert bench.guard.mode in (Mode.DAMPING, Mode.STOPPED)
