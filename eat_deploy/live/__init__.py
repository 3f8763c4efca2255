"""The live Foxglove view of ``run``, ``bench loop`` and the twin, and the Foxglove schemas of the MCAP export.

:mod:`eat_deploy.live.scene` builds the messages (the one builder, also used by ``replay --export-mcap``),
:mod:`eat_deploy.live.server` runs foxglove-sdk's WebSocket server; ``layout.json`` is the shipped layout.
Needs the ``[foxglove]`` extra (foxglove-sdk).
"""

from __future__ import annotations

from typing import Annotated

import typer

#: foxglove-sdk's default port, the one Foxglove's "Open connection" dialog proposes
DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"

#: the options of every command with a live view (run, twin, bench loop)
FoxgloveFlag = Annotated[bool, typer.Option(
    "--foxglove", help="Serve a live Foxglove view (WebSocket, ws://127.0.0.1:PORT; needs the foxglove extra; "
    "docs/robot.md, 'Live view in Foxglove').")]
FoxglovePort = Annotated[int, typer.Option(
    min=0, max=65535, help="Port of the --foxglove live view (0: any free port, printed at start).")]
FoxgloveHost = Annotated[str, typer.Option(
    help="Address the --foxglove live view listens on (default: this computer only).")]
