"""Twin server throughput: simulated seconds per wall second, against plain ``mj_step``."""

from __future__ import annotations

import os
import time

import lcm
import mujoco
import numpy as np

from sim_twin import robot
from sim_twin.server import TwinServer
from sim_twin.twin import JointCommand, Twin


def _one_core() -> int | None:
    """Pin this process to one core (the measurement's definition); returns the core."""
    try:
        core = sorted(os.sched_getaffinity(0))[-1]
        os.sched_setaffinity(0, {core})
        return core
    except (AttributeError, OSError):
        return None


def measure(seconds: float = 10.0) -> dict:
    """``rtf``: the server loop over memq:// holding a PD stand, publishing at the robot's rates;
    ``raw_rtf``: ``mj_step(nstep=...)`` on the same model and state, no Python in the loop."""
    core = _one_core()
    twin = Twin()
    server = TwinServer(twin, lcm.LCM("memq://"))
    twin.set_command(JointCommand.spi_debug(robot.DEFAULT_POSE, np.full(12, robot.POLICY_KP),
                                            np.full(12, robot.POLICY_KD)))
    server.advance(0.5)  # settle onto the feet
    state = np.empty(mujoco.mj_stateSize(twin.model, mujoco.mjtState.mjSTATE_FULLPHYSICS))
    mujoco.mj_getState(twin.model, twin.data, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    published0 = server.stats.published
    t0 = time.perf_counter()
    server.advance(seconds)
    wall = time.perf_counter() - t0
    published = server.stats.published - published0

    raw = mujoco.MjData(twin.model)
    mujoco.mj_setState(twin.model, raw, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    raw.ctrl[:] = twin.data.ctrl
    n = round(seconds / twin.dt)
    t0 = time.perf_counter()
    mujoco.mj_step(twin.model, raw, nstep=n)
    raw_wall = time.perf_counter() - t0
    rtf, raw_rtf = seconds / wall, seconds / raw_wall
    server.close()
    return {
        "rtf": round(rtf, 2),
        "raw_rtf": round(raw_rtf, 2),
        "ratio": round(rtf / raw_rtf, 3),
        "dt": twin.dt,
        "sim_seconds": seconds,
        "messages_per_sim_s": round(published / seconds, 1),
        "fallen": bool(twin.fallen()),
        "core": core,
    }
