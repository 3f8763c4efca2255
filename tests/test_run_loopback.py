"""``eat-deploy run`` and ``eat-deploy twin`` as separate processes over real udpm LCM.

These tests need the private network namespace (``scripts/netns-run``): udpm traffic must
never touch this machine's own network.  Run them as::

    scripts/netns-run python -m pytest -q tests/test_run_loopback.py
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import lcm
import numpy as np
import pytest
from sessions import wait_for_twin_state

from lcm_types import eat_telemetry_t
from lcm_types.channels import APPLIED_COMMAND, COMMAND, IMU, LEG_DATA, STATE_ESTIMATOR, TELEMETRY, TWIN_STATUS
from lcm_types.fast import decode_leg_control_command

pytestmark = [
    pytest.mark.netns,
    pytest.mark.skipif(
        os.environ.get("EAT_NETNS") != "1",
        reason="udpm LCM test: run inside the private network namespace (scripts/netns-run python -m pytest ...)",
    ),
]

URL = "udpm://239.255.76.67:7667?ttl=0"
CLI = [sys.executable, "-m", "eat_deploy.cli"]
WALK_SPEED = 0.5  # m/s, FORWARD_COMMAND of the experts
WALK_SHAPES = [(0.3, 0.2, 0.2), (0.3, 0.2, 0.25), (0.3, 0.25, 0.2)]
#: lock-step LCM vs in-process: the same float32 numbers are expected (measured: bit-identical,
#: max |diff| 0 for q_des, observation and action); this is the tolerance stated
LOCKSTEP_TOL = 1e-5


def _env() -> dict:
    env = dict(os.environ, TERM="dumb", PYTHONUNBUFFERED="1")
    env.pop("LCM_DEFAULT_URL", None)
    return env


def _cli(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([*CLI, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), **kw)


def _twin(*args: str) -> subprocess.Popen:
    # real-time priority: a normal-priority twin on a loaded 2-core machine can stall > 50 ms
    return _cli("twin", "--lcm-url", URL, "--quiet", "--rt-priority", "10", *args)


def _wait_line(proc: subprocess.Popen, needle: str, timeout: float) -> list[str]:
    """Read proc's stderr until a line containing ``needle`` (returns the lines read)."""
    import selectors

    sel = selectors.DefaultSelector()
    sel.register(proc.stderr, selectors.EVENT_READ)
    lines, deadline = [], time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not sel.select(timeout=0.1):
            if proc.poll() is not None:
                break
            continue
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        if needle in line:
            return lines
    raise AssertionError(f"{needle!r} not seen on stderr within {timeout} s: {lines}")


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGKILL)
    proc.wait(5)


def _walking_policy() -> str | None:
    from eat_deploy.policy.base import bundled_names

    for name in ("eat", "ppo-single"):
        if name in bundled_names():
            return name
    return None


def _events(path: Path):
    return list(lcm.EventLog(str(path), "r"))


def _damping_gap_ms(events) -> tuple[float, list]:
    """(ms from the last state message to the first damping command after it, commands from then on)."""
    last_state = max(e.timestamp for e in events if e.channel in (LEG_DATA, STATE_ESTIMATOR))
    damping = [
        e.timestamp
        for e in events
        if e.channel == COMMAND
        and e.timestamp > last_state
        and np.all(decode_leg_control_command(e.data)["kp_joint"] == 0)
    ]
    assert damping, "no damping command after the last state"
    after = [e for e in events if e.channel == COMMAND and e.timestamp >= damping[0]]
    return (damping[0] - last_state) / 1e3, after


def test_killing_the_twin_mid_walk_gets_damping_within_60_ms(tmp_path):
    log = tmp_path / "run.lcmlog"
    wire_log = tmp_path / "wire.lcmlog"
    policy = _walking_policy() or "stand"
    logger = None
    if shutil.which("lcm-logger"):  # an independent listener process on the same LCM URL
        logger = subprocess.Popen(
            ["lcm-logger", "-q", "-f", "--flush-interval=10", "-l", URL, str(wire_log)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    twin = _twin("--embodiment", "0.3,0.2,0.2", "--realtime", "--seconds", "60")
    wait_for_twin_state(URL, twin)
    run = _cli(
        "run",
        "--no-guard",
        "--policy",
        policy,
        "--embodiment",
        "0.3,0.2,0.2",
        "--lcm-url",
        URL,
        "--yes",
        "--seconds",
        "10",
        "--json",
        "--log",
        str(log),
        "--rt-priority",
        "50",
    )
    try:
        _wait_line(run, "running", timeout=20)
        time.sleep(1.0)  # walking
        twin.send_signal(signal.SIGKILL)
        out, err = run.communicate(timeout=15)
    finally:
        _stop(twin)
        _stop(run)
        if logger is not None:
            time.sleep(0.2)
            logger.send_signal(signal.SIGINT)  # lcm-logger flushes and closes on SIGINT
            logger.wait(5)
    assert run.returncode == 4, (run.returncode, err)
    summary = json.loads(out)
    assert summary["exit_code"] == 4 and summary["safety_events"][0]["name"] == "stale state"
    assert summary["foreign_commands"] == 0  # udpm loops our own commands back; they are recognised
    events = _events(log)
    gap_ms, after = _damping_gap_ms(events)  # the controller's own --log
    print(f"last state -> first damping command: {gap_ms:.1f} ms (--log)")
    assert 45.0 <= gap_ms <= 60.0, gap_ms
    # from the first damping command on, nothing but damping goes out
    assert all(np.all(decode_leg_control_command(e.data)["kp_joint"] == 0) for e in after)
    if logger is not None:  # the same, as an independent process saw it on the wire
        wire_gap, wire_after = _damping_gap_ms(_events(wire_log))
        print(f"last state -> first damping command: {wire_gap:.1f} ms (lcm-logger)")
        assert 40.0 <= wire_gap <= 60.0, wire_gap
        assert all(np.all(decode_leg_control_command(e.data)["kp_joint"] == 0) for e in wire_after)
    # the log is a standard LCM log holding every channel in and out
    channels = {e.channel for e in events}
    assert {
        LEG_DATA,
        STATE_ESTIMATOR,
        APPLIED_COMMAND,
        IMU,
        COMMAND,
        TELEMETRY,
        TWIN_STATUS,
    } <= channels
    telemetry = [eat_telemetry_t.decode(e.data) for e in events if e.channel == TELEMETRY]
    assert any(t.safety_event == 1 for t in telemetry) and telemetry[-1].mode == 5


def _policy_for(shape: tuple[float, float, float]) -> tuple[str | None, str]:
    """(bundled walking policy for this shape, why not): ``eat``, else ``ppo-single`` if trained on it.

    The per-shape experts under ``eat_deploy/policies/experts/`` are training material for EAT, not
    deployment policies, and are not used here.
    """
    from eat_deploy.policy.base import load_policy

    if "eat" in _bundled():
        return "eat", ""
    if "ppo-single" in _bundled():
        trained = load_policy("ppo-single").config.get("embodiment")
        if trained is None or tuple(round(v, 3) for v in trained) == shape:
            return "ppo-single", ""
        return None, f"'eat' is not bundled yet and 'ppo-single' is a single-shape expert for {tuple(trained)}"
    return None, "no walking policy bundled yet (eat_deploy/policies/eat or ppo-single)"


def _bundled() -> list[str]:
    from eat_deploy.policy.base import bundled_names

    return bundled_names()


def _walk(policy: str, e: str, *extra: str, seconds: str = "10") -> subprocess.CompletedProcess:
    """A lock-step twin of shape ``e`` and a ``eat-deploy run --lockstep --json`` of ``policy`` against it.

    Lock-step: the twin advances one policy period per command, so a stall of the loaded 2-core CI machine
    cannot end the walk on stale state; the real-time path is tested by the guard and latency tests."""
    run = _cli("run", "--no-guard", "--policy", policy, "--embodiment", e, "--lcm-url", URL, "--yes",
               "--seconds", seconds, "--json", "--lockstep", "--wait-timeout", "20", *extra)
    twin = None
    try:
        _wait_line(run, "waiting for", timeout=60)  # a loaded machine takes its time to import
        twin = _twin("--embodiment", e, "--lockstep", "--seconds", "60")
        out, err = run.communicate(timeout=120)
    finally:
        if twin is not None:
            _stop(twin)
        _stop(run)
    return subprocess.CompletedProcess(run.args, run.returncode, out, err)


@pytest.mark.parametrize("shape", WALK_SHAPES, ids=lambda s: ",".join(map(str, s)))
def test_walking_shapes_travel_forward(shape):
    policy, why = _policy_for(shape)
    if policy is None:
        pytest.skip(why)
    run = _walk(policy, ",".join(map(str, shape)))
    assert run.returncode == 0, run.stderr
    s = json.loads(run.stdout)
    print(f"{policy} on {shape}: {s['distance_m']:.2f} m in {s['seconds']:.1f} s, fell {s['fell']}")
    assert not s["fell"] and s["safety_events"] == []
    assert s["distance_m"] >= 0.6 * WALK_SPEED * 10, s


def _random_expert(path: Path) -> Path:
    """A small expert-mlp checkpoint with random weights: lively, deterministic actions."""
    from eat_deploy.policy.expert import export_actor
    from sim_twin.embodiment import Embodiment
    from sim_twin.policy_io import OBS_DIM

    rng = np.random.default_rng(7)
    dims = [OBS_DIM, 32, 12]
    scales = [0.2, 0.1]
    layers = [(rng.normal(0, scales[i], (dims[i + 1], dims[i])), rng.normal(0, 0.05, dims[i + 1])) for i in range(2)]
    return export_actor(path, layers, embodiment=Embodiment(0.3, 0.2, 0.2), extra={"note": "test"})


def test_lockstep_over_lcm_matches_in_process(tmp_path):
    from eat_deploy.control.in_process import build_in_process
    from eat_deploy.policy.base import load_policy, resolve
    from sim_twin.embodiment import Embodiment

    walking = _walking_policy()  # the bundled walking policy, else a random MLP (lively, deterministic)
    policy_dir = resolve(walking) if walking else _random_expert(tmp_path / "rnd")
    log = tmp_path / "lockstep.lcmlog"
    seconds = "2"
    run = _cli(
        "run",
        "--no-guard",
        "--policy",
        str(policy_dir),
        "--embodiment",
        "0.3,0.2,0.2",
        "--lcm-url",
        URL,
        "--yes",
        "--seconds",
        seconds,
        "--json",
        "--lockstep",
        "--log",
        str(log),
        "--wait-timeout",
        "20",
    )
    twin = None
    try:
        _wait_line(run, "waiting for", timeout=20)
        twin = _twin("--embodiment", "0.3,0.2,0.2", "--lockstep", "--seconds", "30")
        out, err = run.communicate(timeout=40)
    finally:
        if twin is not None:
            _stop(twin)
        _stop(run)
    assert run.returncode == 0, err
    lcm_tel = [eat_telemetry_t.decode(e.data) for e in _events(log) if e.channel == TELEMETRY]

    loop, ctrl, server, _ = build_in_process(load_policy(policy_dir), Embodiment(0.3, 0.2, 0.2), seconds=float(seconds))
    ref_tel: list[eat_telemetry_t] = []
    ctrl.lc.subscribe(TELEMETRY, lambda c, d: ref_tel.append(eat_telemetry_t.decode(d)))
    loop.run()
    while ctrl.lc.handle_timeout(0) > 0:
        pass

    assert [t.mode for t in lcm_tel] == [t.mode for t in ref_tel]
    policy_steps = [i for i, t in enumerate(ref_tel) if t.mode == 3]
    assert len(policy_steps) == 100
    for name in ("q_des", "observation", "action"):
        a = np.array([getattr(t, name) for t in lcm_tel])
        b = np.array([getattr(t, name) for t in ref_tel])
        diff = float(np.max(np.abs(a - b)))
        print(f"lock-step LCM vs in-process, max |diff| of {name}: {diff:.3g}")
        assert diff <= LOCKSTEP_TOL, (name, diff)
    # the policy really moved the robot (the comparison is not trivially equal)
    acts = np.array([ref_tel[i].action for i in policy_steps])
    assert np.ptp(acts, axis=0).max() > 0.05
    s = json.loads(out)
    assert s["distance_m"] == pytest.approx(ctrl.summary()["distance_m"], abs=1e-4)


def test_a_command_policy_needs_the_gamepad_or_a_fixed_command():
    """Without a gamepad stream on ``interface``, run refuses a command-conditioned policy (exit 3, one line, it
    never stands up); with ``--no-gamepad --command`` it walks at that command (here: turning on the spot)."""
    twin = _twin("--embodiment", "0.3,0.2,0.2", "--realtime", "--seconds", "40")
    try:
        wait_for_twin_state(URL, twin)
        refused = subprocess.run([*CLI, "run", "--no-guard", "--policy", "expert-v2-trial", "--embodiment",
                                  "0.3,0.2,0.2", "--lcm-url", URL, "--yes", "--json", "--seconds", "1",
                                  "--wait-timeout", "1"], capture_output=True, text=True, env=_env(), timeout=60)
    finally:
        _stop(twin)
    assert refused.returncode == 3, refused.stderr
    lines = [line for line in refused.stderr.splitlines() if "gamepad" in line]
    assert len(lines) == 1 and "--no-gamepad" in lines[0], refused.stderr
    r = json.loads(refused.stdout)
    assert r["policy_steps"] == 0 and "standing up" not in refused.stderr
    fixed = _walk("expert-v2-trial", "0.3,0.2,0.2", "--no-gamepad", "--command", "0,0,0.8", seconds="3")
    assert fixed.returncode == 0, fixed.stderr
    s = json.loads(fixed.stdout)
    assert s["steering"] == "fixed" and s["command"] == [0.0, 0.0, 0.8] and not s["fell"]
    assert s["heading_change_rad"] > 0.5 * 0.8 * s["seconds"], s  # it turns counter-clockwise, as commanded
