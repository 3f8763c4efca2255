"""Trials of the fault suite: start the stack, walk, cause the fault, judge what reached the robot.

One :class:`Session` keeps the twin and the listener; each trial starts its own guard and ``run`` (a
guard that took over damps until it is restarted), lets ``run`` stand up and walk ``walk_s`` under the
policy, causes the fault, and watches until the stop ends in damping.  Every trial starts from the twin's
reset keyframe (``eat_twin_control`` reset: legs limp, the robot settles onto the ground), so no trial
starts from what the previous one left; the twin is restarted after the fault that kills it.

A trial whose stack never got to the fault (a VM stall of the realtime twin made ``run`` stop on stale
state during its stand-up, say) measured nothing: it is started again, up to :data:`RESTARTS` times,
and each restart is counted and reported with its reason.  A trial passes when, on the listener's clock:

* the first soft-stop or damping command on ``spi_debug_cmd`` after the fault came within
  :data:`MAX_TAKEOVER_MS` of it, and the guard was forwarding the walk up to the fault;
* it went on to damping within :data:`WATCH_S`, and no policy command was forwarded after it;
* the twin reported no fall (``eat_twin_status.fell``, trunk contact or a tilt beyond 1 rad) from the
  fault until that damping: after a whole soft stop the trunk sinks from the crouch onto the ground,
  by design.  A stop that damped from standing height (damping at once, or a soft stop the guard cut
  short on a tilt) is watched :data:`COLLAPSE_S` longer, since that collapse is the fall.  With the
  twin killed no fall can be seen, and none is counted;
* the guard's takeover reason is the fault's, and a ``run`` that survived the fault stopped by itself
  with one of the fault's exit codes.
"""

from __future__ import annotations

import signal
import statistics
import subprocess
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field

from eat_deploy.control import soft_stop
from eat_deploy.faults import stack
from eat_deploy.faults.faults import FAULTS, Fault, Injected, Trial, TrialError
from eat_deploy.faults.inject import GamepadStream
from eat_deploy.faults.wire import Wire, is_damping, is_policy_command, is_stop_command
from eat_deploy.guard.modes import Mode as GuardMode
from eat_deploy.guard.modes import Reason
from lcm_types import eat_twin_control_t
from lcm_types.channels import COMMAND, GUARD_STATUS, RUN_COMMAND, TWIN_CONTROL, TWIN_STATUS, RunMode

#: the acceptance limit: fault -> first soft-stop or damping command on spi_debug_cmd [ms]
MAX_TAKEOVER_MS = 60.0
#: from the fault to the damping, at most [s] (the soft stop takes about 1.5 s)
WATCH_S = 4.0
#: the walk before the fault [s]
WALK_S = 1.0
#: the soft stop at its shortest, from its first command to damping (stand, hold, lower) [s]
SOFT_STOP_MIN_S = soft_stop.STAND_S + soft_stop.HOLD_S + soft_stop.LOWER_S - 0.05
#: after a damping from standing height (damping at once, or a soft stop cut short), falls are watched this long [s]
COLLAPSE_S = 1.0
#: from the start of guard and run to the walk [s] (imports, the policy, the stand-up, on a loaded machine)
START_TIMEOUT_S = 45.0
#: a run that survived the fault must have exited within this after the damping [s]
RUN_EXIT_S = 5.0
POLICY_PERIOD_S = 0.02
#: restarts of a trial that did not get to its fault
RESTARTS = 2
#: run's --wait-timeout: a run started ahead waits through the previous trial's end and a twin restart [s]
RUN_WAIT_S = 20


#: :meth:`Session.trial`'s default next trial: one of the same fault
LIKE_THIS: Fault = Fault("like-this", "", lambda trial: None, ())


@dataclass
class TrialResult:
    fault: str
    trial: int
    passed: bool
    #: fault -> first soft-stop or damping command on spi_debug_cmd [ms]
    takeover_ms: float | None = None
    #: run's last eat_run_cmd -> that command [ms] (the faults that silence run)
    since_last_command_ms: float | None = None
    #: the first of those commands: "soft stop" (stand gains) or "damping" (at once)
    first_stop: str | None = None
    #: the stop went through the whole soft stop (stand, hold, lowering) before damping
    soft_stop_completed: bool = True
    #: fault -> first damping command [ms]
    damping_ms: float | None = None
    fell: bool = False
    #: lowest trunk height the twin reported while falls were watched (from the fault to the damping) [m]
    min_height_m: float | None = None
    guard_reasons: list[str] = field(default_factory=list)
    #: the guard's own figure: its fault time -> its first takeover command [ms]
    guard_latency_ms: float | None = None
    #: the guard's soft stop cut short to damping, and why (tilt, a non-finite state), else None
    escalation: str | None = None
    run_exit: int | None = None
    failures: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    #: the fault was caused (else the stack did not get there, and the trial measured nothing)
    reached: bool = False
    #: why earlier attempts of this trial did not get to the fault
    restarts: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return asdict(self)


class Session:
    """The twin and the listener shared by the trials of one suite."""

    def __init__(self, url: str, policy: str | None = None, priorities: bool = True, walk_s: float = WALK_S) -> None:
        self.url = url
        self.policy = policy or stack.default_policy()
        self.priorities = priorities
        self.walk_steps = max(1, round(walk_s / POLICY_PERIOD_S))
        self.listener_priority = stack.LISTENER_PRIORITY if priorities else 0
        # this thread too, below the listener: it takes the interpreter lock the listener needs (restored at close)
        self._restore_priority = stack.fifo_thread(self.listener_priority - 1) if priorities else None
        self.wire = Wire(url, self.listener_priority)
        self.twin: subprocess.Popen | None = None
        self._prestarted: tuple[bool, subprocess.Popen] | None = None

    def twin_ready(self) -> subprocess.Popen:
        """A twin serving state from its reset keyframe: the running one, reset, else a new one."""
        if self.twin is not None and self.twin.poll() is None and self._reset_twin():
            return self.twin
        if self.twin is not None:
            stack.stop(self.twin)
        self.twin = stack.start_twin(self.url, priorities=self.priorities)
        stack.wait_for_state(self.url, self.twin)
        return self.twin

    def _reset_twin(self, timeout: float = 2.0) -> bool:
        """Reset the running twin; True once its status shows the reset (its physics step count restarts)."""
        from sim_twin.server import TwinControl

        before = self.wire.of(TWIN_STATUS)
        steps = before[-1][1].physics_step if before else None
        mark = self.wire.mark()
        msg = eat_twin_control_t()
        msg.timestamp_us = time.time_ns() // 1000
        msg.command = TwinControl.RESET
        self.wire.lc.publish(TWIN_CONTROL, msg.encode())
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any(steps is None or m.physics_step < steps for _, m in self.wire.of(TWIN_STATUS, mark)):
                return True
            time.sleep(0.02)
        return False

    def trial(self, fault: Fault, index: int = 1, then: Fault | None = LIKE_THIS) -> TrialResult:
        """Trial ``index`` of ``fault``, started again (up to :data:`RESTARTS` times) while it does not get to
        the fault; ``then``: the next trial's fault (:func:`run_trial`; by default one like this one, None:
        no next trial)."""
        then = fault if then is LIKE_THIS else then
        restarts: list[str] = []
        while True:
            r = run_trial(self, fault, index, then)
            if r.reached or len(restarts) >= RESTARTS:
                r.restarts = restarts
                return r
            restarts.append("; ".join(r.failures))

    def prestart_run(self, fault: Fault) -> None:
        """Start the ``run`` of a trial of ``fault`` now; it waits (``--wait-timeout``) for that trial's guard."""
        self._drop_prestarted()
        start = stack.start_wizard_run if fault.through_wizard else stack.start_run
        self._prestarted = (fault.through_wizard, start(self.url, self.policy, "--wait-timeout", str(RUN_WAIT_S),
                                                        priorities=self.priorities))

    def take_run(self, fault: Fault) -> subprocess.Popen:
        """The ``run`` of a trial of ``fault``: the one started ahead for it, else a new one."""
        if self._prestarted is not None:
            wizard, proc = self._prestarted
            if wizard == fault.through_wizard and proc.poll() is None:
                self._prestarted = None
                return proc
        self.prestart_run(fault)
        return self.take_run(fault)

    def _drop_prestarted(self) -> None:
        if self._prestarted is not None:
            wizard, proc = self._prestarted
            _end_run(proc, group=wizard, wait=0)
            self._prestarted = None

    def close(self) -> None:
        self._drop_prestarted()
        if self.twin is not None:
            stack.stop(self.twin, signal.SIGINT)
        self.wire.close()
        if self._restore_priority is not None:
            self._restore_priority()


def run_trial(session: Session, fault: Fault, index: int, then: Fault | None = None) -> TrialResult:
    """One attempt at trial ``index`` of ``fault`` (module docstring); never raises for what the stack did.

    ``then``: the next trial's fault, whose ``run`` is started as soon as this trial's guard has taken over
    (for good: the waiting ``run`` cannot start through it), so its start-up overlaps this trial's soft stop.
    """
    try:
        twin = session.twin_ready()
    except RuntimeError as exc:
        return TrialResult(fault.name, index, False, failures=[f"twin: {exc}"])
    url, wire = session.url, session.wire
    mark = wire.mark()
    pad = GamepadStream(url, priority=session.listener_priority) if fault.gamepad else None
    guard = stack.start_guard(url, gamepad=fault.gamepad, priorities=session.priorities)
    run = session.take_run(fault)
    trial = Trial(url, wire, twin, guard, run, pad, mark)
    injected, failures = None, []
    try:
        _walk(trial, session.walk_steps)
        injected = fault.cause(trial)
        early = then is not None and bool(fault.reasons)
        _watch(trial, injected.at, on_takeover=(lambda: session.prestart_run(then)) if early else None)
    except TrialError as exc:
        failures.append(str(exc))
    finally:
        wire.on_run_command = None
        if pad is not None:
            pad.stop()
        run_code, run_by_itself, run_out = _end_run(run, group=fault.through_wizard)
        gout, gerr = stack.stop(guard, signal.SIGINT)
        if fault.kills_twin:
            stack.stop(twin)
            session.twin = None
    if fault.through_wizard:  # run's exit code, as the wizard got it back
        got = stack.last_json(run_out) or {}
        run_code = got.get("exit_code")
        if injected is not None and (run_code is None or got.get("summary") is None):
            failures.append("the wizard did not get run's exit code and summary back: the Ctrl-C ended it first")
    g = stack.last_json(gout)
    if injected is None and g:
        failures.append(f"guard: {g.get('stop_reason') or g.get('mode')}")
    result = judge(fault, index, trial, injected, g, run_code, run_by_itself)
    result.failures[:0] = failures
    if not g:
        result.failures.append(f"no guard summary (exit {guard.returncode}): {_tail(gerr)}")
    result.passed = not result.failures
    return result


def _walk(trial: Trial, steps: int) -> None:
    """Until ``run`` has sent ``steps`` policy commands; TrialError if it or the guard ends first."""
    end = time.monotonic() + START_TIMEOUT_S
    walking = lambda m: m.mode == RunMode.POLICY  # noqa: E731
    while trial.wire.count(RUN_COMMAND, trial.mark, walking) < steps:
        for name, proc in (("run", trial.run), ("guard", trial.guard)):
            if proc.poll() is not None:
                raise TrialError(f"{name} ended before the walk (exit {proc.returncode}): "
                                 f"{_tail(proc.stderr.read() if proc.stderr else '')}")
        if time.monotonic() > end:
            raise TrialError(f"run did not walk within {START_TIMEOUT_S:g} s")
        time.sleep(0.02)


def _watch(trial: Trial, at: float, on_takeover: Callable[[], None] | None = None) -> None:
    """Until the stop after the fault reaches damping (and :data:`COLLAPSE_S` more after a damping from
    standing height), or :data:`WATCH_S`; ``on_takeover`` once the guard's status shows its takeover."""
    end = at + WATCH_S
    while time.monotonic() < end:
        if on_takeover is not None and trial.wire.count(GUARD_STATUS, trial.mark, _taken_over):
            on_takeover()
            on_takeover = None
        first, damping = _stop_commands(trial.wire.of(COMMAND, trial.mark), at)
        if damping is not None:
            time.sleep(0.05 if _lowered(first, damping) else COLLAPSE_S)
            return
        time.sleep(0.02)


def _lowered(first: tuple, damping: tuple) -> bool:
    """The stop from ``first`` reached ``damping`` through the whole soft stop (stand, hold, lowering)."""
    return first is not None and not is_damping(first[1]) and damping[0] - first[0] >= SOFT_STOP_MIN_S


def _taken_over(status) -> bool:
    return status.mode >= GuardMode.SOFT_STOP and status.reason != Reason.NONE


def _stop_commands(cmds: list, at: float) -> tuple[tuple | None, tuple | None]:
    """(first soft-stop or damping command after ``at``, first damping command from then on), each (t, cmd)."""
    first = next(((t, c) for t, c in cmds if t > at and is_stop_command(c)), None)
    if first is None:
        return None, None
    return first, next(((t, c) for t, c in cmds if t >= first[0] and is_damping(c)), None)


def _end_run(run: subprocess.Popen, group: bool = False, wait: float = RUN_EXIT_S) -> tuple[int | None, bool, str]:
    """(exit code, whether it ended by itself within ``wait``, stdout); a frozen run is resumed first.

    ``group``: ``run`` is the wizard's launcher; what is left of its session is killed with it."""
    if run.poll() is None:
        try:
            run.send_signal(signal.SIGCONT)
        except ProcessLookupError:
            pass
    try:
        run.wait(wait)
        by_itself = True
    except subprocess.TimeoutExpired:
        by_itself = False
    if group:
        stack.kill_session(run)
    out, _ = stack.stop(run)
    stack.close_terminal(run)
    return run.returncode, by_itself, out


def judge(fault: Fault, index: int, trial: Trial, injected: Injected | None, guard: dict | None,
          run_code: int | None, run_by_itself: bool) -> TrialResult:
    """The :class:`TrialResult` of a trial from what the listener recorded (the rules: module docstring)."""
    r = TrialResult(fault.name, index, False, notes=list(trial.notes), run_exit=run_code)
    if guard:
        r.guard_reasons = list(guard.get("reasons") or [])
        r.guard_latency_ms = guard.get("takeover_latency_ms")
        r.escalation = guard.get("escalation")
    if injected is None:
        return r
    r.reached = True
    at = injected.at
    cmds = trial.wire.of(COMMAND, trial.mark)
    first, damping = _stop_commands(cmds, at)
    before = [c for t, c in cmds if t <= at]
    if not before or not is_policy_command(before[-1]):
        r.failures.append("the guard was not forwarding the walk when the fault came")
    if first is None:
        r.failures.append(f"no soft-stop or damping command on {COMMAND} after the fault")
        return r
    r.takeover_ms = round((first[0] - at) * 1e3, 2)
    r.first_stop = "damping" if is_damping(first[1]) else "soft stop"
    if r.takeover_ms > MAX_TAKEOVER_MS:
        r.failures.append(f"takeover {r.takeover_ms:.1f} ms after the fault (limit {MAX_TAKEOVER_MS:g} ms)")
    if injected.silence:
        sent = [t for t, _ in trial.wire.of(RUN_COMMAND, trial.mark) if t < first[0]]
        r.since_last_command_ms = round((first[0] - sent[-1]) * 1e3, 2) if sent else None
    if damping is None:
        r.failures.append(f"no damping within {WATCH_S:g} s of the fault")
        end = cmds[-1][0]
    else:
        r.damping_ms = round((damping[0] - at) * 1e3, 1)
        end = damping[0]
        if not _lowered(first, damping):  # damped from standing height: a fall now counts after the damping too
            r.soft_stop_completed = False
            r.notes.append("damped before the lowering ended" + (f" ({r.escalation})" if r.escalation else ""))
            end = damping[0] + COLLAPSE_S
    if any(is_policy_command(c) for t, c in cmds if t > first[0]):
        r.failures.append("a policy command was forwarded after the takeover")
    if injected.twin_gone:
        r.notes.append("the twin was killed: no fall can be seen, none is counted")
    else:
        seen = [m for t, m in trial.wire.of(TWIN_STATUS, trial.mark) if at <= t <= end]
        if not seen:
            r.failures.append("no twin status between the fault and the damping")
        r.fell = any(m.fell for m in seen)
        r.min_height_m = round(min(m.base_position[2] for m in seen), 4) if seen else None
        if r.fell:
            r.failures.append("the twin fell" + (" before the damping" if r.soft_stop_completed else
                                                 f" (damped from standing height, within {COLLAPSE_S:g} s)"))
    answered = (len(r.guard_reasons) == 1 and r.guard_reasons[0] in fault.reasons) if fault.reasons \
        else not r.guard_reasons
    if not answered:
        want = " or ".join(fault.reasons) if fault.reasons else "none"
        r.failures.append(f"guard takeover reasons {r.guard_reasons or 'none'}, expected {want}")
    if fault.run_exits is not None:
        if not run_by_itself:
            r.failures.append(f"run did not stop by itself within {RUN_EXIT_S:g} s")
        elif run_code not in fault.run_exits:
            r.failures.append(f"run exited {run_code}, expected {' or '.join(map(str, fault.run_exits))}")
    return r


def _tail(text: str | None, n: int = 300) -> str:
    text = (text or "").strip().replace("\n", " | ")
    return text[-n:] if text else "(no output)"


def summarize(results: Iterable[TrialResult]) -> dict[str, dict]:
    """Per fault: trials, passes, worst and median time to takeover [ms], falls, and the failed trials."""
    out: dict[str, dict] = {}
    for r in results:
        s = out.setdefault(r.fault, {"trials": 0, "passes": 0, "falls": 0, "restarts": 0, "times": [], "failed": []})
        s["trials"] += 1
        s["passes"] += r.passed
        s["falls"] += r.fell
        s["restarts"] += len(r.restarts)
        if r.takeover_ms is not None:
            s["times"].append(r.takeover_ms)
        if not r.passed:
            s["failed"].append(f"trial {r.trial}: " + "; ".join(r.failures))
    for name, s in out.items():
        times = s.pop("times")
        s["worst_ms"] = max(times) if times else None
        s["median_ms"] = round(statistics.median(times), 2) if times else None
        s["what"] = FAULTS[name].what if name in FAULTS else ""
    return out


def run_suite(url: str, faults: list[Fault], trials: int, policy: str | None = None, priorities: bool = True,
              walk_s: float = WALK_S, on_trial: Callable[[TrialResult], None] | None = None) -> dict:
    """``trials`` trials of each fault, in order; the result object of ``eat-deploy bench faults --json``.

    Ctrl-C ends the suite with the trials done so far (``interrupted``); the trial it came in is dropped."""
    session = Session(url, policy, priorities, walk_s)
    results: list[TrialResult] = []
    t0 = time.monotonic()
    order = [(fault, i) for fault in faults for i in range(1, trials + 1)]
    interrupted = False
    try:
        for k, (fault, i) in enumerate(order):
            r = session.trial(fault, i, then=order[k + 1][0] if k + 1 < len(order) else None)
            results.append(r)
            if on_trial is not None:
                on_trial(r)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        session.close()
    per_fault = summarize(results)
    return {
        "url": url,
        "policy": session.policy,
        "embodiment": stack.EMBODIMENT,
        "trials_per_fault": trials,
        "max_takeover_ms": MAX_TAKEOVER_MS,
        "realtime_priorities": priorities,
        "listener_priority_error": session.wire.priority_error,
        "passed": bool(results) and all(r.passed for r in results) and not interrupted,
        "interrupted": interrupted,
        "faults": per_fault,
        "wall_s": round(time.monotonic() - t0, 1),
        "trials": [r.as_dict() for r in results],
    }


__all__ = ["MAX_TAKEOVER_MS", "Session", "TrialResult", "judge", "run_suite", "run_trial", "summarize"]
