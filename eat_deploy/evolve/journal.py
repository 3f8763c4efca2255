"""The session journal: append-only JSON lines, fsync'd after every event; the source of truth.

Events (``"event"`` key): ``session`` (first line: the configuration), ``build`` (a trial's
configuration is built / about to run), ``result`` (its outcome), ``undo`` (a trial voided),
``discard`` (a build given up before a result), ``skip`` (a suggestion set aside), ``rerun``
(a trial repeated; audit only), ``finish`` (the session ended).  Every event carries ``time``
(UTC, ISO 8601).  A torn last line (power loss while writing) is ignored on reading and cut
off before the next append, so nothing after it is ever mixed with it.
"""

from __future__ import annotations

import json
import os
from datetime import UTC, datetime
from pathlib import Path

from eat_deploy.errors import UserError

JOURNAL_NAME = "journal.jsonl"


class JournalError(UserError):
    """A journal that cannot be read (not a torn last line: that is tolerated)."""


def now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z")


def read_events(path: Path) -> list[dict]:
    """All complete events; a torn final line is dropped, a bad line elsewhere is an error."""
    if not path.exists():
        return []
    data = path.read_bytes()
    lines = data.split(b"\n")
    # an event is written as one line with its newline in one write: a last line without
    # one was torn by a crash and never committed
    lines = lines[:-1]
    events = []
    for n, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            ev = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise JournalError(f"{path}: line {n} is not a JSON event; the journal is damaged") from None
        if not isinstance(ev, dict) or "event" not in ev:
            raise JournalError(f"{path}: line {n} is not a journal event")
        events.append(ev)
    return events


class Journal:
    """Append-only JSONL file; :meth:`append` returns after the event is on disk."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.events = read_events(self.path)

    def _repair_tail(self) -> None:
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            keep = data.rfind(b"\n") + 1
            with open(self.path, "r+b") as f:
                f.truncate(keep)
                f.flush()
                os.fsync(f.fileno())

    def append(self, event: str, **fields) -> dict:
        ev = {"event": event, "time": now_iso(), **fields}
        line = json.dumps(ev, sort_keys=False, allow_nan=False) + "\n"
        self._repair_tail()
        new = not self.path.exists()
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, line.encode())
            os.fsync(fd)
        finally:
            os.close(fd)
        if new:
            fsync_dir(self.path.parent)
        self.events.append(ev)
        return ev


def fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a crash leaves either the old or the new file."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)
