"""Live terminal dashboard of the controller (rich), refreshed a few times a second.

Shown by ``eat-deploy run`` / ``demo`` unless ``--quiet`` or ``--json``.  Rendering happens
right after a control step (never on a timer thread), so it cannot delay a command.
"""

from __future__ import annotations

import time

from rich.console import Console
from rich.live import Live
from rich.text import Text

from eat_deploy.control.controller import Controller, Mode

_MODE_STYLE = {
    Mode.WAITING: "yellow",
    Mode.STANDING_UP: "cyan",
    Mode.READY: "bold cyan",
    Mode.POLICY: "bold green",
    Mode.DAMPING: "bold red",
    Mode.STOPPED: "red",
}


def render(ctrl: Controller) -> Text:
    """The dashboard as one block of text (cheap: a rich Table costs 5-10 ms per render)."""
    s = ctrl.summary()
    leg = ctrl.state.leg
    age = (ctrl.clock() - leg.received_at) * 1e3 if leg is not None else float("nan")
    inf, lat = s["inference_p99_ms"], s["state_to_command_p99_ms"]
    bad = sum(s["malformed_packets"].values())
    events = s["safety_events"]
    rows = [
        ("mode", f"[{_MODE_STYLE[ctrl.mode]}]{ctrl.mode.name.lower()}[/]"),
        ("policy time", f"{s['seconds']:.1f} s" + (f" / {ctrl.config.seconds:g} s" if ctrl.config.seconds else "")),
        ("distance / speed", f"{s['distance_m']:+.2f} m   {s['speed_mps']:+.2f} m/s"),
        ("loop", f"{s['loop_hz']:.1f} Hz   misses {s['deadline_misses']}   skipped {s['skipped_periods']}"),
        ("state age", f"{age:.1f} ms   seq {leg.sequence if leg else 0}"),
        ("inference p99", "-" if inf is None else f"{inf:.2f} ms"),
        ("state->command p99", "-" if lat is None else f"{lat:.2f} ms"),
        ("malformed packets", f"[red]{bad}[/]" if bad else "0"),
        ("safety events", "[red]" + "; ".join(e["name"] for e in events) + "[/]" if events else "none"),
    ]
    lines = [f"[bold]eat-deploy[/]  policy {s['policy']}  embodiment {tuple(s['embodiment'])}"]
    lines += [f"  [dim]{k:<20}[/] {v}" for k, v in rows]
    if ctrl.mode == Mode.READY:
        lines.append("  [bold]press Enter (or gamepad A/Start) to start the policy; Ctrl-C aborts[/]")
    return Text.from_markup("\n".join(lines))


class Dashboard:
    """``with Dashboard(console) as d: ... d.update(ctrl)`` after each step."""

    def __init__(self, console: Console, refresh_hz: float = 4.0) -> None:
        self.console = console
        self.interval = 1.0 / refresh_hz
        self._live: Live | None = None
        self._last = 0.0

    def __enter__(self) -> Dashboard:
        self._live = Live(console=self.console, auto_refresh=False, transient=False)
        self._live.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self._live is not None:
            self._live.__exit__(*exc)
            self._live = None

    def update(self, ctrl: Controller, force: bool = False) -> None:
        now = time.monotonic()
        if self._live is None or (not force and now - self._last < self.interval):
            return
        self._last = now
        self._live.update(render(ctrl), refresh=True)
