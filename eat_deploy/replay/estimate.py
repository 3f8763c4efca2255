"""``eat-deploy replay estimate LOG``: the own velocity estimate recomputed from a log, and its error.

The log's ``leg_control_data`` and ``microstrain`` go, in log order, into the same
:class:`sim_twin.own_estimator.StreamEstimate` that ``eat-deploy run`` feeds
(:class:`eat_deploy.control.state.StateStore`): one update per accepted leg message with the latest
accepted IMU sample.  The recording is made in the order the controller handled the messages, so the
recomputation is the online estimate; each logged ``eat_estimate`` (what run published after each
command) is compared with the recomputation at its place in the log.  A copy of the message just
logged (the loopback of run's own publication, recorded again on receipt) is skipped.

The reference the error is taken against, the first that the log holds:

* ``twin-cheater``: the twin's ground truth, its ``state_estimator`` in cheater mode (``Twin(estimator=
  "cheater")``, ``eat-deploy twin --estimator cheater``).  A log has it when it holds ``eat_twin_status``
  (a twin's log) and the ``state_estimator`` positions are the twin's ground-truth trunk positions of
  ``eat_twin_status`` (the same path up to a planar rotation and shift, within 5 mm; the same height
  within 1 mm).  Each update is compared with the ``state_estimator`` of the same controller tick.
* ``twin-status``: a twin's log whose ``state_estimator`` is the robot's estimate: the ground truth of
  ``eat_twin_status`` (10 Hz): the trunk's mean body velocity over each interval between two status
  messages (position difference, turned into the body frame at the interval's middle) against the
  estimate's mean over the same updates.  These are errors of 0.1 s means, smaller than per-tick errors.
* ``robot``: the robot's ``state_estimator`` (not ground truth: under the SPI controller the robot's
  estimate averages its feet to about zero while walking; docs/twin.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lcm_types.channels import IMU, LEG_DATA, OWN_ESTIMATE, STATE_ESTIMATOR, TWIN_STATUS
from lcm_types.fast import decode_leg_control_data, decode_microstrain, decode_state_estimator
from sim_twin.own_estimator import StreamEstimate

#: fields of eat_estimate compared with the recomputation
COMPARED_FIELDS = ("p", "vWorld", "vBody", "rpy", "omegaBody", "quat")
#: the recomputation equals the logged eat_estimate when within this share of max(1, |value|) (float32 rounding)
EQUAL_REL = 1e-6
#: cheater detection: the state_estimator path equals the twin's ground-truth path within these [m]
CHEATER_XY_M = 5e-3
CHEATER_Z_M = 1e-3

REFERENCES = {
    "twin-cheater": "the twin's ground truth (its state_estimator in cheater mode, checked against eat_twin_status)",
    "twin-status": "the twin's ground truth from eat_twin_status (10 Hz trunk positions: errors of 0.1 s means; "
                   "its state_estimator is the robot's estimate)",
    "robot": "the robot's state_estimator (not ground truth)",
}


class NothingToCompare(Exception):
    """The log has no leg data or no IMU: nothing to recompute."""


@dataclass
class Recomputation:
    """The recomputed estimate per update (N) and what the log holds to compare it with."""

    t: np.ndarray  # (N,) each update's time [s]: the twin's simulated time in a twin's log, else log time
    #: "twin time" or "log time"
    clock: str
    v_body: np.ndarray  # (N, 3)
    v_world: np.ndarray  # (N, 3)
    contact: np.ndarray  # (N, 4) bool: the detector's contact
    accepted: np.ndarray  # (N, 4) bool: the feet the correction used
    ref: np.ndarray  # (N,) index into se_* of the update's state_estimator (-1: none)
    se_v_body: np.ndarray  # (M, 3) the logged state_estimator
    se_p: np.ndarray  # (M, 3)
    status: list = field(default_factory=list)  # (update index, sim_time, base position, base quat, se index)
    leg_messages: int = 0
    imu_messages: int = 0
    own_compared: int = 0
    own_max_abs: float = 0.0
    own_max_rel: float = 0.0


def recompute(events, embodiment) -> Recomputation:
    """Feed the log's leg data and IMU through a :class:`StreamEstimate` (module docstring); raises
    :class:`NothingToCompare` when the log has no leg data or no IMU, or no update happened."""
    from lcm_types import eat_twin_status_t

    stream = StreamEstimate(embodiment.hip_positions(), embodiment.shanks)
    est = stream.estimator
    t0 = events[0].timestamp if events else 0
    t, vb, vw, contact, accepted, last_se, next_se = [], [], [], [], [], [], []
    se_v, se_p, status = [], [], []
    n_leg = n_imu = 0
    own = {"compared": 0, "abs": 0.0, "rel": 0.0}
    previous_own = None
    for ev in events:
        ch = ev.channel
        try:
            if ch == IMU:
                n_imu += stream.on_imu(decode_microstrain(ev.data))
            elif ch == LEG_DATA:
                m = decode_leg_control_data(ev.data)
                n_leg += 1
                if stream.on_leg(m):
                    t.append((ev.timestamp - t0) / 1e6)
                    vb.append(est.v_body[0].copy())
                    vw.append(est.v_world[0].copy())
                    contact.append(est.contact.contact[0].copy())
                    accepted.append(est.accepted[0].copy())
                    last_se.append(len(se_v) - 1)
                    next_se.append(-1)
            elif ch == STATE_ESTIMATOR:
                m = decode_state_estimator(ev.data)
                se_v.append(np.asarray(m["vBody"], dtype=np.float64))
                se_p.append(np.asarray(m["p"], dtype=np.float64))
                if next_se and next_se[-1] < 0 and last_se[-1] == len(se_v) - 2:
                    next_se[-1] = len(se_v) - 1  # the state_estimator of the last update's tick
            elif ch == OWN_ESTIMATE:
                if ev.data == previous_own:
                    continue  # the loopback of the message just logged
                previous_own = ev.data
                if stream.updates:
                    _compare_own(decode_state_estimator(ev.data), stream.fields(), own)
            elif ch == TWIN_STATUS:
                s = eat_twin_status_t.decode(ev.data)
                status.append((len(t) - 1, float(s.sim_time), np.array(s.base_position, dtype=np.float64),
                               np.array(s.base_quat, dtype=np.float64), len(se_v) - 1))
        except ValueError:  # a damaged message: skipped, as the controller skips it
            continue
    if not n_leg or not n_imu:
        missing = " and ".join(w for w, n in ((LEG_DATA, n_leg), (IMU, n_imu)) if not n)
        raise NothingToCompare(f"the log has no {missing}: the own estimate needs both")
    if not t:
        raise NothingToCompare("no leg_control_data after the first microstrain sample: nothing was estimated")
    ref = np.where(np.array(next_se) >= 0, next_se, last_se)
    if len(status) >= 2:  # a twin's log: its simulated time (the log's stamps are wall time, bursty in lock step)
        t = _twin_time(len(t), status)
    return Recomputation(
        t=np.asarray(t, dtype=np.float64), clock="twin time" if len(status) >= 2 else "log time",
        v_body=np.array(vb), v_world=np.array(vw), contact=np.array(contact), accepted=np.array(accepted), ref=ref,
        se_v_body=np.array(se_v).reshape(-1, 3),
        se_p=np.array(se_p).reshape(-1, 3), status=status, leg_messages=n_leg, imu_messages=n_imu,
        own_compared=own["compared"], own_max_abs=own["abs"], own_max_rel=own["rel"])


def _twin_time(n: int, status: list) -> np.ndarray:
    """Simulated time of each update from the status messages' sim_time (one leg message per 2 ms outside them)."""
    from sim_twin.twin import CONTROL_TICK

    idx = np.array([s[0] for s in status], dtype=np.float64)
    sim = np.array([s[1] for s in status])
    i = np.arange(n, dtype=np.float64)
    t = np.interp(i, idx, sim)
    t = np.where(i < idx[0], sim[0] + (i - idx[0]) * CONTROL_TICK, t)
    return np.where(i > idx[-1], sim[-1] + (i - idx[-1]) * CONTROL_TICK, t)


def _compare_own(logged: dict, fields: dict, acc: dict) -> None:
    """Largest difference between a logged eat_estimate and the recomputation (as float32, as sent)."""
    for k in COMPARED_FIELDS:
        a = np.asarray(fields[k], dtype=np.float32).astype(np.float64)
        b = np.asarray(logged[k], dtype=np.float64)
        if k == "quat" and float(a @ b) < 0:  # q and -q are one orientation
            a = -a
        d = np.abs(a - b)
        acc["abs"] = max(acc["abs"], float(d.max()))
        acc["rel"] = max(acc["rel"], float((d / np.maximum(1.0, np.abs(b))).max()))
    acc["compared"] += 1


# --- the reference --------------------------------------------------------------------------------------------
def is_cheater(r: Recomputation) -> bool:
    """The log's state_estimator is the twin's ground truth (module docstring)."""
    pairs = [(r.se_p[se], pos) for _, _, pos, _, se in r.status if se >= 0]
    if len(pairs) < 2:
        return False
    p = np.array([a for a, _ in pairs])
    b = np.array([c for _, c in pairs])
    if np.abs(p[:, 2] - b[:, 2]).max() > CHEATER_Z_M:
        return False
    # the best planar rotation and shift taking the ground-truth path onto the state_estimator's (Procrustes)
    pc, bc = p[:, :2] - p[:, :2].mean(0), b[:, :2] - b[:, :2].mean(0)
    ang = np.arctan2((bc[:, 0] * pc[:, 1] - bc[:, 1] * pc[:, 0]).sum(), (bc * pc).sum())
    c, s = np.cos(ang), np.sin(ang)
    fit = bc @ np.array([[c, s], [-s, c]])
    return float(np.linalg.norm(fit - pc, axis=1).max()) <= CHEATER_XY_M


def reference_kind(r: Recomputation) -> str | None:
    """``twin-cheater``, ``twin-status``, ``robot`` or None (module docstring)."""
    if r.status and is_cheater(r):
        return "twin-cheater"
    if len(r.status) >= 2:
        return "twin-status"
    if len(r.se_v_body) and (r.ref >= 0).any():
        return "robot"
    return None


def errors(r: Recomputation, kind: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(time, estimate, reference) body velocities compared under ``kind``: per update, or per status interval."""
    if kind in ("twin-cheater", "robot"):
        ok = r.ref >= 0
        return r.t[ok], r.v_body[ok], r.se_v_body[r.ref[ok]]
    from sim_twin.estimator import quat_to_rot

    t, est, ref = [], [], []
    for (ia, ta, pa, qa, _), (ib, tb, pb, qb, _) in zip(r.status, r.status[1:], strict=False):
        if ib <= ia or ia < 0 or tb <= ta:
            continue
        q = qa + qb if float(qa @ qb) >= 0 else qa - qb
        rot = quat_to_rot((q / np.linalg.norm(q))[None])[0]
        t.append(0.5 * (ta + tb))
        est.append(r.v_body[ia + 1:ib + 1].mean(axis=0))
        ref.append(rot.T @ ((pb - pa) / (tb - ta)))
    return np.array(t), np.array(est).reshape(-1, 3), np.array(ref).reshape(-1, 3)


def stats(err: np.ndarray) -> dict:
    """mean, RMS and p99 |error| of one component [m/s] (None without samples)."""
    if not len(err):
        return {"mean": None, "rms": None, "p99_abs": None}
    return {"mean": round(float(err.mean()), 5), "rms": round(float(np.sqrt((err * err).mean())), 5),
            "p99_abs": round(float(np.percentile(np.abs(err), 99)), 5)}


def evaluate(events, embodiment) -> tuple[dict, Recomputation, tuple | None]:
    """Everything ``replay estimate`` reports (its JSON), the recomputation and the compared series."""
    r = recompute(events, embodiment)
    kind = reference_kind(r)
    out: dict = {"embodiment": embodiment.to_list(), "updates": len(r.t), "leg_messages": r.leg_messages,
                 "imu_messages": r.imu_messages, "reference_kind": kind,
                 "reference": REFERENCES[kind] if kind else "none (no state_estimator, no eat_twin_status)"}
    series = None
    if kind is not None:
        series = errors(r, kind)
        t, est, ref = series
        out["compared"] = len(t)
        out["vx"], out["vy"] = stats(est[:, 0] - ref[:, 0]), stats(est[:, 1] - ref[:, 1])
    out[OWN_ESTIMATE] = {"compared": r.own_compared, "max_abs_diff": r.own_max_abs, "max_rel_diff": r.own_max_rel,
                           "equal": r.own_max_rel <= EQUAL_REL if r.own_compared else None}
    out["contact_share"] = [round(float(v), 4) for v in r.contact.mean(axis=0)]
    out["accepted_share"] = [round(float(v), 4) for v in r.accepted.mean(axis=0)]
    return out, r, series


def plot(r: Recomputation, series: tuple | None, kind: str | None, path: str | Path) -> str:
    """vx, vy (recomputed and the reference) and the four feet's contact over log time, one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sim_twin.robot import LEGS

    fig, axes = plt.subplots(3, 1, figsize=(10, 7.5), sharex=True, gridspec_kw={"height_ratios": [2, 2, 1.4]})
    for k, (ax, name) in enumerate(zip(axes[:2], ("vx", "vy"), strict=True)):
        ax.plot(r.t, r.v_body[:, k], lw=0.8, label=f"{name} recomputed (own estimate)")
        if series is not None:
            style = {"lw": 0, "marker": ".", "ms": 3} if kind == "twin-status" else {"lw": 0.8}
            ax.plot(series[0], series[2][:, k], label=f"{name} reference ({kind})", **style)
        ax.set_ylabel(f"{name} body (m/s)")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=8)
    ax = axes[2]
    for i in range(len(LEGS)):
        ax.fill_between(r.t, i + 0.1, i + 0.1 + 0.8 * r.contact[:, i], step="post", lw=0, alpha=0.7)
    ax.set_yticks(np.arange(4) + 0.5, list(LEGS))
    ax.set_ylim(0, 4)
    ax.set_ylabel("contact")
    ax.set_xlabel(f"{r.clock} (s)")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return str(path)


__all__ = ["NothingToCompare", "Recomputation", "evaluate", "plot", "recompute", "reference_kind"]
