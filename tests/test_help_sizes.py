"""Every size a help text states (``45-D``) is the size the code uses (``sim_twin.policy_io.layout_dim``)."""

from __future__ import annotations

import re

import click
import typer

from eat_deploy import cli
from sim_twin.env import TASKS, task
from sim_twin.policy_io import LAYOUTS, layout_dim

#: "v3 (v2's task on the own velocity estimate, 48-D, ...)", "layout v2 (... 45-D)": a name, then its size
NAMED_SIZE = re.compile(r"\b(?:layout )?(v\d(?:\+command)?)\b\s*\(([^()]*?)\b(\d+)-D\b")


def help_texts() -> list[tuple[str, str]]:
    """(command path, text) of every command's and option's help."""
    out = []

    def walk(cmd: click.Command, path: str) -> None:
        out.append((path, cmd.help or ""))
        out.extend((f"{path} {p.name}", getattr(p, "help", None) or "") for p in cmd.params)
        for name, sub in getattr(cmd, "commands", {}).items():
            walk(sub, f"{path} {name}")

    walk(typer.main.get_command(cli.app), "eat-deploy")
    return out


def stated_sizes(text: str) -> list[tuple[str, int]]:
    return [(m[1], int(m[3])) for m in NAMED_SIZE.finditer(text)]


def size_of(name: str) -> int:
    """A task's observation size (its layout's), or a layout's."""
    return layout_dim(task(name)[0].obs_layout if name in TASKS else name)


def test_every_stated_observation_size_is_the_codes():
    stated = [(where, name, n) for where, text in help_texts() for name, n in stated_sizes(text)]
    assert stated, "no help text states a size: the check would pass on anything"
    assert [(w, name, n, size_of(name)) for w, name, n in stated if n != size_of(name)] == []


def test_no_help_text_states_a_size_without_saying_of_what():
    bare = [(where, text) for where, text in help_texts()
            if len(re.findall(r"\b\d+-D\b", text)) != len(stated_sizes(text))]
    assert bare == []


def test_the_checker_reads_a_task_and_a_layout():
    assert stated_sizes("v1 (forward, 45-D), v3 (own velocity, 48-D)") == [("v1", 45), ("v3", 48)]
    assert stated_sizes("layout v1+command (48-D)") == [("v1+command", 48)]
    assert size_of("v3") == layout_dim("v1+command") and set(LAYOUTS) >= {"v1", "v2"}
