"""``eat-deploy replay LOG``: summarise, republish, re-check the policy, plot, export, drive the twin;
``eat-deploy replay estimate LOG``: recompute the own velocity estimate and its error.

``replay`` is a group whose default command (hidden, ``replay summary``) takes ``LOG`` and the options
when the first word is not a subcommand (:func:`eat_deploy.cli_common.default_command_group`).

Exit codes (:class:`eat_deploy.exit_codes.ExitCode`, docs/robot.md), the first that applies:
USAGE (2), POLICY_DIFFERS (9), NOTHING_TO_COMPARE (10), DAMAGED_LOG (8), ERROR (1, in one line;
``--debug`` shows the traceback), else OK (0).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Annotated

import typer

from eat_deploy.cli_common import AllowNetwork, Json, LcmUrl
from eat_deploy.errors import UserError
from eat_deploy.exit_codes import ExitCode
from eat_deploy.paths import check_text, check_writable
from lcm_types.channels import OWN_ESTIMATE


def replay(
    log: Annotated[Path, typer.Argument(help="LCM log (eat-deploy run --log, eat-deploy twin --log, lcm-logger).")],
    json_out: Json = False,
    republish: Annotated[bool, typer.Option(help="Publish the log's messages on --lcm-url (as lcm-logplayer).")]
    = False,
    lcm_url: LcmUrl = None,
    allow_network: AllowNetwork = False,
    speed: Annotated[float, typer.Option(help="Republish speed factor; <= 0: as fast as possible.")] = 1.0,
    channel: Annotated[str | None, typer.Option(help="Republish only channels fully matching this regex.")] = None,
    start: Annotated[float, typer.Option(help="Republish from this many seconds after the log's first event.")] = 0.0,
    loop: Annotated[bool, typer.Option(help="Republish in a loop until Ctrl-C (or --loops N times).")] = False,
    loops: Annotated[int, typer.Option(help="With --loop: play this many times (0: forever).")] = 0,
    check_policy: Annotated[bool, typer.Option(help="Re-run the logged policy on the logged observations and "
                                               "diff against the logged commands.")] = False,
    policy: Annotated[str | None, typer.Option(help="Policy for --check-policy (name or checkpoint folder); "
                                         "default: the name in the telemetry.")] = None,
    tolerance: Annotated[float, typer.Option(help="--check-policy: largest accepted |q_des| difference (rad).")] = 1e-4,
    plot: Annotated[Path | None, typer.Option(help="Write PNG plots into this folder.")] = None,
    export_mcap: Annotated[Path | None, typer.Option(
        help="Write an MCAP file: every LCM message as JSON, plus Foxglove's schemas (joint states, transforms, "
        "events) for its 3D panel.")] = None,
    export_csv: Annotated[Path | None, typer.Option(help="Write one CSV per channel into this folder.")] = None,
    twin: Annotated[bool, typer.Option("--twin", help="Drive the twin with the logged commands; error per joint "
                                       "against the logged joint state.")] = False,
    twin_params: Annotated[Path | None, typer.Option(help="--twin: twin parameter file (calibrate twin).")] = None,
    embodiment: Annotated[str | None, typer.Option(help="--twin: T,F,H of the robot (default: the telemetry's, "
                                             "else stock).")] = None,
    base: Annotated[str, typer.Option(help="--twin: free (robot on the ground) or fixed (on a stand).")] = "free",
    segment: Annotated[float, typer.Option(help="--twin: segment length (s); each starts from the logged state.")]
    = 0.5,
    debug: Annotated[bool, typer.Option(help="Show tracebacks of internal errors.")] = False,
) -> None:
    """Read an LCM log: summary, damage report, and optionally republish / check / plot / export / twin.

    Subcommand: eat-deploy replay estimate LOG recomputes the own velocity estimate from the log's leg data and
    IMU, with its error against the twin's ground truth or the robot's state_estimator (docs/replay.md).
    """
    import sys

    from rich.console import Console

    from sim_twin.lcm_net import network_refusal

    console = Console(stderr=True, highlight=False, width=None if sys.stderr.isatty() else 160)
    if republish and (problem := network_refusal(lcm_url, allow_network)):  # before the log is read
        raise UserError(problem)
    _exit_with(console, debug, lambda: _replay(console, log, json_out, republish, lcm_url, speed, channel, start, loop,
                                               loops, check_policy, policy, tolerance, plot, export_mcap, export_csv,
                                               twin, twin_params, embodiment, base, segment))



def _exit_with(console, debug: bool, work) -> None:
    """Exit with ``work()``'s code; an unexpected error is one line (with ``--debug``, its traceback)."""
    try:
        code = work()
    except (UserError, typer.Exit, KeyboardInterrupt):
        raise
    except Exception as exc:  # noqa: BLE001 - one line, never a traceback (unless --debug)
        if debug:
            raise
        console.print(f"[bold red]error:[/] internal error: {type(exc).__name__}: {exc} (--debug for details)")
        raise typer.Exit(ExitCode.ERROR) from None
    raise typer.Exit(code)

def _replay(console, log, json_out, republish, lcm_url, speed, channel, start, loop, loops, check_policy, policy,
            tolerance, plot, export_mcap, export_csv, twin, twin_params, embodiment, base, segment) -> int:
    from eat_deploy.replay.reader import scan_user_log
    from eat_deploy.replay.summary import print_summary, summarise

    if channel is not None:
        try:
            re.compile(channel)
        except re.error as exc:
            raise UserError(f"--channel {channel!r} is not a valid regex: {exc}") from None
    if base not in ("free", "fixed"):
        raise UserError("--base must be free or fixed")
    check_outputs(plot, export_mcap, export_csv)
    check_text(twin_params, "twin parameter file")
    if check_policy and policy is not None:
        from eat_deploy.control.setup import check_policy_files

        check_policy_files(policy)
    scan = scan_user_log(log)
    out = summarise(scan)
    events = scan.events
    if not json_out:
        print_summary(console, out)
    code = ExitCode.DAMAGED_LOG if scan.damaged else ExitCode.OK
    if scan.damaged and not json_out:
        console.print(f"[yellow]continuing with the {len(events)} readable events[/]")

    if export_mcap is not None:
        from eat_deploy.replay.export import export_mcap as do_mcap

        res = do_mcap(events, export_mcap)
        out["mcap"] = res
        if not json_out:
            console.print(f"mcap: {res['messages']} messages on {len(res['channels'])} topics -> {export_mcap}"
                          + (f" ({res['raw']} undecodable, exported raw)" if res["raw"] else ""))
    if export_csv is not None:
        from eat_deploy.replay.export import export_csv as do_csv

        res = do_csv(events, export_csv)
        out["csv"] = res
        if not json_out:
            console.print(f"csv: {len(res['files'])} files, {sum(res['rows'].values())} rows -> {export_csv}"
                          + (f"; skipped (unknown type): {res['skipped']}" if res["skipped"] else ""))
    if plot is not None:
        from eat_deploy.replay.plots import make_plots

        files = make_plots(events, plot)
        out["plots"] = files
        if not json_out:
            console.print(f"plots: {len(files)} PNG files -> {plot}")

    if check_policy:
        from eat_deploy.replay.check_policy import NothingToCompare
        from eat_deploy.replay.check_policy import check_policy as do_check

        try:
            res = do_check(events, policy, tolerance)
        except UserError as exc:  # the policy named in the telemetry cannot be loaded here
            raise UserError(f"{exc}; pass --policy NAME|PATH to choose the policy to re-run") from None
        except NothingToCompare as exc:
            out["check_policy_error"] = str(exc)
            console.print(f"[bold red]check-policy:[/] {exc}")
            code = ExitCode.NOTHING_TO_COMPARE
        else:
            out.update(res)
            if not json_out:
                status = "[green]ok[/]" if res["passed"] else "[bold red]DIFFERS[/]"
                console.print(f"check-policy {status}: policy {res['policy']!r}, {res['commands_compared']} commands "
                              f"in {res['episodes']} episode(s), max |dq_des| {res['max_abs_diff']:.3g} rad, mean "
                              f"{res['mean_abs_diff']:.3g} rad (tolerance {tolerance:g})")
                console.print("per joint max: " + " ".join(f"{v:.2g}" for v in res["per_joint_max"]))
            if not res["passed"]:
                code = ExitCode.POLICY_DIFFERS

    if twin:
        from eat_deploy.replay.twin_compare import NoTrajectory, compare

        kwargs = {}
        if twin_params is not None:
            from sim_twin.twin_params import load_twin_params

            kwargs = load_twin_params(twin_params)
        e = _embodiment(embodiment, events)
        try:
            res = compare(events, kwargs, e, base=base, segment_s=segment)
        except NoTrajectory as exc:
            out["twin_error"] = str(exc)
            console.print(f"[bold red]twin:[/] {exc}")
            if code != ExitCode.POLICY_DIFFERS:
                code = ExitCode.NOTHING_TO_COMPARE
        else:
            out["twin"] = res
            if not json_out:
                console.print(f"twin ({base} base, {res['segments']} segments of {segment:g} s, embodiment {e}): "
                              f"joint angle error rms {res['rms_rad']:.4g} rad, max {res['max_rad']:.4g} rad")
                for name, rms, mx in zip(res["joint_names"], res["per_joint_rms_rad"], res["per_joint_max_rad"],
                                         strict=True):
                    console.print(f"  {name:8s} rms {rms:.4g}  max {mx:.4g} rad")

    if republish:
        from eat_deploy.lcm_url import open_lcm
        from eat_deploy.replay.republish import republish as do_republish

        lc, url = open_lcm(lcm_url)
        n_loops = (loops if loops > 0 else 0) if loop else 1
        if not json_out:
            console.print(f"republishing on {url or 'the default LCM URL'} at speed {speed:g}"
                          + (f", channels {channel!r}" if channel else "") + (f", from {start:g} s" if start else "")
                          + (", looping (Ctrl-C stops)" if loop and n_loops == 0 else ""))
        res = do_republish(events, lc, speed=speed, channel_regex=channel, start_s=start, loops=n_loops)
        out["republish"] = res
        if not json_out:
            console.print(f"republished {res['published']} messages ({res['loops']} pass(es))")

    out["exit_code"] = int(code)
    if json_out:
        print(json.dumps(_finite(out), default=_json_default, allow_nan=False), flush=True)
    return code


def check_outputs(plot: Path | None, export_mcap: Path | None, export_csv: Path | None) -> None:
    """Every output can be written, before the log is read (one line, exit 2)."""
    if plot is not None:
        check_writable(plot, "plots", folder=True)
    if export_mcap is not None:
        check_writable(export_mcap, "MCAP file")
    if export_csv is not None:
        check_writable(export_csv, "CSV files", folder=True)


def _finite(v):
    """Non-finite floats become null (strict JSON)."""
    import math

    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_finite(x) for x in v]
    return v


def _embodiment(text: str | None, events):
    """--embodiment, else the one in the log's telemetry, else the default (STOCK)."""
    from eat_deploy.control.setup import default_embodiment, parse_embodiment
    from eat_deploy.replay.check_policy import extract_steps
    from sim_twin.embodiment import Embodiment, EmbodimentError

    if text:
        return parse_embodiment(text)
    steps, _ = extract_steps(events)
    if steps:
        try:
            # float32 on the wire: round to the micrometre (as the twin does), so 0.195 stays 0.195
            return Embodiment.from_sequence([round(float(v), 6) for v in steps[0].embodiment])
        except EmbodimentError as exc:
            raise UserError(f"the log's telemetry embodiment: {exc}; pass --embodiment T,F,H") from None
    return default_embodiment()


def _json_default(v):
    import numpy as np

    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return str(v)


def estimate(
    log: Annotated[Path, typer.Argument(help="LCM log with leg_control_data and microstrain (eat-deploy run --log).")],
    json_out: Json = False,
    plot: Annotated[Path | None, typer.Option(
        help="Write one PNG: vx, vy (recomputed and the reference) and the four feet's contact over time.")] = None,
    embodiment: Annotated[str | None, typer.Option(help="T,F,H of the robot (default: the telemetry's, else "
                                                   "stock).")] = None,
    debug: Annotated[bool, typer.Option(help="Show tracebacks of internal errors.")] = False,
) -> None:
    """Recompute the own velocity estimate from a log's leg data and IMU, with its error (docs/replay.md).

    The error is taken against the twin's ground truth where the log has it, else against the robot's
    state_estimator; and the recomputation is compared with the logged eat_estimate.

    Exit codes: USAGE (2), NOTHING_TO_COMPARE (10: no leg data or no IMU), DAMAGED_LOG (8), ERROR (1), else OK.
    """
    import sys

    from rich.console import Console

    console = Console(stderr=True, highlight=False, width=None if sys.stderr.isatty() else 160)
    _exit_with(console, debug, lambda: _estimate(console, log, json_out, plot, embodiment))


def _estimate(console, log, json_out, plot, embodiment) -> int:
    from eat_deploy.replay.estimate import NothingToCompare, evaluate
    from eat_deploy.replay.estimate import plot as do_plot
    from eat_deploy.replay.reader import scan_user_log

    if plot is not None:
        check_writable(plot, "plot")
    scan = scan_user_log(log)
    events = scan.events
    e = _embodiment(embodiment, events)
    try:
        out, rec, series = evaluate(events, e)
    except NothingToCompare as exc:
        raise UserError(f"replay estimate: {exc}", ExitCode.NOTHING_TO_COMPARE) from None
    code = ExitCode.DAMAGED_LOG if scan.damaged else ExitCode.OK
    out["log"] = str(log)
    out["damaged"] = scan.damaged
    if plot is not None:
        out["plot"] = do_plot(rec, series, out["reference_kind"], plot)
    out["exit_code"] = int(code)
    if json_out:
        print(json.dumps(_finite(out), default=_json_default, allow_nan=False), flush=True)
        return code
    _print_estimate(out)
    return code


def _print_estimate(out: dict) -> None:
    """The error table on stdout (warnings on stderr)."""
    import sys

    print(f"own estimate: {out['updates']} updates from {out['leg_messages']} leg_control_data and "
          f"{out['imu_messages']} microstrain messages, embodiment {out['embodiment']}")
    print(f"reference: {out['reference']}")
    if out["reference_kind"] is not None:
        print(f"compared: {out['compared']} " + ("intervals" if out["reference_kind"] == "twin-status" else "updates"))
        print(f"{'':4} {'mean':>9} {'rms':>9} {'p99 |err|':>10}   (m/s, estimate - reference, body frame)")
        for k in ("vx", "vy"):
            s = out[k]
            print(f"{k:4} " + " ".join(f"{v:>9.4f}" if v is not None else f"{'-':>9}"
                                        for v in (s["mean"], s["rms"], s["p99_abs"])))
    own = out[OWN_ESTIMATE]
    if own["compared"]:
        state = "equal" if own["equal"] else "DIFFERS"
        print(f"{OWN_ESTIMATE}: {own['compared']} logged estimates, max |recomputed - logged| "
              f"{own['max_abs_diff']:.3g} ({state}, float32)")
        if not own["equal"]:
            print("warning: the recomputation differs from the logged eat_estimate: a log from another version of "
                  "the estimator, or messages the controller did not see", file=sys.stderr)
    else:
        print("eat_estimate: none in the log (run --log records it)")
    print("contact share: " + " ".join(f"{v:.2f}" for v in out["contact_share"]) + " (FR FL HR HL)")
    if "plot" in out:
        print(f"plot: {out['plot']}")


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    from eat_deploy.cli_common import default_command_group

    replay_app = typer.Typer(cls=default_command_group("summary"), add_completion=False,
                             help="Read an LCM log (eat-deploy replay LOG --help); replay estimate LOG: the own "
                             "velocity estimate.")
    replay_app.command("summary", hidden=True)(replay)
    replay_app.command("estimate")(estimate)
    app.add_typer(replay_app, name="replay")
