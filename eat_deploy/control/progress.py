"""What a :class:`~eat_deploy.control.controller.Controller` run has done so far: travel, heading, policy time.

Distance and displacement come from the run's velocity source (the own estimate's position, or
``state_estimator``'s) from where the policy started, frozen when the policy phase ends; the twin's status
says whether the robot fell and which shape it simulates.
"""

from __future__ import annotations

import numpy as np


class Progress:
    """The bookkeeping half of the controller (a mixin of :class:`~eat_deploy.control.controller.Controller`)."""

    def _update_fell(self) -> None:
        st = self.state.status
        if st is None:
            return
        if st.fell and self._policy_t0 is not None:
            self.fell = True
        if not self._shape_checked:  # a twin reports its shape: it must be the one given to the policy
            self._shape_checked = True
            if max(abs(a - b) for a, b in zip(st.embodiment, self.embodiment.to_list(), strict=True)) > 1e-3:
                self.twin_embodiment_mismatch = list(st.embodiment)
                self.log(
                    f"warning: the twin simulates embodiment {tuple(round(v, 3) for v in st.embodiment)}, "
                    f"the policy is told {self.embodiment}"
                )

    def _track_heading(self, yaw: float) -> None:
        if self._yaw_last is not None:
            self.heading_change += float(np.angle(np.exp(1j * (yaw - self._yaw_last))))
        self._yaw_last = yaw

    def displacement(self) -> float:
        """Horizontal distance (the velocity source's x, y) from where the policy started [m]; frozen at its end."""
        if self._displacement_final is not None:
            return self._displacement_final
        if self._p0 is None or self.state.estimate is None:
            return 0.0
        return float(np.linalg.norm(self._position()[:2] - self._p0[:2]))

    def distance(self) -> float:
        """Forward travel (the velocity source's x) under the policy; frozen when the policy phase ends."""
        if self._distance_final is not None:
            return self._distance_final
        if self._p0 is None or self.state.estimate is None:
            return 0.0
        return float(self._position()[0] - self._p0[0])

    def policy_seconds(self) -> float:
        if self._policy_t0 is None:
            return 0.0
        end = self._policy_t_last if self._policy_t_last is not None else self._policy_t0
        return float(end - self._policy_t0)

    @property
    def foreign_commands(self) -> int:
        """``spi_debug_cmd`` messages heard that this controller did not send (a second sender)."""
        return self.own_commands.foreign


__all__ = ["Progress"]
