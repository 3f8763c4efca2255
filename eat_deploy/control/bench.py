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

:func:`compare_live` (``bench loop --foxglove``) measures the loop with and without the Foxglove live
view publishing in one run: ``run --foxglove``'s wiring, a client in a second process subscribed to
every topic (:mod:`eat_deploy.live.client`), the publishing switched on and off every second, each
policy step counted under the condition it ran in; both figures and their difference are reported.
Interleaving keeps the comparison fair on a shared machine, whose load drifts between two runs.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import lcm
import numpy as np

from eat_deploy.control.controller import Controller, ControllerConfig
from eat_deploy.control.modes import Mode
from eat_deploy.control.runners import run_realtime
from eat_deploy.realtime import set_realtime_priority
from lcm_types.channels import COMMAND, IMU, LEG_DATA, STATE_ESTIMATOR, TWIN_STATUS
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
        # ground truth on state_estimator: the controller observes its own estimate, and the robot's filter would
        # cost this thread (the controller's process) 175 us a tick
        self.server = TwinServer(Twin(embodiment, dt=TWIN_DT, estimator="cheater"), lc_twin)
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
    seconds: float = 60.0, policy=None, embodiment: Embodiment | None = None, rt_priority: int = 0, live=None,
    on_step=None, velocity: str = "own",
) -> dict:
    """Run the realtime controller against the twin thread for ``seconds`` under the policy.

    ``rt_priority`` > 0 puts the controller thread (only) on SCHED_FIFO, as ``run --rt-priority``.
    ``live``: an ``eat_deploy.live.server.LiveView`` wired as ``run --foxglove`` wires it (``on_step``: the
    runner's hook instead of its flush).
    """
    from eat_deploy.policy.base import load_policy

    policy = policy or load_policy("stand")
    e = embodiment or Embodiment.from_sequence(getattr(policy, "config", {}).get("embodiment", STOCK.to_list()))
    lc_twin, lc_ctrl = lcm.LCM("memq://"), lcm.LCM("memq://")
    for ch in (LEG_DATA, STATE_ESTIMATOR, IMU, TWIN_STATUS):
        lc_twin.subscribe(ch, lambda c, d: lc_ctrl.publish(c, d))
    lc_ctrl.subscribe(COMMAND, lambda c, d: lc_twin.publish(c, d))
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(0.0002)
    twin = TwinThread(lc_twin, e)
    config = ControllerConfig(seconds=seconds, auto_go=True, velocity=velocity)
    ctrl = Controller(lc_ctrl, policy, e, config, clock=time.monotonic)
    if live is not None:
        from eat_deploy.live.scene import INCOMING

        live.listen(lc_ctrl, INCOMING)
        ctrl.telemetry.taps.append(live.feed)
        on_step = on_step or live.after()
    twin.rt_priority = max(0, rt_priority - 1)
    twin.start()
    problem = set_realtime_priority(rt_priority)
    t0 = time.monotonic()
    frames0 = live.frames if live is not None else 0
    try:
        run_realtime(ctrl, keyboard=False, on_step=on_step)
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
        "policy_steps": s["policy_steps"],
        "exit_code": s["exit_code"],
        "stop_reason": s["stop_reason"],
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
        **(_live_figures(live, frames0) if live is not None else {}),
    }


#: the figures compared between the loop without and with the live view publishing
COMPARED = ("deadline_misses", "skipped_periods", "state_to_command_p50_ms", "state_to_command_p99_ms",
            "jitter_p99_ms", "inference_p99_ms")
#: compare_live switches the live view's publishing on and off this often [s]
ALTERNATE_S = 1.0


class Alternation:
    """The runner's on_step of a side-by-side run: a feature is on in every other ``period``-long block
    (``switch(ctrl, on)`` turns it on or off), and each policy step's figures go to the condition it ran under
    (the condition changes only here, so the steps since the previous call all ran under the one set then)."""

    def __init__(self, switch, names: tuple[str, str], period: float = ALTERNATE_S) -> None:
        self.switch, self.names, self.period = switch, names, period
        self.on = False
        self.t0: float | None = None
        self.pools = {c: {"state_to_command_ms": [], "lateness_ms": [], "inference_ms": [], "skipped_periods": 0,
                          "policy_steps": 0} for c in names}
        self._seen = (0, 0, 0, 0)

    def __call__(self, ctrl) -> None:
        st = ctrl.stats
        now = (len(st.state_to_command_ms), len(st.lateness_ms), len(st.inference_ms), st.skipped_periods)
        policy = ctrl.mode == Mode.POLICY
        if policy and self.t0 is None:
            self.t0 = time.monotonic()
        if policy and self._seen[0] > 0:  # samples of this block's condition (the first step's warm-up left out)
            pool = self.pools[self.names[self.on]]
            pool["state_to_command_ms"] += st.state_to_command_ms[self._seen[0]:now[0]]
            pool["lateness_ms"] += st.lateness_ms[self._seen[1]:now[1]]
            pool["inference_ms"] += st.inference_ms[self._seen[2]:now[2]]
            pool["skipped_periods"] += now[3] - self._seen[3]
            pool["policy_steps"] += now[0] - self._seen[0]
        self._seen = now
        if self.t0 is not None:
            self.on = int((time.monotonic() - self.t0) / self.period) % 2 == 1
        self.switch(ctrl, self.on)

    def figures(self, condition: str) -> dict:
        from eat_deploy.control.controller import MISS_LATENESS_S

        p = self.pools[condition]
        pct = lambda v, q: round(float(np.percentile(v, q)), 4) if v else None  # noqa: E731
        jitter = [abs(v) for v in p["lateness_ms"]]
        return {
            "policy_steps": p["policy_steps"],
            "deadline_misses": sum(v > MISS_LATENESS_S * 1e3 for v in p["lateness_ms"]),
            "skipped_periods": p["skipped_periods"],
            "state_to_command_p50_ms": pct(p["state_to_command_ms"], 50),
            "state_to_command_p99_ms": pct(p["state_to_command_ms"], 99),
            "state_to_command_max_ms": round(max(p["state_to_command_ms"]), 4) if p["state_to_command_ms"] else None,
            "jitter_p99_ms": pct(jitter, 99),
            "inference_p99_ms": pct(p["inference_ms"], 99),
        }

    def result(self, run: dict) -> dict:
        """The run, either condition's figures and their difference (second - first)."""
        off, on = (self.figures(c) for c in self.names)
        return {"run": run, self.names[0]: off, self.names[1]: on,
                "difference": {k: _minus(on.get(k), off.get(k)) for k in COMPARED}, "alternate_s": self.period}


def live_switch(live):
    """:class:`Alternation`'s switch for the live view: it publishes (as run does, on the next state) when on."""
    publish = live.after()

    def switch(ctrl, on: bool) -> None:
        live.paused = not on
        if on:
            publish(ctrl)
    return switch


def estimator_switch(ctrl, on: bool) -> None:
    """:class:`Alternation`'s switch for the own velocity estimate: updated on every leg message when on, not at all
    when off (the run observes the robot's estimate throughout, so only the cost changes)."""
    ctrl.state.velocity = ctrl.velocity if on else None


def compare_estimator(seconds: float, policy=None, embodiment: Embodiment | None = None,
                      rt_priority: int = 0) -> dict:
    """One run of ``2 * seconds`` under ``--velocity robot`` with the own estimate's updates switched off and on every
    second (:class:`Alternation`): its cost on the control loop, side by side."""
    alternation = Alternation(estimator_switch, ("without", "estimator"))
    run = measure_loop(2 * seconds, policy, embodiment, rt_priority, on_step=alternation, velocity="robot")
    return alternation.result(run)


def compare_live(seconds: float, policy=None, embodiment: Embodiment | None = None, rt_priority: int = 0,
                 subscribe_timeout: float = 20.0) -> dict:
    """One run of ``2 * seconds`` with the live view wired in and a client subscribed in another process; its
    publishing alternates off and on every second (:class:`Alternation`).  Returns the run, the figures of
    either condition and their difference (foxglove - plain)."""
    from eat_deploy.live.server import LiveView

    live = LiveView(port=0, embodiment=embodiment or STOCK, name="eat-deploy bench loop")
    client = subprocess.Popen([sys.executable, "-m", "eat_deploy.live.client", str(live.port), str(2 * seconds + 120)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    alternation = Alternation(live_switch(live), ("plain", "foxglove"))
    try:
        end = time.monotonic() + subscribe_timeout
        while not live.watched() and time.monotonic() < end and client.poll() is None:
            time.sleep(0.05)
        if not live.watched():
            raise RuntimeError("the live view's client did not subscribe "
                               f"({client.stderr.read() if client.poll() is not None else 'timeout'})")
        run = measure_loop(2 * seconds, policy, embodiment, rt_priority, live=live, on_step=alternation)
    finally:
        live.close()  # the client sees the server go and prints what it received
        try:
            out, _ = client.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            client.kill()
            out, _ = client.communicate()
    received = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
    run["client_messages"] = received.get("messages", 0)
    run["client_topics"] = received.get("topics", {})
    return alternation.result(run)


def _live_figures(live, frames0: int) -> dict:
    ms = np.asarray(live.flush_ms[frames0:] if len(live.flush_ms) >= frames0 else live.flush_ms)
    return {"live_frames": live.frames - frames0,
            "live_flush_p50_ms": round(float(np.percentile(ms, 50)), 4) if ms.size else None,
            "live_flush_p99_ms": round(float(np.percentile(ms, 99)), 4) if ms.size else None}


def _minus(a, b):
    if a is None or b is None:
        return None
    return round(a - b, 4)
