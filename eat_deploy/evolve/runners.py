"""How an evolution session runs its trials: in the twin (measured here) or on the robot (``eat-deploy run``).

A twin session fixes its policy's weights: :func:`policy_fingerprint` is recorded with every trial,
and :func:`check_fingerprint` warns when they changed since the session's earlier trials.
"""

from __future__ import annotations

import hashlib


def policy_fingerprint(policy: str) -> str:
    """First 12 hex digits of the SHA-256 of the checkpoint's files (to notice a retrained policy)."""
    from eat_deploy.policy.base import resolve

    h = hashlib.sha256()
    for f in sorted(p for p in resolve(policy).iterdir() if p.is_file()):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:12]


def check_fingerprint(session, console) -> str:
    """The session policy's fingerprint; warns when the session's earlier trials used other weights."""
    fp = policy_fingerprint(session.config.controller)
    seen = {t.extra.get("policy") for t in session.trials if t.extra.get("policy")}
    if seen and seen != {fp}:
        console.print(f"warning: {session.config.controller} has changed since earlier trials of this session "
                      f"(weights {', '.join(sorted(seen))} -> {fp}); results are not comparable")
    return fp


def twin_runner(policy_name: str, trial: dict):
    """``build -> TrialOutcome``: the session's twin trial for one build, with the policy loaded once."""
    from eat_deploy.control.setup import resolve_policy
    from eat_deploy.evolve.trial import TrialSpec, run_twin_trial

    policy = resolve_policy(policy_name)
    spec = TrialSpec(**trial)
    return lambda build: run_twin_trial(policy, build.embodiment, spec)


def hardware_launcher(run_seconds: float | None):
    """``(session, build, index) -> info``: start ``eat-deploy run`` on the built robot, with its files (each
    attempt its own log); ``info`` is run's JSON summary with ``exit_code``, ``log``, ``morphology`` and, when
    run printed no summary, ``error_line`` (its last word on stderr)."""
    from eat_deploy.evolve.trial import error_line, hardware_run_command, launch_hardware_run
    from eat_deploy.evolve.wizard import write_trial_files

    def launch(session, build, index) -> dict:
        morph, log = write_trial_files(session, build, index)
        cmd = hardware_run_command(morph, log, session.config.controller, run_seconds)
        tail: list[str] = []
        code, summary = launch_hardware_run(cmd, stderr_tail=tail)
        info = dict(summary or {})
        info.setdefault("exit_code", code)
        info["log"] = str(log)
        info["morphology"] = str(morph)
        if summary is None:
            info["error_line"] = error_line("".join(tail))
        return info

    return launch


__all__ = ["check_fingerprint", "hardware_launcher", "policy_fingerprint", "twin_runner"]
