"""The faults: how each one is caused, and what the stack must answer it with.

Each :class:`Fault` acts on a running :class:`Trial` (twin, guard, a walking ``run``, the listener)
and returns when it was caused (:class:`Injected`, on the listener's clock).  The rules every trial is
judged by are in :mod:`eat_deploy.faults.suite`; a fault adds which takeover reasons of the guard
answer it, and which exit codes of ``run`` are its own stop.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from eat_deploy.exit_codes import ExitCode
from eat_deploy.faults import stack
from eat_deploy.faults.inject import GamepadStream, Impersonator, nan_target, skipped_sequence, target_out_of_limits
from eat_deploy.faults.wire import Wire
from lcm_types import eat_run_cmd_t
from lcm_types.channels import RUN_COMMAND

#: how long ``run`` is frozen in the SIGSTOP fault [s]
SIGSTOP_S = 0.2
#: how long ``run`` stays frozen after an injected command, before SIGCONT [s]
FROZEN_AFTER_INJECTION_S = 0.1
#: ``run`` stops by itself after a fault it survives: on stale state, or at the guard's takeover
RUN_STOPS = (int(ExitCode.STALE), int(ExitCode.TAKEOVER))


class TrialError(RuntimeError):
    """The trial could not cause its fault (the stack did not get there): a failed trial, with why."""


@dataclass
class Trial:
    """One trial's processes, handed to a fault; ``mark``: the listener's first event of this trial."""

    url: str
    wire: Wire
    twin: subprocess.Popen
    guard: subprocess.Popen
    run: subprocess.Popen
    pad: GamepadStream | None
    mark: int
    notes: list[str] = field(default_factory=list)


@dataclass
class Injected:
    at: float  #: when the fault was caused (listener clock)
    twin_gone: bool = False  #: the twin was killed: no fall can be seen
    silence: bool = False  #: ``run`` fell silent: also measure from its last command


@dataclass(frozen=True)
class Fault:
    name: str
    what: str  #: one line, for the table and the docs
    cause: Callable[[Trial], Injected]
    reasons: tuple[str, ...]  #: the guard's takeover reasons that answer it (empty: no takeover, run's own stop)
    run_exits: tuple[int, ...] | None = RUN_STOPS  #: run's exit codes that are its own stop (None: run is killed)
    gamepad: bool = False  #: the guard watches the gamepad, and a scripted gamepad streams
    kills_twin: bool = False
    through_wizard: bool = False  #: ``run`` is launched by the evolution wizard's launcher


def kill_run(trial: Trial) -> Injected:
    at = time.monotonic()
    os.kill(trial.run.pid, signal.SIGKILL)
    return Injected(at, silence=True)


def freeze_run(trial: Trial) -> Injected:
    at = time.monotonic()
    os.kill(trial.run.pid, signal.SIGSTOP)
    time.sleep(SIGSTOP_S)
    os.kill(trial.run.pid, signal.SIGCONT)
    return Injected(at, silence=True)


def kill_twin(trial: Trial) -> Injected:
    at = time.monotonic()
    os.kill(trial.twin.pid, signal.SIGKILL)
    trial.twin.wait(5)
    return Injected(at, twin_gone=True)


def stop_gamepad(trial: Trial) -> Injected:
    last = trial.pad.stop()
    if last is None:
        raise TrialError("the scripted gamepad never sent")
    return Injected(last)


def interrupt_wizard(trial: Trial) -> Injected:
    """Ctrl-C typed on the wizard's terminal (:func:`eat_deploy.faults.stack.ctrl_c`)."""
    at = time.monotonic()
    stack.ctrl_c(trial.run)
    return Injected(at)


def in_runs_name(make: Callable[[eat_run_cmd_t], eat_run_cmd_t]) -> Callable[[Trial], Injected]:
    """A fault that is one bad command in ``run``'s name (:class:`eat_deploy.faults.inject.Impersonator`)."""

    def cause(trial: Trial) -> Injected:
        imp = Impersonator(trial.wire, trial.run.pid, make)
        imp.arm()
        if not imp.done.wait(2.0):
            trial.wire.on_run_command = None
            raise TrialError("no policy command from run to follow")
        time.sleep(FROZEN_AFTER_INJECTION_S)
        resumed = time.monotonic()
        imp.resume_run()
        # while frozen, nothing but the injected command may follow run's last one
        events = trial.wire.events
        after = next(i for i in range(trial.mark, len(events)) if events[i][2] is imp.after)
        between = [m for t, c, m in events[after + 1:] if c == RUN_COMMAND and t < resumed]
        if any(m.encode() != imp.data for m in between):
            # run's next command went out before the freeze: the guard judged that one, not the injected
            raise TrialError("run's next command raced the injected one (the freeze came late)")
        return Injected(imp.sent_at)

    return cause


FAULTS: dict[str, Fault] = {f.name: f for f in (
    Fault("kill-run", "kill -9 of run mid-walk", kill_run, ("silence",), run_exits=None),
    Fault("stop-run", f"run frozen (SIGSTOP) for {SIGSTOP_S * 1e3:.0f} ms, then SIGCONT", freeze_run, ("silence",)),
    Fault("kill-twin", "the twin (the robot's state) killed: run and the guard see stale state", kill_twin,
          ("stale_state", "silence"), kills_twin=True),
    Fault("gamepad-stopped", "the gamepad stream (interface) stops; the guard watches it", stop_gamepad,
          ("stale_gamepad",), gamepad=True),
    Fault("nan-action", "a command with a NaN target in run's name", in_runs_name(nan_target), ("bad_command",)),
    Fault("out-of-limits", "a command with a knee target 0.5 rad beyond its limit in run's name",
          in_runs_name(target_out_of_limits), ("bad_command",)),
    Fault("sequence-gap", "a command in run's name that skips a sequence number", in_runs_name(skipped_sequence),
          ("sequence",)),
    Fault("wizard-ctrl-c", "Ctrl-C on the evolution wizard's terminal while it runs run: run's own soft stop, "
          "through the guard", interrupt_wizard, (), run_exits=(int(ExitCode.INTERRUPTED),), through_wizard=True),
)}

__all__ = ["FAULTS", "Fault", "Injected", "Trial", "TrialError"]
