"""PNG plots of a log (matplotlib, Agg backend, no display needed).

* ``joints_<LEG>.png``: q (``leg_control_data``) against q_des (``spi_debug_cmd``, or the applied
  ``leg_control_command`` when the log has no commands), one figure per leg, abad / hip / knee;
* ``torque.png``: ``tau_est`` per joint (on the Mini Cheetah a command-derived estimate, not a
  measurement: kp (q_des - q) + kd (qd_des - qd), unclamped);
* ``base_velocity.png``: body-frame base velocity (``state_estimator.vBody``) and yaw rate;
* ``timing.png``: controller step interval, inference time and state age from ``eat_telemetry``,
  with the mode and every safety event marked.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eat_deploy.replay.reader import Event
from lcm_types import eat_telemetry_t
from lcm_types.channels import APPLIED_COMMAND, COMMAND, LEG_DATA, STATE_ESTIMATOR, TELEMETRY
from lcm_types.fast import decode_leg_control_command, decode_leg_control_data, decode_state_estimator

LEGS = ("FR", "FL", "HR", "HL")
JOINTS = ("abad", "hip", "knee")
SAFETY_NAMES = {1: "stale state", 2: "tilt", 3: "joint position", 4: "joint velocity", 5: "non-finite",
                6: "target step", 7: "inference overrun", 8: "operator stop", 9: "sequence", 10: "distance"}


def _series(events: list[Event], channel: str, decode, t0: int):
    t, rows = [], []
    for e in events:
        if e.channel != channel:
            continue
        try:
            rows.append(decode(e.data))
        except Exception:  # noqa: BLE001 - damaged message: skipped
            continue
        t.append((e.timestamp - t0) / 1e6)
    return np.array(t), rows


def make_plots(events: list[Event], directory: str | Path) -> list[str]:
    """Write the PNGs that the log has data for; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if not events:
        return []
    t0 = min(e.timestamp for e in events)
    written: list[str] = []
    t_q, data = _series(events, LEG_DATA, decode_leg_control_data, t0)
    t_c, cmds = _series(events, COMMAND, decode_leg_control_command, t0)
    cmd_label = f"q_des ({COMMAND})"
    if not cmds:
        t_c, cmds = _series(events, APPLIED_COMMAND, decode_leg_control_command, t0)
        cmd_label = f"q_des ({APPLIED_COMMAND})"
    q = np.array([d["q"] for d in data]) if data else None
    q_des = np.array([c["q_des"] for c in cmds]) if cmds else None

    def save(fig, name):
        path = directory / name
        fig.tight_layout()
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written.append(str(path))

    if q is not None or q_des is not None:
        for leg, name in enumerate(LEGS):
            fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
            for j, ax in enumerate(axes):
                k = leg * 3 + j
                if q is not None:
                    ax.plot(t_q, q[:, k], lw=1, label="q (leg_control_data)")
                if q_des is not None:
                    ax.step(t_c, q_des[:, k], where="post", lw=1, label=cmd_label)
                ax.set_ylabel(f"{name} {JOINTS[j]} [rad]")
                ax.grid(alpha=0.3)
            axes[0].legend(loc="upper right", fontsize=8)
            axes[-1].set_xlabel("time [s]")
            fig.suptitle(f"{name} leg: joint angle and target")
            save(fig, f"joints_{name}.png")
    if data:
        tau = np.array([d["tau_est"] for d in data])
        fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
        for j, ax in enumerate(axes):
            for leg, name in enumerate(LEGS):
                ax.plot(t_q, tau[:, leg * 3 + j], lw=0.8, label=name)
            ax.set_ylabel(f"{JOINTS[j]} [N m]")
            ax.grid(alpha=0.3)
        axes[0].legend(loc="upper right", fontsize=8, ncol=4)
        axes[-1].set_xlabel("time [s]")
        fig.suptitle("estimated joint torque (tau_est: command-derived, unclamped)")
        save(fig, "torque.png")
    t_e, est = _series(events, STATE_ESTIMATOR, decode_state_estimator, t0)
    if est:
        v = np.array([s["vBody"] for s in est])
        w = np.array([s["omegaBody"] for s in est])
        fig, axes = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
        for i, name in enumerate("xyz"):
            axes[0].plot(t_e, v[:, i], lw=1, label=f"v_{name}")
        axes[0].set_ylabel("body velocity [m/s]")
        axes[0].legend(loc="upper right", fontsize=8, ncol=3)
        axes[1].plot(t_e, w[:, 2], lw=1, label="yaw rate")
        axes[1].set_ylabel("yaw rate [rad/s]")
        axes[1].set_xlabel("time [s]")
        for ax in axes:
            ax.grid(alpha=0.3)
        fig.suptitle(f"base velocity ({STATE_ESTIMATOR})")
        save(fig, "base_velocity.png")
    t_t, tel = _series(events, TELEMETRY, eat_telemetry_t.decode, t0)
    if tel:
        fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
        if len(t_t) > 1:
            axes[0].plot(t_t[1:], np.diff(t_t) * 1e3, lw=1)
        axes[0].set_ylabel("step interval [ms]")
        axes[1].plot(t_t, [m.inference_ms for m in tel], lw=1, label="inference")
        axes[1].plot(t_t, [m.state_age_ms for m in tel], lw=1, label="state age")
        axes[1].set_ylabel("[ms]")
        axes[1].legend(loc="upper right", fontsize=8)
        axes[2].step(t_t, [m.mode for m in tel], where="post", lw=1)
        axes[2].set_yticks(range(6), ["waiting", "stand-up", "ready", "policy", "damping", "stopped"])
        axes[2].set_xlabel("time [s]")
        for t, m in zip(t_t, tel, strict=True):
            if m.safety_event:
                for ax in axes:
                    ax.axvline(t, color="red", lw=1, alpha=0.7)
                axes[2].annotate(SAFETY_NAMES.get(m.safety_event, str(m.safety_event)), (t, m.mode),
                                 color="red", fontsize=8)
        for ax in axes:
            ax.grid(alpha=0.3)
        fig.suptitle("controller loop timing and safety events (eat_telemetry)")
        save(fig, "timing.png")
    return written
