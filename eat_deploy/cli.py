"""The ``eat-deploy`` command line (typer + rich).

Each area registers its commands from its own module in ``eat_deploy.commands``; heavy
imports (torch, mujoco) happen inside the commands, so the CLI starts fast on the base (robot)
install, and a command whose extra is missing says in one line which to install (``eat_deploy.extras``).
"""

from __future__ import annotations

import importlib
import sys
from importlib import metadata

import typer
from rich.console import Console
from rich.markup import escape

from eat_deploy.errors import UserError
from eat_deploy.exit_codes import ExitCode
from eat_deploy.extras import missing_extra_message, missing_optional
from eat_deploy.streams import dropping_std_streams

app = typer.Typer(
    name="eat-deploy",
    help="EAT on the MIT Mini Cheetah: twin, controller, learning pipeline, evolution, replay.",
    no_args_is_help=True,
    pretty_exceptions_show_locals=False,
    add_completion=False,
)
bench_app = typer.Typer(help="Benchmarks that print one JSON object.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")


def version_string() -> str:
    """``eat-deploy X.Y.Z``: the installed distribution's version (the package's own when run from source)."""
    try:
        return f"eat-deploy {metadata.version('eat-deploy')}"
    except metadata.PackageNotFoundError:
        from eat_deploy import __version__

        return f"eat-deploy {__version__}"


def _print_version(value: bool) -> None:
    if value:
        print(version_string())
        raise typer.Exit(ExitCode.OK)


@app.callback()
def _options(
    version: bool = typer.Option(False, "--version", is_eager=True, callback=_print_version,
                                 help="Print the version and exit."),
) -> None:
    pass


#: modules with a ``register(app, bench_app)`` function, one per area
COMMAND_MODULES = [
    "eat_deploy.commands.twin",
    "eat_deploy.commands.experts",
    "eat_deploy.commands.collect",
    "eat_deploy.commands.run",
    "eat_deploy.commands.demo",
    "eat_deploy.commands.evolve",
    "eat_deploy.commands.learning",
    "eat_deploy.commands.replay", "eat_deploy.commands.estimator", "eat_deploy.commands.calibrate",
    "eat_deploy.commands.policy", "eat_deploy.commands.guard", "eat_deploy.commands.faults",
]

for _name in COMMAND_MODULES:
    importlib.import_module(_name).register(app, bench_app)


def command_words(argv: list[str]) -> list[str]:
    """The (sub)command names at the start of ``argv``, e.g. ``['calibrate', 'twin']``."""
    cmd, words = typer.main.get_command(app), []
    for token in argv:
        if token.startswith("-"):
            continue
        sub = getattr(cmd, "commands", {}).get(token)  # a group's subcommands (typer vendors click)
        if sub is None:
            break
        cmd = sub
        words.append(token)
    return words


def main() -> None:
    """Console-script entry point: user mistakes (and a missing extra) become one red line and an exit code."""
    with dropping_std_streams():
        _main()


def _main() -> None:
    err = Console(stderr=True, highlight=False)
    try:
        app()
    except ModuleNotFoundError as exc:  # an extra's module is not installed: say which extra; else a real bug
        entry = missing_optional(exc)
        if entry is None:
            raise
        words = command_words(sys.argv[1:])
        line = missing_extra_message(" ".join(["eat-deploy", *words]), entry, words)
        err.print(f"[bold red]error:[/] {escape(line)}", soft_wrap=True)
        sys.exit(ExitCode.USAGE)
    except UserError as exc:
        err.print(f"[bold red]error:[/] {escape(str(exc))}", soft_wrap=True)
        sys.exit(exc.exit_code)
    except UnicodeDecodeError as exc:  # an input no command checked first (they name the file: paths.check_text)
        err.print(f"[bold red]error:[/] an input file is not UTF-8 text ({escape(str(exc))})", soft_wrap=True)
        sys.exit(ExitCode.USAGE)
    except ValueError as exc:  # validated-type errors (Embodiment, Terrain, ...) are user input
        err.print(f"[bold red]error:[/] {escape(str(exc))}", soft_wrap=True)
        sys.exit(ExitCode.USAGE)
    except KeyboardInterrupt:
        err.print("interrupted")
        sys.exit(ExitCode.INTERRUPTED)


if __name__ == "__main__":
    main()
