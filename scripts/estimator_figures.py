"""How good is the robot's state estimate in the twin, and do the bundled policies walk on it?

For each bundled walking policy (``eat``, ``ppo-single``), the ``eat-deploy demo`` set-up (twin and
controller in one process, lock step, the policy's own shape) runs ``--seconds`` under the policy twice:
with ``state_estimator`` carrying ground truth (``cheater``) and carrying the robot's estimate
(``robot``, sim_twin.estimator), each without and with the twin's IMU noise (``SensorNoise``).  A twin
holding the default pose under the policy gains gives the standing figures.  Printed per run: the
estimate's error against ground truth (body frame, what the policy observes; RMS and p99 of |error| per
axis, m/s), the true forward distance, the distance the controller reports (``state_estimator`` p x),
whether the twin fell under the policy and whether it lies fallen after the controller's damping
stop.  ``--cost`` instead times the estimator: the twin server's real-time factor (standing, memq://,
one core) and the training env's throughput (256 envs, 2 threads), each with ground truth and with the
robot's estimator, measured side by side.

    python scripts/estimator_figures.py [--seconds 10] [--json] [--cost] [--policy P ...]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from eat_deploy.control.controller import Mode
from eat_deploy.control.in_process import build_in_process
from eat_deploy.control.setup import resolve_embodiment, resolve_policy
from sim_twin import kinematics, lcm_io, robot
from sim_twin.estimator import StateEstimator, quat_to_rot
from sim_twin.twin import CONTROL_TICK, JointCommand, SensorNoise, Twin

POLICIES = ("eat", "ppo-single")
#: the first moments under the policy are left out of the walking figures (start-up transient)
SETTLE_S = 0.5
#: a foot sphere within this of the ground counts as in contact [m] (the training env's margin)
CONTACT_MARGIN = 0.004


def _shadow(twin: Twin) -> StateEstimator:
    """The robot's estimator fed from the twin's readings at each tick, started (one update) at this
    instant as the twin starts its own: the same estimate as the twin's in robot mode."""
    est = StateEstimator(twin.embodiment.hip_positions(), twin.embodiment.shanks, dt=CONTROL_TICK)
    _tick(twin, est)
    return est


def _tick(twin: Twin, est: StateEstimator) -> tuple[np.ndarray, np.ndarray]:
    """One controller tick of the shadow estimator: (estimated, true) body-frame velocity."""
    imu = twin.imu()
    d = twin.data
    e = est.update(imu[:4], imu[7:10], imu[10:], d.qpos[7:], d.qvel[6:])
    truth = quat_to_rot(d.qpos[None, 3:7])[0].T @ d.qvel[:3]
    return e.v_body[0].copy(), truth


def _errors(est: np.ndarray, truth: np.ndarray) -> dict:
    diff = np.asarray(est) - np.asarray(truth)
    err = np.abs(diff)
    return {"rms_mps": np.sqrt(np.mean(err**2, axis=0)).round(4).tolist(),
            "p99_mps": np.percentile(err, 99, axis=0).round(4).tolist(),
            "mean_mps": diff.mean(axis=0).round(4).tolist()}


def _stance_slip(twin: Twin) -> np.ndarray:
    """Horizontal world speed of each foot whose sphere touches the ground (NaN in the air) [m/s]."""
    d, e = twin.data, twin.embodiment
    q, qd = d.qpos[7:], d.qvel[6:]
    p_rel = e.hip_positions() + kinematics.foot_position(q, e.shanks)
    rot = quat_to_rot(d.qpos[None, 3:7])[0]
    v_foot = d.qvel[:3] + (np.cross(d.qvel[3:6], p_rel) + kinematics.foot_velocity(q, qd, e.shanks)) @ rot.T
    height = d.qpos[2] + (p_rel @ rot.T)[:, 2]
    return np.where(height < robot.FOOT_RADIUS + CONTACT_MARGIN, np.linalg.norm(v_foot[:, :2], axis=1), np.nan)


def walk(policy: str, estimator: str, noise: bool, seconds: float, seed: int = 0) -> dict:
    """The demo loop with ``estimator`` on ``state_estimator``; the estimate is recorded every tick."""
    pol = resolve_policy(policy)
    e = resolve_embodiment(None, None, pol)
    loop, ctrl, server, _ = build_in_process(pol, e, seconds=seconds, seed=seed)
    twin = server.twin
    twin.noise = SensorNoise() if noise else None
    twin.set_estimator(estimator)
    shadow = _shadow(twin)
    ticks = round(ctrl.config.period / CONTROL_TICK)
    est, truth, slip, x0, x1, fell = [], [], [], None, None, False
    t0 = time.perf_counter()
    while not ctrl.done:
        walking = ctrl.mode == Mode.POLICY
        for _ in range(ticks):
            server.advance(CONTROL_TICK)
            v_est, v_true = _tick(twin, shadow)
            if estimator == "robot":  # the twin published the same estimate
                assert np.allclose(twin.state().v_body, v_est, atol=1e-12)
            if walking and ctrl.policy_seconds() > SETTLE_S:
                est.append(v_est)
                truth.append(v_true)
                slip.append(_stance_slip(twin))
        if walking:
            x0 = twin.base_position[0] if x0 is None else x0
            x1 = twin.base_position[0]
            fell = fell or twin.fallen()
        lcm_io.drain(ctrl.lc)
        ctrl.step(loop.clock.next_tick())
        loop.clock.advance()
    server.advance(ctrl.config.period)
    summary = ctrl.summary()
    ctrl.close()
    server.close()
    return {"policy": policy, "estimator": estimator, "imu_noise": noise, "embodiment": e.to_list(),
            "walking_error": _errors(est, truth), "true_vx_mps": round(float(np.mean(np.array(truth)[:, 0])), 3),
            "stance_slip_mps": np.nanmean(np.array(slip), axis=0).round(3).tolist(),
            "true_distance_m": round(float(x1 - x0), 3) if x0 is not None else 0.0,
            "reported_distance_m": summary["distance_m"], "fell": bool(fell),
            "fell_after_damping": bool(twin.fallen()), "controller_fell": bool(summary["fell"]),
            "wall_s": round(time.perf_counter() - t0, 1)}


def stand(noise: bool, seconds: float, seed: int = 0) -> dict:
    """A twin holding the default pose under the policy gains: the standing error."""
    twin = Twin(noise=SensorNoise() if noise else None, seed=seed)
    twin.set_command(JointCommand.spi_debug(robot.DEFAULT_POSE, np.full(12, robot.POLICY_KP),
                                            np.full(12, robot.POLICY_KD)))
    shadow = _shadow(twin)
    every = round(CONTROL_TICK / twin.dt)
    est, truth = [], []
    for k in range(round(seconds / CONTROL_TICK)):
        twin.step(every)
        v_est, v_true = _tick(twin, shadow)
        if k * CONTROL_TICK > 1.0:  # after settling on the feet
            est.append(v_est)
            truth.append(v_true)
    return {"standing": True, "imu_noise": noise, "standing_error": _errors(est, truth)}


def cost(rounds: int = 5) -> dict:
    """Real-time factor of the twin server and env steps per second, "cheater" against "robot" (medians)."""
    import os
    from dataclasses import replace

    import lcm

    from sim_twin.embodiment import PAPER_STOCK
    from sim_twin.env import EnvConfig, LeggedEnv
    from sim_twin.server import TwinServer

    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[-1]})  # the twin figure is for one core
    except (AttributeError, OSError):
        pass
    servers = {}
    for kind in ("cheater", "robot"):
        twin = Twin(estimator=kind)
        servers[kind] = TwinServer(twin, lcm.LCM("memq://"))
        twin.set_command(JointCommand.spi_debug(robot.DEFAULT_POSE, np.full(12, robot.POLICY_KP),
                                                np.full(12, robot.POLICY_KD)))
        servers[kind].advance(0.5)
    rtf: dict[str, list] = {k: [] for k in servers}
    for _ in range(rounds):
        for kind, server in servers.items():
            t0 = time.perf_counter()
            server.advance(2.0)
            rtf[kind].append(2.0 / (time.perf_counter() - t0))
    try:
        os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))
    except (AttributeError, OSError):
        pass
    envs = {k: LeggedEnv(PAPER_STOCK, 256, cfg=replace(EnvConfig(), estimator=k, nthread=2), seed=0)
            for k in ("cheater", "robot")}
    rng = np.random.default_rng(0)
    sps: dict[str, list] = {k: [] for k in envs}
    for _ in range(rounds):
        for kind, env in envs.items():
            t0 = time.perf_counter()
            for _ in range(40):
                env.step(rng.normal(0.0, 0.5, (256, 12)))
            sps[kind].append(40 * 256 / (time.perf_counter() - t0))
    return {"twin_rtf": {k: round(float(np.median(v)), 2) for k, v in rtf.items()},
            "env_steps_per_s": {k: round(float(np.median(v))) for k, v in sps.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--cost", action="store_true", help="time the estimator instead")
    ap.add_argument("--policy", action="append", help="a policy name or checkpoint folder (repeatable; default: "
                    + ", ".join(POLICIES) + ")")
    args = ap.parse_args()
    if args.cost:
        print(json.dumps(cost()))
        return
    rows = [stand(noise, args.seconds) for noise in (False, True)]
    rows += [walk(p, kind, noise, args.seconds) for p in args.policy or POLICIES for kind in ("cheater", "robot")
             for noise in (False, True)]
    if args.json:
        print(json.dumps(rows, indent=1))
        return
    for r in rows:
        if r.get("standing"):
            err = r["standing_error"]
            print(f"standing            imu noise {r['imu_noise']!s:5}  RMS {err['rms_mps']}  p99 {err['p99_mps']}  "
                  f"mean {err['mean_mps']}")
            continue
        err = r["walking_error"]
        print(f"{r['policy']:10} {r['estimator']:7}  imu noise {r['imu_noise']!s:5}  RMS {err['rms_mps']}  "
              f"p99 {err['p99_mps']}  mean {err['mean_mps']}  true vx {r['true_vx_mps']:.2f}  slip "
              f"{r['stance_slip_mps']}  true {r['true_distance_m']:+.2f} m  reported "
              f"{r['reported_distance_m']:+.2f} m  fell {r['fell']}  fallen after damping {r['fell_after_damping']}")


if __name__ == "__main__":
    main()
