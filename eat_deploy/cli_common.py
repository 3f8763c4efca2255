"""Options and helpers shared by the command modules (``eat_deploy/commands/*.py``).

One definition per concept, so every command spells an option the same way and gives it the same
default: ``--threads``, ``--seed``, ``--rt-priority``, ``--json``, ``--lcm-url``, ``--log``,
``--embodiment`` / ``--morphology``, ``--command``. Command modules import this module, never each other.

Units in help text are written "(m)", never in square brackets: rich reads those as markup and
drops them (``tests/test_cli_conventions.py`` renders every ``--help``).
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated

import typer

from eat_deploy.errors import UserError
from eat_deploy.exit_codes import ExitCode

#: worker threads for physics and torch: the 2 cores of the reference machine
DEFAULT_THREADS = 2
#: the seed every command starts from unless told otherwise
DEFAULT_SEED = 0
#: SCHED_FIFO priority of the processes that keep a rate (run, twin); 0 is normal scheduling
DEFAULT_RT_PRIORITY = 0
#: the priority docs/robot.md recommends on a shared robot laptop; ``bench loop`` measures with it
#: (and falls back to normal scheduling, saying so, where it is not permitted)
RECOMMENDED_RT_PRIORITY = 50

Threads = Annotated[int, typer.Option("--threads", min=1, help="Worker threads (physics and torch).")]
Seed = Annotated[int, typer.Option("--seed", help="Random seed.")]
RtPriority = Annotated[int, typer.Option(
    "--rt-priority", min=0, max=99,
    help="SCHED_FIFO priority 1-99 (0: normal scheduling); needs an rtprio limit or cap_sys_nice, never sudo -E.")]
Json = Annotated[bool, typer.Option("--json", help="Print the result as one JSON object.")]
LcmUrl = Annotated[str | None, typer.Option(
    "--lcm-url", help="LCM URL; default $LCM_DEFAULT_URL, else LCM's host-only default (udpm, ttl=0). "
    "The robot: udpm://239.255.76.67:7667?ttl=255")]
AllowNetwork = Annotated[bool, typer.Option(
    "--allow-network", help="Allow a udpm URL whose ttl is not 0 (the fake robot state then leaves this host, "
    "where a robot's controller could take it for the robot).")]
Log = Annotated[Path | None, typer.Option(
    "--log", help="Write every message in and out to this LCM log (lcm-logplayer compatible).")]
Force = Annotated[bool, typer.Option(
    "--force", help="Overwrite an existing --log file (never a symbolic link's target).")]
EmbodimentText = Annotated[str | None, typer.Option(
    "--embodiment", help="T,F,H in metres (torso, front tibia, hind tibia).")]
Command = Annotated[str | None, typer.Option(
    "--command", help="vx,vy,yaw: the fixed velocity command (m/s, m/s, rad/s) of a command-conditioned policy, "
    "inside its training range (default 0.5,0,0).")]
def _velocity_source(value: str) -> str:
    if value not in ("own", "robot"):
        raise typer.BadParameter(f"{value!r} is not one of own, robot")
    return value


Velocity = Annotated[str, typer.Option(
    "--velocity", callback=_velocity_source, help="What the policy observes as its base velocity: own (the "
    "contact-aided estimate from leg_control_data and microstrain, docs/twin.md) or robot (state_estimator: on a "
    "real Mini Cheetah about zero while walking).")]
Morphology = Annotated[Path | None, typer.Option(
    "--morphology", help="Morphology record (JSON with an 'embodiment' key, from eat-deploy calibrate morphology).")]


def parse_command(text: str | None) -> tuple[float, float, float] | None:
    """``--command vx,vy,yaw`` as three floats inside the v2 training range, or a one-line UserError."""
    from eat_deploy.control.steering import check_command

    if text is None:
        return None
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise UserError(f"--command {text}: expected three numbers vx,vy,yaw (m/s, m/s, rad/s)") from None
    try:
        return check_command(values)
    except ValueError as exc:
        raise UserError(f"--command {text}: {exc}") from None


def default_command_group(default: str):
    """A typer group class whose ``default`` command takes the arguments when the first word is not one of
    its subcommands: ``eat-deploy replay LOG ...`` stays what it was beside ``eat-deploy replay estimate LOG``.

    The default runs under the group's own name (its usage reads ``eat-deploy replay [OPTIONS] LOG``), and
    ``--help`` alone shows the default's help, which should name the subcommands.  Register the default as a
    hidden command named ``default`` (which then also works by its name).
    """
    from typer.core import TyperGroup

    class DefaultCommandGroup(TyperGroup):
        def parse_args(self, ctx, args: list[str]) -> list[str]:
            if args and args[0] in self.commands:
                return super().parse_args(ctx, args)
            ctx.default_args = list(args)  # read back in invoke
            return []

        def invoke(self, ctx):
            args = getattr(ctx, "default_args", None)
            if args is None:
                return super().invoke(ctx)
            cmd = self.commands[default]
            with cmd.make_context(ctx.info_name, args, parent=ctx.parent) as sub:
                return cmd.invoke(sub)

    return DefaultCommandGroup


@contextlib.contextmanager
def resumable(how: str) -> Iterator[None]:
    """A long job (collect, experts train, eval): Ctrl-C or SIGTERM inside print ``interrupted: HOW`` (one line on
    stderr, e.g. ``resume with eat-deploy ...``) and exit 130."""
    from eat_deploy.resume import sigterm_interrupts

    try:
        with sigterm_interrupts():
            yield
    except KeyboardInterrupt:
        print(f"interrupted: {how}", file=sys.stderr, flush=True)
        raise typer.Exit(ExitCode.INTERRUPTED) from None
