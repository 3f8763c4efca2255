"""The own velocity estimate against the twin's ground truth: ``eat-deploy bench estimator``.

Each row is one in-process run (:func:`eat_deploy.control.in_process.build_in_process`: the twin and the
controller in lock step over ``memq://``), the controller running its policy on the own estimate (the
default, ``ControllerConfig.velocity="own"``), the twin with the Cheetah-Software sensor noise
(:class:`sim_twin.twin.SensorNoise`, seeded) as in ``eval --suite gap``.  Every 2 ms, when the twin
publishes ``leg_control_data``, the ground truth of that instant is taken (the trunk's body-frame velocity;
each foot's MuJoCo contact with the ground, and the non-slipping truth: in contact *and* the contact
point's horizontal speed below :data:`SLIP_SPEED`: a loaded foot sinks into and rebounds from MuJoCo's soft
contact, moving vertically at a median 0.26 m/s in the trot of ``expert-v2-trial`` without sliding along the
ground); the controller's :class:`~sim_twin.own_estimator.StreamEstimate`
update for that message is paired with it.  Figures cover the policy phase after its first
:data:`SETTLE_S`:

* ``vx``/``vy``: mean, RMS and p99 |error| of the body-frame velocity (estimate - truth) [m/s];
* ``trusted_agreement``: the share of foot-ticks where "the update used this foot" (``accepted``) equals the
  non-slipping truth (the target's figure); ``trusted_agreement_3d``: the same with the contact point's
  speed in 3-D (the vertical sinking counted as slip); ``contact_agreement``: the detector's ``contact``
  against MuJoCo's raw contacts; ``held_share``/``accepted_share``: the share of foot-ticks held (truth) and
  used (estimator);
* ``cost_p50_us``/``cost_p99_us``: the wall time of each :meth:`OwnEstimator.update` (one robot) in the run
  (the target's figure); ``update_cost_standalone``: the update alone in a tight loop (:func:`standalone_cost`).

Rows (:data:`ROWS`): standing (the ``stand`` policy), walking (the bundled ``eat``; ``expert-v2-trial``
at 0.3, 0.5 and 1.0 m/s), turning, pushed (lateral shoves), and each perturbation of the gap suite
(:data:`eat_deploy.learning.gap.GAP_SUITE`, built by :class:`~eat_deploy.learning.gap.Perturbation`) on the
bundled ``eat``; each checked against its targets (:func:`targets`, docs/twin.md).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

#: a foot in contact whose contact point moves slower than this is holding the ground [m/s]
SLIP_SPEED = 0.1
#: the policy's first seconds are left out (the gait starting from the stand)
SETTLE_S = 0.5
DEFAULT_SECONDS = 6.0
WALKING_POLICY = "eat"
WALKING_SHAPE = "0.30,0.195,0.195"
V2 = "expert-v2-trial"
#: lateral shoves of the pushed row: world y velocity, alternating sign, every PUSH_EVERY_S from PUSH_FIRST_S
PUSH_DV = 0.6
PUSH_EVERY_S = 2.0
PUSH_FIRST_S = 1.0
#: the gap suite's perturbations the bench leaves out: ``estimator=robot`` is the twin's default already
#: (the policy observes the own estimate either way)
GAP_LEFT_OUT = ("velocity=robot",)  # the own estimate is not what the policy observes there
NOMINAL_ROW = "walk-eat"

# the targets (docs/twin.md, "The own estimate")
WALK_MEAN_VX = 0.05
WALK_RMS_VX = 0.15
WALK_RMS_VY = 0.10
STAND_RMS = 0.02
AGREEMENT = 0.90
GAP_FACTOR = 2.0
COST_P99_US = 50.0


@dataclass(frozen=True)
class Row:
    name: str
    kind: str  # standing, walking, turning, pushed, gap
    policy: str
    command: tuple[float, float, float] | None = None
    perturb: str | None = None  # a gap-suite perturbation (KEY=VALUE,...)
    shape: str | None = WALKING_SHAPE  # None: the policy's default body


def rows() -> list[Row]:
    """Every row, in order."""
    from eat_deploy.learning.gap import GAP_SUITE

    out = [Row("standing", "standing", "stand"), Row(NOMINAL_ROW, "walking", WALKING_POLICY)]
    out += [Row(f"walk-v2-{v:g}", "walking", V2, (v, 0.0, 0.0), shape=None) for v in (0.3, 0.5, 1.0)]
    out += [Row("turning", "turning", V2, (0.3, 0.0, 0.8), shape=None), Row("pushed", "pushed", WALKING_POLICY)]
    out += [Row(f"gap:{text}", "gap", WALKING_POLICY, perturb=text)
            for text, _ in GAP_SUITE if text not in GAP_LEFT_OUT]
    return out


ROWS = rows()
ROW_NAMES = tuple(r.name for r in ROWS)


class _Probe:
    """Ground truth at each leg_control_data, the controller's estimate for it, and the update's cost."""

    def __init__(self, twin, server, ctrl) -> None:
        import mujoco

        from sim_twin.robot import FOOT_RADIUS

        self.twin, self.mujoco, self.radius = twin, mujoco, FOOT_RADIUS
        self.t, self.v_true, self.raw, self.held, self.held_xy = [], [], [], [], []
        self.v_est, self.accepted, self.contact, self.cost_ns = [], [], [], []
        self._v6, self._rot = np.zeros(6), np.zeros(9)
        publish, on_leg = server.publish_state, ctrl.velocity.on_leg
        est = ctrl.velocity.estimator
        update = est.update

        def publish_state() -> None:
            self._truth()
            publish()

        def timed_update(*a) -> None:
            t0 = time.perf_counter_ns()
            update(*a)
            self._last_ns = time.perf_counter_ns() - t0

        def leg(m) -> bool:
            self._last_ns = math.nan
            ok = on_leg(m)
            self.cost_ns.append(self._last_ns)
            self.v_est.append(est.v_body[0].copy() if ok else np.full(3, np.nan))
            self.accepted.append(est.accepted[0].copy() if ok else np.zeros(4, bool))
            self.contact.append(est.contact.contact[0].copy() if ok else np.zeros(4, bool))
            return ok

        server.publish_state = publish_state
        ctrl.velocity.on_leg = leg
        est.update = timed_update

    def _truth(self) -> None:
        tw, mj = self.twin, self.mujoco
        d = tw.data
        raw = np.zeros(4, dtype=bool)
        feet = tw._foot_geoms
        for i in range(d.ncon):
            g1, g2 = d.contact.geom1[i], d.contact.geom2[i]
            for k, fg in enumerate(feet):
                if (g1 == fg and g2 in tw._ground) or (g2 == fg and g1 in tw._ground):
                    raw[k] = True
        held, held_xy = raw.copy(), raw.copy()
        for k in np.nonzero(raw)[0]:
            mj.mj_objectVelocity(tw.model, d, mj.mjtObj.mjOBJ_GEOM, feet[k], self._v6, 0)
            point = self._v6[3:] + np.cross(self._v6[:3], (0.0, 0.0, -self.radius))
            held[k] = float(np.linalg.norm(point)) < SLIP_SPEED
            held_xy[k] = float(np.hypot(point[0], point[1])) < SLIP_SPEED
        mj.mju_quat2Mat(self._rot, d.qpos[3:7])
        self.t.append(tw.time)
        self.v_true.append(self._rot.reshape(3, 3).T @ d.qvel[:3])
        self.raw.append(raw)
        self.held.append(held)
        self.held_xy.append(held_xy)


def run_row(row: Row, seconds: float = DEFAULT_SECONDS, seed: int = 0) -> dict:
    """One row's figures (module docstring)."""
    from eat_deploy.control.in_process import build_in_process
    from eat_deploy.control.modes import Mode
    from eat_deploy.control.setup import check_command_fits, default_embodiment, parse_embodiment, resolve_policy
    from eat_deploy.learning.gap import parse_perturb
    from sim_twin.twin import TWIN_DT, SensorNoise, Twin

    policy = resolve_policy(row.policy)
    check_command_fits(policy, row.command)
    e = parse_embodiment(row.shape) if row.shape else default_embodiment(policy)
    kwargs = parse_perturb(row.perturb).twin_kwargs(seed) if row.perturb else {}
    twin = Twin(e, dt=TWIN_DT, noise=SensorNoise(), seed=seed, **kwargs)
    loop, ctrl, server, _ = build_in_process(policy, e, seconds=seconds, twin=twin,
                                             config_overrides={"command": row.command})
    probe = _Probe(twin, server, ctrl)
    phase = {"t0": None, "t1": None, "fell": False, "next_push": PUSH_FIRST_S, "pushes": 0}

    def watch(c) -> None:
        if c.mode != Mode.POLICY:
            return
        now = twin.time
        if phase["t0"] is None:
            phase["t0"] = now
        phase["t1"] = now
        phase["fell"] = phase["fell"] or twin.fallen()
        if row.kind == "pushed" and now - phase["t0"] >= phase["next_push"]:
            twin.push(np.array([0.0, PUSH_DV * (-1.0) ** phase["pushes"], 0.0]))
            phase["pushes"] += 1
            phase["next_push"] += PUSH_EVERY_S

    wall = time.perf_counter()
    try:
        loop.run(on_step=watch)
    finally:
        ctrl.close()
        server.close()
    wall = time.perf_counter() - wall
    summary = ctrl.summary()
    out = {"row": row.name, "kind": row.kind, "policy": row.policy, "embodiment": e.to_list(),
           "command": list(row.command) if row.command else None, "perturbation": row.perturb,
           "policy_s": round(phase["t1"] - phase["t0"], 3) if phase["t0"] is not None else 0.0,
           "fell": bool(phase["fell"] or summary.get("fell")), "stop_reason": summary.get("stop_reason"),
           "wall_s": round(wall, 2)}
    if row.kind == "pushed":
        out["pushes"] = phase["pushes"]
    out.update(_figures(probe, phase))
    return out


def _figures(p: _Probe, phase: dict) -> dict:
    n = min(len(p.t), len(p.v_est))
    if phase["t0"] is None or n == 0:
        return {"samples": 0}
    t = np.array(p.t[:n])
    keep = (t >= phase["t0"] + SETTLE_S) & (t <= phase["t1"])
    v_est, v_true = np.array(p.v_est[:n])[keep], np.array(p.v_true[:n])[keep]
    ok = np.isfinite(v_est).all(axis=1)
    keep_idx = np.nonzero(keep)[0][ok]
    v_est, v_true = v_est[ok], v_true[ok]
    if not len(keep_idx):
        return {"samples": 0}
    err = v_est - v_true
    acc, held = np.array(p.accepted[:n])[keep_idx], np.array(p.held[:n])[keep_idx]
    held_xy = np.array(p.held_xy[:n])[keep_idx]
    con, raw = np.array(p.contact[:n])[keep_idx], np.array(p.raw[:n])[keep_idx]
    cost = np.array(p.cost_ns[:n], dtype=np.float64)[keep_idx] / 1e3
    cost = cost[np.isfinite(cost)]

    def r(x: float) -> float:
        return round(float(x), 5)

    return {
        "samples": int(len(keep_idx)),
        "vx_mean": r(err[:, 0].mean()), "vx_rms": r(np.sqrt((err[:, 0] ** 2).mean())),
        "vx_p99_abs": r(np.percentile(np.abs(err[:, 0]), 99)),
        "vy_mean": r(err[:, 1].mean()), "vy_rms": r(np.sqrt((err[:, 1] ** 2).mean())),
        "vy_p99_abs": r(np.percentile(np.abs(err[:, 1]), 99)),
        "true_vx_mean": r(v_true[:, 0].mean()),
        "trusted_agreement": r((acc == held_xy).mean()),
        "trusted_agreement_3d": r((acc == held).mean()),
        "contact_agreement": r((con == raw).mean()),
        "held_share": r(held_xy.mean()), "accepted_share": r(acc.mean()),
        "cost_p50_us": round(float(np.percentile(cost, 50)), 2) if len(cost) else None,
        "cost_p99_us": round(float(np.percentile(cost, 99)), 2) if len(cost) else None,
    }


def standalone_cost(updates: int = 5000, warmup: int = 500) -> dict:
    """p50/p99 of :meth:`OwnEstimator.update` for one robot in a tight loop on fixed standing inputs [µs]:
    the update alone, without the run's other work between the calls (cache, allocator, the twin)."""
    from sim_twin import kinematics, robot
    from sim_twin.embodiment import STOCK
    from sim_twin.own_estimator import OwnEstimator

    est = OwnEstimator(np.array(STOCK.hip_positions()), np.array(STOCK.shanks), batch=1)
    q = robot.DEFAULT_POSE[None].copy()
    args = (np.array([[1.0, 0.0, 0.0, 0.0]]), np.zeros((1, 3)), np.array([[0.0, 0.0, 9.81]]), q,
            np.zeros((1, 12)), np.tile([0.0, -2.0, 8.0], (1, 4)),
            kinematics.foot_position(q, est.shanks).reshape(1, 12), np.zeros((1, 12)))
    ns = np.empty(updates)
    for i in range(warmup + updates):
        t0 = time.perf_counter_ns()
        est.update(*args)
        if i >= warmup:
            ns[i - warmup] = time.perf_counter_ns() - t0
    return {"updates": updates, "p50_us": round(float(np.percentile(ns, 50)) / 1e3, 2),
            "p99_us": round(float(np.percentile(ns, 99)) / 1e3, 2)}


def targets(row: dict, nominal: dict | None) -> dict:
    """The targets that apply to ``row``: {name: (limit, value, met)}."""
    t: dict = {}

    def check(name: str, value, limit: float, above: bool = False) -> None:
        met = value is not None and math.isfinite(value) and (value >= limit if above else value <= limit)
        t[name] = {"limit": limit, "value": value, "met": bool(met)}

    kind = row["kind"]
    if kind == "walking":
        check("abs_vx_mean", abs(row["vx_mean"]), WALK_MEAN_VX)
        check("vx_rms", row["vx_rms"], WALK_RMS_VX)
        check("vy_rms", row["vy_rms"], WALK_RMS_VY)
    elif kind == "standing":
        check("vx_rms", row["vx_rms"], STAND_RMS)
        check("vy_rms", row["vy_rms"], STAND_RMS)
    elif kind == "gap" and nominal is not None and nominal.get("samples"):
        check("vx_rms", row["vx_rms"], round(GAP_FACTOR * nominal["vx_rms"], 5))
        check("vy_rms", row["vy_rms"], round(GAP_FACTOR * nominal["vy_rms"], 5))
    check("trusted_agreement", row["trusted_agreement"], AGREEMENT, above=True)
    check("cost_p99_us", row["cost_p99_us"], COST_P99_US)
    return t


def measured_nothing(row: dict) -> str | None:
    """Why a row measured nothing (no samples, a non-finite figure), else None."""
    if not row.get("samples"):
        return f"no samples under the policy (stop: {row.get('stop_reason')}, policy {row.get('policy_s')} s)"
    bad = [k for k, v in row.items() if isinstance(v, float) and not math.isfinite(v)]
    return f"non-finite {', '.join(bad)}" if bad else None


def select(names: list[str] | None) -> list[Row]:
    """The rows named (all when None); a gap row brings the nominal walking row it is compared with."""
    if not names:
        return list(ROWS)
    by_name = {r.name: r for r in ROWS}
    unknown = [n for n in names if n not in by_name]
    if unknown:
        from eat_deploy.errors import UserError

        raise UserError(f"--rows: unknown row(s) {', '.join(unknown)} (rows: {', '.join(ROW_NAMES)})")
    chosen = [by_name[n] for n in dict.fromkeys(names)]
    if any(r.kind == "gap" for r in chosen) and NOMINAL_ROW not in names:
        chosen.insert(0, by_name[NOMINAL_ROW])
    return chosen


def measure(names: list[str] | None = None, seconds: float = DEFAULT_SECONDS, seed: int = 0,
            progress=None) -> dict:
    """Every selected row with its targets; ``targets_met`` over them all."""
    import os
    import platform

    results: list[dict] = []
    t0 = time.perf_counter()
    for row in select(names):
        if progress is not None:
            progress(row.name)
        res = run_row(row, seconds=seconds, seed=seed)
        results.append(res)
    nominal = next((r for r in results if r["row"] == NOMINAL_ROW), None)
    for res in results:
        if res.get("samples"):
            res["targets"] = targets(res, nominal)
            res["pass"] = all(v["met"] for v in res["targets"].values())
    missed = [f"{r['row']}:{k}" for r in results for k, v in r.get("targets", {}).items() if not v["met"]]
    return {"rows": results, "targets_met": not missed and all(r.get("samples") for r in results), "missed": missed,
            "update_cost_standalone": standalone_cost(),
            "seconds": seconds, "seed": seed, "settle_s": SETTLE_S, "slip_speed": SLIP_SPEED,
            "wall_s": round(time.perf_counter() - t0, 1), "machine": f"{platform.machine()}, {os.cpu_count()} cores, "
            f"Python {platform.python_version()}"}


__all__ = ["ROWS", "ROW_NAMES", "Row", "measure", "measured_nothing", "run_row", "select", "targets"]
