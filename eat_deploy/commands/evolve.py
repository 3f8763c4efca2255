"""``eat-deploy evolve``: the morphology-evolution wizard (hardware or twin), ``evolve compare`` and ``evolve trial``.

Docs: docs/evolution.md.  The library is :mod:`eat_deploy.evolve`; heavy imports (skopt, mujoco,
matplotlib) happen inside the commands.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from eat_deploy.cli_common import Json
from eat_deploy.errors import UserError
from eat_deploy.evolve.trial import TrialSpec
from eat_deploy.exit_codes import ExitCode
from eat_deploy.paths import check_text, check_writable

TASK = TrialSpec()  #: the evolution task's defaults, one source (eat_deploy/evolve/trial.py)

StepHeight = Annotated[float, typer.Option(help="Step height (m).")]
StepDistance = Annotated[float, typer.Option(help="Trunk start to step edge (m).")]
MaxSeconds = Annotated[float, typer.Option(help="Episode limit (s).")]
Repeats = Annotated[int, typer.Option(help="Episodes per trial (start spread over one stride; mean).")]


def _console(stderr: bool):
    from rich.console import Console

    return Console(stderr=stderr, highlight=False, markup=False)


def evolve(
    ctx: typer.Context,
    session: Annotated[Path | None, typer.Option(help="Session directory (journal, optimiser, plot, report).")] = None,
    twin: Annotated[bool | None, typer.Option(
        "--twin/--hardware", help="Trials in the twin (measured here) or on the robot (the operator types the result). "
        "Default on a new session: hardware.")] = None,
    auto: Annotated[bool, typer.Option(help="Twin only: take every suggestion without asking (unattended).")] = False,
    policy: Annotated[str | None, typer.Option(
        help="Policy name or path (twin: default eat, else ppo-single; hardware: passed to eat-deploy run).")] = None,
    iterations: Annotated[int | None, typer.Option(help="Trial budget (default 20; may be raised on resume).")] = None,
    seed: Annotated[int | None, typer.Option(help="Optimiser seed (default 0).")] = None,
    initial_points: Annotated[int | None, typer.Option(help="Random trials before the GP (default 5).")] = None,
    catalogue: Annotated[Path | None, typer.Option(
        help="Parts catalogue (default calibration/data/parts_catalogue.json).")] = None,
    step_height: Annotated[float | None, typer.Option(help="Twin: step height (m) (default 0.13).")] = None,
    step_distance: Annotated[float | None, typer.Option(
        help="Twin: trunk start to step edge (m) (default 0.5).")] = None,
    max_seconds: Annotated[float | None, typer.Option(
        help="Twin: episode limit (s) (default 12; shorter is a test shortcut).")] = None,
    repeats: Annotated[int | None, typer.Option(
        help="Twin: episodes per trial, start spread over one stride; score = their mean (default 3).")] = None,
    stop_at_cap: Annotated[bool | None, typer.Option(
        "--stop-at-cap/--full-budget",
        help="End as soon as a trial walks through (default on hardware), or run every trial of the budget "
        "(default in the twin).")] = None,
    launch_run: Annotated[bool, typer.Option(
        help="Hardware: offer to start eat-deploy run for each build (with --allow-extrapolation: every shape in "
        "the catalogue's search box runs).")] = False,
    run_seconds: Annotated[float | None, typer.Option(help="Hardware: --seconds for eat-deploy run.")] = None,
    status: Annotated[bool, typer.Option("--status", help="Print the session's trials and best; changes nothing.")]
    = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print the session's status as one JSON object.")] = False,
) -> None:
    """Bayesian optimisation of the body (tibia tubes, torso spacers) with the policy fixed."""
    from eat_deploy.evolve.resume import is_twin_session, open_session
    from eat_deploy.evolve.runners import check_fingerprint, hardware_launcher, twin_runner
    from eat_deploy.evolve.trial import training_range

    if ctx.invoked_subcommand is not None:
        return
    if session is None:
        raise UserError("give the session directory: --session DIR (a new one starts, an existing one resumes)")
    if status:
        return _print_status(session, json_out)
    check_writable(session, "evolution session", folder=True)
    check_text(catalogue, "parts catalogue")
    if auto and twin is not True and not is_twin_session(session):
        raise UserError("--auto needs --twin (on hardware the operator builds every trial)")
    from eat_deploy.evolve.wizard import Wizard

    s = open_session(session, twin=twin, policy=policy, seed=seed, iterations=iterations,
                     initial_points=initial_points, catalogue=catalogue, step_height=step_height,
                     step_distance=step_distance, max_seconds=max_seconds, stop_at_cap=stop_at_cap,
                     repeats=repeats)
    if auto and s.config.mode != "twin":
        raise UserError("--auto needs a twin session")
    console = _console(stderr=json_out)
    in_twin = s.config.mode == "twin"
    runner = twin_runner(s.config.controller, s.config.trial) if in_twin else None
    extra = {"policy": check_fingerprint(s, console)} if in_twin else {}
    launcher = hardware_launcher(run_seconds) if (launch_run and not in_twin) else None
    outcome = Wizard(s, console, twin_runner=runner, auto=auto, hardware_launcher=launcher,
                     trial_extra=extra, training_range=training_range(s.config.controller)).run()
    if json_out:
        print(json.dumps(s.status()))
    if outcome == "quit":
        raise typer.Exit(ExitCode.OK)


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
    policy: Annotated[list[str], typer.Option(help="Policy name or path; repeat for each.")],
    out: Annotated[Path, typer.Option(help="Directory for one session per policy and seed, and the plot.")],
    iterations: Annotated[int, typer.Option(help="Trials per session.")] = 20,
    seeds: Annotated[str, typer.Option(help="Optimiser seeds, comma-separated.")] = "0",
    initial_points: Annotated[int, typer.Option(help="Random trials before the GP.")] = 5,
    step_height: StepHeight = TASK.step_height,
    step_distance: StepDistance = TASK.start_before_edge_m,
    max_seconds: MaxSeconds = TASK.max_seconds,
    repeats: Repeats = TASK.repeats,
    catalogue: Annotated[Path | None, typer.Option(help="Parts catalogue.")] = None,
    results_md: Annotated[Path | None, typer.Option(
        help="Also write the 'Evolution' section of this markdown file (only between its markers).")] = None,
    plot: Annotated[Path | None, typer.Option(help="Where the curves PNG goes (default OUT/compare.png).")] = None,
    json_out: Json = False,
) -> None:
    """The same optimiser with several policies (twin, unattended): one curve per policy."""
    from eat_deploy.control.setup import check_policy_files
    from eat_deploy.evolve.compare import run_compare, write_compare

    try:
        seed_list = [int(v) for v in seeds.split(",") if v.strip()]
    except ValueError:
        raise UserError(f"--seeds must be integers separated by commas, got {seeds!r}") from None
    if not seed_list:
        raise UserError("--seeds is empty")
    check_writable(out, "comparison", folder=True)
    if plot is not None:
        check_writable(plot, "plot")
    if results_md is not None:
        check_writable(results_md, "results file")
        check_text(results_md if results_md.exists() else None, "results file")
    check_text(catalogue, "parts catalogue")
    for name in policy:
        check_policy_files(name)  # a missing or unreadable policy is an error before anything runs
    console = _console(stderr=True)
    summary = run_compare(policy, out, seeds=seed_list, iterations=iterations, initial_points=initial_points,
                          step_height=step_height, step_distance=step_distance, max_seconds=max_seconds,
                          repeats=repeats, catalogue=catalogue, console=console)
    md = write_compare(summary, out, plot, results_md)
    if json_out:
        print(json.dumps(summary))
    else:
        console.print(md)


def trial(
    policy: Annotated[str | None, typer.Option(help="Policy name or path (default eat, else ppo-single).")] = None,
    embodiment: Annotated[str | None, typer.Option(
        help="Bodies: 'T,F,H', 'T,F,H;T,F,H' or a named grid (paper27, paper80, ld8); default: the policy's own "
        "shape, else the stock Mini Cheetah if inside its range, else the paper's stock shape.")] = None,
    random_bodies: Annotated[int | None, typer.Option(
        "--random", help="Instead of --embodiment: this many distinct buildable bodies of the catalogue's search "
        "box, drawn uniformly (--seed), with the stock shape first.")] = None,
    seed: Annotated[int, typer.Option(help="Seed of --random.")] = 0,
    catalogue: Annotated[Path | None, typer.Option(help="Parts catalogue of --random.")] = None,
    step_height: Annotated[str, typer.Option(help="Step heights (m), comma-separated.")] = f"{TASK.step_height:g}",
    step_distance: StepDistance = TASK.start_before_edge_m,
    max_seconds: MaxSeconds = TASK.max_seconds,
    repeats: Repeats = TASK.repeats,
    json_out: Annotated[bool, typer.Option("--json", help="One JSON object per trial, one per line, then one "
                                           "with the key 'summary'.")] = False,
) -> None:
    """Twin trials outside a session: each body at each step height (e.g. where does the stock shape fail?)."""
    from eat_deploy.control.setup import default_embodiment, default_policy_name, resolve_policy
    from eat_deploy.evolve.report import cap_summary
    from eat_deploy.evolve.trial import TrialSpec, run_twin_trial

    try:
        heights = [float(v) for v in step_height.split(",") if v.strip()]
    except ValueError:
        raise UserError(f"--step-height must be numbers in m separated by commas, got {step_height!r}") from None
    try:
        specs = [TrialSpec(step_height=h, start_before_edge_m=step_distance, max_seconds=max_seconds,
                           repeats=repeats) for h in heights]
    except ValueError as exc:
        raise UserError(str(exc)) from None
    name = policy or default_policy_name(walking_only=True)
    pol = resolve_policy(name)
    bodies = _trial_bodies(embodiment, random_bodies, seed, catalogue) or [default_embodiment(pol)]
    console = _console(stderr=False)
    rows = []
    for e in bodies:
        for spec in specs:
            out = run_twin_trial(pol, e, spec)
            row = {"policy": name, "embodiment": e.to_list(), "step_height": spec.step_height, **out.to_dict()}
            rows.append(row)
            if json_out:
                print(json.dumps(row), flush=True)
            else:
                res = (f"{out.result_m:.2f} m" + (" (walked through)" if out.walked_through else "")
                       + (", fell" if out.fell else "")) if out.status == "done" else f"failed: {out.reason}"
                console.print(f"{e}  step {spec.step_height * 100:g} cm: {res}")
    summary = cap_summary(rows, first_is_stock=random_bodies is not None)
    if json_out:
        print(json.dumps({"summary": summary}))
    elif len(bodies) > 1:
        for s in summary:
            console.print(f"step {s['step_height'] * 100:g} cm: {s['walked_through']} of {s['bodies']} bodies "
                          f"walk through ({s['fraction']:.0%}), mean {s['mean_m']:.2f} m"
                          + (f"; stock shape {s['stock_m']:.2f} m" if "stock_m" in s else ""))


def _trial_bodies(embodiment: str | None, random_bodies: int | None, seed: int, catalogue: Path | None) -> list:
    """The bodies of ``evolve trial``: a grid, or the stock shape and N random buildable bodies."""
    from sim_twin.embodiment import STOCK, EmbodimentError, parse_grid

    if embodiment is not None and random_bodies is not None:
        raise UserError("give --embodiment or --random, not both")
    if random_bodies is None:
        try:
            return parse_grid(embodiment) if embodiment is not None else []
        except EmbodimentError as exc:
            raise UserError(str(exc)) from None
    from calibration.parts import CatalogueError, load_catalogue
    from eat_deploy.evolve.optimizer import SearchSpace

    try:
        return [STOCK] + [b.embodiment for b in SearchSpace(load_catalogue(catalogue)).sample(random_bodies, seed)]
    except CatalogueError as exc:
        raise UserError(str(exc)) from None


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    evolve_app = typer.Typer(help="Morphology evolution: BO over the parts catalogue with the policy fixed "
                                  "(docs/evolution.md).", invoke_without_command=True, no_args_is_help=False)
    evolve_app.callback()(evolve)
    evolve_app.command("compare")(compare)
    evolve_app.command("trial")(trial)
    app.add_typer(evolve_app, name="evolve")


__all__ = ["register"]
