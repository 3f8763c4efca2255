"""Telling this process's own commands from a second sender's on the robot's command channel.

LCM hands a process its own publications back. A command heard that is not one of ours means that
another process also commands the robot, which obeys whichever message came last: ``run``, the
guard and ``calibrate excite`` each count such commands and warn once.
"""

from __future__ import annotations

import collections

#: the one warning, with the channel's name
WARNING = "warning: another process publishes {channel} (the robot obeys whichever came last)"


class OwnCommands:
    """The last ``maxlen`` commands sent, matched against the commands heard on the same channel."""

    def __init__(self, maxlen: int = 256) -> None:
        self._sent: collections.deque[bytes] = collections.deque(maxlen=maxlen)
        self.foreign = 0  #: commands heard that this process did not send

    def sent(self, data: bytes) -> None:
        self._sent.append(data)

    def heard(self, data: bytes) -> bool:
        """Account one command heard on the channel; True for the first foreign one (the moment to warn)."""
        try:
            self._sent.remove(data)  # one of ours, looped back
            return False
        except ValueError:
            self.foreign += 1
            return self.foreign == 1
