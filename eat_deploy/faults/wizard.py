"""The evolution wizard's launch of ``run``, as a process of its own, for the Ctrl-C fault.

``python -m eat_deploy.faults.wizard [--tty PATH] RUN_COMMAND...`` calls the wizard's own
:func:`eat_deploy.evolve.trial.launch_hardware_run` on ``RUN_COMMAND`` and prints one JSON object:
``exit_code`` and ``summary`` (what the wizard got back from ``run``: its exit code and its ``--json``
summary, also when the Ctrl-C ends the wizard with a KeyboardInterrupt that carries them), and
``interrupted`` (the Ctrl-C reached the wizard as a KeyboardInterrupt).

``--tty PATH``: a pseudo-terminal that becomes this process's controlling terminal and standard input,
as the operator's terminal is the wizard's.  The fault suite types Ctrl-C (``\\x03``) on it: the
terminal's line discipline sends SIGINT to its foreground process group, whichever that is then.
"""

from __future__ import annotations

import json
import os
import signal
import sys


def take_terminal(path: str) -> None:
    """Make the terminal at ``path`` this session leader's controlling terminal, and standard input."""
    fd = os.open(path, os.O_RDWR)  # a session leader without a terminal acquires the one it opens
    os.dup2(fd, 0)
    if fd != 0:
        os.close(fd)


def main(argv: list[str]) -> int:
    if argv[:1] == ["--tty"]:
        take_terminal(argv[1])
        argv = argv[2:]
    from eat_deploy.evolve.trial import launch_hardware_run

    signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a terminal, even if started with it ignored
    try:
        code, summary = launch_hardware_run(argv)
        interrupted = False
    except KeyboardInterrupt as exc:  # what the wizard got back travels with the interrupt, where it does
        code, summary, interrupted = getattr(exc, "exit_code", None), getattr(exc, "summary", None), True
    print(json.dumps({"exit_code": code, "summary": summary, "interrupted": interrupted}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
