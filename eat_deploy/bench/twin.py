"""Twin server throughput: simulated seconds per wall second, against plain ``mj_step``."""

from __future__ import annotations

import os
import statistics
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


def _standing_server() -> tuple[Twin, TwinServer]:
    """A stock twin behind a memq:// server, holding a PD stand (policy gains), settled 0.5 s."""
    twin = Twin()
    server = TwinServer(twin, lcm.LCM("memq://"))
    twin.set_command(JointCommand.spi_debug(robot.DEFAULT_POSE, np.full(12, robot.POLICY_KP),
                                            np.full(12, robot.POLICY_KD)))
    server.advance(0.5)
    return twin, server


def _raw_seconds(twin: Twin, seconds: float) -> float:
    """Wall time of ``mj_step(nstep=...)`` over ``seconds`` from the twin's current state and controls."""
    kind = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.empty(mujoco.mj_stateSize(twin.model, kind))
    mujoco.mj_getState(twin.model, twin.data, state, kind)
    raw = mujoco.MjData(twin.model)
    mujoco.mj_setState(twin.model, raw, state, kind)
    raw.ctrl[:] = twin.data.ctrl
    t0 = time.perf_counter()
    mujoco.mj_step(twin.model, raw, nstep=round(seconds / twin.dt))
    return time.perf_counter() - t0


def measure(seconds: float = 10.0, rounds: int = 5) -> dict:
    """``rtf``: the server loop over memq:// holding a PD stand, publishing at the robot's rates;
    ``raw_rtf``: ``mj_step(nstep=...)`` on the same model and state, no Python in the loop.

    The time is split into ``rounds`` pairs (server, then raw from the server's state), and each
    figure is the median over the pairs: a burst of load from elsewhere on a shared VM then
    spoils one pair, not the result.  ``rtf_min`` / ``ratio_min`` report the worst pair.
    """
    core = _one_core()
    twin, server = _standing_server()
    chunk = seconds / rounds
    rtfs, raws, published = [], [], 0
    for _ in range(rounds):
        before = server.stats.published
        t0 = time.perf_counter()
        server.advance(chunk)
        rtfs.append(chunk / (time.perf_counter() - t0))
        published += server.stats.published - before
        raws.append(chunk / _raw_seconds(twin, chunk))
    server.close()
    ratios = [a / b for a, b in zip(rtfs, raws, strict=True)]
    return {
        "rtf": round(statistics.median(rtfs), 2),
        "raw_rtf": round(statistics.median(raws), 2),
        "ratio": round(statistics.median(ratios), 3),
        "rtf_min": round(min(rtfs), 2),
        "ratio_min": round(min(ratios), 3),
        "rounds": rounds,
        "dt": twin.dt,
        "sim_seconds": seconds,
        "messages_per_sim_s": round(published / seconds, 1),
        "fallen": bool(twin.fallen()),
        "core": core,
    }


def _per_call_us(fn, n: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1e6


def pieces(seconds: float = 2.0) -> dict:
    """Where the loop's time goes: each piece alone (µs per call), and the loop with pieces switched off
    (µs of wall time per simulated ms), so that the cost of a piece inside the loop is a difference."""
    _one_core()
    twin, server = _standing_server()
    m, d = twin.model, twin.data
    alone = {
        "mj_step": _per_call_us(lambda: mujoco.mj_step(m, d), 4000),
        "twin_state": _per_call_us(twin.state, 20000),
        "twin_imu": _per_call_us(twin.imu, 20000),
        "publish_state": _per_call_us(server.publish_state, 20000),
        "publish_imu": _per_call_us(server.publish_imu, 20000),
        "pd_update": _per_call_us(lambda: twin._pd.update(d), 20000),
    }

    def loop_us_per_ms() -> float:
        t0 = time.perf_counter()
        server.advance(seconds)
        return (time.perf_counter() - t0) / seconds / 1e3 * 1e6

    in_loop = {"full": loop_us_per_ms()}
    server.publish_imu = lambda late=False: None
    in_loop["without_imu"] = loop_us_per_ms()
    server.publish_state = lambda: None
    in_loop["without_imu_and_state"] = loop_us_per_ms()
    in_loop["raw_mj_step"] = _raw_seconds(twin, seconds) / seconds / 1e3 * 1e6
    server.close()
    return {"alone_us_per_call": {k: round(v, 2) for k, v in alone.items()},
            "loop_us_per_sim_ms": {k: round(v, 1) for k, v in in_loop.items()}}
