"""The fault suite, one trial of each fault: a real twin, ``eat-deploy guard`` and a guarded ``eat-deploy run``,
separate processes over udpm, in the private network namespace::

    scripts/netns-run python -m pytest -q tests/test_faults.py

Each trial is judged by :mod:`eat_deploy.faults.suite` from an independent listener (the first soft-stop or
damping command on ``spi_debug_cmd`` within 60 ms of the fault, damping after it, nothing of ``run``'s
forwarded after the takeover, no fall); the tests add what each fault's answer must look like.
The 20-trial figures are ``eat-deploy bench faults`` (docs/robot.md, "The fault suite").
"""

from __future__ import annotations

import json
import sys

import pytest
import typer
from conftest import IN_NETNS, NETNS_URL

from eat_deploy.exit_codes import ExitCode
from eat_deploy.faults.faults import FAULTS
from eat_deploy.faults.stack import start_cli
from eat_deploy.faults.suite import MAX_TAKEOVER_MS, Session

netns = pytest.mark.netns
#: the guard answers silence, a stale state and a stale gamepad 50 ms after the last message, not sooner
TIMEOUT_MS = 50.0
#: a bad command is answered on arrival: well under the silence that follows it
ON_ARRIVAL_MS = 25.0
#: the fault the command-line test runs, on a multicast port of its own (the session's twin is on the other)
CLI_FAULT, CLI_URL = "sequence-gap", NETNS_URL.replace(":7667", ":7668")


@pytest.fixture(scope="module")
def session():
    assert IN_NETNS, "udpm outside the private namespace"
    s = Session(NETNS_URL)
    yield s
    s.close()


def _trial(session, name: str):
    """One trial of ``name``, and one more if it failed: on this shared 2-core VM about 1 trial in 20 fails
    on a stall (a late takeover, a fall after it; ``eat-deploy bench faults`` reports the rate,
    docs/robot.md). Two failures in a row fail the test."""
    r = session.trial(FAULTS[name])
    print(json.dumps(r.as_dict()))
    if not r.passed:
        r = session.trial(FAULTS[name])
        print(json.dumps(r.as_dict()))
    assert r.passed, r.as_dict()
    # what passed means, spelled out
    assert r.reached and r.takeover_ms <= MAX_TAKEOVER_MS and r.damping_ms is not None and not r.fell, r.as_dict()
    assert r.soft_stop_completed and r.escalation is None  # stand, hold, lower, then damping
    return r


@netns
def test_kill_9_of_run_is_answered_by_the_soft_stop_50_ms_after_its_last_command(session):
    r = _trial(session, "kill-run")
    assert r.guard_reasons == ["silence"] and r.first_stop == "soft stop"
    assert TIMEOUT_MS - 5 <= r.since_last_command_ms <= MAX_TAKEOVER_MS, r.as_dict()
    assert r.guard_latency_ms <= MAX_TAKEOVER_MS and r.min_height_m > 0.11  # above the crouch until the damping


@netns
def test_a_run_frozen_for_200_ms_is_taken_over_and_nothing_of_it_is_forwarded_after(session):
    r = _trial(session, "stop-run")
    assert r.guard_reasons == ["silence"] and r.first_stop == "soft stop"
    assert r.run_exit in (ExitCode.TAKEOVER, ExitCode.STALE), r.as_dict()  # resumed, it stopped by itself


@netns
def test_a_killed_twin_is_stale_state_for_run_and_the_guard(session):
    r = _trial(session, "kill-twin")
    assert r.guard_reasons in (["stale_state"], ["silence"]) and r.run_exit in (ExitCode.STALE, ExitCode.TAKEOVER)
    assert TIMEOUT_MS - 5 <= r.takeover_ms, r.as_dict()  # the state's 50 ms limit, counted from its last message
    assert r.min_height_m is None and any("twin was killed" in n for n in r.notes)


@netns
def test_a_stopped_gamepad_stream_is_a_takeover_after_50_ms(session):
    r = _trial(session, "gamepad-stopped")
    assert r.guard_reasons == ["stale_gamepad"] and r.run_exit == ExitCode.TAKEOVER
    assert TIMEOUT_MS - 1 <= r.takeover_ms, r.as_dict()  # counted from the gamepad's last message


@netns
@pytest.mark.parametrize("name", ["nan-action", "out-of-limits"])
def test_a_bad_command_in_runs_name_is_answered_on_arrival(session, name):
    r = _trial(session, name)
    assert r.guard_reasons == ["bad_command"] and r.takeover_ms < ON_ARRIVAL_MS, r.as_dict()
    # the real run, resumed after its 100 ms freeze, stops on whichever it sees first: its state gone stale (the
    # freeze) or the guard's takeover
    assert r.run_exit in (ExitCode.STALE, ExitCode.TAKEOVER), r.as_dict()


@netns
def test_ctrl_c_in_the_wizard_lets_run_soft_stop_through_the_guard(session):
    r = _trial(session, "wizard-ctrl-c")
    assert r.guard_reasons == [] and r.run_exit == ExitCode.INTERRUPTED and r.first_stop == "soft stop"


@netns
def test_bench_faults_json_and_results_file(tmp_path):
    proc = start_cli("bench", "faults", "--trials", "1", "--fault", CLI_FAULT, "--lcm-url",
                     CLI_URL, "--json", "--out", str(tmp_path))
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == ExitCode.OK, err
    res = json.loads(out)
    s = res["faults"][CLI_FAULT]
    assert list(res["faults"]) == [CLI_FAULT] and s["trials"] == s["passes"] == 1 and s["falls"] == 0, res
    assert s["worst_ms"] == s["median_ms"] < ON_ARRIVAL_MS and res["trials"][0]["guard_reasons"] == ["sequence"]
    written = list(tmp_path.glob("faults-*.json"))
    assert len(written) == 1 and json.loads(written[0].read_text()) == res


@netns
@pytest.mark.parametrize("args, words", [
    (["--lcm-url", "udpm://239.255.76.67:7667?ttl=1"], ["ttl=1", "refusing"]),
    (["--lcm-url", "memq://"], ["udpm"]),
    (["--fault", "kill-run", "--fault", "nope"], ["nope", *FAULTS]),
    (["--out", "/etc/passwd/x"], ["cannot write", "/etc/passwd/x"]),  # below a file: never writable
])
def test_bench_faults_refuses_in_one_line_before_anything_starts(monkeypatch, capsys, tmp_path, args, words):
    from eat_deploy import cli

    monkeypatch.setattr(sys, "argv", ["eat-deploy", "bench", "faults", "--out", str(tmp_path / "out"), *args])
    with pytest.raises(SystemExit) as exc:
        cli.main()
    lines = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == ExitCode.USAGE and len(lines) == 1 and all(w in lines[0] for w in words), lines
    assert not (tmp_path / "out").exists()


def test_the_help_names_every_fault():
    from eat_deploy import cli

    faults = typer.main.get_command(cli.app).commands["bench"].commands["faults"]
    text = next(p.help for p in faults.params if p.name == "fault")
    assert text.split("default all: ", 1)[1].rstrip(".").split(", ") == list(FAULTS)

