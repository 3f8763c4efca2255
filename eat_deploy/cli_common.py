"""Options and helpers shared by the command modules (``eat_deploy/commands/*.py``).

One definition per concept, so every command spells an option the same way and gives it the same
default: ``--threads``, ``--seed``, ``--rt-priority``, ``--json``. Command modules import this
module, never each other.
"""

from __future__ import annotations

from typing import Annotated

import typer

#: worker threads for physics and torch: the 2 cores of the reference machine
DEFAULT_THREADS = 2
#: the seed every command starts from unless told otherwise
DEFAULT_SEED = 0
#: SCHED_FIFO priority of the processes that keep a rate (run, twin); 0 is normal scheduling
DEFAULT_RT_PRIORITY = 0

Threads = Annotated[int, typer.Option("--threads", min=1, help="Worker threads (physics and torch).")]
Seed = Annotated[int, typer.Option("--seed", help="Random seed.")]
RtPriority = Annotated[int, typer.Option(
    "--rt-priority", min=0, max=99,
    help="SCHED_FIFO priority 1-99 (0: normal scheduling); needs an rtprio limit or cap_sys_nice, never sudo -E.")]
Json = Annotated[bool, typer.Option("--json", help="Print the result as one JSON object.")]
