"""The live view: foxglove-sdk's WebSocket server, fed from LCM, publishing a :class:`Scene`'s frames.

Who feeds and who flushes:

* ``eat-deploy run`` / ``bench loop``: the controller's incoming state through LCM subscriptions
  (:meth:`LiveView.listen`: each callback keeps the bytes) and its outgoing commands and telemetry
  through ``Telemetry.taps``; one :meth:`flush` per controller step (:meth:`LiveView.after`, the
  runner's ``on_step``, which runs only with time to spare before the next step), done when the
  next state message arrives after the step's command is out.
* ``eat-deploy twin``: every message the twin publishes (``TwinServer.observers``); a flush per
  10 ``leg_control_data`` messages (50 Hz).

The scene encodes the protobuf itself; foxglove-sdk (Rust) frames and sends it.  A flush costs the
caller about 0.6 ms on the 2-core VM of docs/robot.md (p50, most of it in the SDK's ``log``), and
nothing while no client subscribes.  The robot's URDF is served as an asset
(:data:`URDF_URI`) and published on ``/robot_description`` once a second.
"""

from __future__ import annotations

import json
import time

import foxglove

from eat_deploy import viewer_json
from eat_deploy.live import DEFAULT_HOST, DEFAULT_PORT
from eat_deploy.live import scene as sc
from sim_twin.embodiment import STOCK, Embodiment

#: the URDF layer's URL in the shipped layout (fetched through the server's asset handler)
URDF_URI = "package://eat_deploy/mini_cheetah.urdf"
DESCRIPTION_PERIOD_S = 1.0
#: how often flush asks the server whether anyone subscribes [s]
WATCH_CHECK_S = 0.25


class LiveView:
    """A Foxglove WebSocket server on ``host:port`` (0: any free port) showing the robot of shape ``embodiment``."""

    def __init__(self, port: int = DEFAULT_PORT, host: str = DEFAULT_HOST, embodiment: Embodiment = STOCK,
                 name: str = "eat-deploy") -> None:
        self.scene = sc.Scene(embodiment)
        self._urdf = self.scene.urdf().encode()
        self._description = json.dumps({"data": self.scene.urdf()}).encode()  # 10 kB: encoded once
        self.context = foxglove.Context()
        self.channels = {topic: foxglove.Channel(topic, schema=_schema(cls), message_encoding="protobuf",
                                                 context=self.context)
                         for topic, cls in sc.MESSAGE_TYPES.items()}
        self.channels.update({topic: foxglove.Channel(topic, schema=schema, context=self.context)
                              for topic, schema in sc.JSON_SCHEMAS.items()})
        self.server = foxglove.start_server(name=name, host=host, port=port, asset_handler=self._asset,
                                            context=self.context)
        self._subs: list[tuple[object, object]] = []
        self._described_at = -1e9
        self._watched, self._watched_at = False, -1e9
        self.frames = 0
        self.messages = 0
        #: wall time of each flush that published [ms] (bench loop reports it)
        self.flush_ms: list[float] = []
        #: paused: nothing is kept or published (bench loop's plain blocks)
        self.paused = False
        #: the controller whose step's frame waits for the next state (:meth:`after`)
        self._pending = None

    @property
    def port(self) -> int:
        return self.server.port

    def _asset(self, uri: str) -> bytes | None:
        return self._urdf if uri == URDF_URI or uri.endswith("/mini_cheetah.urdf") else None

    # --- input ----------------------------------------------------------------------------------
    def feed(self, channel: str, data: bytes) -> None:
        """One LCM message (any thread that also flushes, or under the GIL: a list append)."""
        if not self.paused:
            self.scene.feed(channel, data, time.time_ns())

    def listen(self, lc, channels=sc.CHANNELS) -> None:
        """Subscribe ``lc`` to ``channels`` (messages are kept, not decoded, in the LCM callback)."""
        for ch in channels:
            self._subs.append((lc, lc.subscribe(ch, self._on_state)))

    def feed_and_flush_when_due(self, channel: str, data: bytes) -> None:
        """Observer of a sender with no controller step (the twin): a frame per 10 leg_control_data."""
        self.feed(channel, data)
        if self.scene.due():
            self.flush()

    # --- output ---------------------------------------------------------------------------------
    def watched(self) -> bool:
        """Some client subscribes to some topic (asked of the server at most every WATCH_CHECK_S)."""
        now = time.monotonic()
        if now - self._watched_at >= WATCH_CHECK_S:
            self._watched_at = now
            self._watched = any(ch.has_sinks() for ch in self.channels.values())
        return self._watched

    def flush(self, ctrl=None) -> None:
        """Publish what is new (``ctrl``: a Controller whose policy command goes on ``/policy``)."""
        if self.paused or not self.watched():
            self.scene.discard()
            return
        t0 = time.perf_counter()
        if ctrl is not None:
            self.scene.command = getattr(ctrl, "command", None) if getattr(ctrl, "obs_spec", None) is not None \
                and ctrl.obs_spec.takes_command else None
        frame = self.scene.frame()
        now = time.monotonic()
        if now - self._described_at >= DESCRIPTION_PERIOD_S:
            self._described_at = now
            frame.append((sc.ROBOT_DESCRIPTION, time.time_ns(), self._description))
        for topic, t_ns, msg in frame:
            data = viewer_json.dumps(msg) if isinstance(msg, dict) else msg
            self.channels[topic].log(data, log_time=t_ns)
        self.messages += len(frame)
        self.frames += 1
        self.flush_ms.append((time.perf_counter() - t0) * 1e3)

    def after(self, hook=None):
        """An ``on_step(ctrl)`` for a runner: ``hook`` (the dashboard; None: none), then a frame, published when
        the next ``leg_control_data`` arrives (:meth:`_on_state`), or at the next step if none has.

        Deferred because the end of a step is where the state stream's next message is due (the step is
        phase-locked to it); a frame built then would delay that message's handling, and an in-process
        sender (``bench loop``'s twin thread) would lose its slot to the frame."""

        def on_step(ctrl) -> None:
            if hook is not None:
                hook(ctrl)
            if self._pending is not None:  # no state since the last step: publish what there is now
                self.flush(self._pending)
            self._pending = ctrl

        return on_step

    def _on_state(self, channel: str, data: bytes) -> None:
        """LCM callback of the state channels: keep the message; the first leg_control_data after a step
        publishes that step's frame."""
        self.feed(channel, data)
        if self._pending is not None and channel == sc.LEG_DATA:
            ctrl, self._pending = self._pending, None
            self.flush(ctrl)

    def close(self) -> None:
        if self._pending is not None:
            self.flush(self._pending)
            self._pending = None
        for lc, sub in self._subs:
            lc.unsubscribe(sub)
        self._subs = []
        self.server.stop()


def _schema(cls) -> foxglove.Schema:
    """The well-known schema of a foxglove.messages class, for a channel that logs its encoded bytes."""
    schema = cls.get_schema()
    return foxglove.Schema(name=schema.name, encoding=schema.encoding, data=schema.data)


def start(port: int, embodiment: Embodiment, host: str = DEFAULT_HOST, name: str = "eat-deploy") -> LiveView:
    """The live view, or a one-line UserError when the port cannot be opened."""
    from eat_deploy.errors import UserError

    try:
        return LiveView(port=port, host=host, embodiment=embodiment, name=name)
    except Exception as exc:  # noqa: BLE001 - the SDK raises its own error type for a busy port
        raise UserError(f"cannot start the Foxglove live view on {host}:{port}: {exc}") from None


__all__ = ["URDF_URI", "LiveView", "start"]
