"""``eat-deploy bench faults``: the fault suite against the twin, guard and run (docs/robot.md, "The fault suite")."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Annotated

import typer

from eat_deploy.cli_common import Json, LcmUrl
from eat_deploy.errors import UserError
from eat_deploy.exit_codes import ExitCode
from eat_deploy.paths import check_writable, command_dir

#: where the results go without --out (the rule of eat_deploy.paths: runs/<command>)
DEFAULT_OUT = command_dir("bench") / "faults"


def bench_faults(
    trials: Annotated[int, typer.Option(min=1, help="Trials of each fault.")] = 20,
    fault: Annotated[list[str] | None, typer.Option(
        "--fault", help="Only this fault (repeatable); default all: kill-run, stop-run, kill-twin, gamepad-stopped, "
        "nan-action, out-of-limits, sequence-gap, wizard-ctrl-c.")] = None,
    lcm_url: LcmUrl = None,
    policy: Annotated[str | None, typer.Option(
        help="The policy run walks with (default: bundled eat, else ppo-single, else stand).")] = None,
    walk: Annotated[float, typer.Option(help="Seconds of walking under the policy before the fault.")] = 1.0,
    realtime: Annotated[bool, typer.Option(
        "--realtime/--normal-priority", help="SCHED_FIFO priorities as on the robot (guard above run above the "
        "twin, the listener above all; needs an rtprio limit, docs/robot.md#real-time-priority), or normal "
        "scheduling.")] = True,
    out: Annotated[Path | None, typer.Option(
        help="Folder for the results file, faults-DATE.json (default runs/bench/faults).")] = None,
    json_out: Json = False,
) -> None:
    """Fault suite: each fault against a walking, guarded run and the twin, over udpm (ttl=0) in separate
    processes; time from the fault to the soft stop on spi_debug_cmd, and falls. Run it in scripts/netns-run."""
    from rich.console import Console
    from rich.markup import escape
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from eat_deploy.faults.faults import FAULTS
    from eat_deploy.faults.stack import host_only_refusal, priority_problem
    from eat_deploy.faults.suite import run_suite
    from eat_deploy.lcm_url import resolve_url
    from eat_deploy.realtime import refused_priority_line
    from sim_twin.lcm_net import LCM_DEFAULT_URL

    unknown = [n for n in fault or [] if n not in FAULTS]
    if unknown:
        raise UserError(f"unknown fault {', '.join(unknown)}; the faults: {', '.join(FAULTS)}")
    if walk <= 0:
        raise UserError("--walk must be positive")
    chosen = [FAULTS[n] for n in dict.fromkeys(fault)] if fault else list(FAULTS.values())
    url = resolve_url(lcm_url) or LCM_DEFAULT_URL
    refusal = host_only_refusal(url)
    if refusal:
        raise UserError(refusal)
    out = DEFAULT_OUT if out is None else out
    check_writable(out, "fault-suite results", folder=True)
    if realtime and (problem := priority_problem()):
        raise UserError(f"{refused_priority_line(problem)}; or --normal-priority")
    console = Console(stderr=True, highlight=False, soft_wrap=True)
    if os.environ.get("EAT_NETNS") != "1":
        console.print("[yellow]warning: not inside scripts/netns-run: the twin's fake robot state is multicast to "
                      "every process on this host[/]")
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=console, transient=True) as progress:
        task = progress.add_task("fault suite", total=trials * len(chosen))

        def on_trial(r) -> None:
            progress.advance(task)
            if not r.passed:
                progress.console.print(f"[red]{r.fault} trial {r.trial} failed:[/] {escape('; '.join(r.failures))}")
            nxt = int(progress.tasks[0].completed)
            if nxt < trials * len(chosen):
                progress.update(task, description=f"{chosen[nxt // trials].name} {nxt % trials + 1}/{trials}")

        progress.update(task, description=f"{chosen[0].name} 1/{trials}")
        result = run_suite(url, chosen, trials, policy=policy, priorities=realtime, walk_s=walk, on_trial=on_trial)
    out.mkdir(parents=True, exist_ok=True)
    path = out / time.strftime("faults-%Y%m%d-%H%M%S.json")
    result["results_file"] = str(path)
    path.write_text(json.dumps(result, indent=1) + "\n")
    if json_out:
        print(json.dumps(result), flush=True)
    else:
        _print_table(console, result)
    failed = sum(s["trials"] - s["passes"] for s in result["faults"].values())
    if result["interrupted"]:
        console.print(f"[yellow]interrupted: {len(result['trials'])} trial(s) done, in {path}[/]")
        raise typer.Exit(ExitCode.INTERRUPTED)
    if not result["passed"]:
        console.print(f"[bold red]{failed} trial(s) failed[/]" if failed else "[bold red]nothing was measured[/]")
        raise typer.Exit(ExitCode.ERROR)


def _print_table(console, result: dict) -> None:
    from rich.markup import escape
    from rich.table import Table

    def ms(v) -> str:
        return "-" if v is None else f"{v:.1f}"

    table = Table(title=f"fault suite: {result['trials_per_fault']} trial(s) per fault, pass = takeover <= "
                  f"{result['max_takeover_ms']:g} ms and no fall ({result['policy']}, {result['embodiment']})")
    for col in ("fault", "trials", "passes", "worst ms", "median ms", "falls", "restarts"):
        table.add_column(col, justify="left" if col == "fault" else "right")
    for name, s in result["faults"].items():
        style = "green" if s["passes"] == s["trials"] else "red"
        table.add_row(name, str(s["trials"]), f"[{style}]{s['passes']}[/]", ms(s["worst_ms"]), ms(s["median_ms"]),
                      str(s["falls"]), str(s["restarts"]))
    console.print(table)
    for name, s in result["faults"].items():
        for line in s["failed"]:
            console.print(f"[red]{name}[/] {escape(line)}")
    console.print(f"results: {result['results_file']} ({result['wall_s']:.0f} s)")


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    bench_app.command("faults")(bench_faults)
