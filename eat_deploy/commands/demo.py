"""``eat-deploy demo``: the twin and the controller in one process, over ``memq://``.

It stands up, starts the policy at once, and after ``--seconds`` (policy time, as in ``run``)
damps and prints the distance and speed (:mod:`eat_deploy.control.in_process`).  Policy: ``eat``
if bundled, else ``ppo-single`` if bundled, else it only stands.  Any shape inside the policy's measured
envelope runs (one line says when it is outside the training range); outside it, demo refuses (exit 3)
unless ``--allow-extrapolation`` (the controller's check, :func:`eat_deploy.control.safety.judge_embodiment`).
"""

from __future__ import annotations

import json
import time
from typing import Annotated

import typer

from eat_deploy.cli_common import DEFAULT_SEED, Command, Force, Json, Log, Morphology, Seed, Velocity, parse_command
from eat_deploy.errors import UserError
from eat_deploy.paths import check_new_file


def demo(
    seconds: Annotated[float, typer.Option(help="Seconds under the policy (after stand-up).")] = 10.0,
    policy: Annotated[str | None, typer.Option(
        help="Policy name or path; default eat, else ppo-single, else stand only.")] = None,
    embodiment: Annotated[str | None, typer.Option(
        help="T,F,H in metres; default: the policy's own shape, else the stock Mini Cheetah (0.30,0.195,0.195) "
        "if inside the policy's measured envelope (else its training range), else the paper's stock shape "
        "(0.30,0.2,0.2).")] = None,
    morphology: Morphology = None,
    terrain: Annotated[str, typer.Option(help="flat, step, rough or sill (docs/twin.md).")] = "flat",
    allow_extrapolation: Annotated[bool, typer.Option(
        help="Run outside the policy's measured envelope (else its training range).")] = False,
    seed: Seed = DEFAULT_SEED,
    log: Log = None,
    force: Force = False,
    json_out: Json = False,
    quiet: Annotated[bool, typer.Option(help="No live dashboard.")] = False,
    command: Command = None,
    velocity: Velocity = "own",
) -> None:
    """Twin + controller in one process (memq://, lock-step): stand up, run the policy, report distance."""
    from rich.console import Console

    from eat_deploy.control.dashboard import Dashboard
    from eat_deploy.control.in_process import build_in_process, twin_summary
    from eat_deploy.control.report import print_summary
    from eat_deploy.control.setup import check_command_fits, resolve_embodiment, resolve_policy
    from eat_deploy.control.shutdown import interrupt_to

    if seconds <= 0:
        raise UserError("--seconds must be positive")
    fixed = parse_command(command)
    if log is not None:
        check_new_file(log, "LCM log", force)
    console = Console(stderr=True, highlight=False, soft_wrap=True)  # one message, one line
    pol = resolve_policy(policy, allow_stand_fallback=True)
    check_command_fits(pol, fixed)
    e = resolve_embodiment(embodiment, morphology, pol)
    if pol.name == "stand" and not quiet and not json_out:
        console.print("demo: no walking policy bundled yet; standing only")
    loop, ctrl, server, recorder = build_in_process(
        pol, e, seconds=seconds, terrain=terrain, seed=seed, log=log,
        log_fn=lambda m: console.print(m),  # stderr: the --json object alone is on stdout
        config_overrides={"allow_extrapolation": allow_extrapolation, "command": fixed, "velocity": velocity},
    )
    dash = Dashboard(console) if not (quiet or json_out) and console.is_terminal else None
    t0 = time.perf_counter()
    try:
        with interrupt_to(ctrl):
            if dash is not None:
                with dash:
                    loop.run(on_step=dash.update)
                    dash.update(ctrl, force=True)
            elif not ctrl.done:
                loop.run()
    finally:
        ctrl.close()
        server.close()
        if recorder is not None:
            recorder.close()
    summary = twin_summary(ctrl, server, time.perf_counter() - t0)
    if json_out:
        print(json.dumps(summary), flush=True)
    else:
        if not quiet:
            print_summary(console, summary)
        print(f"distance {summary['distance_m']:+.3f} m in {summary['seconds']:.1f} s "
              f"(speed {summary['speed_mps']:+.3f} m/s), fell: {summary['fell']}")
    raise typer.Exit(summary["exit_code"])


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    app.command("demo")(demo)
