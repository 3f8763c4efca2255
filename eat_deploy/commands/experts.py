"""``eat-deploy experts train|check|gait`` and ``eat-deploy bench env``: options and output.

The pipeline is the library's :mod:`eat_deploy.learning.experts` (docs/experts.md): PPO per shape
with rsl-rl's runner, the grid with its warm starts, the registry and the gate.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import typer

from eat_deploy.cli_common import DEFAULT_THREADS, Command, EmbodimentText, Json, Threads, parse_command, resumable
from eat_deploy.errors import UserError
from eat_deploy.learning.experts.gate import CHECK_SEED, GATE_EPISODES, GATE_SEED
from eat_deploy.learning.experts.registry import EXPERTS_DIR, load_manifest
from eat_deploy.learning.experts.settings import DEFAULT_TASK, TASK_MAX_STEPS
from eat_deploy.paths import EXPERTS_REGISTRY, EXPERTS_RUNS, check_writable
from eat_deploy.resume import resume_command


def _print_check_table(res: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"experts: {res['passed']}/{res['total']} pass")
    if res["experts"] and res["experts"][0].get("task") in ("v2", "v3"):
        for c in ("shape", "distance m", "falls clean/noisy", "apex cm", "stance", "vx err", "yaw err", "drift",
                  "pass"):
            t.add_column(c)
        for m in res["experts"]:
            t.add_row(str(m["shape"]), f"{m['distance_m']:.2f}",
                      f"{m['fall_rate_clean']:.2f}/{m['fall_rate_noisy']:.2f}",
                      f"{m['swing_apex_median_m'] * 100:.1f}", " ".join(f"{d:.2f}" for d in m["stance_fraction"]),
                      f"{m['vx_tracking_error_mps']:.3f}", f"{m['yaw_tracking_error_radps']:.3f}",
                      f"{m['stand_drift_mps']:.3f}", "yes" if m["pass"] else "[red]no[/]")
        Console().print(t)
        return
    for c in ("shape", "distance m", "falls", "duty", "drift deg", "pass"):
        t.add_column(c)
    for m in res["experts"]:
        t.add_row(str(m["shape"]), f"{m['distance_m']:.2f}", f"{m['fall_rate']:.2f}",
                  " ".join(f"{d:.2f}" for d in m["duty"]), f"{m['heading_drift_deg']:.1f}",
                  "yes" if m["pass"] else "[red]no[/]")
    Console().print(t)


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    experts_app = typer.Typer(help="Per-embodiment PPO experts.", no_args_is_help=True)
    app.add_typer(experts_app, name="experts")

    @experts_app.command("train")
    def train(
        grid: str = typer.Option("paper27", help="paper27, paper80, ld8 or 'T,F,H;T,F,H'"),
        shape: list[str] = typer.Option(None, "--shape", help="train only these shapes T,F,H (repeatable)"),
        workers: int = typer.Option(2, help="parallel single-threaded trainings"),
        resume: bool = typer.Option(False, help="continue from manifest.json and run checkpoints"),
        ray: str = typer.Option(None, "--ray", help="Ray cluster address: run the jobs there"),
        out: Path = typer.Option(EXPERTS_REGISTRY, help="expert registry folder to write (manifest.json and one "
                                 "folder per expert)"),
        runs: Path = typer.Option(EXPERTS_RUNS, help="checkpoints and logs"),
        single_out: Path = typer.Option(None, "--single-out", help="also copy the stock shape's expert here (as "
                                        "the bundled ppo-single policy)"),
        task: str = typer.Option(DEFAULT_TASK, help="training task: v1 (the bundled experts': forward command, "
                                 "45-D), v2 (velocity commands, no linear velocity, 45-D, gait terms, transfer "
                                 "randomisation) or v3 (v2's task on the own velocity estimate, 48-D, privileged "
                                 "critic)"),
        max_steps: int = typer.Option(None, help="step cap per warm-started expert (default: the task's, "
                                      + ", ".join(f"{k} {v[1]:,}" for k, v in TASK_MAX_STEPS.items()) + ")"),
        root_max_steps: int = typer.Option(None, help="step cap per seed of the from-scratch root (default: the "
                                           "task's, " + ", ".join(f"{k} {v[0]:,}" for k, v in TASK_MAX_STEPS.items())
                                           + ")"),
        max_minutes: float = typer.Option(None, help="stop every training job after this many minutes of its "
                                          "wall-clock (checkpointed and exported as at the step cap)"),
        overwrite: bool = typer.Option(False, help="start over although OUT already holds experts"),
        retry_failed: bool = typer.Option(False, help="with --resume: one more try for experts that failed "
                                          "the gate, from another parent"),
        refine: list[str] = typer.Option(None, "--refine", help="with --resume: continue this finished expert "
                                         "(T,F,H) until it passes with a 5% distance margin (repeatable)"),
        retry: list[str] = typer.Option(None, "--retry", help="with --resume: train this shape (T,F,H) again "
                                        "from another parent; the better of the two is kept (repeatable)"),
        init_policy: str = typer.Option(None, "--init-policy", help="start the root's actor from this exported "
                                        "expert (a bundled name or folder) of the task's layout, e.g. "
                                        "expert-v2-trial for task v3; the critic starts fresh"),
        as_json: Json = False,
    ) -> None:
        """Train one expert per shape (root from scratch, the rest warm-started), gated."""
        from rich.console import Console

        from eat_deploy.learning.experts.grid import summary, train_grid
        from sim_twin.embodiment import Embodiment, parse_grid

        for path, what in ((out, "expert registry"), (runs, "checkpoints folder"), (single_out, "stock expert")):
            if path is not None:
                check_writable(path, what, folder=True)
        held = len(load_manifest(out)["experts"])
        if not resume and not overwrite and held:
            raise UserError(f"{out} already holds {held} experts: --resume continues, --overwrite starts over")
        shapes = [Embodiment.parse(s) for s in shape] if shape else parse_grid(grid)
        if workers < 1:
            raise UserError("--workers must be >= 1")
        if task not in TASK_MAX_STEPS:
            raise UserError(f"--task {task}: known tasks are {', '.join(TASK_MAX_STEPS)}")
        console = Console(stderr=True)  # progress on stderr: stdout carries the result alone

        def progress(st: dict) -> None:
            console.print(f"[{st['updated']}] {st['finished']}/{st['total']} finished, "
                          f"{st['passed']} passed, running {', '.join(st['running']) or '-'} "
                          f"({st['wall_s']:.0f} s) {st['note']}", markup=False, highlight=False)

        t0 = time.time()
        with resumable(f"resume with {resume_command(add=('--resume',), drop=('--overwrite',))}"):
            man = train_grid(shapes, out, runs, workers, resume, ray,
                             {"child_max_steps": max_steps, "root_max_steps": root_max_steps, "task": task,
                              "max_wall_s": max_minutes * 60 if max_minutes else None, "init_policy": init_policy},
                             grid_name=grid if not shape else "custom", progress=progress, single_dir=single_out,
                             retry_failed=retry_failed, refine=[Embodiment.parse(r) for r in refine or []],
                             retry_shapes=[Embodiment.parse(r) for r in retry or []])
        res = summary(man, out, runs, single_out, time.time() - t0)
        if as_json:
            print(json.dumps(res))
            return
        print(f"{res['passed']}/{res['experts']} experts pass the gate ({res['wall_s']:.0f} s wall-clock); "
              f"registry {res['registry']}, checkpoints and logs {res['runs']}"
              + (f", stock expert {res['single_out']}" if res["single_out"] else ""))

    @experts_app.command("card")
    def card(
        experts: Path = typer.Option(EXPERTS_DIR, help="expert registry folder"),
    ) -> None:
        """Write each expert's model card (card.md beside its config.json: observation, training, gate)."""
        from eat_deploy.learning.experts.card import write_cards

        paths = write_cards(experts)
        if not paths:
            raise UserError(f"no experts in {experts}")
        print(f"{len(paths)} cards written in {experts}")

    @experts_app.command("status")
    def status(
        runs: Path = typer.Option(EXPERTS_RUNS, help="the campaign's checkpoints and logs (experts train --runs)"),
        workers: int = typer.Option(2, help="the campaign's --workers (for the ETA)"),
        as_json: Json = False,
    ) -> None:
        """Where a training campaign stands: done, running (steps, rate), left, and an ETA; read-only."""
        from eat_deploy.learning.experts.progress import campaign

        try:
            res = campaign(runs, workers)
        except FileNotFoundError:
            raise UserError(f"no campaign in {runs}: no status.json (eat-deploy experts train starts one)") from None
        except (ValueError, KeyError) as exc:
            raise UserError(f"{runs / 'status.json'} is not a campaign status: {exc}") from None
        if as_json:
            print(json.dumps(res))
            return
        eta = "unknown until a warm-started expert finishes" if res["eta_s"] is None else \
            f"{res['eta_s'] / 60:.0f} min at {workers} workers (mean {res['mean_expert_wall_s']:.0f} s an expert)"
        print(f"{res['finished']}/{res['total']} finished ({res['passed']} pass"
              + (f", failed: {', '.join(res['failed'])}" if res["failed"] else "") + f"), {res['left']} left; "
              f"status {res['updated']} ({res['note'] or '-'}); ETA {eta}")
        for r in res["running"]:
            rate = f"{r['steps_per_s']:.0f} steps/s" if r["steps_per_s"] else "no iteration logged yet"
            print(f"  running {r['name']}: {r['steps'] or 0:,} steps, {rate}, log written {r['log_age_s']} s ago")

    @experts_app.command("check")
    def check(
        experts: Path = typer.Option(EXPERTS_DIR, help="expert registry folder"),
        episodes: int = typer.Option(GATE_EPISODES, help="20 s episodes per expert"),
        seed: int = typer.Option(CHECK_SEED, help=f"episode seed (training's stopping gate uses {GATE_SEED}, so "
                                 "the check is an independent test)"),
        threads: Threads = DEFAULT_THREADS,
        as_json: Json = False,
        markdown: bool = typer.Option(False, "--markdown", help="print the docs/experts.md table"),
    ) -> None:
        """Quality gate: every expert on its own shape, 20 s deterministic episodes."""
        from eat_deploy.learning.experts.gate import check_experts, markdown_table

        res = check_experts(experts, episodes, nthread=threads, seed=seed)
        if as_json:
            print(json.dumps(res))
        elif markdown:
            print(markdown_table(res, load_manifest(Path(experts))))
        else:
            _print_check_table(res)

    @experts_app.command("gait")
    def gait(
        policy: str = typer.Option(..., help="policy name or path (an expert folder)"),
        embodiment: EmbodimentText = None,
        command: Command = None,
        seconds: float = typer.Option(2.0, help="seconds in the diagram (after 1 s of settling)"),
        out: Path = typer.Option(..., help="PNG file to write"),
        as_json: Json = False,
    ) -> None:
        """Gait diagram: foot height and contact of each foot over SECONDS, as a PNG."""
        from eat_deploy.control.setup import check_command_fits, resolve_embodiment, resolve_policy
        from eat_deploy.learning.experts.gait import gait_diagram
        from sim_twin.policy_io import FORWARD_COMMAND

        check_writable(out, "gait diagram")
        fixed = parse_command(command)
        if seconds <= 0:
            raise UserError("--seconds must be positive")
        pol = resolve_policy(policy)
        check_command_fits(pol, fixed)
        res = gait_diagram(pol, resolve_embodiment(embodiment, None, pol), out, fixed or FORWARD_COMMAND, seconds)
        if as_json:
            print(json.dumps(res))
        else:
            print(f"wrote {out}: swing apex median {res['swing_apex_median_m'] * 100:.1f} cm, stance "
                  + " ".join(f"{f} {v:.2f}" for f, v in zip(res["rows"], res["stance_fraction"], strict=True))
                  + (" (fell)" if res["fell"] else ""))

    @bench_app.command("env")
    def bench_env(
        num_envs: int = typer.Option(256),
        steps: int = typer.Option(200),
        threads: Threads = DEFAULT_THREADS,
        task: str = typer.Option("v3", help="the task whose env is timed: v3 (the campaign's: native PD, the own "
                                 "velocity estimate, transfer randomisation; also timed on ground truth), v2 or v1 "
                                 "(the bundled experts')"),
        as_json: Json = False,
    ) -> None:
        """Policy steps/s of the training env (random actions) against raw mj_step on the same physics."""
        from eat_deploy.learning.bench_env import bench_env_numbers

        if task not in TASK_MAX_STEPS:
            raise UserError(f"--task {task}: known tasks are {', '.join(TASK_MAX_STEPS)}")
        res = bench_env_numbers(num_envs, steps, threads, task=task)
        print(json.dumps(res) if as_json else json.dumps(res, indent=2))
