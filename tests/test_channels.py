"""The wire's names live in one module (:mod:`lcm_types.channels`): no other file spells a channel."""

from __future__ import annotations

import ast
import re
from pathlib import Path

from lcm_types import channels
from lcm_types.channels import GuardMode, GuardReason, RunMode, SafetyEvent

ROOT = Path(__file__).resolve().parents[1]
NAMES = {v for k, v in vars(channels).items() if k.isupper() and isinstance(v, str)}


def spelled_channels(source: str) -> list[tuple[int, str]]:
    """(line, name) of every string literal that is exactly a channel's name."""
    return [(n.lineno, n.value) for n in ast.walk(ast.parse(source))
            if isinstance(n, ast.Constant) and isinstance(n.value, str) and n.value in NAMES]


def test_every_channel_name_is_one_constant():
    assert len(NAMES) >= 13 and "spi_debug_cmd" in NAMES and "eat_estimate" in NAMES
    values = [v for k, v in vars(channels).items() if k.isupper() and isinstance(v, str)]
    assert len(values) == len(NAMES), "two constants name one channel"


def test_no_file_spells_a_channel_name():
    files = [p for d in ("lcm_types", "sim_twin", "calibration", "eat_deploy", "tests", "scripts")
             for p in sorted((ROOT / d).rglob("*.py"))]
    assert len(files) > 100
    exempt = (Path(__file__).resolve(), ROOT / "lcm_types" / "channels.py")
    bad = [f"{p.relative_to(ROOT)}:{line} {name!r}" for p in files if p.resolve() not in exempt
           for line, name in spelled_channels(p.read_text())]
    assert bad == []


def test_the_checker_sees_a_literal_and_not_prose():
    assert spelled_channels('lc.publish("spi_debug_cmd", b"")') == [(1, "spi_debug_cmd")]
    assert spelled_channels('"""Publishes spi_debug_cmd at 50 Hz."""') == []


def lcm_table(lcm_type: str, heading: str) -> dict[int, str]:
    """code -> first word of its entry, from the comment table under ``// heading`` in the .lcm file."""
    lines = (ROOT / "lcm_types" / "lcm" / f"{lcm_type}.lcm").read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"// {heading}"))
    table = {}
    for line in lines[start + 1:]:
        if not (m := re.match(r"//\s+(\d+)\s+([\w-]+)", line)):
            break
        table[int(m[1])] = m[2].lower().replace("-", "")
    return table


def test_the_codes_are_the_lcm_files_tables():
    for lcm_type, heading, enum in [("eat_telemetry_t", "mode:", RunMode),
                                    ("eat_telemetry_t", "safety_event", SafetyEvent),
                                    ("eat_guard_status_t", "mode:", GuardMode),
                                    ("eat_guard_status_t", "reason", GuardReason)]:
        table = lcm_table(lcm_type, heading)
        assert sorted(table) == [c.value for c in enum], (lcm_type, heading)
        assert all(c.name.lower().replace("_", "").startswith(table[c.value]) for c in enum), (heading, table)
