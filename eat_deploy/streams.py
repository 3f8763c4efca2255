"""Standard output and error that never raise: a lost terminal or pipe never stops a command.

An ssh session that drops hangs up the terminal (writes fail with EIO), a ``| tee`` that died closes
the pipe (EPIPE), a ``> /dev/full`` has no room (ENOSPC).  The guard and ``run`` must go on with the
robot whatever happens to the text they print, so :func:`dropping_std_streams` (used by the CLI's
``main`` for every command) wraps ``sys.stdout`` and ``sys.stderr`` in a :class:`DroppingStream`:
the first write or flush that fails drops that stream for good, and the command keeps its exit code.
"""

from __future__ import annotations

import io
import os
import sys
from contextlib import contextmanager


class DroppingStream:
    """A text stream whose first failed write or flush drops it: later writes are discarded, never raised.

    The dropped stream's file descriptor is pointed at /dev/null, so that what is left in its buffer, and
    the interpreter's flush at exit, go nowhere instead of failing again (which would turn the exit code
    into 120).  ``lost`` is the error that dropped it (None while it works)."""

    def __init__(self, stream) -> None:
        self._stream = stream
        self.lost: OSError | None = None

    @property
    def wrapped(self):
        return self._stream

    def write(self, text: str) -> int:
        if self.lost is None:
            try:
                return self._stream.write(text)
            except OSError as exc:
                self._drop(exc)
        return len(text)

    def writelines(self, lines) -> None:
        for line in lines:
            self.write(line)

    def flush(self) -> None:
        if self.lost is None:
            try:
                self._stream.flush()
            except OSError as exc:
                self._drop(exc)

    def isatty(self) -> bool:
        if self.lost is not None:
            return False
        try:
            return self._stream.isatty()
        except (OSError, ValueError):
            return False

    def _drop(self, exc: OSError) -> None:
        self.lost = exc
        try:
            fd = self._stream.fileno()
            null = os.open(os.devnull, os.O_WRONLY)
            try:
                os.dup2(null, fd)
            finally:
                os.close(null)
            self._stream.flush()  # the buffered rest goes to /dev/null
        except (OSError, ValueError, io.UnsupportedOperation):
            pass

    def __getattr__(self, name: str):
        return getattr(self._stream, name)


def lost_line(name: str, stream: DroppingStream) -> str | None:
    """'standard output lost (...)': one line for a stream that was dropped, else None."""
    if stream.lost is None:
        return None
    return f"warning: {name} was lost ({stream.lost.strerror or stream.lost}); what was printed there is gone"


@contextmanager
def dropping_std_streams():
    """``sys.stdout`` and ``sys.stderr`` as :class:`DroppingStream` while inside; yields (out, err).  On the
    way out a lost standard output is reported on standard error (when that still works)."""
    old_out, old_err = sys.stdout, sys.stderr
    out = old_out if isinstance(old_out, DroppingStream) else DroppingStream(old_out)
    err = old_err if isinstance(old_err, DroppingStream) else DroppingStream(old_err)
    sys.stdout, sys.stderr = out, err
    try:
        yield out, err
    finally:
        out.flush()
        line = lost_line("standard output", out)
        if line:
            err.write(line + "\n")
            err.flush()
        sys.stdout, sys.stderr = old_out, old_err
