"""The evolution wizard's ``eat-deploy run`` against the twin: Ctrl-C (run's own soft stop, then the wizard saves,
130) and EAT on a suggestion with a 0.15 m tibia (driven, not refused).

The real wizard (``eat-deploy evolve --hardware --launch-run``) against a realtime twin over udpm; the only
change is that the run command it builds also gets ``--no-guard --yes`` and the namespace's URL (a twin,
no guard, no operator at a keyboard).  Namespace only::

    scripts/netns-run python -m pytest -q tests/test_wizard_sigint.py
"""

from __future__ import annotations

import fcntl
import os
import signal
import subprocess
import sys
import termios
import threading
import time
from pathlib import Path

import lcm
import pytest
from conftest import NETNS_URL
from sessions import interrupt_and_wait, wait_for_twin_state
from wire import Wire
from wizard_driver import wizard_argv

from eat_deploy.control import safety
from eat_deploy.evolve.journal import JOURNAL_NAME, read_events
from eat_deploy.evolve.session import Session, SessionConfig
from eat_deploy.exit_codes import ExitCode
from eat_deploy.replay.reader import scan_log
from lcm_types import eat_twin_control_t
from lcm_types.channels import COMMAND, TWIN_CONTROL
from lcm_types.fast import decode_leg_control_command
from sim_twin.server import TwinControl

URL = NETNS_URL
pytestmark = pytest.mark.netns
#: what the run command the wizard builds also gets here (it passes --allow-extrapolation itself)
RUN_ARGS = ["--no-guard", "--yes", "--lcm-url", URL, "--rt-priority", "20"]
#: the wizard's prompts before run starts, each answered y once it is shown (typed earlier, it would be discarded)
BUILT, START = "Build it, then:", "start eat-deploy run"


def _env() -> dict:
    env = dict(os.environ, TERM="dumb", PYTHONUNBUFFERED="1", COLUMNS="300")
    env.pop("LCM_DEFAULT_URL", None)
    return env


def _policy() -> str:
    from eat_deploy.policy.base import bundled_names

    return next((n for n in ("eat", "ppo-single") if n in bundled_names()), "stand")


def _wizard_args(session, policy: str | None = None, seconds: float = 30, seed: int = 0) -> list[str]:
    return wizard_argv(RUN_ARGS, ["--session", str(session), "--hardware", "--launch-run", "--policy",
                                  policy or _policy(), "--run-seconds", f"{seconds:g}", "--iterations", "1",
                                  "--seed", str(seed)])


def _reset() -> None:
    """The twin back to its start (standing in the default pose): the previous test left it crouched on the
    ground."""
    m = eat_twin_control_t()
    m.command = TwinControl.RESET
    lcm.LCM(URL).publish(TWIN_CONTROL, m.encode())
    time.sleep(0.3)


@pytest.fixture(scope="module")
def twin():
    proc = subprocess.Popen([sys.executable, "-m", "eat_deploy.cli", "twin", "--lcm-url", URL, "--quiet",
                             "--rt-priority", "10", "--seconds", "120"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=_env())
    wait_for_twin_state(URL, proc)
    yield proc
    interrupt_and_wait(proc)


class Wizard:
    """The wizard process and what its terminal (a pty) or its pipes show."""

    def __init__(self, session, tty: bool, args: list[str] | None = None) -> None:
        self.session, self.tty, self._out = session, tty, []
        args = args or _wizard_args(session)
        if tty:
            master, slave = os.openpty()
            self.proc = subprocess.Popen(args, stdin=slave, stdout=slave, stderr=slave, env=_env(),
                                         start_new_session=True, preexec_fn=_controlling_terminal)
            os.close(slave)
            self.terminal = master
            self._readers = [threading.Thread(target=self._read_fd, args=(master,), daemon=True)]
        else:
            self.proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                         stderr=subprocess.PIPE, env=_env())
            self._readers = [threading.Thread(target=self._read_fd, args=(f.fileno(),), daemon=True)
                             for f in (self.proc.stdout, self.proc.stderr)]
        for r in self._readers:
            r.start()
        for prompt in (BUILT, START):  # built as shown; start eat-deploy run
            self.answer(prompt, "y")

    def answer(self, prompt: str, line: str, timeout: float = 60) -> None:
        """Type ``line`` once ``prompt`` is shown one more time than so far answered (an operator reads first)."""
        seen = getattr(self, "_answered", {})
        self._answered = seen
        n = seen.get(prompt, 0) + 1
        end = time.monotonic() + timeout
        while self.text().count(prompt) < n:
            assert time.monotonic() < end and self.proc.poll() is None, f"no {prompt!r}: {self.text()}"
            time.sleep(0.02)
        seen[prompt] = n
        time.sleep(0.1)  # the prompt is written just before input() reads
        self.type(line + "\n")

    def type(self, data: str) -> None:
        if self.tty:
            os.write(self.terminal, data.encode())
        else:
            self.proc.stdin.write(data.encode())
            self.proc.stdin.flush()

    def _read_fd(self, fd: int) -> None:
        while True:
            try:
                data = os.read(fd, 4096)
            except OSError:  # the pty once the wizard has exited (EIO)
                data = b""
            if not data:
                return
            self._out.append(data)

    def text(self) -> str:
        return b"".join(self._out).decode(errors="replace")

    def interrupt(self) -> None:
        if self.tty:
            os.write(self.terminal, b"\x03")  # Ctrl-C typed on the terminal
        else:
            self.proc.send_signal(signal.SIGINT)  # to the wizard alone: it forwards one SIGINT to run

    def finish(self, timeout: float = 60) -> int:
        code = self.proc.wait(timeout)
        for r in self._readers:
            r.join(5)
        if self.tty:
            os.close(self.terminal)
        return code


def _controlling_terminal() -> None:
    """In the child, a session leader: the pty on its standard input becomes its controlling terminal."""
    fcntl.ioctl(0, termios.TIOCSCTTY, 0)


def _walking_wizard(tmp_path, tty: bool, walk_s: float = 0.5) -> Wizard:
    """A wizard whose run has walked ``walk_s``; a second try when run stopped by itself first (a stale-state
    stop on a VM stall of the realtime twin, sessions.stopped_on_stale_state)."""
    for attempt in range(2):
        w = Wizard(tmp_path / f"session{attempt}", tty)
        end = time.monotonic() + 60
        while time.monotonic() < end and w.proc.poll() is None and "running for 30 s" not in w.text():
            time.sleep(0.02)
        time.sleep(walk_s)
        if "running for 30 s" in w.text() and "SAFETY" not in w.text() and w.proc.poll() is None:
            return w
        w.proc.kill()
        w.finish()
        assert attempt == 0, w.text()
    raise AssertionError("unreachable")


def _check_the_stop(w: Wizard, wire: Wire, t_signal: float) -> None:
    """run walked until the interrupt, then soft-stopped (one SIGINT: the stand gains, not damping at once) and
    damped last, by its log (send times) and on the wire; the wizard journalled the open trial, which a resume
    returns to."""
    sent = [(e.timestamp / 1e6, float(decode_leg_control_command(e.data)["kp_joint"].max()))
            for e in scan_log(w.session / "trials" / "001" / "run-1.lcm").events if e.channel == COMMAND]
    assert sum(kp == safety.POLICY_KP for t, kp in sent if t < t_signal) >= 10  # walking
    after = [kp for t, kp in sent if t > t_signal + 0.1]
    assert after and safety.POLICY_KP not in after, "a walking command after the interrupt"
    assert safety.STAND_KP in after and after[-1] == 0.0
    heard = wire.kp()
    last_walk = max(i for i, kp in enumerate(heard) if kp == safety.POLICY_KP)
    assert safety.STAND_KP in heard[last_walk:] and heard[-1] == 0.0  # the robot's side: soft stop, damping last
    events = read_events(w.session / JOURNAL_NAME)
    assert [e["event"] for e in events][-2:] == ["build", "rerun"]
    assert "interrupted (Ctrl-C, exit 130)" in events[-1]["reason"]
    s = Session(w.session, readonly=True)
    assert s.pending is not None and s.pending.index == 1 and not s.trials


@pytest.mark.parametrize("tty", [False, True], ids=["sigint-to-the-wizard", "ctrl-c-on-its-terminal"])
def test_ctrl_c_reaches_run_once_run_soft_stops_then_the_wizard_saves_and_exits_130(twin, tmp_path, tty):
    """A SIGINT to the wizard is forwarded to run; a Ctrl-C on the terminal goes to its foreground process group,
    run's while it runs. Either way run gets one SIGINT (a second one would make it damp at once)."""
    _reset()
    wire = Wire(URL)
    try:
        w = _walking_wizard(tmp_path, tty)
        t_signal = time.time()
        w.interrupt()
        code = w.finish()
    finally:
        wire.close()
    text = " ".join(w.text().split())  # a dumb terminal wraps at 80 columns
    assert code == ExitCode.INTERRUPTED, text
    assert "eat-deploy run: interrupted, exit 130 after its soft stop" in text
    assert "interrupted: everything so far is saved in" in text
    _check_the_stop(w, wire, t_signal)


def _first_suggestion_with_a_short_tibia(tmp_path) -> tuple[int, list[float]]:
    """(seed, shape): the first optimiser seed whose first suggestion has a 0.15 m tibia (the box's lower edge,
    5 cm under eat's training range)."""
    for seed in range(60):
        b, _, _ = Session(tmp_path / "probe" / str(seed), SessionConfig(mode="hardware", seed=seed)).suggest()
        if min(b.embodiment.front_tibia, b.embodiment.hind_tibia) < 0.15 + 1e-9:
            return seed, b.embodiment.to_list()
    raise AssertionError("no seed in 0..59 suggests a 0.15 m tibia first")


def _set_twin_shape(shape) -> None:
    lc = lcm.LCM(URL)
    for code in (TwinControl.SET_EMBODIMENT, TwinControl.RESET):
        m = eat_twin_control_t()
        m.command = code
        m.embodiment = [float(v) for v in shape]
        lc.publish(TWIN_CONTROL, m.encode())
        time.sleep(0.3)


def test_eat_is_driven_on_a_suggestion_with_a_015_m_tibia(twin, tmp_path):
    """Every suggestion in the search box runs with EAT: the wizard starts run with --allow-extrapolation (the test
    adds no such option), run warns once and drives the robot; the result records the attempt's log."""
    from eat_deploy.control.setup import default_embodiment
    from eat_deploy.policy.base import bundled_names

    if "eat" not in bundled_names():
        pytest.skip("needs the bundled eat policy")
    seed, shape = _first_suggestion_with_a_short_tibia(tmp_path)
    _set_twin_shape(shape)
    wire, w = Wire(URL), None
    try:
        w = Wizard(tmp_path / "s", tty=True, args=_wizard_args(tmp_path / "s", policy="eat", seconds=2, seed=seed))
        for attempt in range(3):
            end = time.monotonic() + 90
            while "result of trial 1" not in w.text() and w.text().count("r retry") <= attempt:
                assert time.monotonic() < end, w.text()
                assert w.proc.poll() is None, w.text()
                time.sleep(0.05)
            if "result of trial 1" in w.text():
                break
            # run stopped before the policy started: only a VM stall (stale state) earns the one retry
            assert attempt < 2 and ("stale" in w.text() or "the guard stopped" in w.text()), w.text()
            w.answer("r retry", "r")
            w.answer(START, "y")
        w.answer("result of trial 1", "0.4")
        code = w.finish()
    finally:
        wire.close()
        if w is not None and w.proc.poll() is None:  # a failed check above: no wizard (or its run) left behind
            os.killpg(w.proc.pid, signal.SIGKILL)
            w.finish()
        _set_twin_shape(default_embodiment().to_list())
    text = " ".join(w.text().split())
    assert code == 0, text
    assert "outside eat's training range" in text and "not in [0.200, 0.300]" in text  # the build sheet says so
    assert "refused" not in text and "did not start" not in text
    t = Session(w.session, readonly=True).status()["trials"][0]
    run = t["run"]
    assert t["embodiment"] == shape and run["embodiment"] == shape and run["policy"] == "eat"
    # driven (whatever stopped it: the 2 s, or a fall at this shape is a trial too)
    assert run["policy_steps"] >= 50 and run["commands_sent"] >= 50, run
    assert isinstance(run["distance_m"], float) and run["distance_m"] > 0.0 and t["result_m"] == 0.4
    log = w.session / "trials" / "001" / Path(run["log"]).name
    sent = [decode_leg_control_command(e.data)["kp_joint"].max() for e in scan_log(log).events
            if e.channel == COMMAND]
    assert sum(kp == safety.POLICY_KP for kp in sent) >= 50  # the policy's commands, in the trial's own log
    assert sum(kp == safety.POLICY_KP for kp in wire.kp()) >= 50  # and on the robot's side of the wire
