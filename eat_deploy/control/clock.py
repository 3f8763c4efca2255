"""The controller's period and the clock of lock-step and in-process runs."""

from __future__ import annotations

#: one policy step [s] (50 Hz)
PERIOD_S = 0.02


class LockstepClock:
    """Controller time for lock-step and in-process runs: ``k * period`` for the k-th step.

    Messages received between step k-1 and step k are stamped with step k's time, so a state
    that arrived during the last period has age 0 and each period without one adds ``period``.
    """

    def __init__(self, period: float = PERIOD_S) -> None:
        self.period = period
        self.k = 1

    def __call__(self) -> float:
        return self.k * self.period

    def next_tick(self) -> float:
        return self.k * self.period

    def advance(self) -> None:
        self.k += 1


__all__ = ["PERIOD_S", "LockstepClock"]
