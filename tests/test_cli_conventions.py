"""Conventions every command keeps: one exit-code table, outputs checked first, inputs named, units shown, --json.

The checks go through the console script's entry point (``eat_deploy.cli.main``) in this process,
so a user mistake is seen exactly as a user sees it: one line on stderr and an exit code.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from eat_deploy import cli
from eat_deploy.exit_codes import ExitCode
from lcm_types.channels import COMMAND, LEG_DATA, STATE_ESTIMATOR

ROOT = Path(__file__).resolve().parent.parent
UNDER_A_FILE = "/etc/passwd/x"  # a path below a file: never writable, not even for root


def main(monkeypatch, capsys, *args: str) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of ``eat-deploy ARGS`` run through the entry point."""
    monkeypatch.setattr(sys, "argv", ["eat-deploy", *map(str, args)])
    try:
        cli.main()
        code = 0
    except SystemExit as exc:
        code = 0 if exc.code is None else exc.code
    out, err = capsys.readouterr()
    return int(code), out, err


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


# --- exit codes ------------------------------------------------------------------------------------
def docs_exit_table() -> dict[int, tuple[str, str]]:
    """code -> (name, meaning) from the first table of docs/robot.md's "Exit codes" section."""
    text = (ROOT / "docs" / "robot.md").read_text()
    section = re.split(r"^## (?:\d+\. )?Exit codes\n", text, flags=re.M)[1].split("\n## ", 1)[0]
    table = section.split("| code | name | meaning |\n| --- | --- | --- |\n", 1)[1].split("\n\n", 1)[0]
    rows = {}
    for line in table.strip().splitlines():
        code, name, meaning = (c.strip() for c in line.strip().strip("|").split("|"))
        rows[int(code)] = (name.strip("`"), meaning)
    return rows


def test_the_docs_exit_code_table_is_the_enum():
    assert docs_exit_table() == {int(c): (c.name, c.meaning) for c in ExitCode}


def test_each_exit_code_means_one_thing():
    assert len({int(c) for c in ExitCode}) == len(ExitCode)
    assert ExitCode.DAMAGED_LOG not in (ExitCode.REFUSED, ExitCode.STALE, ExitCode.TILT)  # the old clash


def test_the_controller_stops_with_the_shared_codes():
    from eat_deploy.control import controller

    assert controller.ExitCode is ExitCode  # one table, not a copy


# --- help text: every unit survives rich's markup --------------------------------------------------
def all_commands() -> list[tuple[list[str], object]]:
    found = []

    def walk(cmd, words):
        found.append((words, cmd))
        for name, sub in sorted(getattr(cmd, "commands", {}).items()):
            walk(sub, [*words, name])

    walk(typer.main.get_command(cli.app), [])
    return found


UNIT_IN_BRACKETS = re.compile(r"\[(?:m|s|ms|rad|Hz|m/s|N m|deg|cm|mm|kg|µs)\]")


def test_no_help_text_writes_a_unit_in_square_brackets():
    helps = [(words, p.name, p.help) for words, cmd in all_commands() for p in cmd.params if getattr(p, "help", None)]
    assert len(helps) > 100
    assert [h for h in helps if UNIT_IN_BRACKETS.search(h[2])] == []
    sources = [*sorted((ROOT / "eat_deploy" / "commands").glob("*.py")), ROOT / "eat_deploy" / "cli_common.py"]
    assert [(p.name, m.group()) for p in sources for m in UNIT_IN_BRACKETS.finditer(p.read_text())] == []


def _words_in_order(needle: list[str], haystack: list[str]) -> bool:
    it = iter(haystack)
    return all(any(w == h for h in it) for w in needle)


def test_every_option_help_is_shown_whole():
    """Rendered with COLUMNS=200, each option's help appears word for word (nothing eaten as markup)."""
    runner = CliRunner()
    checked = 0
    for words, cmd in all_commands():
        res = runner.invoke(cli.app, [*words, "--help"], env={"COLUMNS": "200"})
        assert res.exit_code == 0, (words, res.output)
        shown = re.sub(r"[│╭╮╰╯─]", " ", res.output).split()
        for p in cmd.params:
            if getattr(p, "help", None):
                assert _words_in_order(p.help.split(), shown), (words, p.name, p.help)
                checked += 1
    assert checked > 100


def test_a_unit_shows_in_the_help():
    res = CliRunner().invoke(cli.app, ["twin", "--help"], env={"COLUMNS": "200"})
    row = next(line for line in res.output.splitlines() if "--step-height" in line)
    assert "Step height (m)" in row


# --- outputs are checked before any work -----------------------------------------------------------
@pytest.fixture
def log_file(tmp_path) -> Path:
    from eat_deploy.replay.reader import write_log

    path = tmp_path / "in.lcmlog"
    write_log(path, [])
    return path


FILE_OUTPUTS = {
    "demo --log": ["demo", "--seconds", "0.1", "--quiet", "--log", "{out}"],
    "run --log": ["run", "--policy", "stand", "--embodiment", "0.3,0.2,0.2", "--lcm-url", "memq://", "--seconds",
                  "0.1", "--wait-timeout", "0.1", "--log", "{out}"],
    "twin --log": ["twin", "--free-run", "--seconds", "0.01", "--lcm-url", "memq://", "--quiet", "--log", "{out}"],
    "calibrate morphology --out": ["calibrate", "morphology", "--no-input", "--hip-to-hip", "0.38", "--front-tibia",
                                   "0.2", "--hind-tibia", "0.2", "--operator", "t", "--out", "{out}"],
    "calibrate joints --out": ["calibrate", "joints", "{log}", "--out", "{out}"],
    "calibrate twin --out": ["calibrate", "twin", "{log}", "--out", "{out}"],
    "calibrate excite --log": ["calibrate", "excite", "--simulate", "--log", "{out}"],
    "replay --export-mcap": ["replay", "{log}", "--export-mcap", "{out}"],
    "replay estimate --plot": ["replay", "estimate", "{log}", "--plot", "{out}"],
    "evolve compare --plot": ["evolve", "compare", "--policy", "stand", "--out", "{tmp}/cmp", "--plot", "{out}"],
    "evolve compare --results-md": ["evolve", "compare", "--policy", "stand", "--out", "{tmp}/cmp", "--results-md",
                                    "{out}"],
}
FOLDER_OUTPUTS = {
    "replay --export-csv": ["replay", "{log}", "--export-csv", "{out}"],
    "replay --plot": ["replay", "{log}", "--plot", "{out}"],
    "evolve --session": ["evolve", "--twin", "--auto", "--policy", "stand", "--session", "{out}"],
    "evolve compare --out": ["evolve", "compare", "--policy", "stand", "--out", "{out}"],
}


def _args(template: list[str], out, tmp_path: Path, log: Path) -> list[str]:
    return [a.format(out=out, tmp=tmp_path, log=log) for a in template]


@pytest.mark.parametrize("target", ["a folder", "under a file"])
@pytest.mark.parametrize("case", sorted(FILE_OUTPUTS))
def test_a_file_output_that_cannot_be_written_is_one_line(monkeypatch, capsys, tmp_path, log_file, case, target):
    out = tmp_path if target == "a folder" else UNDER_A_FILE
    before = sorted(tmp_path.rglob("*"))
    code, stdout, err = main(monkeypatch, capsys, *_args(FILE_OUTPUTS[case], out, tmp_path, log_file))
    assert code == ExitCode.USAGE, err
    assert one_line(err).startswith("error: cannot write the ") and str(out) in err
    assert sorted(tmp_path.rglob("*")) == before  # nothing was written


@pytest.mark.parametrize("target", ["a file", "under a file"])
@pytest.mark.parametrize("case", sorted(FOLDER_OUTPUTS))
def test_a_folder_output_that_cannot_be_written_is_one_line(monkeypatch, capsys, tmp_path, log_file, case, target):
    if target == "a file":
        out = tmp_path / "taken"
        out.write_text("a file where the folder should go\n")
    else:
        out = UNDER_A_FILE
    before = sorted(tmp_path.rglob("*"))
    code, stdout, err = main(monkeypatch, capsys, *_args(FOLDER_OUTPUTS[case], out, tmp_path, log_file))
    assert code == ExitCode.USAGE, err
    assert one_line(err).startswith("error: cannot write the ") and str(out) in err
    assert sorted(tmp_path.rglob("*")) == before


# --- a text input that is not UTF-8 names the file -------------------------------------------------
TEXT_INPUTS = {
    "run --morphology": ["run", "--morphology", "{bad}", "--lcm-url", "memq://"],
    "run --joint-offsets": ["run", "--policy", "stand", "--embodiment", "0.3,0.2,0.2", "--joint-offsets", "{bad}"],
    "run --policy": ["run", "--policy", "{policy}", "--embodiment", "0.3,0.2,0.2"],
    "demo --policy": ["demo", "--policy", "{policy}"],
    "demo --morphology": ["demo", "--morphology", "{bad}"],
    "twin --params": ["twin", "--params", "{bad}", "--seconds", "0.01"],
    "calibrate morphology --catalogue": ["calibrate", "morphology", "--catalogue", "{bad}", "--no-input"],
    "calibrate twin --params": ["calibrate", "twin", "{log}", "--params", "{bad}"],
    "calibrate twin --morphology": ["calibrate", "twin", "{log}", "--morphology", "{bad}"],
    "calibrate excite --twin-params": ["calibrate", "excite", "--simulate", "--log", "{tmp}/e.lcmlog",
                                       "--twin-params", "{bad}"],
    "replay --twin-params": ["replay", "{log}", "--twin", "--twin-params", "{bad}"],
    "replay --policy": ["replay", "{log}", "--check-policy", "--policy", "{policy}"],
    "evolve --catalogue": ["evolve", "--twin", "--session", "{tmp}/s", "--catalogue", "{bad}"],
    "evolve trial --policy": ["evolve", "trial", "--policy", "{policy}"],
    "evolve compare --results-md": ["evolve", "compare", "--policy", "stand", "--out", "{tmp}/cmp", "--results-md",
                                    "{bad}"],
    "bench loop --policy": ["bench", "loop", "--policy", "{policy}"],
    "policy export": ["policy", "export", "{policy}"],
}


@pytest.mark.parametrize("case", sorted(TEXT_INPUTS))
def test_an_input_that_is_not_utf8_is_named(monkeypatch, capsys, tmp_path, log_file, case):
    bad = tmp_path / "latin1.json"
    bad.write_bytes('{"note": "café"}'.encode("latin-1"))
    policy = tmp_path / "policy"
    policy.mkdir()
    (policy / "config.json").write_bytes(bad.read_bytes())
    args = [a.format(bad=bad, policy=policy, tmp=tmp_path, log=log_file) for a in TEXT_INPUTS[case]]
    code, stdout, err = main(monkeypatch, capsys, *args)
    assert code == ExitCode.USAGE, err
    named = bad if "{bad}" in TEXT_INPUTS[case] else policy / "config.json"
    assert one_line(err).startswith(f"error: {named} is not UTF-8 text (byte 0xe9 at offset 13); expected the ")


# --- --json: one object on stdout ------------------------------------------------------------------
def _cli(*args, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "eat_deploy.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=120, cwd=cwd)


def test_twin_json_reports_its_run_and_its_log(tmp_path):
    pytest.importorskip("mujoco")
    from eat_deploy.replay.reader import scan_log

    log = tmp_path / "logs" / "twin.lcmlog"
    res = _cli("twin", "--free-run", "--seconds", "0.1", "--lcm-url", "memq://", "--embodiment", "0.3,0.2,0.25",
               "--log", log, "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)  # stdout holds the object alone
    assert out["embodiment"] == [0.3, 0.2, 0.25] and out["pacing"] == "free" and out["terrain"] == "flat"
    assert 0.1 <= out["sim_time_s"] < 0.11 and out["commands"] == 0 and out["fallen"] is False
    assert out["log"] == str(log)
    channels = {e.channel for e in scan_log(log).events}
    assert {LEG_DATA, STATE_ESTIMATOR} <= channels


def test_twin_defaults_to_the_stock_robot():
    pytest.importorskip("mujoco")
    res = _cli("twin", "--free-run", "--seconds", "0.01", "--lcm-url", "memq://", "--json")
    assert res.returncode == 0, res.stderr
    from sim_twin.embodiment import STOCK

    assert json.loads(res.stdout)["embodiment"] == STOCK.to_list()


def test_calibrate_excite_json_counts_what_it_logged(tmp_path):
    pytest.importorskip("mujoco")
    from eat_deploy.replay.reader import scan_log

    log = tmp_path / "excite.lcmlog"
    res = _cli("calibrate", "excite", "--simulate", "--log", log, "--seed", "3", "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    events = scan_log(log).events
    assert out["log"] == str(log) and out["simulated"] is True and out["seed"] == 3
    assert out["events"] == len(events)
    assert out["commands"] == sum(e.channel == COMMAND for e in events)
    assert out["seconds"] == pytest.approx(3.26)


def test_a_journal_that_is_not_utf8_is_named(monkeypatch, capsys, tmp_path):
    journal = tmp_path / "session" / "journal.jsonl"
    journal.parent.mkdir()
    journal.write_bytes('{"event": "session", "note": "café"}\n'.encode("latin-1"))
    for args in (["--status"], ["--twin", "--auto"]):
        code, stdout, err = main(monkeypatch, capsys, "evolve", "--session", journal.parent, *args)
        assert code == ExitCode.USAGE, err
        assert one_line(err).startswith(f"error: {journal}: line 1 is not a JSON event")


def test_calibrate_excite_on_lcm_without_state_refuses_in_one_line_and_sends_nothing(tmp_path):
    """memq:// (nothing leaves the process), no robot: run's fresh-state wait, then a refusal (exit 3)."""
    from eat_deploy.replay.reader import scan_log

    log = tmp_path / "excite.lcmlog"
    res = _cli("calibrate", "excite", "--on-stand", "--lcm-url", "memq://", "--log", log, "--wait-timeout", "0.2",
               "--json")
    assert res.returncode == ExitCode.REFUSED and res.stdout == ""
    assert one_line(res.stderr) == "error: refusing to start: no fresh state within 0.2 s: no state received; " \
                                   "nothing was sent"
    assert [e for e in scan_log(log).events if e.channel == COMMAND] == []
