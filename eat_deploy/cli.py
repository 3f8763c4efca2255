"""The ``eat-deploy`` command line (typer + rich).

Each area registers its commands from its own module in ``eat_deploy.commands``; heavy
imports (torch, mujoco) happen inside the commands so ``eat-deploy --help`` stays fast.
"""

from __future__ import annotations

import importlib
import sys

import typer
from rich.console import Console

from eat_deploy.errors import UserError

app = typer.Typer(
    name="eat-deploy",
    help="EAT on the MIT Mini Cheetah: twin, controller, learning pipeline, evolution, replay.",
    no_args_is_help=True,
    pretty_exceptions_show_locals=False,
    add_completion=False,
)
bench_app = typer.Typer(help="Benchmarks that print one JSON object.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")

#: modules with a ``register(app, bench_app)`` function, one per area
COMMAND_MODULES = [
    "eat_deploy.commands.twin",
    "eat_deploy.commands.experts",
    "eat_deploy.commands.collect",
    "eat_deploy.commands.run",
    "eat_deploy.commands.demo",
    "eat_deploy.commands.evolve",
    "eat_deploy.commands.learning",
    "eat_deploy.commands.replay", "eat_deploy.commands.calibrate",
]

for _name in COMMAND_MODULES:
    importlib.import_module(_name).register(app, bench_app)


def main() -> None:
    """Console-script entry point: user mistakes become one red line and an exit code."""
    err = Console(stderr=True, highlight=False)
    try:
        app()
    except UserError as exc:
        err.print(f"[bold red]error:[/] {exc}")
        sys.exit(exc.exit_code)
    except ValueError as exc:  # validated-type errors (Embodiment, Terrain, ...) are user input
        err.print(f"[bold red]error:[/] {exc}")
        sys.exit(2)
    except KeyboardInterrupt:
        err.print("interrupted")
        sys.exit(130)


if __name__ == "__main__":
    main()
