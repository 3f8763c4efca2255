"""``eat-deploy bench loop``: control-loop timing of ``run`` against the twin, off the network.

The twin server runs in a thread of this process, paced to the wall clock in 2 ms ticks
(the robot's 500 Hz leg-controller rate: one ``leg_control_data`` + ``state_estimator``
per tick, not a burst per 20 ms).  Twin and controller each have their own ``memq://``
instance, joined by a two-way bridge that forwards the state channels to the controller
and ``spi_debug_cmd`` to the twin, so the controller runs exactly as in ``eat-deploy run``
(``run_realtime``: its own monotonic 50 Hz clock, select on the LCM fd) and nothing touches
a network interface.

Figures (targets in parentheses): ``deadline_misses`` (0; a command more than half a period
late), ``jitter_p99_ms`` (<= 1 ms; |step start - scheduled time|), ``state_to_command_p99_ms``
(<= 2 ms; newest ``leg_control_data`` received -> command published).  Caveat: the twin's
Python thread shares the GIL with the controller, which a real deployment (controller alone
in its process, robot elsewhere) does not; the switch interval is lowered to 0.2 ms.
"""

from __future__ import annotations

import os
import sys
import threading
import time

import lcm

from eat_deploy.control.controller import Controller, ControllerConfig
from eat_deploy.control.runners import run_realtime
from eat_deploy.control.state import COMMAND, LEG_DATA, STATE_ESTIMATOR, TWIN_STATUS
from eat_deploy.realtime import set_realtime_priority
from sim_twin import lcm_io
from sim_twin.embodiment import STOCK, Embodiment

TWIN_TICK_S = 0.002


class TwinThread(threading.Thread):
    """A ``TwinServer`` paced to the wall clock in 2 ms ticks, on its own memq instance."""

    def __init__(self, lc_twin: lcm.LCM, embodiment: Embodiment) -> None:
        super().__init__(name="twin", daemon=True)
        from sim_twin.server import TwinServer
        from sim_twin.twin import TWIN_DT, Twin

        self.lc = lc_twin
        self.server = TwinServer(Twin(embodiment, dt=TWIN_DT), lc_twin)
        self.stop = threading.Event()
        self.overruns = 0
        self.ticks = 0
        self.rt_priority = 0

    def run(self) -> None:
        if self.rt_priority > 0:  # a preempted GIL holder would stall the controller (priority inversion)
            set_realtime_priority(self.rt_priority)
        t_next = time.monotonic()
        while not self.stop.is_set():
            self.server.advance(TWIN_TICK_S)
            lcm_io.drain(self.lc)  # forward everything published this tick
            self.ticks += 1
            t_next += TWIN_TICK_S
            delay = t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                self.overruns += 1
                if delay < -0.05:  # far behind: re-anchor instead of bursting
                    t_next = time.monotonic()


def measure_loop(
    seconds: float = 60.0, policy=None, embodiment: Embodiment | None = None, rt_priority: int = 0
) -> dict:
    """Run the realtime controller against the twin thread for ``seconds`` under the policy.

    ``rt_priority`` > 0 puts the controller thread (only) on SCHED_FIFO, as ``run --rt-priority``.
    """
    from eat_deploy.policy.base import load_policy

    policy = policy or load_policy("stand")
    e = embodiment or Embodiment.from_sequence(getattr(policy, "config", {}).get("embodiment", STOCK.to_list()))
    lc_twin, lc_ctrl = lcm.LCM("memq://"), lcm.LCM("memq://")
    for ch in (LEG_DATA, STATE_ESTIMATOR, TWIN_STATUS):
        lc_twin.subscribe(ch, lambda c, d: lc_ctrl.publish(c, d))
    lc_ctrl.subscribe(COMMAND, lambda c, d: lc_twin.publish(c, d))
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(0.0002)
    twin = TwinThread(lc_twin, e)
    ctrl = Controller(lc_ctrl, policy, e, ControllerConfig(seconds=seconds, auto_go=True), clock=time.monotonic)
    twin.rt_priority = max(0, rt_priority - 1)
    twin.start()
    problem = set_realtime_priority(rt_priority)
    t0 = time.monotonic()
    try:
        run_realtime(ctrl, keyboard=False)
    finally:
        twin.stop.set()
        twin.join(timeout=2.0)
        sys.setswitchinterval(old_switch)
        if rt_priority > 0 and problem is None:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        ctrl.close()
    s = ctrl.summary()
    return {
        "seconds": s["seconds"],
        "policy": s["policy"],
        "embodiment": s["embodiment"],
        "loop_hz": s["loop_hz"],
        "deadline_misses": s["deadline_misses"],
        "skipped_periods": s["skipped_periods"],
        "jitter_p99_ms": s["jitter_p99_ms"],
        "jitter_max_ms": s["jitter_max_ms"],
        "wake_lateness_p99_ms": s["wake_lateness_p99_ms"],
        "period_jitter_p99_ms": s["period_jitter_p99_ms"],
        "state_to_command_p50_ms": s["state_to_command_p50_ms"],
        "state_to_command_p99_ms": s["state_to_command_p99_ms"],
        "state_to_command_max_ms": s["state_to_command_max_ms"],
        "inference_p50_ms": s["inference_p50_ms"],
        "inference_p99_ms": s["inference_p99_ms"],
        "safety_events": s["safety_events"],
        "fell": s["fell"],
        "twin_tick_overruns": twin.overruns,
        "twin_ticks": twin.ticks,
        "wall_s": round(time.monotonic() - t0, 2),
        "transport": "memq (twin thread + bridge, same process)",
        "rt_priority": rt_priority if problem is None else 0,
        "rt_priority_error": problem,
    }
