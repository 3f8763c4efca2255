"""``eat-deploy evolve``: the morphology-evolution wizard (hardware or twin) and ``evolve compare``.

Docs: docs/evolution.md.  Heavy imports (skopt, mujoco, matplotlib) happen inside the commands.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from eat_deploy.errors import UserError

#: bundled controllers tried, in order, when a twin session gets no --controller
DEFAULT_CONTROLLERS = ("eat", "ppo-single")
#: marker tag of the block `evolve compare --results-md` owns (inside the Evolution section when there is one)
COMPARE_TAG = "evolution-compare"


def _console(stderr: bool):
    from rich.console import Console

    return Console(stderr=stderr, highlight=False, markup=False)


def _default_controller() -> str:
    from eat_deploy.policy.base import bundled_names

    bundled = bundled_names()
    for name in DEFAULT_CONTROLLERS:
        if name in bundled:
            return name
    raise UserError(f"no walking controller is bundled yet (looked for {', '.join(DEFAULT_CONTROLLERS)}); "
                    "pass --controller NAME|PATH")


def policy_fingerprint(controller: str) -> str:
    """First 12 hex digits of the SHA-256 of the checkpoint's files (to notice a retrained policy)."""
    import hashlib

    from eat_deploy.policy.base import resolve

    h = hashlib.sha256()
    for f in sorted(p for p in resolve(controller).iterdir() if p.is_file()):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:12]


def _twin_runner(controller: str, trial: dict):
    from eat_deploy.evolve.trial import TrialSpec, run_twin_trial
    from eat_deploy.policy.base import load_policy

    policy = load_policy(controller)
    spec = TrialSpec(**trial)
    return lambda build: run_twin_trial(policy, build.embodiment, spec)


def _check_policy(session, console) -> str:
    """The controller's fingerprint; warns when the session's earlier trials used other weights."""
    fp = policy_fingerprint(session.config.controller)
    seen = {t.extra.get("policy") for t in session.trials if t.extra.get("policy")}
    if seen and seen != {fp}:
        console.print(f"warning: {session.config.controller} has changed since earlier trials of this session "
                      f"(weights {', '.join(sorted(seen))} -> {fp}); results are not comparable")
    return fp


def _hardware_launcher(run_seconds: float | None):
    from eat_deploy.evolve.trial import hardware_run_command, launch_hardware_run
    from eat_deploy.evolve.wizard import write_trial_files

    def launch(session, build, index):
        morph, log = write_trial_files(session, build, index)
        cmd = hardware_run_command(morph, log, session.config.controller, run_seconds)
        code, summary = launch_hardware_run(cmd)
        info = dict(summary or {})
        info.setdefault("exit_code", code)
        info["log"] = str(log)
        info["morphology"] = str(morph)
        return info

    return launch


def open_session(session_dir: Path, *, twin: bool | None, controller: str | None, seed: int | None,
                 iterations: int | None, initial_points: int | None, catalogue: Path | None,
                 step_height: float | None, start_distance: float | None, max_seconds: float | None,
                 stop_at_cap: bool | None = None, repeats: int | None = None):
    """Resume the session in ``session_dir`` (explicit options must match) or start one."""
    from eat_deploy.evolve.journal import JOURNAL_NAME, read_events
    from eat_deploy.evolve.session import Session, SessionConfig
    from eat_deploy.evolve.trial import TrialSpec

    trial_given = {"step_height": step_height, "start_before_edge_m": start_distance, "max_seconds": max_seconds,
                   "repeats": repeats}
    trial_given = {k: v for k, v in trial_given.items() if v is not None}
    if read_events(session_dir / JOURNAL_NAME):
        expect = {"mode": None if twin is None else ("twin" if twin else "hardware"), "controller": controller,
                  "seed": seed, "n_initial_points": initial_points}
        expect = {k: v for k, v in expect.items() if v is not None}
        expect.update({f"trial.{k}": v for k, v in trial_given.items()})
        return Session(session_dir, iterations=iterations, catalogue_path=catalogue, expect=expect,
                       stop_at_cap=stop_at_cap, lock=True)
    mode = "twin" if twin else "hardware"
    if mode == "twin" and controller is None:
        controller = _default_controller()
    try:
        spec = TrialSpec(seed=seed or 0, **trial_given)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    trial = spec.to_dict() if mode == "twin" else {k: v for k, v in spec.to_dict().items()
                                                   if k in ("step_height", "cap_m")}
    cfg = SessionConfig(mode=mode, controller=controller, seed=seed or 0,
                        iterations=iterations or 20, n_initial_points=initial_points or 5, trial=trial,
                        cap_m=spec.cap_m, stop_at_cap=stop_at_cap)
    return Session(session_dir, cfg, catalogue_path=catalogue, lock=True)


def evolve(
    ctx: typer.Context,
    session: Annotated[Path | None, typer.Option(help="Session directory (journal, optimiser, plot, report).")] = None,
    twin: Annotated[bool | None, typer.Option(
        "--twin/--hardware", help="Trials in the twin (measured here) or on the robot (the operator types the result). "
        "Default on a new session: hardware.")] = None,
    auto: Annotated[bool, typer.Option(help="Twin only: take every suggestion without asking (unattended).")] = False,
    controller: Annotated[str | None, typer.Option(
        help="Policy name or path (twin: default eat, else ppo-single; hardware: passed to eat-deploy run).")] = None,
    iterations: Annotated[int | None, typer.Option(help="Trial budget (default 20; may be raised on resume).")] = None,
    seed: Annotated[int | None, typer.Option(help="Optimiser seed (default 0).")] = None,
    initial_points: Annotated[int | None, typer.Option(help="Random trials before the GP (default 5).")] = None,
    catalogue: Annotated[Path | None, typer.Option(
        help="Parts catalogue (default calibration/data/parts_catalogue.json).")] = None,
    step_height: Annotated[float | None, typer.Option(help="Twin: step height in m (default 0.10).")] = None,
    start_distance: Annotated[float | None, typer.Option(
        help="Twin: trunk start to step edge in m (default 0.5).")] = None,
    max_seconds: Annotated[float | None, typer.Option(
        help="Twin: episode limit in s (default 12; shorter is a test shortcut).")] = None,
    repeats: Annotated[int | None, typer.Option(
        help="Twin: episodes per trial, start spread over one stride; score = their mean (default 1).")] = None,
    stop_at_cap: Annotated[bool | None, typer.Option(
        "--stop-at-cap/--full-budget",
        help="End as soon as a trial walks through (default on hardware), or run every trial of the budget "
        "(default in the twin).")] = None,
    launch_run: Annotated[bool, typer.Option(help="Hardware: offer to start eat-deploy run for each build.")] = False,
    run_seconds: Annotated[float | None, typer.Option(help="Hardware: --seconds for eat-deploy run.")] = None,
    status: Annotated[bool, typer.Option("--status", help="Print the session's trials and best; changes nothing.")]
    = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print the status as one JSON object.")] = False,
) -> None:
    """Bayesian optimisation of the body (tibia tubes, torso spacers) with the policy fixed."""
    if ctx.invoked_subcommand is not None:
        return
    if session is None:
        raise UserError("give the session directory: --session DIR (a new one starts, an existing one resumes)")
    if status:
        return _print_status(session, json_out)
    if auto and twin is not True:
        from eat_deploy.evolve.journal import JOURNAL_NAME, read_events

        ev = read_events(session / JOURNAL_NAME)
        if not (ev and ev[0].get("config", {}).get("mode") == "twin"):
            raise UserError("--auto needs --twin (on hardware the operator builds every trial)")
    from eat_deploy.evolve.wizard import Wizard

    s = open_session(session, twin=twin, controller=controller, seed=seed, iterations=iterations,
                     initial_points=initial_points, catalogue=catalogue, step_height=step_height,
                     start_distance=start_distance, max_seconds=max_seconds, stop_at_cap=stop_at_cap,
                     repeats=repeats)
    if auto and s.config.mode != "twin":
        raise UserError("--auto needs a twin session")
    console = _console(stderr=json_out)
    runner = _twin_runner(s.config.controller, s.config.trial) if s.config.mode == "twin" else None
    extra = {"policy": _check_policy(s, console)} if s.config.mode == "twin" else {}
    launcher = _hardware_launcher(run_seconds) if (launch_run and s.config.mode == "hardware") else None
    outcome = Wizard(s, console, twin_runner=runner, auto=auto, hardware_launcher=launcher,
                     trial_extra=extra).run()
    if json_out:
        print(json.dumps(s.status()))
    if outcome == "quit":
        raise typer.Exit(0)


def _print_status(session: Path, json_out: bool) -> None:
    from eat_deploy.evolve import report
    from eat_deploy.evolve.session import Session

    s = Session(session, readonly=True)
    st = s.status()
    if json_out:
        print(json.dumps(st))
        return
    c = _console(stderr=False)
    c.print(report.trials_table(st))
    c.print(report.best_line(st))
    if st["pending"]:
        c.print(f"open: trial {st['pending']['index']} is built and waits for its result")


def compare(
    controller: Annotated[list[str], typer.Option(help="Controller (policy name or path); repeat for each.")],
    out: Annotated[Path, typer.Option(help="Directory for one session per controller and seed, and the plot.")],
    iterations: Annotated[int, typer.Option(help="Trials per session.")] = 20,
    seeds: Annotated[str, typer.Option(help="Optimiser seeds, comma-separated.")] = "0",
    initial_points: Annotated[int, typer.Option(help="Random trials before the GP.")] = 5,
    step_height: Annotated[float, typer.Option(help="Step height in m.")] = 0.10,
    start_distance: Annotated[float, typer.Option(help="Trunk start to step edge in m.")] = 0.5,
    max_seconds: Annotated[float, typer.Option(help="Episode limit in s.")] = 12.0,
    repeats: Annotated[int, typer.Option(help="Episodes per trial (start spread over one stride; mean).")] = 1,
    catalogue: Annotated[Path | None, typer.Option(help="Parts catalogue.")] = None,
    results_md: Annotated[Path | None, typer.Option(
        help="Also write the 'Evolution' section of this markdown file (only between its markers).")] = None,
    plot: Annotated[Path | None, typer.Option(help="Where the curves PNG goes (default OUT/compare.png).")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON summary object.")] = False,
) -> None:
    """The same optimiser with several controllers (twin, unattended): one curve per controller."""
    from eat_deploy.evolve import report
    from eat_deploy.evolve.wizard import Wizard
    from eat_deploy.policy.base import resolve

    try:
        seed_list = [int(v) for v in seeds.split(",") if v.strip()]
    except ValueError:
        raise UserError(f"--seeds must be integers separated by commas, got {seeds!r}") from None
    if not seed_list:
        raise UserError("--seeds is empty")
    for name in controller:
        resolve(name)  # a missing controller is an error before anything runs
    console = _console(stderr=True)
    summary: dict = {"iterations": iterations, "seeds": seed_list, "step_height": step_height, "repeats": repeats,
                     "start_distance": start_distance, "controllers": {}}
    curves: dict[str, list[list[float]]] = {}
    for name in controller:
        label = Path(name).name
        runs = []
        for sd in seed_list:
            d = out / label / f"seed{sd}"
            s = open_session(d, twin=True, controller=name, seed=sd, iterations=iterations,
                             initial_points=initial_points, catalogue=catalogue, step_height=step_height,
                             start_distance=start_distance, max_seconds=max_seconds, repeats=repeats)
            Wizard(s, console, twin_runner=_twin_runner(name, s.config.trial), auto=True, quiet=True,
                   trial_extra={"policy": _check_policy(s, console)}).run()
            st = s.status()
            runs.append({"seed": sd, "session": str(d), "best": st["best"], "curve": report.best_so_far(st),
                         "trials_to_cap": st["trials_to_cap"]})
        curves[label] = [r["curve"] for r in runs]
        summary["controllers"][label] = runs
    out.mkdir(parents=True, exist_ok=True)
    png = report.plot_compare(curves, plot or out / "compare.png",
                              title=f"Evolution on a {step_height * 100:g} cm step"
                              + (f" (mean of {repeats} episodes per trial)" if repeats > 1 else ""))
    md = compare_markdown(summary, png, results_md)
    (out / "compare.json").write_text(json.dumps(summary, indent=2) + "\n")
    (out / "compare.md").write_text(md)
    if results_md is not None:
        has_section = results_md.exists() and "<!-- evolution:begin" in results_md.read_text()
        update_results_section(results_md, md if has_section else "## Evolution\n\n" + md, tag=COMPARE_TAG)
    if json_out:
        print(json.dumps(summary))
    else:
        console.print(md)


def trial(
    controller: Annotated[str | None, typer.Option(help="Policy name or path (default eat, else ppo-single).")] = None,
    embodiment: Annotated[str, typer.Option(
        help="Bodies: 'T,F,H', 'T,F,H;T,F,H' or a named grid (paper27, paper80, ld8).")] = "0.30,0.20,0.20",
    step_height: Annotated[str, typer.Option(help="Step heights in m, comma-separated.")] = "0.10",
    start_distance: Annotated[float, typer.Option(help="Trunk start to step edge in m.")] = 0.5,
    max_seconds: Annotated[float, typer.Option(help="Episode limit in s.")] = 12.0,
    repeats: Annotated[int, typer.Option(help="Episodes per trial (start spread over one stride; mean).")] = 1,
    json_out: Annotated[bool, typer.Option("--json", help="One JSON object per trial, one per line.")] = False,
) -> None:
    """Twin trials outside a session: each body at each step height (e.g. where does the stock shape fail?)."""
    from eat_deploy.evolve.trial import TrialSpec, run_twin_trial
    from eat_deploy.policy.base import load_policy
    from sim_twin.embodiment import EmbodimentError, parse_grid

    try:
        bodies = parse_grid(embodiment)
    except EmbodimentError as exc:
        raise UserError(str(exc)) from None
    try:
        heights = [float(v) for v in step_height.split(",") if v.strip()]
    except ValueError:
        raise UserError(f"--step-height must be numbers in m separated by commas, got {step_height!r}") from None
    name = controller or _default_controller()
    policy = load_policy(name)
    console = _console(stderr=False)
    for e in bodies:
        for h in heights:
            try:
                spec = TrialSpec(step_height=h, start_before_edge_m=start_distance, max_seconds=max_seconds,
                                 repeats=repeats)
            except ValueError as exc:
                raise UserError(str(exc)) from None
            out = run_twin_trial(policy, e, spec)
            row = {"controller": name, "embodiment": e.to_list(), "step_height": h, **out.to_dict()}
            if json_out:
                print(json.dumps(row))
            else:
                res = (f"{out.result_m:.2f} m" + (" (walked through)" if out.walked_through else "")
                       + (", fell" if out.fell else "")) if out.status == "done" else f"failed: {out.reason}"
                console.print(f"{e}  step {h * 100:g} cm: {res}")


def compare_markdown(summary: dict, png: Path, results_md: Path | None) -> str:
    import os

    rel = os.path.relpath(png, results_md.parent) if results_md is not None else png.name
    lines = ["### Controllers under the same optimiser (`eat-deploy evolve compare`)", "",
             f"Twin rehearsal of the morphology evolution (`eat-deploy evolve compare`): step down "
             f"{summary['step_height'] * 100:g} cm, {summary['iterations']} trials per session, optimiser seeds "
             f"{', '.join(map(str, summary['seeds']))}; score = distance past the edge, capped at 1.5 m"
             + (f", mean of {summary['repeats']} episodes per trial" if summary.get("repeats", 1) > 1 else "")
             + " (docs/evolution.md).", "",
             "| controller | seed | best [m] | best embodiment (T, F, H) | trials to reach the cap |",
             "|---|---|---|---|---|"]
    for name, runs in summary["controllers"].items():
        for r in runs:
            b = r["best"]
            best = f"{b['result_m']:.2f}" if b else "-"
            emb = ", ".join(f"{v:.2f}" for v in b["embodiment"]) if b else "-"
            lines.append(f"| {name} | {r['seed']} | {best} | {emb} | {r['trials_to_cap'] or 'not reached'} |")
    lines += ["", f"![evolution curves]({rel})", ""]
    return "\n".join(lines)


def update_results_section(path: Path, section: str, tag: str = "evolution") -> None:
    """Write ``section`` between the ``tag`` markers in ``path``; nothing outside them changes.

    Without those markers, a ``evolution-compare`` block goes at the end of the Evolution section
    (before its end marker) when there is one, anything else is appended to the file.
    """
    import re

    text = path.read_text() if path.exists() else ""
    note = " (written by eat-deploy evolve compare --results-md)" if tag == COMPARE_TAG else ""
    block = f"<!-- {tag}:begin{note} -->\n{section.rstrip()}\n<!-- {tag}:end -->\n"
    found = re.search(rf"<!-- {re.escape(tag)}:begin[^>]*-->.*?<!-- {re.escape(tag)}:end -->\n?", text, re.S)
    outer = "<!-- evolution:end -->"
    if found:
        text = text[:found.start()] + block + text[found.end():]
    elif tag != "evolution" and outer in text:
        i = text.index(outer)
        text = text[:i] + "\n" + block + text[i:]
    else:
        text = text + ("\n" if text and not text.endswith("\n") else "") + ("\n" if text else "") + block
    path.write_text(text)


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    evolve_app = typer.Typer(help="Morphology evolution: BO over the parts catalogue with the policy fixed "
                                  "(docs/evolution.md).", invoke_without_command=True, no_args_is_help=False)
    evolve_app.callback()(evolve)
    evolve_app.command("compare")(compare)
    evolve_app.command("trial")(trial)
    app.add_typer(evolve_app, name="evolve")


__all__ = ["register"]
