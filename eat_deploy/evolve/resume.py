"""Open an evolution session from the command line's options: resume the one in the folder, or start one.

On resume, every option given explicitly must match what the session was started with (the
session refuses otherwise); options left out keep the session's values.  A new twin session
without ``--policy`` takes the first bundled walking policy.
"""

from __future__ import annotations

from pathlib import Path

from eat_deploy.errors import UserError


def open_session(session_dir: Path, *, twin: bool | None, policy: str | None, seed: int | None,
                 iterations: int | None, initial_points: int | None, catalogue: Path | None,
                 step_height: float | None, step_distance: float | None, max_seconds: float | None,
                 stop_at_cap: bool | None = None, repeats: int | None = None):
    """Resume the session in ``session_dir`` (explicit options must match) or start one; holds its lock."""
    from eat_deploy.control.setup import default_policy_name
    from eat_deploy.evolve.journal import JOURNAL_NAME, read_events
    from eat_deploy.evolve.session import Session, SessionConfig
    from eat_deploy.evolve.trial import TrialSpec

    trial_given = {"step_height": step_height, "start_before_edge_m": step_distance, "max_seconds": max_seconds,
                   "repeats": repeats}
    trial_given = {k: v for k, v in trial_given.items() if v is not None}
    if read_events(session_dir / JOURNAL_NAME):
        expect = {"mode": None if twin is None else ("twin" if twin else "hardware"), "controller": policy,
                  "seed": seed, "n_initial_points": initial_points}
        expect = {k: v for k, v in expect.items() if v is not None}
        expect.update({f"trial.{k}": v for k, v in trial_given.items()})
        return Session(session_dir, iterations=iterations, catalogue_path=catalogue, expect=expect,
                       stop_at_cap=stop_at_cap, lock=True)
    mode = "twin" if twin else "hardware"
    if mode == "twin" and policy is None:
        policy = default_policy_name(walking_only=True)
    try:
        spec = TrialSpec(seed=seed or 0, **trial_given)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    trial = spec.to_dict() if mode == "twin" else {k: v for k, v in spec.to_dict().items()
                                                   if k in ("step_height", "cap_m")}
    cfg = SessionConfig(mode=mode, controller=policy, seed=seed or 0,
                        iterations=iterations or 20, n_initial_points=initial_points or 5, trial=trial,
                        cap_m=spec.cap_m, stop_at_cap=stop_at_cap)
    return Session(session_dir, cfg, catalogue_path=catalogue, lock=True)


def is_twin_session(session_dir: Path) -> bool:
    """Whether the session in ``session_dir`` (if any) was started in the twin."""
    from eat_deploy.evolve.journal import JOURNAL_NAME, read_events

    ev = read_events(session_dir / JOURNAL_NAME)
    return bool(ev and ev[0].get("config", {}).get("mode") == "twin")
