"""Which network an LCM URL reaches, and who is publishing on a udpm channel.

Two guards against a twin posing as the robot (it is wire-identical on purpose):

* :func:`network_refusal`: a twin on a udpm URL with ``ttl`` > 0 (the robot's URL has ttl=255)
  sends fake ``leg_control_data`` beyond this host, where a powered robot's ``run`` could take it
  for the robot. ttl=0 keeps multicast on the host (``scripts/netns-run`` keeps it in a private
  namespace); anything else needs an explicit ``allow_network``.
* :class:`PublisherWatch`: two publishers on one channel (the robot and a twin). LCM's API hands a
  subscriber only (channel, bytes), and ``leg_control_data_lcmt`` has no sender id, counter or
  timestamp, so the messages cannot tell their senders apart. The UDP packets can: every LCM
  instance sends from its own socket, so each sender has its own source (address, port), and each
  packet starts with that instance's message counter. The watch joins the URL's multicast group on
  a socket of its own (beside LCM's, ``SO_REUSEADDR``) and counts the distinct sources heard on a
  channel within the last ``window`` seconds; a restarted sender (new port) ages out of the window
  instead of counting twice. ``memq://`` has no packets and no second process: nothing to watch.

LCM's udpm packet (lcm ``udpm_util.h``, big-endian): a short message is ``magic "LC02"``,
``msg_seqno`` (uint32), the NUL-terminated channel, the payload; a fragmented one is ``"LC03"``,
``msg_seqno``, ``msg_size``, ``fragment_offset`` (uint32), ``fragment_no``, ``n_fragments``
(uint16), and the channel in fragment 0 only.
"""

from __future__ import annotations

import os
import socket
import struct
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from urllib.parse import parse_qsl

from lcm_types.channels import GAMEPAD, LEG_DATA

#: LCM's default URL (no argument, no $LCM_DEFAULT_URL): host-only multicast
LCM_DEFAULT_URL = "udpm://239.255.76.67:7667?ttl=0"
DEFAULT_GROUP, DEFAULT_PORT = "239.255.76.67", 7667
#: providers whose ttl option lets packets leave the host
MULTICAST_PROVIDERS = ("udpm", "mpudpm")

#: who the publishers of a watched channel are, in the refusal
WHO_PUBLISHES = {
    LEG_DATA: "the robot and a twin (or two twins)",
    GAMEPAD: "two gamepads (two Cheetah GUIs, or a GUI and a script)",
}

SHORT_MAGIC = 0x4C433032  # "LC02"
FRAGMENT_MAGIC = 0x4C433033  # "LC03"
_SHORT = struct.Struct(">II")
_FRAGMENT = struct.Struct(">IIIIHH")


@dataclass(frozen=True)
class LcmUrl:
    """An LCM URL taken apart: ``provider://network?options``."""

    provider: str
    network: str = ""
    options: dict[str, str] = field(default_factory=dict)

    @classmethod
    def parse(cls, url: str | None) -> LcmUrl:
        """``url``; None is what ``lcm.LCM()`` would use ($LCM_DEFAULT_URL, else LCM's default)."""
        text = url or os.environ.get("LCM_DEFAULT_URL") or LCM_DEFAULT_URL
        provider, sep, rest = text.partition("://")
        if not sep or not provider:
            raise ValueError(f"not an LCM URL: {text!r} (expected provider://network?options)")
        network, _, query = rest.partition("?")
        return cls(provider, network, dict(parse_qsl(query, keep_blank_values=True)))

    @property
    def ttl(self) -> int:
        """Multicast time-to-live (0 when not given, LCM's default); ValueError when not an integer."""
        raw = self.options.get("ttl", "0")
        try:
            return int(raw)
        except ValueError:
            raise ValueError(f"ttl must be an integer, got {raw!r}") from None

    @property
    def group_port(self) -> tuple[str, int]:
        """(multicast group, port) of a udpm URL (LCM's defaults where not given)."""
        host, _, port = self.network.partition(":")
        return host or DEFAULT_GROUP, int(port) if port else DEFAULT_PORT

    def __str__(self) -> str:
        query = "&".join(f"{k}={v}" for k, v in self.options.items())
        return f"{self.provider}://{self.network}" + (f"?{query}" if query else "")


def network_refusal(url: str | None, allow_network: bool = False,
                    remedy: str = "or pass --allow-network") -> str | None:
    """None when ``url`` stays on this host (or ``allow_network``), else the one-line reason to refuse.

    The one rule of every command that could put a fake robot on a network (the twin, a republished log,
    the fault suite): a udpm/mpudpm URL is host-only when its ttl is absent (LCM's default, 0) or exactly
    ``ttl=0``.  Anything else (``ttl=1``, ``ttl=-1``, which LCM turns into 255, ``ttl=256``, ``ttl= 0``)
    needs ``allow_network``; ``remedy`` ends the refusal.  A malformed URL is refused too (LCM would
    refuse it later, less clearly).
    """
    try:
        parsed = LcmUrl.parse(url)
    except ValueError as exc:
        return f"bad LCM URL: {exc}"
    raw = parsed.options.get("ttl", "0") if parsed.provider in MULTICAST_PROVIDERS else "0"
    if raw == "0" or allow_network:
        return None
    return (
        f"refusing {parsed}: ttl={raw} may send robot state that is not the robot's beyond this host, where a robot's "
        f"controller could take it for the robot; use ttl=0 (host only; or scripts/netns-run), {remedy}"
    )


def parse_packet(data: bytes) -> tuple[int, str | None] | None:
    """(msg_seqno, channel) of an LCM udpm packet; channel None for a later fragment; None if not LCM."""
    if len(data) < _SHORT.size:
        return None
    magic, seqno = _SHORT.unpack_from(data)
    if magic == SHORT_MAGIC:
        start = _SHORT.size
    elif magic == FRAGMENT_MAGIC and len(data) >= _FRAGMENT.size:
        fragment_no = _FRAGMENT.unpack_from(data)[4]
        if fragment_no != 0:
            return seqno, None
        start = _FRAGMENT.size
    else:
        return None
    end = data.find(b"\0", start)
    if end < 0:
        return None
    try:
        return seqno, data[start:end].decode("utf-8")
    except UnicodeDecodeError:
        return None


class SenderTracker:
    """Distinct senders heard on each channel, each remembered for ``window`` seconds after its last packet."""

    def __init__(self, window: float = 0.25) -> None:
        self.window = window
        self._last: dict[str, dict[tuple[str, int], float]] = {}

    def observe(self, channel: str, source: tuple[str, int], now: float) -> None:
        self._last.setdefault(channel, {})[source] = now

    def senders(self, channel: str, now: float) -> list[tuple[str, int]]:
        """The sources heard on ``channel`` within the window, sorted."""
        seen = self._last.get(channel, {})
        return sorted(s for s, t in seen.items() if now - t <= self.window)


class PublisherWatch:
    """The senders of some channels of a udpm URL, from the UDP packets (see the module docstring)."""

    def __init__(
        self,
        url: str | None,
        channels: Iterable[str] = (LEG_DATA,),
        window: float = 0.25,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        parsed = LcmUrl.parse(url)
        if parsed.provider != "udpm":
            raise ValueError(f"only a udpm URL has packets to watch, not {parsed}")
        group, port = parsed.group_port
        self.channels = frozenset(channels)
        self.tracker = SenderTracker(window)
        self.clock = clock
        self.packets = 0
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if hasattr(socket, "SO_REUSEPORT"):  # LCM sets it on its own socket where it exists
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            sock.bind(("", port))
            mreq = struct.pack("4s4s", socket.inet_aton(group), socket.inet_aton("0.0.0.0"))
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        self._sock = sock

    @classmethod
    def open(cls, url: str | None, **kwargs) -> PublisherWatch | None:
        """A watch for a udpm URL, None for any other provider (memq://, file://: nothing to watch)."""
        return cls(url, **kwargs) if LcmUrl.parse(url).provider == "udpm" else None

    def fileno(self) -> int:
        return self._sock.fileno()

    def poll(self) -> int:
        """Read every packet waiting (never blocks); returns how many were read."""
        n = 0
        while True:
            try:
                data, source = self._sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            n += 1
            head = parse_packet(data)
            if head is not None and head[1] in self.channels:
                self.tracker.observe(head[1], (source[0], source[1]), self.clock())
        self.packets += n
        return n

    def publishers(self, channel: str = LEG_DATA) -> list[tuple[str, int]]:
        """The sources heard on ``channel`` within the window (after a :meth:`poll`)."""
        return self.tracker.senders(channel, self.clock())

    def second_publisher(self, channel: str = LEG_DATA) -> str | None:
        """None while at most one sender publishes ``channel``, else the one-line reason to refuse."""
        senders = self.publishers(channel)
        if len(senders) < 2:
            return None
        names = ", ".join(f"{a}:{p}" for a, p in senders)
        who = WHO_PUBLISHES.get(channel, "two senders")
        return f"{len(senders)} publishers of {channel} ({names}): {who} share this LCM network; stop all but one"

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> PublisherWatch:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = [
    "LCM_DEFAULT_URL",
    "LcmUrl",
    "PublisherWatch",
    "SenderTracker",
    "WHO_PUBLISHES",
    "network_refusal",
    "parse_packet",
]
