"""The twin and the controller in one process over ``memq://`` (``eat-deploy demo`` and the tests).

The same :class:`~eat_deploy.control.controller.Controller` as ``eat-deploy run``, in lock step
with a :class:`~sim_twin.server.TwinServer` on one in-process LCM instance (nothing leaves the
process): the twin simulates 20 ms, the controller steps, and so on.
"""

from __future__ import annotations

from pathlib import Path


def build_in_process(
    policy,
    embodiment,
    *,
    seconds: float | None,
    terrain: str = "flat",
    seed: int = 0,
    twin=None,
    log: Path | None = None,
    log_fn=None,
    config_overrides: dict | None = None,
):
    """(loop, controller, server, recorder) for an in-process run; ``log`` records all traffic.

    The twin is a plain one on ``terrain`` seeded with ``seed``, or ``twin``, a prebuilt
    :class:`sim_twin.twin.Twin` (a perturbed one: ``eat-deploy eval --perturb``), whose own terrain and
    seed then hold.
    """
    import lcm

    from eat_deploy.control.controller import Controller, ControllerConfig, LockstepClock
    from eat_deploy.control.runners import InProcessLoop
    from eat_deploy.control.telemetry import LcmRecorder
    from lcm_types.channels import COMMAND, OWN_ESTIMATE, RUN_COMMAND, TELEMETRY
    from sim_twin.server import TwinServer
    from sim_twin.terrain import Terrain
    from sim_twin.twin import TWIN_DT, Twin

    lc = lcm.LCM("memq://")
    if twin is None:
        twin = Twin(embodiment, Terrain(terrain), dt=TWIN_DT, seed=seed)
    server = TwinServer(twin, lc)
    # what this process sends is recorded when sent, not again when memq loops it back
    own = (COMMAND, RUN_COMMAND, TELEMETRY, OWN_ESTIMATE)
    recorder = LcmRecorder(log, lc, own_channels=own) if log else None
    config = ControllerConfig(
        **{"seconds": seconds, "auto_go": True, "inference_limit_s": None, **(config_overrides or {})}
    )
    ctrl = Controller(lc, policy, embodiment, config, clock=LockstepClock(config.period), recorder=recorder, log=log_fn)
    return InProcessLoop(server, ctrl), ctrl, server, recorder


def run_logged(policy, embodiment, *, seconds: float, log: Path, **kw) -> dict:
    """Build, run to its end and close an in-process run that records all traffic to ``log``; the summary."""
    loop, ctrl, server, recorder = build_in_process(policy, embodiment, seconds=seconds, log=log, **kw)
    try:
        loop.run()
    finally:
        ctrl.close()
        server.close()
        recorder.close()
    return ctrl.summary()


def twin_summary(ctrl, server, wall_s: float) -> dict:
    """The controller's summary plus what the twin saw: ``twin_fell`` (and ``fell`` if either fell)."""
    summary = ctrl.summary()
    summary["wall_s"] = round(wall_s, 2)
    summary["twin_fell"] = bool(server.twin.fallen())
    summary["twin_estimator"] = server.twin.estimator  # what state_estimator carried
    summary["fell"] = summary["fell"] or summary["twin_fell"]
    return summary
