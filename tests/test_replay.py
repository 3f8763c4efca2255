"""eat-deploy replay: reader, damage, summary, policy check, exports, plots, republish, twin."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import lcm
import numpy as np
import pytest
from sessions import stopped_on_stale_state, wait_for_twin_state
from typer.testing import CliRunner

from eat_deploy.exit_codes import ExitCode
from eat_deploy.replay.reader import HEADER_SIZE, scan_log, write_log
from lcm_types.channels import COMMAND, IMU, LEG_DATA, STATE_ESTIMATOR, TELEMETRY

runner = CliRunner()


def cli(*args: str):
    from eat_deploy.cli import app

    return runner.invoke(app, list(args))


def random_policy(path: Path, seed: int = 1, scale: float = 0.05) -> Path:
    from eat_deploy.policy.expert import export_actor
    from sim_twin.embodiment import STOCK

    rng = np.random.default_rng(seed)
    dims = [45, 32, 12]
    layers = [(rng.normal(0, scale, (dims[i + 1], dims[i])), rng.normal(0, scale, dims[i + 1])) for i in range(2)]
    return export_actor(path, layers, embodiment=STOCK, extra={})


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory) -> Path:
    return random_policy(tmp_path_factory.mktemp("pol") / "testpol")


@pytest.fixture(scope="module")
def run_log(tmp_path_factory, policy_dir) -> Path:
    """A controller + twin run in one process over memq (the controller's own --log recorder)."""
    from eat_deploy.control.in_process import run_logged
    from eat_deploy.policy.base import load_policy
    from sim_twin.embodiment import STOCK

    log = tmp_path_factory.mktemp("logs") / "run.lcmlog"
    summary = run_logged(load_policy(policy_dir), STOCK, seconds=1.0, log=log)
    assert summary["exit_code"] == 0 and summary["policy_steps"] == 50
    return log


def eventlog(path: Path) -> list:
    return [(e.eventnum, e.timestamp, e.channel, e.data) for e in lcm.EventLog(str(path), "r")]


def test_reader_equals_lcm_eventlog(run_log):
    scan = scan_log(run_log)
    assert not scan.damaged
    assert [(e.eventnum, e.timestamp, e.channel, e.data) for e in scan.events] == eventlog(run_log)


def test_summary_json(run_log):
    r = cli("replay", str(run_log), "--json")
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    counts: dict[str, int] = {}
    for _n, _t, ch, _d in eventlog(run_log):
        counts[ch] = counts.get(ch, 0) + 1
    assert s["events"] == sum(counts.values()) and not s["damaged"] and s["damage_offset"] is None
    assert {k: v["count"] for k, v in s["channels"].items()} == counts
    assert s["channels"][LEG_DATA]["type"] == "leg_control_data_lcmt"
    assert s["channels"][TELEMETRY]["type"] == "eat_telemetry_t"
    assert s["channels"][COMMAND]["type"] == "leg_control_command_lcmt"
    assert s["duration_s"] > 0 and s["channels"][IMU]["rate_hz"] > 0


def test_check_policy_reports_zero_difference(run_log, policy_dir):
    r = cli("replay", str(run_log), "--check-policy", "--policy", str(policy_dir), "--json")
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["commands_compared"] == 50 and s["episodes"] == 1
    assert s["max_abs_diff"] <= 1e-6 and s["mean_abs_diff"] <= 1e-6 and len(s["per_joint_max"]) == 12
    assert s["action_max_abs_diff"] == 0.0 and s["passed"]


def test_check_policy_with_the_bundled_policy_by_its_logged_name(tmp_path):
    """No --policy: the name in the telemetry (a bundled policy) is loaded and re-run."""
    from eat_deploy.control.in_process import run_logged
    from eat_deploy.policy.base import bundled_names, load_policy
    from sim_twin.embodiment import STOCK

    if "ppo-single" not in bundled_names():
        pytest.skip("ppo-single is not bundled yet")
    log = tmp_path / "bundled.lcmlog"
    run_logged(load_policy("ppo-single"), STOCK, seconds=0.5, log=log)
    r = cli("replay", str(log), "--check-policy", "--json")
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["policy"] == "ppo-single" and s["commands_compared"] == 25 and s["max_abs_diff"] <= 1e-4


def test_check_policy_catches_another_policy(run_log, tmp_path):
    other = random_policy(tmp_path / "other", seed=7)
    r = cli("replay", str(run_log), "--check-policy", "--policy", str(other), "--json")
    assert r.exit_code == ExitCode.POLICY_DIFFERS
    assert json.loads(r.stdout)["max_abs_diff"] > 1e-3


def test_check_policy_sequence_model_gets_history(run_log, policy_dir):
    """A stateful policy that echoes a running sum: only an in-order replay after reset reproduces it."""
    from eat_deploy.policy.base import load_policy
    from eat_deploy.replay.check_policy import check_policy

    inner = load_policy(policy_dir)

    class Counting:
        name, config = "counting", inner.config
        resets = 0

        def reset(self, embodiments):
            assert len(embodiments) == 1 and embodiments[0].torso == pytest.approx(0.30)
            Counting.resets += 1

        def act(self, obs):
            return inner.act(obs)

        def embodiment_range(self):
            return None

    res = check_policy(scan_log(run_log).events, Counting())
    assert Counting.resets == 1 and res["max_abs_diff"] <= 1e-6


def test_check_policy_without_telemetry_exits_5(tmp_path):
    from calibration.twin_id import excitation, simulate_log
    from eat_deploy.replay.twin_compare import make_twin

    log = tmp_path / "twin_only.lcmlog"
    simulate_log(log, make_twin(), excitation()[:10], seconds=0.1)
    r = cli("replay", str(log), "--check-policy")
    assert r.exit_code == ExitCode.NOTHING_TO_COMPARE and "no policy steps" in r.output


def test_mcap_export_reads_back_with_equal_counts(run_log, tmp_path):
    from mcap.reader import make_reader

    out = tmp_path / "run.mcap"
    r = cli("replay", str(run_log), "--export-mcap", str(out), "--json")
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        counts: dict[str, int] = {}
        for schema, channel, message in reader.iter_messages():
            if channel.topic.startswith("/"):  # the scene's Foxglove topics: tests/test_live_view.py
                continue
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            msg = json.loads(message.data)
            if channel.topic == LEG_DATA:
                assert len(msg["q"]) == 12 and schema.name == "leg_control_data_lcmt"
                assert set(json.loads(schema.data)["properties"]) == {"q", "qd", "p", "v", "tau_est", "nonfinite"}
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert counts == {k: v["count"] for k, v in s["channels"].items()}
    lcm_ids = {i for i, ch in summary.channels.items() if not ch.topic.startswith("/")}
    assert sum(n for i, n in summary.statistics.channel_message_counts.items() if i in lcm_ids) == s["events"]


def test_csv_export(run_log, tmp_path):
    r = cli("replay", str(run_log), "--export-csv", str(tmp_path / "csv"), "--json")
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    lines = (tmp_path / "csv" / "leg_control_data.csv").read_text().splitlines()
    assert lines[0].startswith("timestamp_us,t_s,eventnum,q_0,q_1")
    assert len(lines) - 1 == s["channels"][LEG_DATA]["count"]
    assert s["csv"]["rows"] == {k: v["count"] for k, v in s["channels"].items()}


def test_plots(run_log, tmp_path):
    r = cli("replay", str(run_log), "--plot", str(tmp_path / "plots"))
    assert r.exit_code == 0, r.output
    names = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert names == sorted(["joints_FR.png", "joints_FL.png", "joints_HR.png", "joints_HL.png", "torque.png",
                            "base_velocity.png", "timing.png"])
    assert all((tmp_path / "plots" / n).read_bytes()[:4] == b"\x89PNG" for n in names)


def test_republish_filter_seek_loop_and_speed(run_log):
    from eat_deploy.replay.republish import republish, select

    events = scan_log(run_log).events
    lc = lcm.LCM("memq://")
    got: list[tuple[str, bytes]] = []
    lc.subscribe(".*", lambda ch, data: got.append((ch, data)))
    # seek a third into the log: its wall-clock length depends on how fast this machine ran the demo
    start_s = (events[-1].timestamp - events[0].timestamp) / 1e6 / 3
    chosen = select(events, "spi_.*", start_s=start_s)
    assert chosen and all(e.channel == COMMAND for e in chosen)
    assert all(e.timestamp >= events[0].timestamp + start_s * 1e6 for e in chosen)
    assert len(chosen) < sum(e.channel == COMMAND for e in events)  # the seek skipped some
    res = republish(events, lc, speed=0, channel_regex="spi_.*", start_s=start_s, loops=2,
                    on_event=lambda e: lc.handle_timeout(0))
    while lc.handle_timeout(0) > 0:
        pass
    assert res["published"] == 2 * len(chosen) == len(got)
    assert [d for _, d in got] == [e.data for e in chosen] * 2
    # timing: the log's own time divided by the speed, on a fake clock
    now = [0.0]
    res = republish(events[:200], lcm.LCM("memq://"), speed=4.0, clock=lambda: now[0],
                    sleep=lambda s: now.__setitem__(0, now[0] + s))
    assert now[0] == pytest.approx((events[199].timestamp - events[0].timestamp) / 1e6 / 4.0, abs=1e-6)


def test_cli_republish_to_memq(run_log):
    r = cli("replay", str(run_log), "--republish", "--lcm-url", "memq://", "--speed", "0", "--channel",
            TELEMETRY, "--loop", "--loops", "3", "--json")
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["republish"]["published"] == 3 * s["channels"][TELEMETRY]["count"]


def test_truncated_log_replays_its_intact_prefix(run_log, policy_dir, tmp_path):
    data = run_log.read_bytes()
    scan = scan_log(run_log)
    cut = scan.events[1000].offset + HEADER_SIZE + 5  # inside event 1000
    bad = tmp_path / "truncated.lcmlog"
    bad.write_bytes(data[:cut])
    r = cli("replay", str(bad), "--json")
    assert r.exit_code == ExitCode.DAMAGED_LOG
    s = json.loads(r.stdout)
    assert s["damaged"] and s["damage_offset"] == scan.events[1000].offset and s["intact_events"] == 1000
    assert "truncated" in s["damage"][0]["reason"]
    r = subprocess.run([sys.executable, "-m", "eat_deploy.cli", "replay", str(bad), "--check-policy", "--policy",
                        str(policy_dir)], capture_output=True, text=True, timeout=120)
    assert r.returncode in (ExitCode.DAMAGED_LOG, ExitCode.NOTHING_TO_COMPARE) and "Traceback" not in r.stderr
    assert f"damaged at byte {scan.events[1000].offset}" in r.stderr and "1000 intact events" in r.stderr


def replay_to_memq(events) -> list[bytes]:
    from eat_deploy.replay.republish import republish

    lc = lcm.LCM("memq://")
    seen: list[bytes] = []
    lc.subscribe(".*", lambda ch, d: seen.append(d))
    republish(events, lc, speed=0, on_event=lambda e: lc.handle_timeout(0))
    return seen


def test_fuzz_damaged_logs(run_log, tmp_path):
    """>= 200 truncated / bit-flipped variants: no crash, every event before the damage comes back intact."""
    from eat_deploy.replay.export import export_mcap
    from eat_deploy.replay.summary import summarise

    original = scan_log(run_log).events[:600]
    src = tmp_path / "small.lcmlog"
    write_log(src, original)
    data = src.read_bytes()
    ends = [e.offset + HEADER_SIZE + len(e.channel) + len(e.data) for e in original]
    rng = np.random.default_rng(0)
    path = tmp_path / "fuzz.lcmlog"
    for i in range(240):
        buf = bytearray(data)
        if i % 2 == 0:
            first_bad = int(rng.integers(0, len(buf)))
            buf = buf[:first_bad]
        else:
            where = np.sort(rng.integers(0, len(buf), int(rng.integers(1, 5))))
            for w in where:
                buf[w] ^= int(rng.integers(1, 256))
            first_bad = int(where[0])
        path.write_bytes(bytes(buf))
        scan = scan_log(path)
        intact = sum(1 for end in ends if end <= first_bad)
        got = [(e.eventnum, e.timestamp, e.channel, e.data) for e in scan.events[:intact]]
        assert got == [(e.eventnum, e.timestamp, e.channel, e.data) for e in original[:intact]], i
        if i % 2 == 0 and first_bad < len(data):
            assert (scan.damaged or first_bad in ends) and len(scan.events) == intact
        summarise(scan)
        if i % 20 == 0:
            seen = replay_to_memq(scan.events)
            assert seen[:intact] == [e.data for e in original[:intact]]
            export_mcap(scan.events, tmp_path / "fuzz.mcap")
        if i % 40 == 1:
            r = cli("replay", str(path), "--json", "--export-mcap", str(tmp_path / "f.mcap"), "--plot",
                    str(tmp_path / "fp"))
            assert r.exit_code in (ExitCode.OK, ExitCode.DAMAGED_LOG), r.output


def test_not_a_log_and_missing_file(tmp_path):
    junk = tmp_path / "junk.lcmlog"
    junk.write_bytes(os.urandom(5000))
    r = cli("replay", str(junk), "--json")
    assert r.exit_code == ExitCode.DAMAGED_LOG and json.loads(r.stdout)["events"] == 0
    r = subprocess.run([sys.executable, "-m", "eat_deploy.cli", "replay", str(tmp_path / "missing.lcmlog")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no such log" in r.stderr and "Traceback" not in r.stderr


def test_twin_compare_on_a_twin_log_is_near_zero(tmp_path):
    """A log made by the twin itself (stamped in simulated time): the twin reproduces it."""
    from calibration.twin_id import excitation, simulate_log
    from eat_deploy.replay.twin_compare import make_twin
    from sim_twin import robot

    log = tmp_path / "twin.lcmlog"
    cmds = [(round(k * 0.02, 6), robot.DEFAULT_POSE + 0.1 * np.sin(k / 5) * np.tile([0, 1, -1], 4),
             np.full(12, 20.0), np.full(12, 0.5)) for k in range(50)]
    simulate_log(log, make_twin(), cmds, seconds=1.0)
    r = cli("replay", str(log), "--twin", "--json")
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)["twin"]
    assert s["segments"] == 2 and s["rms_rad"] < 2e-3, s
    # a twin with other gains does not
    params = tmp_path / "p.json"
    params.write_text(json.dumps({"version": 1, "kp_scale": 2.0, "kd_scale": 2.0}))
    s2 = json.loads(cli("replay", str(log), "--twin", "--twin-params", str(params), "--json").stdout)["twin"]
    assert s2["rms_rad"] > 5 * s["rms_rad"]
    del excitation


# --- multi-process, over udpm inside the private namespace ------------------------------------------------
def stop_group(p: subprocess.Popen) -> None:
    """SIGINT to the process group (clean shutdown, logs closed), then SIGKILL if it lingers."""
    import signal

    try:
        os.killpg(p.pid, signal.SIGINT)
        p.wait(10)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(10)
    except ProcessLookupError:
        pass


def _logged_session(netns_url: str, root: Path, policy_dir: Path) -> tuple:
    """lcm-logger, a realtime twin and a 2 s ``run --log`` over udpm; returns the run and the three logs."""
    root.mkdir(parents=True, exist_ok=True)
    logger_log, run_log_path, twin_log = root / "logger.lcmlog", root / "run.lcmlog", root / "twin.lcmlog"
    # own sessions: the lcm-logger console script is a wrapper around the native binary, and SIGINT to the
    # whole group makes the binary flush and close its log (a plain terminate() leaves it running)
    logger = subprocess.Popen(["lcm-logger", "-q", "-f", "-l", netns_url, str(logger_log)], start_new_session=True)
    twin = subprocess.Popen([sys.executable, "-m", "eat_deploy.cli", "twin", "--quiet", "--realtime", "--rt-priority",
                             "10", "--seconds", "30", "--log", str(twin_log), "--lcm-url", netns_url],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        wait_for_twin_state(netns_url, twin)
        run = subprocess.run([sys.executable, "-m", "eat_deploy.cli", "run", "--no-guard", "--policy", str(policy_dir),
                              "--embodiment", "0.30,0.195,0.195", "--yes", "--seconds", "2", "--quiet", "--json",
                              "--rt-priority", "20", "--log", str(run_log_path), "--lcm-url", netns_url],
                             capture_output=True, text=True, timeout=120)
        time.sleep(0.3)
    finally:
        for p in (twin, logger):
            stop_group(p)
    return run, logger_log, run_log_path, twin_log


@pytest.mark.netns
def test_lcm_logger_records_twin_and_controller(netns_url, tmp_path, policy_dir):
    run, logger_log, run_log_path, twin_log = _logged_session(netns_url, tmp_path / "a", policy_dir)
    if stopped_on_stale_state(run):  # this test is about logging and replay: one fresh session more
        run, logger_log, run_log_path, twin_log = _logged_session(netns_url, tmp_path / "b", policy_dir)
    assert run.returncode == 0, run.stderr
    # the acceptance check: a fresh `run --log` log, re-run policy, difference <= 1e-4
    r = cli("replay", str(run_log_path), "--check-policy", "--policy", str(policy_dir), "--json")
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    assert s["max_abs_diff"] <= 1e-4 and s["commands_compared"] >= 90
    # the independent lcm-logger log: every channel of both processes, exports with equal counts
    r = cli("replay", str(logger_log), "--json", "--export-mcap", str(tmp_path / "l.mcap"), "--check-policy",
            "--policy", str(policy_dir), "--twin")
    assert r.exit_code == 0, r.output
    s = json.loads(r.stdout)
    for ch in (LEG_DATA, STATE_ESTIMATOR, IMU, COMMAND, TELEMETRY):
        assert s["channels"][ch]["count"] > 0, ch
    assert s["channels"][LEG_DATA]["rate_hz"] > 300
    from eat_deploy.replay.export import read_mcap_counts

    assert read_mcap_counts(tmp_path / "l.mcap") == {k: v["count"] for k, v in s["channels"].items()}
    assert s["max_abs_diff"] <= 1e-4
    assert np.isfinite(s["twin"]["rms_rad"])
    print("lcm-logger log: twin error rms", s["twin"]["rms_rad"], "max", s["twin"]["max_rad"])
    # the twin's own --log log
    r = cli("replay", str(twin_log), "--json")
    assert r.exit_code == 0 and json.loads(r.stdout)["channels"][COMMAND]["count"] > 0
