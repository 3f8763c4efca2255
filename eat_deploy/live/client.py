"""A minimal Foxglove WebSocket client on the standard library: subscribes to every channel and counts.

``bench loop --foxglove`` runs it in a second process (``python -m eat_deploy.live.client PORT SECONDS``)
so that the live view really encodes and sends while the loop is timed, as with Foxglove watching,
without the client's own work landing on the controller's interpreter.  It prints one JSON line:
``{"messages": n, "bytes": n, "topics": {topic: n}}``.

Protocol (foxglove-sdk's ``foxglove.sdk.v1`` subprotocol): the server sends ``serverInfo`` and
``advertise`` (JSON text frames); the client sends ``subscribe``; data arrive as binary frames
``0x01, uint32 subscription id, uint64 log time (ns), payload`` (little endian).
"""

from __future__ import annotations

import base64
import json
import os
import socket
import struct
import sys
import time

SUBPROTOCOL = "foxglove.sdk.v1"
OP_MESSAGE_DATA = 1


class Client:
    """One WebSocket connection to a Foxglove server on ``host:port``."""

    def __init__(self, port: int, host: str = "127.0.0.1", timeout: float = 10.0) -> None:
        self.sock = socket.create_connection((host, port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                           f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                           f"Sec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("the server closed the connection during the handshake")
            head += chunk
        status, _, rest = head.partition(b"\r\n\r\n")
        if b" 101 " not in status.split(b"\r\n", 1)[0] + b" ":
            raise ConnectionError(f"no WebSocket upgrade: {status.splitlines()[0]!r}")
        self._buf = rest
        self._op, self._parts = 0, []

    def _frame(self) -> tuple[int, int, bytes] | None:
        """(fin and opcode byte, opcode, payload) of the first whole frame in the buffer, consumed; else None."""
        buf = self._buf
        if len(buf) < 2:
            return None
        b0, b1 = buf[0], buf[1]
        n, at = b1 & 0x7F, 2
        if n == 126:
            if len(buf) < 4:
                return None
            n, at = struct.unpack_from(">H", buf, 2)[0], 4
        elif n == 127:
            if len(buf) < 10:
                return None
            n, at = struct.unpack_from(">Q", buf, 2)[0], 10
        mask = None
        if b1 & 0x80:
            mask, at = buf[at:at + 4], at + 4
        if len(buf) < at + n:
            return None
        data, self._buf = buf[at:at + n], buf[at + n:]
        if mask:
            data = bytes(c ^ mask[i % 4] for i, c in enumerate(data))
        return b0, b0 & 0x0F, data

    def recv(self) -> tuple[int, bytes]:
        """(opcode, payload) of the next whole message (pings answered, fragments joined); a socket timeout
        leaves a partly received message in the buffer for the next call."""
        while True:
            frame = self._frame()
            if frame is None:
                chunk = self.sock.recv(65536)
                if not chunk:
                    raise ConnectionError("connection closed")
                self._buf += chunk
                continue
            b0, op, data = frame
            if op == 0x9:  # ping
                self._send(0xA, data)
                continue
            if op == 0x8:
                raise ConnectionError("closed by the server")
            if op != 0:
                self._op, self._parts = op, []
            self._parts.append(data)
            if b0 & 0x80:
                return self._op, b"".join(self._parts)

    def _send(self, op: int, payload: bytes) -> None:
        mask = os.urandom(4)
        n = len(payload)
        head = bytes([0x80 | op])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 65536:
            head += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack(">Q", n)
        self.sock.sendall(head + mask + bytes(c ^ mask[i % 4] for i, c in enumerate(payload)))

    def send_json(self, obj: dict) -> None:
        self._send(0x1, json.dumps(obj).encode())

    def close(self) -> None:
        try:
            self._send(0x8, b"")
        except OSError:
            pass
        self.sock.close()


def watch(port: int, seconds: float, host: str = "127.0.0.1") -> dict:
    """Subscribe to every advertised channel for ``seconds`` or until the server stops; count what arrives."""
    c = Client(port, host)
    topics: dict[int, str] = {}
    counts: dict[str, int] = {}
    total = size = 0
    end = time.monotonic() + seconds
    c.sock.settimeout(0.2)
    try:
        while time.monotonic() < end:
            try:
                op, data = c.recv()
            except TimeoutError:
                continue
            except (ConnectionError, OSError):  # the server stopped: the measurement is over
                break
            if op == 0x1:
                msg = json.loads(data)
                if msg.get("op") == "advertise":
                    subs = []
                    for ch in msg["channels"]:
                        sid = len(topics) + 1
                        topics[sid] = ch["topic"]
                        subs.append({"id": sid, "channelId": ch["id"]})
                    c.send_json({"op": "subscribe", "subscriptions": subs})
            elif op == 0x2 and data and data[0] == OP_MESSAGE_DATA:
                sid = struct.unpack_from("<I", data, 1)[0]
                topic = topics.get(sid, "?")
                counts[topic] = counts.get(topic, 0) + 1
                total += 1
                size += len(data)
    finally:
        c.close()
    return {"messages": total, "bytes": size, "topics": counts}


if __name__ == "__main__":
    print(json.dumps(watch(int(sys.argv[1]), float(sys.argv[2]))), flush=True)
