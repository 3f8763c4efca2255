"""``eat-deploy demo``: the twin and the controller in one process, over ``memq://``.

The same :class:`~eat_deploy.control.controller.Controller` as ``eat-deploy run``, in lock
step with a :class:`~sim_twin.server.TwinServer` on one in-process LCM instance (nothing
leaves the process): the twin simulates 20 ms, the controller steps, and so on.  It stands
up, starts the policy at once, and after ``--seconds`` (policy time, as in ``run``) damps
and prints the distance and speed.  Policy: ``eat`` if bundled, else ``ppo-single`` if
bundled, else it only stands.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated

import typer

from eat_deploy.errors import UserError


def build_in_process(
    policy,
    embodiment,
    *,
    seconds: float | None,
    terrain: str = "flat",
    seed: int = 0,
    log: Path | None = None,
    log_fn=None,
    config_overrides: dict | None = None,
):
    """(loop, controller, server, recorder) for an in-process run; used by ``demo`` and the tests."""
    import lcm

    from eat_deploy.control.controller import Controller, ControllerConfig, LockstepClock
    from eat_deploy.control.runners import InProcessLoop
    from eat_deploy.control.state import COMMAND
    from eat_deploy.control.telemetry import TELEMETRY_CHANNEL, LcmRecorder
    from sim_twin.server import TwinServer
    from sim_twin.terrain import Terrain
    from sim_twin.twin import TWIN_DT, Twin

    lc = lcm.LCM("memq://")
    twin = Twin(embodiment, Terrain(terrain), dt=TWIN_DT, seed=seed)
    server = TwinServer(twin, lc)
    recorder = LcmRecorder(log, lc, own_channels=(COMMAND, TELEMETRY_CHANNEL)) if log else None
    config = ControllerConfig(
        **{"seconds": seconds, "auto_go": True, "inference_limit_s": None, **(config_overrides or {})}
    )
    ctrl = Controller(lc, policy, embodiment, config, clock=LockstepClock(config.period), recorder=recorder, log=log_fn)
    return InProcessLoop(server, ctrl), ctrl, server, recorder


def demo(
    seconds: Annotated[float, typer.Option(help="Seconds under the policy (after stand-up).")] = 10.0,
    policy: Annotated[
        str | None, typer.Option(help="Policy name or path; default eat, else ppo-single, else stand only.")
    ] = None,
    embodiment: Annotated[
        str | None, typer.Option(help="T,F,H in metres; default: the policy's shape, else the stock Mini Cheetah.")
    ] = None,
    morphology: Annotated[Path | None, typer.Option(help="JSON morphology record with an 'embodiment' key.")] = None,
    terrain: Annotated[str, typer.Option(help="flat or step.")] = "flat",
    allow_extrapolation: Annotated[bool, typer.Option(help="Run outside the policy's embodiment range.")] = False,
    log: Annotated[Path | None, typer.Option(help="Write all traffic to this LCM log.")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON summary object.")] = False,
    quiet: Annotated[bool, typer.Option(help="No live dashboard.")] = False,
) -> None:
    """Twin + controller in one process (memq://, lock-step): stand up, run the policy, report distance."""
    from rich.console import Console

    from eat_deploy.commands.run import interrupt_to, print_summary, resolve_embodiment, resolve_policy
    from eat_deploy.control.dashboard import Dashboard

    if seconds <= 0:
        raise UserError("--seconds must be positive")
    console = Console(stderr=True, highlight=False)
    pol = resolve_policy(policy, allow_stand_fallback=True)
    e = resolve_embodiment(embodiment, morphology, pol, required=False)
    if pol.name == "stand" and not quiet and not json_out:
        console.print("demo: no walking policy bundled yet; standing only")
    loop, ctrl, server, recorder = build_in_process(
        pol,
        e,
        seconds=seconds,
        terrain=terrain,
        log=log,
        log_fn=lambda m: console.print(m),  # stderr: the --json object alone is on stdout
        config_overrides={"allow_extrapolation": allow_extrapolation},
    )
    show = not (quiet or json_out) and console.is_terminal
    dash = Dashboard(console) if show else None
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
    summary = ctrl.summary()
    summary["wall_s"] = round(time.perf_counter() - t0, 2)
    summary["twin_fell"] = bool(server.twin.fallen())
    summary["fell"] = summary["fell"] or summary["twin_fell"]
    if json_out:
        print(json.dumps(summary), flush=True)
    else:
        if not quiet:
            print_summary(console, summary)
        print(
            f"distance {summary['distance_m']:+.3f} m in {summary['seconds']:.1f} s "
            f"(speed {summary['speed_mps']:+.3f} m/s), fell: {summary['fell']}"
        )
    raise typer.Exit(summary["exit_code"])


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    app.command("demo")(demo)
