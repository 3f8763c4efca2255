"""``eat-deploy run`` (the onboard policy process over LCM) and ``eat-deploy bench loop``.

Exit codes: :class:`eat_deploy.exit_codes.ExitCode` (docs/robot.md, "Exit codes").
"""

from __future__ import annotations

import json
import sys
import time
from contextlib import nullcontext
from pathlib import Path
from typing import Annotated

import typer

from eat_deploy.cli_common import (
    DEFAULT_RT_PRIORITY,
    RECOMMENDED_RT_PRIORITY,
    Command,
    EmbodimentText,
    Force,
    Json,
    LcmUrl,
    Log,
    Morphology,
    RtPriority,
    Velocity,
    parse_command,
)
from eat_deploy.errors import UserError
from eat_deploy.exit_codes import ExitCode
from eat_deploy.live import DEFAULT_HOST, DEFAULT_PORT, FoxgloveFlag, FoxgloveHost, FoxglovePort
from eat_deploy.paths import check_new_file, check_text


def run(
    policy: Annotated[str | None, typer.Option(
        help="Bundled policy name or checkpoint folder; 'stand' only stands. Default: 'eat', else 'ppo-single' "
        "if bundled.")] = None,
    embodiment: EmbodimentText = None,
    morphology: Morphology = None,
    lcm_url: LcmUrl = None,
    seconds: Annotated[float | None, typer.Option(
        help="Stop after this long under the policy (after stand-up), then the soft stop and exit.")] = None,
    yes: Annotated[bool, typer.Option("--yes", "-y", help="Start the policy without asking once standing.")] = False,
    json_out: Json = False,
    quiet: Annotated[bool, typer.Option(help="No live dashboard.")] = False,
    log: Log = None,
    force: Force = False,
    log_required: Annotated[bool, typer.Option(
        "--log-required", help="Soft-stop the robot (exit 13) when --log cannot be written (a full disk); without "
        "it, run warns and keeps walking, and exits 12 at the end.")] = False,
    allow_extrapolation: Annotated[bool, typer.Option(
        help="Run even if the embodiment is outside the policy's training range.")] = False,
    lockstep: Annotated[bool, typer.Option(
        help="Step on each eat_twin_status turn signal of a --lockstep twin instead of the wall clock "
        "(deterministic tests).")] = False,
    wait_timeout: Annotated[float, typer.Option(
        help="Refuse to start if no fresh state arrives within this many seconds.")] = 5.0,
    rt_priority: RtPriority = DEFAULT_RT_PRIORITY,
    joint_offsets: Annotated[Path | None, typer.Option(
        help="Joint zero offsets from `eat-deploy calibrate joints` (default: runs/calibrate/joint_offsets.json "
        "in the working directory, else the bundled calibration/data/joint_offsets.json, else none).")] = None,
    no_guard: Annotated[bool, typer.Option(
        "--no-guard", help="Publish spi_debug_cmd directly instead of through `eat-deploy guard` (twin rehearsals; "
        "without it, run refuses to start when no guard answers).")] = False,
    radius: Annotated[float | None, typer.Option(
        help="Geofence: stop (soft stop, exit 5) beyond this distance (m) from where the policy started.")] = None,
    no_gamepad: Annotated[bool, typer.Option(
        "--no-gamepad", help="Do not steer a command-conditioned policy from the gamepad: walk at --command "
        "instead (without it, run refuses to start such a policy when no gamepad stream arrives).")] = False,
    command: Command = None,
    velocity: Velocity = "own",
    foxglove: FoxgloveFlag = False,
    foxglove_port: FoxglovePort = DEFAULT_PORT,
    foxglove_host: FoxgloveHost = DEFAULT_HOST,
) -> None:
    """Run a policy on the Mini Cheetah (or its twin) over LCM: stand up, wait for go, walk, damp.

    A refused --rt-priority stops with exit 2 before anything is sent (docs/robot.md#real-time-priority).
    """
    from rich.console import Console
    from rich.markup import escape

    from calibration.joints import OffsetError, describe, load_offsets
    from eat_deploy.control.controller import Controller, ControllerConfig, LockstepClock
    from eat_deploy.control.dashboard import Dashboard
    from eat_deploy.control.log_failure import log_outcome, watch_log
    from eat_deploy.control.report import print_summary
    from eat_deploy.control.runners import run_lockstep, run_realtime
    from eat_deploy.control.setup import (
        check_command_fits,
        resolve_embodiment,
        resolve_policy,
        trained_shape_warning,
    )
    from eat_deploy.control.shutdown import emergency_damping, interrupt_to
    from eat_deploy.control.telemetry import LcmRecorder
    from eat_deploy.lcm_url import open_lcm
    from eat_deploy.realtime import refused_priority_line, set_realtime_priority
    from lcm_types.channels import COMMAND, GAMEPAD, LEG_DATA, OWN_ESTIMATE, RUN_COMMAND, TELEMETRY
    from sim_twin.lcm_net import PublisherWatch

    if seconds is not None and seconds <= 0:
        raise UserError("--seconds must be positive")
    fixed = parse_command(command)
    if fixed is not None and not no_gamepad:
        raise UserError("--command is the fixed command of a run without the gamepad: add --no-gamepad "
                        "(with the gamepad, the sticks steer)")
    if radius is not None and radius <= 0:
        raise UserError("--radius must be positive")
    if log_required and log is None:
        raise UserError("--log-required needs --log")
    if log is not None:
        check_new_file(log, "LCM log", force)
    check_text(joint_offsets, "joint offsets file")
    console = Console(stderr=True, highlight=False, soft_wrap=True)  # one message, one line
    pol = resolve_policy(policy)
    check_command_fits(pol, fixed)
    e = resolve_embodiment(embodiment, morphology, pol, required=True)
    warning = trained_shape_warning(pol, e)
    if warning:
        console.print(f"[yellow]{warning}[/]")
    problem = set_realtime_priority(rt_priority)  # asked for and refused: stop before anything is opened or sent
    if problem:
        raise UserError(f"{refused_priority_line(problem)}; or --rt-priority 0 for normal scheduling")
    try:
        offsets = load_offsets(joint_offsets)
    except OffsetError as exc:
        raise UserError(f"refusing to start: {exc}", ExitCode.REFUSED) from None
    live = None
    if foxglove:  # before LCM is opened: a missing extra or a busy port stops here, nothing sent
        from eat_deploy.live.server import start as start_live

        live = start_live(foxglove_port, e, foxglove_host, name="eat-deploy run")
    lc, url = open_lcm(lcm_url)
    own = (COMMAND, RUN_COMMAND, TELEMETRY, OWN_ESTIMATE)  # recorded when sent, not again on loop-back
    recorder = LcmRecorder(log, lc, own_channels=own) if log else None
    config = ControllerConfig(
        seconds=seconds, auto_go=yes, wait_timeout=wait_timeout, allow_extrapolation=allow_extrapolation,
        joint_offsets=offsets if offsets.any() else None, guarded=not no_guard, radius=radius,
        command=fixed, steer=not no_gamepad, velocity=velocity,
    )
    if lockstep:
        config.inference_limit_s = None  # simulated time waits for the policy
    clock = LockstepClock(config.period) if lockstep else time.monotonic
    # the senders of the state and the gamepad, from the udpm packets (not in lock step: the twin waits for commands)
    watch = None if lockstep else PublisherWatch.open(url, channels=(LEG_DATA, GAMEPAD))
    ctrl = Controller(lc, pol, e, config, clock=clock, recorder=recorder, log=lambda m: console.print(m), watch=watch)
    if recorder is not None:
        watch_log(ctrl, recorder, log_required, lambda m: console.print(f"[yellow]{escape(m)}[/]"))
    if live is not None:
        from eat_deploy.live.scene import INCOMING

        live.listen(lc, INCOMING)  # the state in (kept in the LCM callback), the commands out through the tap
        ctrl.telemetry.taps.append(live.feed)
        console.print(f"live view: ws://{foxglove_host}:{live.port} (Foxglove: Open connection; layout "
                      "eat_deploy/live/layout.json, docs/robot.md, 'Live view in Foxglove')")
    if not quiet and not json_out:
        console.print(f"run: policy {ctrl.telemetry.policy!r}, embodiment {e}, LCM {url or 'default'}"
                      + (", lock-step" if lockstep else "") + (", no guard" if no_guard else ", through the guard"))
        console.print(describe(offsets))
    dash = Dashboard(console) if not (quiet or json_out) and console.is_terminal else None
    try:
        with interrupt_to(ctrl), dash if dash is not None else nullcontext():
            on_step = dash.update if dash is not None else None
            if live is not None:
                on_step = live.after(on_step)  # one frame per step, after the command is out
            try:
                if not ctrl.done:
                    if lockstep:
                        run_lockstep(ctrl, on_step=on_step)
                    else:
                        run_realtime(ctrl, keyboard=not yes, on_step=on_step)
            except Exception:  # a bug: damping first, then say what happened (exit 1)
                emergency_damping(ctrl)
                console.print_exception()
                ctrl.exit_code = ExitCode.ERROR
                ctrl.stop_reason = "internal error (traceback above); damping sent"
            except BaseException:
                emergency_damping(ctrl)
                raise
            if dash is not None:
                dash.update(ctrl, force=True)
    finally:
        ctrl.close()
        if recorder is not None:
            recorder.close()
        if live is not None:
            live.close()
    summary = log_outcome(ctrl.summary(), recorder)
    if log:
        summary["log"] = str(log)
    if json_out:
        print(json.dumps(summary), flush=True)
    else:
        print_summary(console, summary)
    raise typer.Exit(summary["exit_code"])


def bench_loop(
    seconds: Annotated[float, typer.Option(help="Seconds under the policy (with --foxglove: per condition, the run "
                                           "lasts twice as long).")] = 60.0,
    policy: Annotated[str | None, typer.Option(help="Policy (default: bundled eat / ppo-single, else stand).")] = None,
    embodiment: EmbodimentText = None,
    json_out: Json = False,
    rt_priority: Annotated[int, typer.Option(
        "--rt-priority", min=0, max=99,
        help="SCHED_FIFO priority of the control loop, as recommended on the robot laptop (0: normal; falls back "
        "to normal, with a warning, where it is not permitted).")] = RECOMMENDED_RT_PRIORITY,
    foxglove: Annotated[bool, typer.Option(
        "--foxglove", help="One run with the Foxglove live view wired in and a client subscribed, its publishing "
        "switched off and on every second: the figures of both conditions and their difference (needs the "
        "foxglove extra, foxglove-sdk).")] = False,
    compare_estimator: Annotated[bool, typer.Option(
        "--compare-estimator", help="One run under --velocity robot with the own velocity estimate's updates "
        "switched off and on every second: its cost on the loop, both conditions and their difference.")] = False,
) -> None:
    """Control-loop timing against the twin (twin in a thread, memq://, never the network).

    Exits with the controller's exit code (else 1) when it measured nothing (the policy refused the shape,
    no policy step), saying why in one line.
    """
    from eat_deploy.control.bench import compare_estimator as compare_own
    from eat_deploy.control.bench import compare_live, measure_loop
    from eat_deploy.control.setup import default_embodiment, parse_embodiment, resolve_policy

    if seconds <= 0:
        raise UserError("--seconds must be positive")
    pol = resolve_policy(policy, allow_stand_fallback=True)
    e = parse_embodiment(embodiment) if embodiment is not None else default_embodiment(pol)
    if foxglove and compare_estimator:
        raise UserError("--foxglove and --compare-estimator are two separate runs: give one")
    if foxglove:
        import eat_deploy.live.server  # noqa: F401 - a missing [foxglove] extra stops here, in one line

        result = compare_live(seconds, pol, embodiment=e, rt_priority=rt_priority)
        run = result["run"]
    elif compare_estimator:
        result = compare_own(seconds, pol, embodiment=e, rt_priority=rt_priority)
        run = result["run"]
    else:
        result = run = measure_loop(seconds, pol, embodiment=e, rt_priority=rt_priority)
    if not run["policy_steps"]:
        raise UserError(f"bench loop measured nothing: {run['stop_reason'] or 'no policy step'} (policy "
                        f"{run['policy']!r}, embodiment {e}); pick a policy and --embodiment it accepts",
                        run["exit_code"] or ExitCode.ERROR)
    if run["exit_code"]:  # it measured, but less than asked: a safety event ended the run early
        print(f"warning: the run ended after {run['seconds']:g} s under the policy: {run['stop_reason']}; the "
              "figures cover that part", file=sys.stderr)
    if run.get("rt_priority_error"):  # not permitted: measured at normal priority (the JSON says so)
        from eat_deploy.realtime import refused_priority_line

        print(f"warning: {refused_priority_line(run['rt_priority_error'])}; measured at normal priority",
              file=sys.stderr)
    if json_out:
        print(json.dumps(result), flush=True)
    elif foxglove or compare_estimator:
        _print_comparison(result)
    else:
        for k, v in result.items():
            print(f"{k:>26}: {v}")
    sys.stdout.flush()


def _print_comparison(result: dict) -> None:
    from eat_deploy.control.bench import COMPARED

    run, diff = result["run"], result["difference"]
    first, second = (k for k in result if k not in ("run", "difference", "alternate_s"))
    what = "the live view publishing" if second == "foxglove" else "the own velocity estimate updating"
    print(f"one run of {run['seconds']} s under {run['policy']!r}, embodiment {run['embodiment']}, rt priority "
          f"{run['rt_priority']}; {what} in every other {result['alternate_s']:g} s")
    print(f"{'':>26}  {first:>10}  {second:>10}  {'difference':>10}")
    for k in ("policy_steps", *COMPARED):
        print(f"{k:>26}  {result[first].get(k)!s:>10}  {result[second].get(k)!s:>10}  {diff.get(k, '')!s:>10}")
    if second == "foxglove":
        print(f"{'live view':>26}  {run['live_frames']} frames published (flush p50 {run['live_flush_p50_ms']} ms, "
              f"p99 {run['live_flush_p99_ms']} ms), {run['client_messages']} messages received by the client")


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    app.command("run")(run)
    bench_app.command("loop")(bench_loop)
