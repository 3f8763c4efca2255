"""``eat-deploy guard``: the robot-side process that alone publishes ``spi_debug_cmd`` (docs/robot.md, "The guard").

Exit codes: :class:`eat_deploy.exit_codes.ExitCode`; which one for which takeover: docs/robot.md.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from eat_deploy.cli_common import DEFAULT_RT_PRIORITY, Json, LcmUrl, RtPriority
from eat_deploy.errors import UserError
from eat_deploy.exit_codes import ExitCode
from eat_deploy.paths import check_text


def guard(
    lcm_url: LcmUrl = None,
    seconds: Annotated[float | None, typer.Option(
        help="Stop after this long (tests): a forwarded stream is soft-stopped first, then damping.")] = None,
    no_gamepad: Annotated[bool, typer.Option(
        "--no-gamepad", help="Do not take over when the gamepad stream (interface) goes stale.")] = False,
    radius: Annotated[float | None, typer.Option(
        help="Geofence: take over beyond this distance (m) from where forwarding began.")] = None,
    wait_timeout: Annotated[float, typer.Option(
        help="Refuse if no fresh state arrives within this many seconds.")] = 5.0,
    joint_offsets: Annotated[Path | None, typer.Option(
        help="Joint zero offsets, the file run uses (default: as run, runs/calibrate/joint_offsets.json, else the "
        "bundled one, else none).")] = None,
    rt_priority: RtPriority = DEFAULT_RT_PRIORITY,
    json_out: Json = False,
    quiet: Annotated[bool, typer.Option(help="Print only the summary.")] = False,
) -> None:
    """Guard the robot: forward run's checked commands to spi_debug_cmd, take over with a soft stop on any fault."""
    from rich.console import Console

    from calibration.joints import OffsetError, load_offsets
    from eat_deploy.control.shutdown import interrupt_to
    from eat_deploy.guard.guard import Guard, GuardConfig
    from eat_deploy.guard.runner import run_guard
    from eat_deploy.lcm_url import open_lcm
    from eat_deploy.realtime import refused_priority_line, set_realtime_priority

    if seconds is not None and seconds <= 0:
        raise UserError("--seconds must be positive")
    if radius is not None and radius <= 0:
        raise UserError("--radius must be positive")
    if wait_timeout <= 0:
        raise UserError("--wait-timeout must be positive")
    check_text(joint_offsets, "joint offsets file")
    console = Console(stderr=True, highlight=False, soft_wrap=True)
    try:
        offsets = load_offsets(joint_offsets)
    except OffsetError as exc:
        raise UserError(f"refusing to start: {exc}", ExitCode.REFUSED) from None
    problem = set_realtime_priority(rt_priority)
    if problem:
        raise UserError(f"{refused_priority_line(problem)}; or --rt-priority 0 for normal scheduling")
    lc, url = open_lcm(lcm_url)
    config = GuardConfig(gamepad=not no_gamepad, radius=radius, wait_timeout=wait_timeout,
                         joint_offsets=offsets if offsets.any() else None)
    talk = not (quiet or json_out)
    g = Guard(lc, config, log=(lambda m: console.print(m)) if talk else None)
    if talk:
        console.print(f"guard: LCM {url or 'default'}, gamepad check {'off' if no_gamepad else 'on'}, geofence "
                      + (f"{radius:g} m" if radius else "off"))
    try:
        with interrupt_to(g):
            run_guard(g, seconds)
    finally:
        g.close()
    summary = g.summary()
    if json_out:
        print(json.dumps(summary), flush=True)
    else:
        _print_summary(console, summary)
    raise typer.Exit(summary["exit_code"])


def _print_summary(console, s: dict) -> None:
    style = "green" if s["exit_code"] == 0 else "bold red"
    console.print(f"[{style}]{s['stop_reason'] or 'done'}[/] (exit {s['exit_code']})")
    if s["refused"]:
        return
    for t in s["takeovers"]:
        how = "damping at once" if t["damped_at_once"] else "soft stop"
        console.print(f"takeover at {t['at_s']:.2f} s while {t['mode']}: {t['reason']} ({t['detail']}), {how}, "
                      f"first command {t['latency_ms']:.1f} ms after the fault")
    console.print(f"forwarded {s['forwarded']} of {s['received']} commands ({s['rate_limited']} rate-limited), "
                  f"forward latency p50/p99 {s['forward_latency_p50_ms']}/{s['forward_latency_p99_ms']} ms")
    if s["foreign_commands"]:
        console.print(f"[yellow]{s['foreign_commands']} spi_debug_cmd messages from another sender[/]")
    if s["malformed_commands"] or s["malformed_packets"]:
        console.print(f"malformed: {s['malformed_commands']} commands, packets {s['malformed_packets']}")


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    app.command("guard")(guard)
