"""The stack as separate processes: ``eat-deploy twin``, ``eat-deploy guard`` and a guarded ``eat-deploy run``.

Each is the installed command line (``python -m eat_deploy.cli``), started with an explicit
``--lcm-url`` (``$LCM_DEFAULT_URL`` is removed from the children's environment, so no child can drift
to another network) and its stdout/stderr piped: the guard and ``run`` print one JSON object at exit.

Real-time priorities (SCHED_FIFO, as on the robot; ``priorities=False``: normal scheduling): the guard
highest, since it is what answers a fault, then ``run``, then the twin, whose physics would otherwise
keep a core busy ahead of both.  The guard is started at its priority already (``chrt``, where
util-linux has it), not only from its ``--rt-priority`` on: on a loaded machine its imports otherwise
take seconds of each trial.  ``run`` is not: its imports take over a second of CPU, and real-time
tasks that use 95 % of a second (``sched_rt_runtime_us``) are all throttled for the rest of it, the
twin with them, which ``run`` then sees as 50 ms of stale state.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable

import lcm

from eat_deploy.realtime import set_realtime_priority
from lcm_types.channels import LEG_DATA
from sim_twin import lcm_io
from sim_twin.lcm_net import LcmUrl, network_refusal

CLI = [sys.executable, "-m", "eat_deploy.cli"]
#: the shape of the twin and of ``run``'s embodiment in every trial
EMBODIMENT = "0.3,0.2,0.2"
TWIN_PRIORITY, RUN_PRIORITY, GUARD_PRIORITY = 10, 20, 30
#: the listener's and the scripted gamepad's threads: above the stack, so that what they time is the
#: stack's answer, not their own wait for a core
LISTENER_PRIORITY = 40


def host_only_refusal(url: str) -> str | None:
    """None for a udpm URL with ttl=0 (multicast that never leaves the host), else the one-line reason.

    Faults are injected on purpose: damping, a kill, bad commands, a fake robot state.  None of it may
    reach a lab network where a robot listens; memq:// and file:// cannot carry separate processes."""
    try:
        parsed = LcmUrl.parse(url)
    except ValueError as exc:
        return f"bad LCM URL: {exc}"
    if parsed.provider != "udpm":
        return f"refusing {parsed}: the fault suite runs separate processes, which only udpm connects"
    return network_refusal(url, remedy="run inside scripts/netns-run (the fault suite has no --allow-network)")


def fifo_thread(priority: int) -> Callable[[], None] | None:
    """SCHED_FIFO ``priority`` for the calling thread, reset to normal in the processes it starts
    (SCHED_RESET_ON_FORK); the function that restores what it had, or None where it is refused (or 0).

    The suite's own threads share one interpreter lock: a normal-priority thread that holds it while the
    machine's other work preempts it would hold up the listener's timestamps (a priority inversion)."""
    if priority <= 0:
        return None
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
    except (OSError, AttributeError):
        return None
    return lambda: os.sched_setscheduler(0, policy, param)


def priority_problem(priority: int = LISTENER_PRIORITY) -> str | None:
    """Why SCHED_FIFO ``priority`` is refused here (None: it is granted), tried in a thread of its own."""
    found: list[str | None] = []
    t = threading.Thread(target=lambda: found.append(set_realtime_priority(priority)))
    t.start()
    t.join()
    return found[0]


def child_env() -> dict:
    env = dict(os.environ, TERM="dumb", PYTHONUNBUFFERED="1")
    env.pop("LCM_DEFAULT_URL", None)
    return env


def start_cli(*args: str, fifo: int = 0) -> subprocess.Popen:
    """``eat-deploy ARGS`` in a child process, stdout and stderr piped (text); ``fifo``: started at that
    SCHED_FIFO priority (:func:`at_priority`)."""
    return subprocess.Popen([*at_priority(fifo), *CLI, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=child_env())


def at_priority(fifo: int) -> list[str]:
    """The prefix that starts a command at SCHED_FIFO ``fifo`` (``chrt -f``); none for 0 or without chrt."""
    chrt = shutil.which("chrt") if fifo > 0 else None
    return [chrt, "-f", str(fifo)] if chrt else []


def _priority(value: int, priorities: bool) -> list[str]:
    return ["--rt-priority", str(value if priorities else 0)]


def start_twin(url: str, *args: str, priorities: bool = True) -> subprocess.Popen:
    """A realtime twin of the test shape, quiet (``--json`` among ``args`` for its summary)."""
    return start_cli("twin", "--lcm-url", url, "--quiet", *_priority(TWIN_PRIORITY, priorities),
                     "--embodiment", EMBODIMENT, *args)


def start_guard(url: str, *args: str, gamepad: bool = False, priorities: bool = True) -> subprocess.Popen:
    """The guard with ``--json``; without ``gamepad`` it does not watch the ``interface`` stream."""
    watch = [] if gamepad else ["--no-gamepad"]
    return start_cli("guard", "--lcm-url", url, *watch, "--json", *_priority(GUARD_PRIORITY, priorities), *args,
                     fifo=GUARD_PRIORITY if priorities else 0)


def run_args(url: str, policy: str, *args: str, priorities: bool = True) -> list[str]:
    """The arguments of a guarded ``eat-deploy run`` that walks at once (``--yes``) and prints ``--json``.

    ``--no-gamepad``: ``run`` walks the policy's fixed command instead of steering from the sticks (the
    scripted gamepad of the gamepad fault is there for the guard to watch, with neutral sticks)."""
    return ["run", "--lcm-url", url, "--policy", policy, "--embodiment", EMBODIMENT, "--yes", "--json",
            "--no-gamepad", *_priority(RUN_PRIORITY, priorities), *args]


def start_run(url: str, policy: str, *args: str, priorities: bool = True) -> subprocess.Popen:
    return start_cli(*run_args(url, policy, *args, priorities=priorities))


def start_wizard_run(url: str, policy: str, *args: str, priorities: bool = True) -> subprocess.Popen:
    """The same ``run``, launched by the evolution wizard's launcher (:mod:`eat_deploy.faults.wizard`) in a
    session of its own, whose controlling terminal is a new pseudo-terminal: the returned process's
    ``terminal`` attribute is its master side, where :func:`ctrl_c` types the operator's Ctrl-C."""
    master, slave = os.openpty()
    cmd = [*CLI, *run_args(url, policy, *args, priorities=priorities)]
    try:
        proc = subprocess.Popen([sys.executable, "-m", "eat_deploy.faults.wizard", "--tty", os.ttyname(slave), *cmd],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_env(),
                                start_new_session=True)
    except BaseException:
        os.close(master)
        raise
    finally:
        os.close(slave)
    proc.terminal = master
    return proc


def ctrl_c(proc: subprocess.Popen) -> None:
    """Ctrl-C on the terminal of :func:`start_wizard_run`: its line discipline sends SIGINT to the foreground
    process group (the wizard's, or the one the wizard handed the terminal to)."""
    os.write(proc.terminal, b"\x03")


def kill_session(proc: subprocess.Popen) -> None:
    """SIGKILL to every process of the session ``proc`` leads (started with a session of its own), whatever
    process groups they have moved to (the wizard gives ``run`` a group of its own)."""
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()  # after "pid (comm)": state ppid pgrp session ...
        except OSError:
            continue
        if int(fields[3]) == proc.pid:
            try:
                os.kill(int(entry.name), signal.SIGKILL)
            except ProcessLookupError:
                pass


def close_terminal(proc: subprocess.Popen) -> None:
    fd = getattr(proc, "terminal", None)
    if fd is not None:
        os.close(fd)
        proc.terminal = None


def default_policy() -> str:
    """The policy ``run`` walks with: the bundled ``eat``, else ``ppo-single``, else ``stand``."""
    from eat_deploy.policy.base import bundled_names

    return next((n for n in ("eat", "ppo-single") if n in bundled_names()), "stand")


def stop(proc: subprocess.Popen, sig: int = signal.SIGKILL, timeout: float = 10.0) -> tuple[str, str]:
    """Send ``sig`` unless it has exited, then its (stdout, stderr); SIGKILL when it outlasts ``timeout``."""
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate(timeout=5)


def last_json(text: str | None) -> dict | None:
    """The last line of ``text`` that is a JSON object (a command's ``--json`` summary), else None."""
    for line in reversed((text or "").strip().splitlines()):
        try:
            obj = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(obj, dict):
            return obj
    return None


def wait_for_state(url: str, twin: subprocess.Popen, timeout: float = 30.0) -> None:
    """Block until ``twin`` publishes ``leg_control_data``; RuntimeError (with its stderr) if it does not.

    ``run`` and the guard refuse after their ``--wait-timeout`` without state, and the twin's start-up
    (the MuJoCo model compile) can take seconds on a loaded machine: start them once it serves."""
    lc, seen = lcm.LCM(url), []
    sub = lc.subscribe(LEG_DATA, lambda channel, data: seen.append(channel))
    end = time.monotonic() + timeout
    try:
        while not seen and time.monotonic() < end and twin.poll() is None:
            lcm_io.handle_timeout(lc, 100)
    finally:
        lc.unsubscribe(sub)
    if not seen:
        why = ""
        if twin.poll() is not None:
            why = f" (exited {twin.returncode}: {(twin.stderr.read() if twin.stderr else '').strip()})"
        raise RuntimeError(f"no state from the twin within {timeout:g} s{why}")


__all__ = [
    "CLI",
    "at_priority",
    "EMBODIMENT",
    "child_env",
    "close_terminal",
    "ctrl_c",
    "default_policy",
    "fifo_thread",
    "host_only_refusal",
    "kill_session",
    "last_json",
    "priority_problem",
    "run_args",
    "start_cli",
    "start_guard",
    "start_run",
    "start_twin",
    "start_wizard_run",
    "stop",
    "wait_for_state",
]
