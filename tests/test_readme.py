"""The README's two Quickstart commands are the ones that set up a machine, and CI runs the second."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def quickstart_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Quickstart", 1)[1].split("\n## ", 1)[0]
    return [block.strip() for block in re.findall(r"```bash\n(.*?)```", section, re.S)]


def test_quickstart_has_two_one_line_commands():
    commands = quickstart_commands()
    assert len(commands) == 2
    assert all("\n" not in c for c in commands)
    assert commands[0].endswith("eat-deploy demo")
    assert "pytest" in commands[1]


def test_both_commands_install_from_the_lock_into_a_fresh_venv():
    for command in quickstart_commands():
        assert command.startswith("python3 -m venv .venv && . .venv/bin/activate && ")
        assert "pip install -c requirements.lock " in command
    assert "torch" not in quickstart_commands()[0]
    assert "'.[twin]'" in quickstart_commands()[0] and "'.[dev]'" in quickstart_commands()[1]


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text().strip().splitlines()
    assert ci[-1].strip() == quickstart_commands()[1]


def test_test_command_runs_inside_the_private_namespace():
    assert "scripts/netns-run" in quickstart_commands()[1]
    assert (ROOT / "scripts" / "netns-run").stat().st_mode & 0o111
