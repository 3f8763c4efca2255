"""Files the operator did not mean to touch, and outputs that cannot be written: one line, exit 2, nothing hangs."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from eat_deploy.errors import UserError
from eat_deploy.exit_codes import ExitCode
from eat_deploy.paths import MAX_TEXT_BYTES, check_new_file

CLI = [sys.executable, "-m", "eat_deploy.cli"]
RUN = ["run", "--no-guard", "--lcm-url", "memq://"]


def _cli(monkeypatch, capsys, *args: str) -> tuple[int, list[str]]:
    from eat_deploy import cli

    monkeypatch.setattr(sys, "argv", ["eat-deploy", *args])
    with pytest.raises(SystemExit) as exc:
        cli.main()
    return exc.value.code, capsys.readouterr().err.strip().splitlines()


def _one_line(code, lines, *words):
    assert code == ExitCode.USAGE and len(lines) == 1 and all(w in lines[0] for w in words), (code, lines)


def test_log_refuses_an_existing_file_unless_force_and_never_a_symlink(monkeypatch, capsys, tmp_path):
    existing = tmp_path / "old.lcmlog"
    existing.write_bytes(b"keep me")
    _one_line(*_cli(monkeypatch, capsys, "twin", "--lcm-url", "memq://", "--log", str(existing)), "exists", "--force")
    assert existing.read_bytes() == b"keep me"
    morphology = tmp_path / "morphology.json"
    morphology.write_text('{"embodiment": [0.3, 0.2, 0.2]}')
    link = tmp_path / "link.lcmlog"
    link.symlink_to(morphology)
    for extra in ([], ["--force"]):
        _one_line(*_cli(monkeypatch, capsys, "twin", "--lcm-url", "memq://", "--log", str(link), *extra),
                  "symbolic link")
    assert morphology.read_text() == '{"embodiment": [0.3, 0.2, 0.2]}'
    assert check_new_file(existing, "LCM log", force=True) == existing  # --force: an existing regular file
    assert check_new_file(tmp_path / "new.lcmlog", "LCM log") == tmp_path / "new.lcmlog"
    dangling = tmp_path / "dangling"
    dangling.symlink_to(tmp_path / "nowhere")
    with pytest.raises(UserError, match="symbolic link"):
        check_new_file(dangling, "LCM log", force=True)


@pytest.mark.parametrize("args", [
    ["run", "--morphology", "{fifo}", "--no-guard", "--lcm-url", "memq://"],
    ["twin", "--log", "{fifo}", "--lcm-url", "memq://"],
    ["guard", "--joint-offsets", "{fifo}", "--lcm-url", "memq://"],
    ["replay", "{fifo}"],
])
def test_a_fifo_is_refused_up_front(tmp_path, args):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    argv = [a.format(fifo=fifo) for a in args]
    proc = subprocess.run([*CLI, *argv], capture_output=True, text=True, timeout=20)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == ExitCode.USAGE and len(lines) == 1 and "FIFO" in lines[0], proc.stderr


def test_a_deeply_nested_morphology_is_one_line(monkeypatch, capsys, tmp_path):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    _one_line(*_cli(monkeypatch, capsys, *RUN, "--morphology", str(deep)), "nested too deeply")


def test_a_huge_morphology_is_refused_before_it_is_read(monkeypatch, capsys, tmp_path):
    big = tmp_path / "big.json"
    with open(big, "wb") as f:
        f.truncate(300 * 2**20)  # sparse: 300 MB on paper
    _one_line(*_cli(monkeypatch, capsys, *RUN, "--morphology", str(big)), "too big", f"{MAX_TEXT_BYTES // 2**20} MiB")


def test_guard_json_into_a_full_device_keeps_its_exit_code(tmp_path):
    with open("/dev/full", "w") as full:
        proc = subprocess.run([*CLI, "guard", "--json", "--lcm-url", "memq://", "--wait-timeout", "0.3"],
                              stdout=full, stderr=subprocess.PIPE, text=True, timeout=60)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == ExitCode.REFUSED, proc.stderr  # no state: refused, as with a working stdout
    assert len(lines) == 1 and "standard output was lost" in lines[0] and "Traceback" not in proc.stderr, lines


def test_json_on_a_working_stdout_is_unchanged(tmp_path):
    proc = subprocess.run([*CLI, "guard", "--json", "--lcm-url", "memq://", "--wait-timeout", "0.3"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == ExitCode.REFUSED and json.loads(proc.stdout)["exit_code"] == ExitCode.REFUSED
