"""How an interrupted long job goes on: ``collect``, ``experts train`` and ``eval``.

:func:`sigterm_interrupts` makes SIGTERM a ``KeyboardInterrupt`` as Ctrl-C is; :func:`resume_command` is the
command that continues: the one that was run (``sys.argv``), shell-quoted, with the options that would start
over left out and the one that continues added.  ``eat_deploy.cli_common.resumable`` prints it, e.g.
``interrupted: resume with eat-deploy experts train --shape 0.3,0.2,0.2 --resume``.
"""

from __future__ import annotations

import contextlib
import shlex
import signal
import sys
import threading
from collections.abc import Iterable, Iterator, Sequence


def resume_command(argv: Sequence[str] | None = None, *, add: Iterable[str] = (), drop: Iterable[str] = ()) -> str:
    """``eat-deploy`` and ``argv`` (default ``sys.argv[1:]``) without the flags ``drop``, with the flags ``add``
    that are not already there, shell-quoted.  ``drop`` and ``add`` name flags without a value."""
    words = list(sys.argv[1:] if argv is None else argv)
    dropped = set(drop)
    words = [w for w in words if w not in dropped]
    words += [a for a in add if a not in words]
    return shlex.join(["eat-deploy", *words])


@contextlib.contextmanager
def sigterm_interrupts() -> Iterator[None]:
    """SIGTERM raises ``KeyboardInterrupt`` as Ctrl-C does, inside (main thread only; restored after)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


__all__ = ["resume_command", "sigterm_interrupts"]
