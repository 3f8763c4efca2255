"""``eat-deploy calibrate``: morphology records, joint zero offsets, twin identification.

Exit codes: :class:`eat_deploy.exit_codes.ExitCode` (docs/robot.md): USAGE (2) for unusable
input (bad log, robot not still, offsets out of range, unknown part), DAMAGED_LOG (8) when
``joints`` used the intact part of a damaged log.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated

import typer

from calibration import WORK_DIR
from eat_deploy.cli_common import (
    DEFAULT_RT_PRIORITY,
    DEFAULT_SEED,
    EmbodimentText,
    Force,
    Json,
    LcmUrl,
    Morphology,
    RtPriority,
    Seed,
)
from eat_deploy.errors import UserError
from eat_deploy.exit_codes import ExitCode
from eat_deploy.paths import check_new_file, check_text, check_writable

calibrate_app = typer.Typer(help="Calibration: morphology records, joint offsets, twin identification.",
                            no_args_is_help=True)


def _console():
    from rich.console import Console

    return Console(stderr=True, highlight=False)


def _floats_or_none(text: str) -> float | None:
    text = text.strip()
    if not text:
        return None
    try:
        return float(text)
    except ValueError:
        raise UserError(f"expected a length in metres, got {text!r}") from None


@calibrate_app.command("morphology")
def morphology(
    spacers: Annotated[str | None, typer.Option(
        help="Torso spacers fitted as on the build sheet (S10+S10+S10; spaces or commas work too), or 'none'.")]
    = None,
    front_tube: Annotated[str | None, typer.Option(help="Front tibia tube id (parts catalogue).")] = None,
    hind_tube: Annotated[str | None, typer.Option(help="Hind tibia tube id (parts catalogue).")] = None,
    hip_to_hip: Annotated[float | None, typer.Option(help="Measured front-to-hind abad pivot distance (m).")] = None,
    torso: Annotated[float | None, typer.Option(help="Torso value (paper scale) if hip-to-hip was not measured.")]
    = None,
    front_tibia: Annotated[float | None, typer.Option(help="Measured front tube length, knee axis to foot centre "
                                                      "(m).")] = None,
    hind_tibia: Annotated[float | None, typer.Option(help="Measured hind tube length (m).")] = None,
    operator: Annotated[str | None, typer.Option(help="Who measured.")] = None,
    notes: Annotated[str, typer.Option(help="Free text kept in the record.")] = "",
    catalogue: Annotated[Path | None, typer.Option(help="Parts catalogue (default calibration/data/"
                                                   "parts_catalogue.json).")] = None,
    out: Annotated[Path | None, typer.Option(help=f"Record file (default {WORK_DIR}/morphology/"
                                             "morphology-DATE.json in the working directory).")] = None,
    no_input: Annotated[bool, typer.Option(help="Never prompt: missing values are an error.")] = False,
    json_out: Json = False,
) -> None:
    """Record what is installed (parts, measured lengths) and the embodiment it gives."""
    from calibration.morphology import build_record, default_path, load_catalogue_or_none, write_record
    from calibration.parts import parse_spacers

    out = check_writable(out or default_path(), "morphology record")
    check_text(catalogue, "parts catalogue")
    console = _console()
    try:
        cat = load_catalogue_or_none(catalogue)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    ask = not no_input
    if cat is None and not json_out:
        console.print("no parts catalogue: enter the measured lengths directly")
    spacer_ids = None
    if cat is not None:
        if spacers is None and ask and hip_to_hip is None and torso is None:
            have = ", ".join(f"{s.id} ({s.thickness_m * 100:g} cm, {s.count} pieces)" for s in cat.spacers)
            spacers = typer.prompt(f"torso spacers fitted [{have}], e.g. S10+S10+S10, or 'none'", default="none")
        if spacers is not None:
            spacer_ids = parse_spacers(spacers)
        if hip_to_hip is None and torso is None and ask:
            hip_to_hip = _floats_or_none(typer.prompt("measured hip-to-hip distance (m) (Enter: from the spacer "
                                                      "stack)", default="", show_default=False))
        tubes = ", ".join(t.id for t in cat.tubes)
        if front_tube is None and ask:
            front_tube = typer.prompt(f"front tibia tube [{tubes}]")
        if hind_tube is None and ask:
            hind_tube = typer.prompt(f"hind tibia tube [{tubes}]", default=front_tube)
        for side in ("front", "hind"):
            tube_id = front_tube if side == "front" else hind_tube
            if (front_tibia if side == "front" else hind_tibia) is None and ask and tube_id:
                try:
                    listed = cat.tube(tube_id).measured_m
                except ValueError as exc:
                    raise UserError(str(exc)) from None
                value = _floats_or_none(typer.prompt(f"measured {side} tube length (m) (Enter: {listed:g} from the "
                                                     "catalogue)", default="", show_default=False))
                if side == "front":
                    front_tibia = value
                else:
                    hind_tibia = value
    else:
        if hip_to_hip is None and torso is None and ask:
            hip_to_hip = float(typer.prompt("measured hip-to-hip distance (m)", default="0.38"))
        if front_tibia is None and ask:
            front_tibia = float(typer.prompt("measured front tibia, knee axis to foot centre (m)", default="0.195"))
        if hind_tibia is None and ask:
            hind_tibia = float(typer.prompt("measured hind tibia (m)", default=str(front_tibia)))
    if operator is None:
        operator = typer.prompt("operator", default=os.environ.get("USER", "")) if ask else \
            os.environ.get("USER", "")
    try:
        record = build_record(catalogue=cat, spacers=spacer_ids, front_tube=front_tube, hind_tube=hind_tube,
                              hip_to_hip_m=hip_to_hip, torso=torso, front_tibia_m=front_tibia,
                              hind_tibia_m=hind_tibia, operator=operator, notes=notes)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    path = write_record(record, out)
    record["path"] = str(path)
    if json_out:
        print(json.dumps(record))
        return
    for w in record["warnings"]:
        console.print(f"[yellow]warning:[/] {w}")
    e = record["embodiment"]
    console.print(f"embodiment T,F,H = {e[0]:g},{e[1]:g},{e[2]:g} m  ->  {path}")
    console.print(f"use it with: eat-deploy run --morphology {path}")


@calibrate_app.command("joints")
def joints(
    log: Annotated[Path, typer.Argument(help="LCM log with the robot held in the calibration pose.")],
    pose: Annotated[str, typer.Option(help="fold (lying, legs folded: 0, -1.4, 2.7) or straight (hanging, "
                                      "legs straight down: 0, 0, 0).")] = "fold",
    window: Annotated[float, typer.Option(help="Average over the stillest stretch of this many seconds.")] = 1.0,
    out: Annotated[Path | None, typer.Option(help=f"Offsets file (default {WORK_DIR}/joint_offsets.json in the "
                                             "working directory, where `eat-deploy run` looks first).")] = None,
    operator: Annotated[str, typer.Option(help="Who calibrated.")] = "",
    json_out: Annotated[bool, typer.Option("--json", help="Print the offsets file as one JSON object.")] = False,
) -> None:
    """Joint zero offsets from a log of the robot in its calibration pose."""
    from calibration.joints import WORK_PATH, OffsetError, describe, measure_offsets, write_offsets
    from eat_deploy.replay.reader import scan_user_log

    out = check_writable(out or WORK_PATH, "joint offsets")
    console = _console()
    scan = scan_user_log(log)
    if scan.damaged:
        console.print(f"[yellow]log damaged at byte {scan.damage_offset}: using the {len(scan.events)} readable "
                      "events[/]")
    try:
        res = measure_offsets(scan.events, pose, window)
    except OffsetError as exc:
        raise UserError(str(exc)) from None
    path = write_offsets(out, res, log=str(log), operator=operator or os.environ.get("USER", ""))
    if json_out:
        print(Path(path).read_text().strip())
    else:
        console.print(describe(res["offsets"]))
        if res["warn"]:
            console.print("[yellow]warning:[/] an offset above 0.15 rad: check the pose before trusting it")
        console.print(f"{res['samples']} samples in {res['window_s'][0]:.2f}-{res['window_s'][1]:.2f} s, max std "
                      f"{max(res['std_rad']):.2g} rad -> {path}")
    if scan.damaged:
        raise typer.Exit(ExitCode.DAMAGED_LOG)


@calibrate_app.command("twin")
def twin(
    logs: Annotated[list[Path], typer.Argument(help="LCM logs with commands (spi_debug_cmd) and joint state.")],
    out: Annotated[Path | None, typer.Option(help=f"Twin parameter file to write, for eat-deploy twin --params "
                                             f"(default {WORK_DIR}/twin_params.json in the working directory).")]
    = None,
    base: Annotated[str, typer.Option(help="fixed: robot on a stand, feet clear (the documented procedure); free: "
                                      "on the ground.")] = "fixed",
    fit: Annotated[str, typer.Option(help="Parameters to fit, comma separated.")]
    = "latency,gain,damping,friction,torque_limit",
    params: Annotated[Path | None, typer.Option(help="Start values (a twin parameter file).")] = None,
    embodiment: EmbodimentText = None,
    morphology: Morphology = None,
    segment: Annotated[float, typer.Option(help="Segment length (s); each starts from the logged state.")] = 0.25,
    max_seconds: Annotated[float, typer.Option(help="Use at most this much of each log (s) (0: all).")] = 4.0,
    max_nfev: Annotated[int, typer.Option(help="Least-squares iterations per stage.")] = 8,
    json_out: Json = False,
) -> None:
    """Fit latency, damping, friction, gain scale per joint and torque limit to logged joint trajectories.

    Without --embodiment or --morphology the robot is the stock Mini Cheetah (0.30,0.195,0.195).
    """
    from calibration.twin_id import WORK_PATH, TwinParams, identify, write_params
    from eat_deploy.control.setup import resolve_embodiment
    from eat_deploy.replay.reader import NotALogError, scan_log
    from sim_twin.log_replay import NoTrajectory

    console = _console()
    if base not in ("fixed", "free"):
        raise UserError("--base must be fixed or free")
    for p in logs:
        if not p.exists():
            raise UserError(f"no such log: {p}")
    out = check_writable(out or WORK_PATH, "twin parameter file")
    check_text(params, "twin parameter file")
    names = tuple(s.strip() for s in fit.split(",") if s.strip())
    e = resolve_embodiment(embodiment, morphology)
    start = TwinParams.from_file(params) if params is not None else None
    try:
        events = {str(p): scan_log(p).events for p in logs}
        res = identify(events, embodiment=e, base=base, fit=names, start=start, segment_s=segment,
                       max_seconds=max_seconds or None, max_nfev=max_nfev,
                       progress=None if json_out else (lambda m: console.print(m)))
    except (NoTrajectory, NotALogError) as exc:
        raise UserError(str(exc)) from None
    write_params(out, res)
    summary = {"params_file": str(out), "params": res["params"].as_dict(), "start": res["start"].as_dict(),
               "error_before": res["error_before"], "error_after": res["error_after"],
               **{k: res[k] for k in ("not_identified", "fitted", "base", "segments", "evaluations", "wall_s")}}
    if json_out:
        print(json.dumps(summary))
        return
    p = summary["params"]
    console.print(f"joint-angle error rms {res['error_before']['rms_rad']:.5f} rad -> "
                  f"{res['error_after']['rms_rad']:.6f} rad (max {res['error_before']['max_rad']:.4f} -> "
                  f"{res['error_after']['max_rad']:.5f})")
    console.print(f"latency {p['latency_s'] * 1e3:.0f} ms; gain scale per joint {p['gain_scale']}")
    console.print(f"damping (abad, hip, knee) {p['damping']} N m s/rad; friction {p['friction']} N m; torque "
                  f"limit {p['torque_limit']} N m")
    if res["not_identified"]:
        console.print(f"[yellow]not excited by the log, kept at the start value:[/] {', '.join(res['not_identified'])}")
    console.print(f"{res['evaluations']} twin runs in {res['wall_s']:.1f} s -> {out}  (eat-deploy twin --params {out})")


@calibrate_app.command("excite")
def excite(
    log: Annotated[Path, typer.Option(help="LCM log to write.")],
    force: Force = False,
    simulate: Annotated[bool, typer.Option(help="Run the excitation on the twin in-process (no LCM) instead of a "
                                           "robot.")] = False,
    twin_params: Annotated[Path | None, typer.Option(help="--simulate: twin parameter file.")] = None,
    base: Annotated[str, typer.Option(help="--simulate: fixed (on a stand) or free.")] = "fixed",
    lcm_url: LcmUrl = None,
    on_stand: Annotated[bool, typer.Option("--on-stand", help="Confirm the robot hangs on its stand, feet clear "
                                           "(needed on LCM).")] = False,
    joint_offsets: Annotated[Path | None, typer.Option(
        help="Joint zero offsets from `eat-deploy calibrate joints`, as run uses them (default: "
        "runs/calibrate/joint_offsets.json in the working directory, else the bundled "
        "calibration/data/joint_offsets.json, else none).")] = None,
    wait_timeout: Annotated[float, typer.Option(
        help="Refuse to start if no fresh state arrives within this many seconds.")] = 5.0,
    rt_priority: RtPriority = DEFAULT_RT_PRIORITY,
    seed: Seed = DEFAULT_SEED,
    json_out: Json = False,
) -> None:
    """Send the identification excitation (3.25 s of random steps, free swing, damping) and log the response.

    On LCM it goes through run's safety layer (docs/calibration.md, "Twin identification"): exit 3 when
    refused (nothing sent), 4 (stale state) or 5 (tilt) on a trip, after damping, 130 on Ctrl-C or SIGTERM,
    after the soft stop.
    """
    from calibration.twin_id import excitation, simulate_log

    check_new_file(log, "LCM log", force)
    check_text(twin_params, "twin parameter file")
    check_text(joint_offsets, "joint offsets file")
    if base not in ("fixed", "free"):
        raise UserError("--base must be fixed or free")
    if wait_timeout <= 0:
        raise UserError("--wait-timeout must be positive")
    console = _console()
    cmds = excitation(seed)
    if simulate:
        from sim_twin.log_replay import make_twin
        from sim_twin.twin_params import load_twin_params

        kwargs = load_twin_params(twin_params) if twin_params else {}
        log.absolute().parent.mkdir(parents=True, exist_ok=True)
        n = simulate_log(log, make_twin(kwargs, None, base), cmds, settle_s=0.5)
        res = {"log": str(log), "simulated": True, "commands": len(cmds), "events": n,
               "seconds": round(cmds[-1][0] + 0.02, 3), "seed": seed}
        if not json_out:
            console.print(f"simulated excitation: {n} events -> {log}")
    else:
        if not on_stand:
            raise UserError("the excitation swings the legs hard and lets them drop: hang the robot on its stand "
                            "with the feet clear of the ground, then pass --on-stand")
        from calibration.joints import OffsetError, describe, load_offsets
        from eat_deploy.control.excite import excite_live
        from eat_deploy.lcm_url import open_lcm
        from eat_deploy.realtime import refused_priority_line, set_realtime_priority
        from sim_twin.lcm_net import PublisherWatch

        try:
            offsets = load_offsets(joint_offsets)
        except OffsetError as exc:
            raise UserError(f"refusing to start: {exc}", ExitCode.REFUSED) from None
        problem = set_realtime_priority(rt_priority)  # asked for and refused: stop before anything is opened
        if problem:
            raise UserError(f"{refused_priority_line(problem)}; or --rt-priority 0 for normal scheduling")
        lc, url = open_lcm(lcm_url)
        say = None if json_out else (lambda m: console.print(m, soft_wrap=True, markup=False))
        if not json_out:
            console.print(f"excitation on {url or 'the default LCM URL'}: {cmds[-1][0] + 0.02:.2f} s; "
                          + describe(offsets))
        res = excite_live(cmds, log, lc, joint_offsets=offsets if offsets.any() else None,
                          watch=PublisherWatch.open(url), wait_timeout=wait_timeout, say=say)
        res = {"simulated": False, "lcm_url": url, "seed": seed, **res}
        if res["exit_code"] == ExitCode.REFUSED:
            raise UserError(f"refusing to start: {res['stop_reason']}; nothing was sent", ExitCode.REFUSED)
        if not json_out:
            console.print(("done" if res["exit_code"] == ExitCode.OK else f"stopped: {res['stop_reason']}")
                          + f" ({res['commands']} of {len(cmds)} excitation commands sent); log {log}",
                          soft_wrap=True, markup=False)
    if json_out:
        print(json.dumps(res), flush=True)
    raise typer.Exit(res.get("exit_code", ExitCode.OK))


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    app.add_typer(calibrate_app, name="calibrate")
