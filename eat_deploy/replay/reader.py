"""A robust reader of standard LCM event logs that reports where a log is damaged.

The format (LCM ``log-file-format``): a sequence of events, each a 28-byte big-endian header

    sync word 0xEDA1DA01 (u32) | event number (u64) | timestamp [us since the epoch] (u64)
    | channel length (u32) | data length (u32)

followed by the channel name (UTF-8, no NUL) and the data (an LCM-encoded message that starts
with its 8-byte type fingerprint).  There is no checksum, so the reader can only detect damage
that breaks the framing: a missing sync word, an implausible channel or data length, an event
that runs past the end of the file (truncation), an undecodable channel name.  Flipped bytes
inside a payload are caught later, by the fingerprint lookup and the decoder (``summary``).

On damage the reader records a :class:`Damage` (byte offset and reason), then scans forward for
the next sync word whose header is plausible and resumes there ("resync"), so what is intact
after a corrupt region is still replayed.  ``strict=True`` stops at the first damage instead.
Every event before the first damage is returned exactly as written.

The file is memory-mapped, so multi-GB logs are not read into memory at once.
"""

from __future__ import annotations

import mmap
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

SYNC = 0xEDA1DA01
SYNC_BYTES = struct.pack(">I", SYNC)
HEADER = struct.Struct(">IQQII")
HEADER_SIZE = HEADER.size  # 28
#: LCM refuses channel names longer than this (LCM_MAX_CHANNEL_NAME_LENGTH)
MAX_CHANNEL = 63
#: the largest message we believe (LCM's own UDP limit is far lower; logs of big maps stay below)
MAX_DATA = 256 * 1024 * 1024


@dataclass(frozen=True)
class Event:
    eventnum: int
    timestamp: int  # us since the Unix epoch
    channel: str
    data: bytes
    offset: int  # byte offset of the event's header in the file


@dataclass(frozen=True)
class Damage:
    offset: int  # byte offset where the framing broke
    reason: str
    resumed_at: int | None  # offset of the next plausible event, None if nothing followed
    skipped_bytes: int

    def as_dict(self) -> dict:
        return {"offset": self.offset, "reason": self.reason, "resumed_at": self.resumed_at,
                "skipped_bytes": self.skipped_bytes}


@dataclass
class LogScan:
    """What :func:`scan_log` found: the readable events and every damaged region."""

    path: Path
    size: int
    events: list[Event] = field(default_factory=list)
    damage: list[Damage] = field(default_factory=list)
    #: events whose event number did not follow the previous one (lost or filtered events)
    eventnum_jumps: int = 0
    #: events whose timestamp went backwards
    time_reversals: int = 0

    @property
    def damaged(self) -> bool:
        return bool(self.damage)

    @property
    def damage_offset(self) -> int | None:
        return self.damage[0].offset if self.damage else None

    @property
    def intact_events(self) -> int:
        """Events read before the first damage."""
        if not self.damage:
            return len(self.events)
        first = self.damage[0].offset
        return sum(1 for e in self.events if e.offset < first)


class NotALogError(ValueError):
    """The file cannot be read at all (missing, a directory, unreadable)."""


def _check_header(buf, pos: int, size: int) -> tuple[str | None, tuple | None]:
    """(None, fields) for a plausible header at pos, else (reason, None)."""
    if size - pos < HEADER_SIZE:
        return f"truncated: {size - pos} bytes left, a header needs {HEADER_SIZE}", None
    fields = HEADER.unpack_from(buf, pos)
    sync, _num, _ts, clen, dlen = fields
    if sync != SYNC:
        return f"bad sync word 0x{sync:08x} (expected 0x{SYNC:08x})", None
    if clen == 0 or clen > MAX_CHANNEL:
        return f"implausible channel-name length {clen}", None
    if dlen > MAX_DATA:
        return f"implausible data length {dlen}", None
    end = pos + HEADER_SIZE + clen + dlen
    if end > size:
        return f"truncated: event of {HEADER_SIZE + clen + dlen} bytes runs {end - size} bytes past the end", None
    return None, fields


def _decode_channel(buf, pos: int, clen: int) -> str | None:
    raw = bytes(buf[pos + HEADER_SIZE:pos + HEADER_SIZE + clen])
    try:
        name = raw.decode("utf-8")
    except UnicodeDecodeError:
        return None
    if not name.isprintable() or any(c.isspace() for c in name):
        return None
    return name


def _plausible_next(buf, pos: int, size: int) -> bool:
    """A resync candidate: its header is sane, its channel decodes, and what follows it is either
    the end of the file or another sync word (two consecutive frames: a random 0xEDA1DA01 in a
    payload almost never passes)."""
    reason, fields = _check_header(buf, pos, size)
    if reason is not None:
        return False
    clen, dlen = fields[3], fields[4]
    if _decode_channel(buf, pos, clen) is None:
        return False
    end = pos + HEADER_SIZE + clen + dlen
    return end == size or bytes(buf[end:end + 4]) == SYNC_BYTES or size - end < 4


def iter_events(path: str | Path, strict: bool = False, damage: list[Damage] | None = None) -> Iterator[Event]:
    """Yield the readable events of a log in file order; damaged regions go to ``damage``."""
    path = Path(path)
    try:
        f = open(path, "rb")  # noqa: SIM115 - closed in finally
    except IsADirectoryError:
        raise NotALogError(f"{path} is a directory, not an LCM log") from None
    except OSError as exc:
        raise NotALogError(f"cannot read {path}: {exc.strerror or exc}") from None
    try:
        size = path.stat().st_size
        if size == 0:
            return
        buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            pos = 0
            while pos < size:
                reason, fields = _check_header(buf, pos, size)
                name = None
                if reason is None:
                    name = _decode_channel(buf, pos, fields[3])
                    if name is None:
                        reason = "channel name is not printable UTF-8"
                if reason is not None:
                    nxt = _resync(buf, pos + 1, size)
                    if damage is not None:
                        damage.append(Damage(pos, reason, nxt, (nxt if nxt is not None else size) - pos))
                    if strict or nxt is None:
                        return
                    pos = nxt
                    continue
                _sync, num, ts, clen, dlen = fields
                start = pos + HEADER_SIZE + clen
                yield Event(num, ts, name, bytes(buf[start:start + dlen]), pos)
                pos = start + dlen
        finally:
            buf.close()
    finally:
        f.close()


def _resync(buf, start: int, size: int) -> int | None:
    pos = start
    while True:
        pos = buf.find(SYNC_BYTES, pos)
        if pos < 0:
            return None
        if _plausible_next(buf, pos, size):
            return pos
        pos += 1


def scan_log(path: str | Path, strict: bool = False) -> LogScan:
    """Read a whole log: events, damage, event-number jumps and time reversals."""
    path = Path(path)
    damage: list[Damage] = []
    events = list(iter_events(path, strict=strict, damage=damage))
    scan = LogScan(path=path, size=path.stat().st_size, events=events, damage=damage)
    for prev, cur in zip(events, events[1:], strict=False):
        if cur.eventnum != prev.eventnum + 1:
            scan.eventnum_jumps += 1
        if cur.timestamp < prev.timestamp:
            scan.time_reversals += 1
    return scan


def write_log(path: str | Path, events, start_eventnum: int = 0) -> None:
    """Write events (objects with timestamp, channel, data) as a standard LCM log (tests, cuts)."""
    with open(path, "wb") as f:
        for i, e in enumerate(events):
            ch = e.channel.encode()
            f.write(HEADER.pack(SYNC, start_eventnum + i, e.timestamp, len(ch), len(e.data)))
            f.write(ch)
            f.write(e.data)


def scan_user_log(path: str | Path):
    """:func:`scan_log` for a path the user gave: a missing file, a FIFO or device, or a non-log is a UserError."""
    from eat_deploy.errors import UserError
    from eat_deploy.paths import check_input_file

    if not Path(path).exists():
        raise UserError(f"no such log: {path}")
    check_input_file(Path(path), "LCM log")
    try:
        return scan_log(path)
    except NotALogError as exc:
        raise UserError(str(exc)) from None
