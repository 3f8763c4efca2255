"""Twin identification: fit the twin's actuation to logged joint trajectories.

``eat-deploy calibrate twin LOG...`` replays the logged commands (``spi_debug_cmd``) through the
twin (:mod:`sim_twin.log_replay`: short segments, each started from the logged joint
state) and fits, by nonlinear least squares on the joint-angle error:

============  ========  ==========================================================  =========
parameter     count     meaning                                                     default
============  ========  ==========================================================  =========
latency_s     1         command latency, on the twin's 2 ms controller tick grid     0
gain_scale    12        one scale per joint on both kp and kd (kp_scale = kd_scale): 1
                        the knee-gain OPEN question (protocol sheet 12 #5)
damping       3         joint viscous damping [N m s/rad], per joint type            0.01
friction      3         joint dry friction [N m], per joint type                     0.2
torque_limit  3         the torque clamp [N m] (spine / motor), per joint type       17/17/26
============  ========  ==========================================================  =========

"Per joint type": one value shared by the four abad (hip, knee) joints.  The twin takes a command
at the first 2 ms controller tick at or after it is due, so a latency acts as the next multiple of
the tick (5 ms as 6 ms): latency is identified to one tick, a grid value L with the true latency in
(L - 2 ms, L].  It is found on that grid by a profile (:func:`_search_latency`: each latency compared
at its own best gains, since a late command and a soft joint look alike), the rest by
``scipy.optimize.least_squares`` (trust-region reflective, bounded) with finite differences.  On a
fixed base (the robot on a stand) the legs do not interact, so the twelve gain columns of the
Jacobian cost three simulations (``jac_sparsity`` groups them).

The excitation (:func:`excitation`) is what makes the parameters identifiable: steps at the
policy gains (gain, latency), stiff steps that saturate (torque limit), a free swing with kp = kd
= 0 (damping, friction) and damping-only commands (kd gain vs joint damping).  A parameter the
log does not excite (e.g. a torque limit never reached) is reported as not identified and keeps
its starting value.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calibration import WORK_DIR
from sim_twin import robot

JOINT_TYPES = ("abad", "hip", "knee")
PARAMETERS = ("latency", "gain", "damping", "friction", "torque_limit")
MAX_LATENCY_S = 0.02
TICK = 0.002
#: where ``calibrate twin`` writes by default, below the working directory
WORK_PATH = WORK_DIR / "twin_params.json"
#: a joint type must reach this speed [rad/s] in the passive segments for them to fit its damping and friction
PASSIVE_MIN_SPEED = 0.2


@dataclass
class TwinParams:
    latency_s: float = 0.0
    gain_scale: np.ndarray = field(default_factory=lambda: np.ones(12))
    damping: np.ndarray = field(default_factory=lambda: np.full(3, robot.JOINT_DAMPING))
    friction: np.ndarray = field(default_factory=lambda: np.full(3, robot.JOINT_DRY_FRICTION))
    torque_limit: np.ndarray = field(default_factory=lambda: robot.SPINE_TORQUE_LIMIT[:3].copy())

    def twin_kwargs(self) -> dict:
        from sim_twin.actuation import ActuatorParams

        g = np.asarray(self.gain_scale, dtype=np.float64)
        return {
            "latency_s": float(self.latency_s),
            "joint_damping": np.tile(self.damping, 4),
            "joint_friction": np.tile(self.friction, 4),
            "actuator": ActuatorParams(torque_limit=np.tile(self.torque_limit, 4), kp_scale=g.copy(),
                                       kd_scale=g.copy()),
        }

    def file_values(self) -> dict:
        """Keys of the twin parameter file (sim_twin.twin_params)."""
        g = np.asarray(self.gain_scale, dtype=np.float64)
        return {"latency_s": float(self.latency_s), "joint_damping": np.tile(self.damping, 4),
                "joint_friction": np.tile(self.friction, 4), "kp_scale": g, "kd_scale": g.copy(),
                "torque_limit": np.tile(self.torque_limit, 4)}

    def as_dict(self) -> dict:
        return {"latency_s": round(float(self.latency_s), 6),
                "gain_scale": [round(float(v), 5) for v in self.gain_scale],
                "damping": [round(float(v), 5) for v in self.damping],
                "friction": [round(float(v), 5) for v in self.friction],
                "torque_limit": [round(float(v), 4) for v in self.torque_limit]}

    @classmethod
    def from_file(cls, path: Path) -> TwinParams:
        """Start values from a twin parameter file (per-type values: the mean over the four legs)."""
        from sim_twin.twin_params import load_twin_params

        kw = load_twin_params(path)
        p = cls()
        if "latency_s" in kw:
            p.latency_s = kw["latency_s"]
        if "joint_damping" in kw:
            p.damping = np.asarray(kw["joint_damping"]).reshape(4, 3).mean(axis=0)
        if "joint_friction" in kw:
            p.friction = np.asarray(kw["joint_friction"]).reshape(4, 3).mean(axis=0)
        if "actuator" in kw:
            a = kw["actuator"]
            p.gain_scale = np.asarray(a.kp_scale, dtype=np.float64).copy()
            p.torque_limit = np.asarray(a.torque_limit).reshape(4, 3).mean(axis=0)
        return p


# --- the excitation ----------------------------------------------------------------------------------
def excitation(seed: int = 0, period: float = 0.02) -> list[tuple[float, np.ndarray, np.ndarray, np.ndarray]]:
    """Commands (t [s], q_des, kp, kd) at 50 Hz for a robot **on a stand** (feet clear of the ground).

    Phases on a 0.25 s grid (the default fit segment): 0-0.25 s hold the default pose (kp 20,
    kd 0.5); 0.25-1.25 s random steps around it (+-0.3 / 0.5 / 0.5 rad) every 0.25 s; 1.25-1.75 s
    stiff steps (kp 80, kd 1) of +-0.3 / 0.5 / 0.5 rad that hit the torque clamp; 1.75-2.0 s hold a
    splayed pose; 2.0-2.5 s free swing (kp = kd = 0); 2.5-2.75 s damping only (kd 1); 2.75-3.25 s
    steps at kp 40, kd 0.3.  3.25 s in all.
    """
    rng = np.random.default_rng(seed)
    base = robot.DEFAULT_POSE
    amp = np.tile([0.3, 0.5, 0.5], 4)
    splay = base + np.concatenate([[0.4 * s, 0.6, -0.6] for s in robot.SIDE_SIGN])
    sched: list[tuple[float, np.ndarray, float, float]] = [(0.25, base, 20.0, 0.5)]
    sched += [(0.25, base + amp * rng.uniform(-1, 1, 12), 20.0, 0.5) for _ in range(4)]
    sched += [(0.125, base + sign * amp, 80.0, 1.0) for sign in (1.0, -1.0, 1.0, -1.0)]
    sched += [(0.25, splay, 20.0, 0.5), (0.5, splay, 0.0, 0.0), (0.25, base, 0.0, 1.0)]
    sched += [(0.25, base + 0.6 * amp * rng.uniform(-1, 1, 12), 40.0, 0.3) for _ in range(2)]
    out = []
    t = 0.0
    for duration, q, kp, kd in sched:
        for k in range(int(np.ceil(duration / period - 1e-9))):
            out.append((round(t + k * period, 6), q.copy(), np.full(12, kp), np.full(12, kd)))
        t += duration
    return out


def simulate_log(path: Path, twin, commands, seconds: float | None = None, t0_us: int = 1_700_000_000_000_000,
                 settle_s: float = 0.0) -> int:
    """Run ``twin`` under ``commands`` as the robot would and write an LCM log stamped in simulated
    time: each 2 ms tick the commands due are taken (``spi_debug_cmd``, through the wire encoding),
    then ``leg_control_data`` and ``state_estimator`` are written, then the twin steps.  Returns
    the number of events."""
    import lcm

    from lcm_types.channels import COMMAND, LEG_DATA, STATE_ESTIMATOR
    from lcm_types.fast import (
        decode_leg_control_command,
        encode_leg_control_command,
        encode_leg_control_data,
        encode_state_estimator,
    )
    from sim_twin.twin import JointCommand

    zero = np.zeros(12)
    end = seconds if seconds is not None else (commands[-1][0] + 0.1 if commands else 1.0)
    every = max(1, round(TICK / twin.dt))
    log = lcm.EventLog(str(path), "w", overwrite=True)
    n = 0
    try:
        if settle_s > 0 and commands:  # let the first command settle the legs before the log starts
            twin.set_command(JointCommand.spi_debug(commands[0][1], commands[0][2], commands[0][3]))
            twin.step(int(round(settle_s / twin.dt)))
        t_sim0 = twin.time
        j = 0
        for k in range(int(round(end / TICK)) + 1):
            t = k * TICK
            stamp = t0_us + int(round(t * 1e6))
            while j < len(commands) and commands[j][0] <= t + 1e-9:
                _, q_des, kp, kd = commands[j]
                data = encode_leg_control_command(zero, zero, q_des, zero, zero, zero, zero, zero, kp, kd)
                log.write_event(stamp, COMMAND, data)
                c = decode_leg_control_command(data)
                twin.set_command(JointCommand.spi_debug(c["q_des"], c["kp_joint"], c["kd_joint"]))
                j += 1
                n += 1
            s = twin.state()
            log.write_event(stamp, LEG_DATA, encode_leg_control_data(s.q, s.qd, s.p, s.v, s.tau_est))
            log.write_event(stamp, STATE_ESTIMATOR, encode_state_estimator(
                s.position, s.v_world, s.v_body, s.rpy, s.omega_body, s.omega_world, s.quat))
            n += 2
            twin.step(every)
        del t_sim0
    finally:
        log.close()
    return n


# --- the fit -----------------------------------------------------------------------------------------
class _Problem:
    def __init__(self, trajs, embodiment, base, fit, start: TwinParams, only: set[tuple[str, int]] | None = None):
        self.trajs = trajs  # [(traj, segs)]
        self.embodiment = embodiment
        self.base = base
        self.fit = fit
        self.only = only  # fit just these (name, index) entries of ``fit``; None: all of them
        self.start = start
        self.evaluations = 0

    def layout(self) -> list[tuple[str, int]]:
        out = []
        if "gain" in self.fit:
            out += [("gain", i) for i in range(12)]
        for name in ("damping", "friction", "torque_limit"):
            if name in self.fit:
                out += [(name, i) for i in range(3)]
        return out if self.only is None else [e for e in out if e in self.only]

    def to_vector(self, p: TwinParams) -> np.ndarray:
        return np.array([getattr(p, "gain_scale" if n == "gain" else n)[i] for n, i in self.layout()], dtype=float)

    def from_vector(self, x: np.ndarray, latency: float) -> TwinParams:
        p = TwinParams(float(latency), self.start.gain_scale.copy(), self.start.damping.copy(),
                       self.start.friction.copy(), self.start.torque_limit.copy())
        for v, (n, i) in zip(x, self.layout(), strict=True):
            getattr(p, "gain_scale" if n == "gain" else n)[i] = v
        return p

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = [], []
        for n, i in self.layout():
            if n == "torque_limit":
                a, b = 1.0, float(robot.MOTOR_TORQUE_LIMIT[i])  # up to the motors' limit at the joint
            else:
                a, b = {"gain": (0.1, 5.0), "damping": (0.0, 2.0), "friction": (0.0, 3.0)}[n]
            lo.append(a)
            hi.append(b)
        return np.array(lo), np.array(hi)

    def residual(self, p: TwinParams) -> np.ndarray:
        from sim_twin.log_replay import make_twin, residuals

        twin = make_twin(p.twin_kwargs(), self.embodiment, self.base)
        self.evaluations += 1
        out = []
        for traj, segs in self.trajs:
            out.append(residuals(twin, traj, segs, self.base).reshape(-1))
        return np.concatenate(out)

    def sparsity(self, n_res: int) -> np.ndarray | None:
        """Which residuals each parameter can move; None where every parameter moves every residual."""
        if self.base != "fixed":
            return None
        joint_of_res = np.arange(n_res) % 12
        cols = []
        for n, i in self.layout():
            if n == "gain":
                cols.append(joint_of_res // 3 == i // 3)  # its own leg only
            else:
                cols.append(np.ones(n_res, dtype=bool))
        return np.stack(cols, axis=1)


def _cost(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(r**2))) if len(r) else 0.0


def _moving_types(trajs) -> list[int]:
    """Joint types (0 abad, 1 hip, 2 knee) that move in the segments: only those tell their damping and
    friction (a joint held by its dry friction in a free swing says nothing about its damping)."""
    speed = np.zeros(12)
    for traj, segs in trajs:
        for i0, i1 in segs:
            speed = np.maximum(speed, np.abs(traj.qd[i0:i1 + 1]).max(axis=0))
    return [i for i in range(3) if speed[i::3].max() > PASSIVE_MIN_SPEED]


def _passive(traj, seg) -> bool:
    """Every command that can be in force during the segment has kp = kd = 0."""
    t0, t1 = traj.t_state[seg[0]], traj.t_state[seg[1]]
    lo = max(int(np.searchsorted(traj.t_cmd, t0 - MAX_LATENCY_S - 1e-9)) - 1, 0)
    hi = int(np.searchsorted(traj.t_cmd, t1 - 1e-9))
    return hi > lo and bool(np.all(traj.kp[lo:hi] == 0) and np.all(traj.kd[lo:hi] == 0))


def _fit(prob: _Problem, params: TwinParams, latency: float, max_nfev: int) -> tuple[TwinParams, object]:
    from scipy.optimize import least_squares

    lo, hi = prob.bounds()
    x0 = np.clip(prob.to_vector(params), lo + 1e-9, hi - 1e-9)
    if not len(x0):
        return params, None
    fun = lambda v: prob.residual(prob.from_vector(v, latency))  # noqa: E731
    r0 = fun(x0)
    res = least_squares(fun, x0, bounds=(lo, hi), jac_sparsity=prob.sparsity(len(r0)), diff_step=1e-3,
                        x_scale="jac", max_nfev=max_nfev, method="trf")
    return prob.from_vector(res.x, latency), res


def _search_latency(prob: _Problem, params: TwinParams, max_nfev: int, say) -> tuple[float, TwinParams]:
    """The latency on the tick grid whose cost, with ``prob``'s parameters refitted there, is least.

    Latency trades off against gain and damping (a late command looks like a softer, less damped
    joint over a step), so latencies are compared each at its own best fit (a profile), never at
    values fitted for one of them: frozen values favour the latency they were fitted at.  The profile
    is walked downhill from the start latency, one tick at a time, until both neighbours cost more;
    each fit starts from the fit it walked from.
    """
    last = round(MAX_LATENCY_S / TICK)
    fitted: dict[int, tuple[float, TwinParams]] = {}

    def at(k: int, start: TwinParams) -> tuple[float, TwinParams]:
        if k not in fitted:
            prob.start = start
            p, res = _fit(prob, start, k * TICK, max_nfev)
            fitted[k] = (_cost(res.fun) if res is not None else _cost(prob.residual(p)), p)
        return fitted[k]

    k = int(np.clip(round(params.latency_s / TICK), 0, last))
    at(k, params)
    while True:
        for j in (k - 1, k + 1):
            if 0 <= j <= last:
                at(j, fitted[k][1])
        best = min((j for j in (k - 1, k, k + 1) if j in fitted), key=lambda j: fitted[j][0])
        if best == k:
            break
        k = best
    say(f"latency search: {k * TICK * 1e3:.0f} ms (profiled rms " + ", ".join(
        f"{j * TICK * 1e3:.0f} ms {fitted[j][0]:.5f}" for j in sorted(fitted)) + " rad)")
    return k * TICK, prob.from_vector(prob.to_vector(fitted[k][1]), k * TICK)


def identify(logs: Mapping[str, Iterable], embodiment=None, base: str = "fixed", fit: tuple[str, ...] = PARAMETERS,
             start: TwinParams | None = None, segment_s: float = 0.25, max_seconds: float | None = 4.0,
             max_nfev: int = 8, progress=None) -> dict:
    """Fit the twin to the logs in stages; returns the fitted TwinParams, the error before and after.

    ``logs``: each log's events by the log's name (the caller reads the files, e.g. with
    eat_deploy.replay.reader.scan_log).

    1. damping and friction on the passive segments (every command kp = kd = 0), for the joint
       types that swing there (a joint held by its friction tells nothing);
    2. latency: the profile walk on the first second of the other segments, refitting at each
       latency the gains and the damping and friction stage 1 could not fit;
    3. every parameter in ``fit`` on all segments, from there; then the neighbouring latencies are
       profiled over the gains once more, and the fit repeated where one of them is better.
    """
    from sim_twin.log_replay import NoTrajectory, error_report, extract, segments

    t_wall = time.perf_counter()
    say = progress or (lambda msg: None)
    unknown = set(fit) - set(PARAMETERS)
    if unknown:
        raise ValueError(f"unknown parameter(s) to fit: {', '.join(sorted(unknown))} (known: {', '.join(PARAMETERS)})")
    start = start or TwinParams()
    trajs = []
    for path, events in logs.items():
        traj = extract(events)
        segs = segments(traj, segment_s, end_s=traj.t_state[0] + max_seconds if max_seconds else None)
        if not segs:
            raise NoTrajectory(f"{path}: no segment with commands and joint state")
        trajs.append((traj, segs))
    problems: list[_Problem] = []  # every one built here, to count the twin runs

    def problem(subset, names, only=None) -> _Problem:
        problems.append(_Problem(subset, embodiment, base, names, current, only))
        return problems[-1]

    current = start
    everything = problem(trajs, fit)
    before = error_report(everything.residual(start).reshape(-1, 12))
    say(f"start: rms {before['rms_rad']:.5f} rad over {before['samples']} samples")
    latency = start.latency_s

    # 1. passive segments: damping and friction of the joint types that swing there
    passive = [(t, [g for g in segs if _passive(t, g)]) for t, segs in trajs]
    passive = [(t, segs) for t, segs in passive if segs]
    stage1 = tuple(n for n in ("damping", "friction") if n in fit)
    swung = {(n, i) for n in stage1 for i in _moving_types(passive)}
    if swung:
        current, _ = _fit(problem(passive, stage1, swung), current, latency, 2 * max_nfev)
        say(f"passive segments: damping {np.round(current.damping, 4).tolist()}, "
            f"friction {np.round(current.friction, 4).tolist()}")
    # 2. latency: walk the grid on the cost profiled over the gains and what stage 1 left open
    active = [(t, [g for g in segs if not _passive(t, g)]) for t, segs in trajs]
    active = [(t, [g for g in segs if t.t_state[g[0]] < t.t_state[segs[0][0]] + 1.0]) for t, segs in active if segs]
    per_latency = max(2, max_nfev // 2)
    if "latency" in fit and active:
        names = tuple(n for n in ("gain", "damping", "friction") if n in fit)
        open_ = {e for e in _Problem(active, embodiment, base, names, current).layout()
                 if e[0] == "gain" or e not in swung}
        latency, current = _search_latency(problem(active, names, open_), current, per_latency, say)
    # 3. everything; then the neighbouring latencies are profiled over the gains from the fitted values
    result = None
    rounds = 2
    for r in range(rounds):
        everything.start = current
        current, result = _fit(everything, current, latency, max_nfev)
        say(f"full fit at latency {latency * 1e3:.0f} ms: rms {_cost(result.fun) if result else 0:.6f} rad")
        if "latency" not in fit or not active or r == rounds - 1:
            break
        gains = ("gain",) if "gain" in fit else ()
        best, _ = _search_latency(problem(active, gains), current, per_latency, say)
        if abs(best - latency) < 1e-12:
            break
        say(f"latency {best * 1e3:.0f} ms fits better; refitting")
        latency = best
        current.latency_s = latency
    identified = {}
    fitted = current
    if result is not None and result.jac is not None:
        jac = result.jac.toarray() if hasattr(result.jac, "toarray") else np.asarray(result.jac)
        col = np.linalg.norm(jac, axis=0)
        ref = max(col.max(), 1e-12)
        for (n, i), c in zip(everything.layout(), col, strict=True):
            identified[f"{n}[{robot.JOINT_NAMES[i] if n == 'gain' else JOINT_TYPES[i]}]"] = bool(c > 1e-6 * ref)
            if c <= 1e-6 * ref:  # the data cannot move it: keep the start value
                attr = "gain_scale" if n == "gain" else n
                getattr(fitted, attr)[i] = getattr(start, attr)[i]
    after = error_report(everything.residual(fitted).reshape(-1, 12))
    say(f"result: rms {after['rms_rad']:.6f} rad (was {before['rms_rad']:.5f})")
    return {
        "params": fitted,
        "start": start,
        "error_before": before,
        "error_after": after,
        "not_identified": sorted(k for k, v in identified.items() if not v),
        "fitted": list(fit),
        "base": base,
        "logs": [str(p) for p in logs],
        "segments": sum(len(s) for _, s in trajs),
        "segment_s": segment_s,
        "evaluations": sum(p.evaluations for p in problems),
        "wall_s": round(time.perf_counter() - t_wall, 2),
    }


def write_params(path: Path, result: dict) -> None:
    """The twin parameter file (``eat-deploy twin --params``) plus an ``identification`` record."""
    from sim_twin.twin_params import save_twin_params

    p: TwinParams = result["params"]
    ident = {k: result[k] for k in ("base", "logs", "segments", "segment_s", "fitted", "not_identified",
                                     "evaluations", "wall_s")}
    ident["error_before_rms_rad"] = result["error_before"]["rms_rad"]
    ident["error_after_rms_rad"] = result["error_after"]["rms_rad"]
    ident["per_joint_rms_after_rad"] = result["error_after"]["per_joint_rms_rad"]
    ident["gain_model"] = "kp_scale = kd_scale = one gain scale per joint"
    ident["latency_resolution_s"] = TICK
    ident["date"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    save_twin_params(Path(path), **p.file_values(), identification=ident)
