"""``eat-deploy run`` (the onboard policy process over LCM) and ``eat-deploy bench loop``.

Exit codes (docs/robot.md): 0 ok, 1 internal error, 2 usage error, 3 refused to start
(stale/tilted/embodiment outside the policy's range), 4 stale state during the run, 5 tilt,
6 bad action (NaN/Inf/out of range), 7 policy inference too slow (> 50 ms), 130 Ctrl-C.
"""

from __future__ import annotations

import json
import os
import signal
import sys
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Annotated

import typer

from eat_deploy.errors import UserError

#: bundled policies tried, in order, when --policy is not given
DEFAULT_POLICIES = ("eat", "ppo-single")
STAND = "stand"


# --- shared with `eat-deploy demo` ----------------------------------------------------------------
def resolve_policy(name: str | None, allow_stand_fallback: bool):
    """A policy object for a name, a path, ``stand``, or (None) the first bundled default."""
    from eat_deploy.policy.base import bundled_names, load_policy

    if name is None:
        bundled = bundled_names()
        for candidate in DEFAULT_POLICIES:
            if candidate in bundled:
                return load_policy(candidate)
        if allow_stand_fallback:
            return load_policy(STAND)
        raise UserError(
            f"no walking policy is bundled yet (looked for {', '.join(DEFAULT_POLICIES)}); pass --policy NAME|PATH, "
            f"or --policy {STAND} to stand up and hold the default pose"
        )
    return load_policy(name)


def resolve_embodiment(embodiment: str | None, morphology: Path | None, policy, required: bool):
    """The embodiment from --embodiment or --morphology (exactly one), else the policy's own shape."""
    from eat_deploy.control.morphology import load_morphology
    from sim_twin.embodiment import PAPER_STOCK, STOCK, Embodiment, EmbodimentBox, EmbodimentError

    if embodiment is not None and morphology is not None:
        raise UserError("give either --embodiment or --morphology, not both")
    if morphology is not None:
        return load_morphology(morphology)[0]
    if embodiment is not None:
        try:
            return Embodiment.parse(embodiment)
        except EmbodimentError as exc:
            raise UserError(str(exc)) from None
    if required:
        raise UserError("say which robot this is: --embodiment T,F,H (metres) or --morphology FILE")
    trained = getattr(policy, "config", {}).get("embodiment")
    if trained is not None:
        return Embodiment.from_sequence(trained)
    rng = policy.embodiment_range() if hasattr(policy, "embodiment_range") else None
    if rng is not None:
        box = EmbodimentBox.of(*rng)
        for shape in (STOCK, PAPER_STOCK):  # the robot's own shape, else the paper's stock shape
            if box.contains(shape):
                return shape
        return Embodiment.from_sequence(box.centre())
    return STOCK


def open_lcm(url: str | None):
    import lcm

    url = url or os.environ.get("LCM_DEFAULT_URL") or None
    try:
        return (lcm.LCM(url) if url else lcm.LCM()), url
    except RuntimeError as exc:
        raise UserError(f"cannot open LCM URL {url!r}: {exc}") from None


def trained_shape_warning(policy, e) -> str | None:
    trained = getattr(policy, "config", {}).get("embodiment")
    if trained is None:
        return None
    if max(abs(float(a) - float(b)) for a, b in zip(trained, e.to_list(), strict=True)) > 1e-6:
        return f"warning: policy {policy.name!r} was trained on {tuple(trained)}, the robot is {e}"
    return None


@contextmanager
def interrupt_to(ctrl):
    """Ctrl-C / SIGTERM -> ``ctrl.interrupt()`` (the loop then damps and exits 130)."""
    handler = lambda signum, frame: ctrl.interrupt()  # noqa: E731
    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def emergency_damping(ctrl, repeats: int = 5) -> None:
    """After an unexpected error: damping, a few times, before the exception propagates."""
    import time

    from eat_deploy.control.controller import Mode

    for _ in range(repeats):
        try:
            ctrl._send_damping(ctrl.clock(), 0)
        except Exception:  # noqa: BLE001 - best effort on the way out
            return
        time.sleep(0.01)
    ctrl.mode = Mode.STOPPED


def print_summary(console, summary: dict) -> None:
    ok = summary["exit_code"] == 0
    style = "green" if ok else "bold red"
    console.print(f"[{style}]{summary['stop_reason'] or 'done'}[/] (exit {summary['exit_code']})")
    console.print(
        f"policy {summary['policy']}  embodiment {tuple(summary['embodiment'])}  {summary['seconds']:.2f} s under "
        f"the policy  distance {summary['distance_m']:+.3f} m  speed {summary['speed_mps']:+.3f} m/s  "
        f"fell {summary['fell']}"
    )
    loop = "steps/s (lock-step: simulated time, not real time)" if summary.get("clock") == "lockstep" else "Hz"
    console.print(
        f"loop {summary['loop_hz']:.1f} {loop}  deadline misses {summary['deadline_misses']}  inference p50/p99 "
        f"{summary['inference_p50_ms']}/{summary['inference_p99_ms']} ms  state->command p99 "
        f"{summary['state_to_command_p99_ms']} ms"
    )
    for e in summary["safety_events"]:
        console.print(f"[red]safety event[/] {e['name']} in {e['mode']} at {e['t']:.2f} s: {e['detail']}")
    bad = summary["malformed_packets"]
    if bad:
        console.print(f"malformed packets ignored: {bad}")


# --- eat-deploy run --------------------------------------------------------------------------------
def run(
    policy: Annotated[
        str | None,
        typer.Option(
            help="Bundled policy name or checkpoint folder; 'stand' only "
            "stands. Default: 'eat', else 'ppo-single' if bundled."
        ),
    ] = None,
    embodiment: Annotated[str | None, typer.Option(help="T,F,H in metres (torso, front tibia, hind tibia).")] = None,
    morphology: Annotated[Path | None, typer.Option(help="JSON morphology record with an 'embodiment' key.")] = None,
    lcm_url: Annotated[
        str | None,
        typer.Option(
            help="LCM URL; default $LCM_DEFAULT_URL, else LCM's default. The robot: udpm://239.255.76.67:7667?ttl=255"
        ),
    ] = None,
    seconds: Annotated[
        float | None, typer.Option(help="Stop after this long under the policy (after stand-up), then damp and exit.")
    ] = None,
    yes: Annotated[bool, typer.Option("--yes", "-y", help="Start the policy without asking once standing.")] = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON summary object at exit.")] = False,
    quiet: Annotated[bool, typer.Option(help="No live dashboard.")] = False,
    log: Annotated[
        Path | None,
        typer.Option(help="Write every channel in and out plus telemetry to this LCM log (lcm-logplayer compatible)."),
    ] = None,
    allow_extrapolation: Annotated[
        bool, typer.Option(help="Run even if the embodiment is outside the policy's training range.")
    ] = False,
    lockstep: Annotated[
        bool,
        typer.Option(
            help="Step on each eat_twin_status turn signal of a --lockstep "
            "twin instead of the wall clock (deterministic tests)."
        ),
    ] = False,
    wait_timeout: Annotated[
        float, typer.Option(help="Refuse to start if no fresh state arrives within this many seconds.")
    ] = 5.0,
    rt_priority: Annotated[
        int,
        typer.Option(
            min=0, max=99,
            help="Run the control loop at SCHED_FIFO priority N (1-99; needs an rtprio limit or CAP_SYS_NICE, "
            "docs/robot.md#real-time-priority); refused: exit 2 before anything is sent. 0: normal scheduling."
        ),
    ] = 0,
    joint_offsets: Annotated[
        Path | None,
        typer.Option(help="Joint zero offsets from `eat-deploy calibrate joints` (default: "
                     "calibration/data/joint_offsets.json if present, else none)."),
    ] = None,
) -> None:
    """Run a policy on the Mini Cheetah (or its twin) over LCM: stand up, wait for go, walk, damp."""
    import time

    from rich.console import Console

    from eat_deploy.control.controller import Controller, ControllerConfig, ExitCode, LockstepClock
    from eat_deploy.control.dashboard import Dashboard
    from eat_deploy.control.runners import run_lockstep, run_realtime
    from eat_deploy.control.state import COMMAND
    from eat_deploy.control.telemetry import TELEMETRY_CHANNEL, LcmRecorder
    from eat_deploy.realtime import refused_priority_line, set_realtime_priority

    if seconds is not None and seconds <= 0:
        raise UserError("--seconds must be positive")
    console = Console(stderr=True, highlight=False)
    pol = resolve_policy(policy, allow_stand_fallback=False)
    e = resolve_embodiment(embodiment, morphology, pol, required=True)
    warning = trained_shape_warning(pol, e)
    if warning:
        console.print(f"[yellow]{warning}[/]")
    problem = set_realtime_priority(rt_priority)  # asked for and refused: stop before anything is opened or sent
    if problem:
        raise UserError(f"{refused_priority_line(problem)}; or --rt-priority 0 for normal scheduling")
    lc, url = open_lcm(lcm_url)
    recorder = LcmRecorder(log, lc, own_channels=(COMMAND, TELEMETRY_CHANNEL)) if log else None
    from calibration.joints import OffsetError, describe, load_offsets

    try:
        offsets = load_offsets(joint_offsets)
    except OffsetError as exc:
        raise UserError(f"refusing to start: {exc}", exit_code=ExitCode.REFUSED) from None
    config = ControllerConfig(
        seconds=seconds, auto_go=yes, wait_timeout=wait_timeout, allow_extrapolation=allow_extrapolation,
        joint_offsets=offsets if offsets.any() else None,
    )
    if lockstep:
        config.inference_limit_s = None  # simulated time waits for the policy
    clock = LockstepClock(config.period) if lockstep else time.monotonic
    ctrl = Controller(lc, pol, e, config, clock=clock, recorder=recorder, log=lambda m: console.print(m))
    if not quiet and not json_out:
        console.print(
            f"run: policy {ctrl.telemetry.policy!r}, embodiment {e}, LCM {url or 'default'}"
            + (", lock-step" if lockstep else "")
        )
        console.print(describe(offsets))
    show = not (quiet or json_out) and console.is_terminal
    dash = Dashboard(console) if show else None
    try:
        with interrupt_to(ctrl), dash if dash is not None else nullcontext():
            on_step = dash.update if dash is not None else None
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
    summary = ctrl.summary()
    if log:
        summary["log"] = str(log)
    if json_out:
        print(json.dumps(summary), flush=True)
    else:
        print_summary(console, summary)
    raise typer.Exit(summary["exit_code"])


# --- eat-deploy bench loop -------------------------------------------------------------------------
def bench_loop(
    seconds: Annotated[float, typer.Option(help="Seconds under the policy.")] = 60.0,
    policy: Annotated[str | None, typer.Option(help="Policy (default: bundled eat / ppo-single, else stand).")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    rt_priority: Annotated[
        int,
        typer.Option(
            help="SCHED_FIFO priority of the control loop (0: normal; falls back to normal when not permitted)."
        ),
    ] = 50,
) -> None:
    """Control-loop timing against the twin (twin in a thread, memq://, never the network)."""
    from eat_deploy.control.bench import measure_loop

    if seconds <= 0:
        raise UserError("--seconds must be positive")
    pol = resolve_policy(policy, allow_stand_fallback=True)
    result = measure_loop(seconds, pol, rt_priority=rt_priority)
    if result.get("rt_priority_error"):  # not permitted: measured at normal priority (the JSON says so)
        from eat_deploy.realtime import refused_priority_line

        print(f"warning: {refused_priority_line(result['rt_priority_error'])}; measured at normal priority",
              file=sys.stderr)
    if json_out:
        print(json.dumps(result), flush=True)
    else:
        for k, v in result.items():
            print(f"{k:>26}: {v}")
    sys.stdout.flush()


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    app.command("run")(run)
    bench_app.command("loop")(bench_loop)
