"""``eat-deploy collect``: options and output of the expert dataset collection (:mod:`eat_deploy.learning.collect`)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from eat_deploy.cli_common import DEFAULT_SEED, DEFAULT_THREADS, Json, Seed, Threads, resumable
from eat_deploy.learning.collect import DEFAULT_TRAJECTORIES, collect
from eat_deploy.paths import check_writable
from eat_deploy.resume import resume_command


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    @app.command("collect")
    def collect_cmd(
        experts: Path = typer.Option(..., "--experts", help="expert registry folder (manifest.json)"),
        shapes: str = typer.Option("paper27", help="paper27, ld8 or 'T,F,H;T,F,H'"),
        trajectories: int = typer.Option(DEFAULT_TRAJECTORIES, help="trajectories per shape (paper: 1000)"),
        out: Path = typer.Option(..., "--out", help="output .h5 (resumed if it exists)"),
        seconds: float = typer.Option(20.0, help="trajectory length (s): 1000 steps at 50 Hz"),
        envs_per_shape: int = typer.Option(0, help="parallel envs per shape (0: auto)"),
        clean: bool = typer.Option(False, help="no domain randomisation and no observation noise"),
        overwrite: bool = typer.Option(False, help="start the file over instead of resuming"),
        seed: Seed = DEFAULT_SEED,
        threads: Threads = DEFAULT_THREADS,
        as_json: Json = False,
    ) -> None:
        """Roll out each expert on its shape and write observations/actions/... to HDF5."""
        from rich.console import Console
        from rich.progress import Progress

        check_writable(out, "dataset")
        again = resumable(f"resume with {resume_command(drop=('--overwrite',))}")  # the same file, appended to
        with again, Progress(console=Console(stderr=True)) as prog:  # stdout carries the result alone
            task = prog.add_task("collecting", total=None)

            def cb(done: int, total: int) -> None:
                prog.update(task, completed=done, total=total)

            res = collect(experts, shapes, trajectories, out, envs_per_shape=envs_per_shape, seconds=seconds,
                          seed=seed, clean=clean, overwrite=overwrite, nthread=threads, progress=cb)
        if as_json:
            print(json.dumps(res))
            return
        per = res["trajectories"]
        each = str(min(per)) if min(per) == max(per) else f"{min(per)}-{max(per)}"
        print(f"{res['out']}: {res['shapes']} shapes x {each} trajectories, "
              f"{res['stored_steps']:,} steps stored ({res['fallen_trajectories']} trajectories fell); "
              f"{res['env_steps_this_run']:,} env steps this run in {res['wall_s']} s "
              f"({res['env_steps_per_s']:,} steps/s)")
