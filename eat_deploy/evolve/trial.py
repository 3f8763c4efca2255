"""One evolution trial in the twin: walk forward off a step, score the distance past the edge.

Definition (docs/evolution.md, after the EAT paper's protocol):

* terrain ``Terrain("step", step_height, step_distance=start_before_edge_m)``: the robot starts
  standing in the default pose with its trunk centre at x = 0, the edge ``start_before_edge_m``
  (0.5 m) ahead; beyond the edge the ground is ``step_height`` (0.13 m) lower;
* the fixed policy gets the trial's embodiment (``policy.reset([e])``) and walks from the first
  control step at 50 Hz with the fixed forward command, PD kp 20 / kd 0.5 on the twin's
  actuation law, through the robot's own policy step (``eat_deploy.control.policy_step``: the
  observation the policy's config asks for, the action check, the clamp of the targets);
* it ends at a fall (``Twin.fallen``: trunk on the ground or tilt > 1 rad), at the cap, or
  after ``max_seconds``;
* score = furthest forward trunk position past the edge before the fall, clipped to
  [0, ``cap_m``] (1.5 m); reaching the cap is "walked through".

With ``repeats`` K > 1 the trial is K episodes whose start distances are spread over
``start_spread_m`` (one stride: the edge meets the gait at K phases); the score is their
mean, and "walked through" means every episode reached the cap.  One deterministic episode
is very sensitive to where in the gait cycle the edge comes (docs/evolution.md).
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from sim_twin.embodiment import Embodiment, EmbodimentBox

CAP_M = 1.5
POLICY_DT = 0.02


@dataclass(frozen=True)
class TrialSpec:
    """The evolution task.  The defaults separate controllers (docs/evolution.md, "Choosing the task"):
    at 13 cm and 3 episodes per trial the stock shape fails with every bundled policy, and 13 % of
    random bodies in the search box reach the cap with ``eat``."""

    step_height: float = 0.13
    start_before_edge_m: float = 0.5
    cap_m: float = CAP_M
    max_seconds: float = 12.0
    seed: int = 0
    repeats: int = 3
    start_spread_m: float = 0.15

    def __post_init__(self) -> None:
        if not 1 <= int(self.repeats) <= 50:
            raise ValueError(f"repeats must be in 1..50, got {self.repeats}")
        if self.max_seconds <= 0:
            raise ValueError(f"max_seconds must be positive, got {self.max_seconds}")

    def starts(self) -> list[float]:
        """Start distances of the episodes [m]."""
        k = int(self.repeats)
        return [round(self.start_before_edge_m + self.start_spread_m * j / k, 6) for j in range(k)]

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class TrialOutcome:
    status: str  # "done" or "failed"
    result_m: float | None
    walked_through: bool = False
    fell: bool = False
    reason: str | None = None
    seconds: float = 0.0
    max_x_m: float = 0.0
    episodes: list | None = None  # per-episode results when repeats > 1

    def to_dict(self) -> dict:
        return asdict(self)


def run_twin_trial(policy, embodiment: Embodiment, spec: TrialSpec = TrialSpec()) -> TrialOutcome:
    """Run one trial in-process (Twin + policy_io); deterministic for a given spec and policy."""
    if int(spec.repeats) == 1:
        return run_episode(policy, embodiment, spec, spec.start_before_edge_m)
    eps = [run_episode(policy, embodiment, spec, d) for d in spec.starts()]
    bad = next((e for e in eps if e.status == "failed"), None)
    summary = [{"start_before_edge_m": d, "result_m": e.result_m, "fell": e.fell, "status": e.status}
               for d, e in zip(spec.starts(), eps, strict=True)]
    if bad is not None:
        return TrialOutcome("failed", None, reason=bad.reason, seconds=bad.seconds, episodes=summary)
    mean = round(float(np.mean([e.result_m for e in eps])), 4)
    return TrialOutcome("done", mean, walked_through=all(e.walked_through for e in eps), fell=any(e.fell for e in eps),
                        seconds=round(sum(e.seconds for e in eps), 3), max_x_m=max(e.max_x_m for e in eps),
                        episodes=summary)


def run_episode(policy, embodiment: Embodiment, spec: TrialSpec, start_before_edge_m: float) -> TrialOutcome:
    """One episode: start ``start_before_edge_m`` before the edge, walk, score (module docstring)."""
    from eat_deploy.control import policy_step, safety
    from eat_deploy.policy.base import PolicyError
    from sim_twin import robot
    from sim_twin.terrain import Terrain
    from sim_twin.twin import JointCommand, Twin

    try:
        obs_spec = policy_step.ObsSpec.of(policy)
    except PolicyError as exc:
        return TrialOutcome("failed", None, reason=str(exc))
    twin = Twin(embodiment, Terrain("step", spec.step_height, start_before_edge_m), seed=spec.seed)
    edge = start_before_edge_m
    x0 = float(twin.base_position[0])
    kp, kd = safety.policy_gains()
    substeps = max(1, round(POLICY_DT / twin.dt))
    policy.reset([embodiment])
    last = np.zeros(robot.NUM_JOINTS, dtype=np.float32)
    q_des = robot.DEFAULT_POSE.copy()  # it starts standing: the clamp's first reference, as on the robot
    max_x = x0
    n_steps = int(math.ceil(spec.max_seconds / POLICY_DT))
    fell = False
    t = 0.0
    for _ in range(n_steps):
        s = twin.state()
        r = policy_step.step(policy, obs_spec.observe(s.v_body, s.omega_body, s.quat, s.q, s.qd, last), q_des)
        if not r.ok:  # the robot would be stopped here: a failed trial, with the reason
            reason = r.check.detail if r.action is None else f"bad action: {r.check.detail}"
            return TrialOutcome("failed", None, reason=reason, seconds=t)
        twin.set_command(JointCommand.spi_debug(r.q_des, kp, kd))
        twin.step(substeps)
        t += POLICY_DT
        last, q_des = r.action, r.q_des
        if not np.all(np.isfinite(twin.data.qpos)):
            return TrialOutcome("failed", None, reason="simulation became unstable (non-finite state)", seconds=t)
        if twin.fallen():
            fell = True
            break
        max_x = max(max_x, float(twin.base_position[0]))
        if max_x - edge >= spec.cap_m:
            break
    past = float(np.clip(max_x - edge, 0.0, spec.cap_m))
    walked = past >= spec.cap_m - 1e-9
    return TrialOutcome("done", round(past, 4), walked_through=walked, fell=fell, seconds=round(t, 3),
                        max_x_m=round(max_x, 4))


# --- hardware: start `eat-deploy run` for the operator ----------------------------------------------
def hardware_run_command(morphology: Path, log: Path, controller: str | None, seconds: float | None) -> list[str]:
    """The ``eat-deploy run`` command line for one hardware trial (the operator still types the result).

    Through the guard (no ``--no-guard``): on the robot the operator starts ``eat-deploy guard`` first.
    With ``--allow-extrapolation``: the search box is the operator's choice (the catalogue's
    ``search_ranges``), so every suggestion in it runs; the build sheet says when one is outside the
    policy's training range (:func:`training_range`) and ``run`` warns once."""
    # --force: the wizard reserved this attempt's log itself (an empty file, so a run that never starts still
    # takes its name)
    cmd = [sys.executable, "-m", "eat_deploy.cli", "run", "--morphology", str(morphology), "--log", str(log), "--force",
           "--json", "--allow-extrapolation"]
    if controller:
        cmd += ["--policy", controller]
    if seconds:
        cmd += ["--seconds", f"{seconds:g}"]
    return cmd


def run_log_path(trial_dir: Path) -> Path:
    """The next attempt's LCM log in ``trials/NNN/``: ``run-1.lcm``, ``run-2.lcm``... (a re-run keeps the earlier)."""
    names = (re.fullmatch(r"run-(\d+)\.lcm", f.name) for f in Path(trial_dir).glob("run-*.lcm"))
    taken = [int(m.group(1)) for m in names if m]
    return Path(trial_dir) / f"run-{max(taken, default=0) + 1}.lcm"


def training_range(controller: str | None) -> tuple[str, EmbodimentBox] | None:
    """(policy name, the shapes it was trained on): its training range, or the one shape of a single-shape
    policy, by :func:`eat_deploy.control.safety.embodiment_limits`, the rule ``run``'s own note follows; None
    when it ignores the shape or cannot be loaded here."""
    from eat_deploy.control.safety import embodiment_limits
    from eat_deploy.control.setup import default_policy_name
    from eat_deploy.errors import UserError
    from eat_deploy.policy.base import load_policy

    try:
        name = controller or default_policy_name(walking_only=True)
        trained = embodiment_limits(load_policy(name))[1]
    except (UserError, OSError, ValueError, TypeError, IndexError):  # PolicyError is a UserError; a malformed range
        return None
    return None if trained is None else (Path(str(name)).name, trained)


def start_failure(info: dict) -> str | None:
    """Why ``eat-deploy run`` did not start the trial (its policy never stepped: refused, a usage error, no
    state...), in one line; None when the robot was driven: a trial, whatever its exit code."""
    from eat_deploy.exit_codes import ExitCode

    if int(info.get("policy_steps") or 0) > 0:
        return None
    code = info.get("exit_code")
    reason = info.get("stop_reason") or info.get("error_line")
    if not reason:
        known = {int(c): c.meaning for c in ExitCode}
        reason = known.get(code, "the policy never started") if isinstance(code, int) else "the policy never started"
    return str(reason)


def error_line(stderr_text: str) -> str | None:
    """The one line that says why a command stopped, from its stderr (``error: ...``, ``refused to start: ...``,
    else the last line)."""
    text = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", stderr_text)
    lines = [line.strip(" \t│╭╮╰╯─") for line in text.splitlines()]
    lines = [line for line in lines if line]
    for line in reversed(lines):
        if line.lower().startswith(("error:", "refused to start:")):
            return line
    return lines[-1] if lines else None


#: after Ctrl-C, how long ``run`` may take for its own soft stop and damping (about 3 s) before SIGTERM [s]
RUN_STOP_TIMEOUT_S = 15.0
#: after that SIGTERM (``run`` damps at once), how long before SIGKILL, the last resort [s]
RUN_KILL_TIMEOUT_S = 5.0
_POLL_S = 0.05


class RunInterrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM while ``eat-deploy run`` ran; ``run`` has stopped (exit code, its JSON summary or None)."""

    def __init__(self, exit_code: int | None, summary: dict | None) -> None:
        super().__init__(f"eat-deploy run interrupted (exit {exit_code})")
        self.exit_code = exit_code
        self.summary = summary


def launch_hardware_run(cmd: list[str], stderr_tail: list[str] | None = None) -> tuple[int, dict | None]:
    """Run ``eat-deploy run`` attached to this terminal; (exit code, its JSON summary or None).

    ``stderr_tail``: ``run``'s stderr is passed through to this one as it comes and its last part is
    appended there too (for :func:`error_line`: why a run stopped before its JSON summary).

    ``run`` gets a process group of its own, the terminal's foreground group while it runs (when this
    process has the terminal), so a Ctrl-C on the terminal reaches ``run`` alone, once: it soft-stops,
    damps and exits 130.  A SIGINT or SIGTERM sent to this process is forwarded to ``run`` as one SIGINT
    each (a second one: ``run`` damps at once).  Either way this waits for ``run``'s own stop: after
    ``RUN_STOP_TIMEOUT_S`` a SIGTERM, after ``RUN_KILL_TIMEOUT_S`` more a SIGKILL.  Then, if interrupted
    (or ``run`` exited 130), :class:`RunInterrupted`: a KeyboardInterrupt the caller saves its state on.
    (``subprocess.run`` would SIGKILL ``run`` on KeyboardInterrupt: the robot would keep its last command.)
    """
    import json
    import signal

    from eat_deploy.exit_codes import ExitCode

    proc: list[subprocess.Popen] = []
    signals: list[float] = []

    def forward(signum, frame) -> None:
        signals.append(time.monotonic())
        if proc and proc[0].poll() is None:
            proc[0].send_signal(signal.SIGINT)

    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    tee = None
    try:
        err, env = None, None
        if stderr_tail is not None:
            read_end, err = os.pipe()
            tee = threading.Thread(target=_tee, args=(read_end, stderr_tail), daemon=True)
            tee.start()
            if _is_tty(sys.stderr):  # run's colours, as on the terminal
                env = dict(os.environ, FORCE_COLOR="1")
        try:
            proc.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True, process_group=0,
                                         env=env))
        finally:
            if err is not None:
                os.close(err)  # run holds the write end; the tee ends at its exit
        if signals:  # before run existed
            proc[0].send_signal(signal.SIGINT)
        with _terminal_to(proc[0].pid):
            out = _wait_for_run(proc[0], signals)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if tee is not None:
            tee.join(5)
    summary = None
    for line in reversed(out.strip().splitlines()):
        try:
            summary = json.loads(line)
            break
        except json.JSONDecodeError:
            continue
    summary = summary if isinstance(summary, dict) else None
    if signals or proc[0].returncode == ExitCode.INTERRUPTED:
        raise RunInterrupted(proc[0].returncode, summary)
    return proc[0].returncode, summary


#: how much of run's stderr :func:`launch_hardware_run` keeps [characters]
STDERR_TAIL_CHARS = 8000


def _tee(fd: int, tail: list[str]) -> None:
    """Copy ``fd`` (run's stderr) to this process's stderr as it comes; keep its last part in ``tail``."""
    import codecs

    decoder = codecs.getincrementaldecoder("utf-8")(errors="replace")
    kept = ""
    try:
        while data := os.read(fd, 4096):
            text = decoder.decode(data)
            try:
                sys.stderr.write(text)
                sys.stderr.flush()
            except (OSError, ValueError):  # our stderr is gone: keep reading so run never blocks
                pass
            kept = (kept + text)[-STDERR_TAIL_CHARS:]
    except OSError:
        pass
    finally:
        os.close(fd)
        tail.append(kept)


def _is_tty(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


def _wait_for_run(proc: subprocess.Popen, signals: list[float]) -> str:
    """``run``'s stdout once it has exited; after a forwarded signal, SIGTERM then SIGKILL if it hangs."""
    import signal

    escalation = [(RUN_STOP_TIMEOUT_S, signal.SIGTERM), (RUN_STOP_TIMEOUT_S + RUN_KILL_TIMEOUT_S, signal.SIGKILL)]
    while True:
        try:
            return proc.communicate(timeout=_POLL_S)[0] or ""  # retried: nothing read so far is lost
        except subprocess.TimeoutExpired:
            pass
        if signals and escalation and time.monotonic() - signals[0] >= escalation[0][0]:
            proc.send_signal(escalation.pop(0)[1])


@contextmanager
def _terminal_to(pgid: int):
    """While inside, the terminal's foreground process group is ``pgid`` (if this process has the terminal)."""
    import signal

    fd = next((f for f in (0, 1, 2) if _in_foreground(f)), None)
    try:
        if fd is not None:
            os.tcsetpgrp(fd, pgid)
    except OSError:  # run has already exited (its group is gone)
        fd = None
    if fd is None:
        yield
        return
    try:
        yield
    finally:  # taking the terminal back from the background: SIGTTOU must not stop this process
        old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTTOU})
        try:
            os.tcsetpgrp(fd, os.getpgrp())
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _in_foreground(fd: int) -> bool:
    """``fd`` is a terminal whose foreground process group is this process's."""
    try:
        return os.isatty(fd) and os.tcgetpgrp(fd) == os.getpgrp()
    except OSError:  # not our controlling terminal
        return False
