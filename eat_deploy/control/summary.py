"""What a controller run counts and reports: its statistics, its safety-event records, the JSON summary.

The summary is the one object ``eat-deploy run --json`` and ``demo --json`` print (docs/robot.md),
the dashboard renders and ``bench loop`` reads.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class EventRecord:
    code: int
    name: str
    detail: str
    mode: str
    t: float  # controller time [s] since start

    def as_dict(self) -> dict:
        return {
            "code": self.code,
            "name": self.name,
            "detail": self.detail,
            "mode": self.mode,
            "t": round(self.t, 4),
        }


@dataclass
class Stats:
    policy_steps: int = 0
    steps: int = 0
    deadline_misses: int = 0
    skipped_periods: int = 0
    clamped_steps: int = 0
    inference_ms: list[float] = field(default_factory=list)
    state_to_command_ms: list[float] = field(default_factory=list)
    lateness_ms: list[float] = field(default_factory=list)
    period_ms: list[float] = field(default_factory=list)
    wake_ms: list[float] = field(default_factory=list)
    policy_wall: list[float] = field(default_factory=list)


def _pct(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 4) if values else None


def run_summary(ctrl, clock: str) -> dict:
    """The JSON summary of controller ``ctrl`` (``clock``: ``lockstep`` or ``realtime``)."""
    s = ctrl.stats
    secs = ctrl.policy_seconds()
    walls = s.policy_wall
    loop_hz = (len(walls) - 1) / (walls[-1] - walls[0]) if len(walls) > 1 and walls[-1] > walls[0] else 0.0
    jitter = [abs(v) for v in s.lateness_ms]
    period_jitter = [abs(v - ctrl.config.period * 1e3) for v in s.period_ms]
    dist = ctrl.distance()
    return {
        "exit_code": int(ctrl.exit_code) if ctrl.exit_code is not None else 0,
        "stop_reason": ctrl.stop_reason,
        "policy": ctrl.telemetry.policy,
        "embodiment": ctrl.embodiment.to_list(),
        "extrapolating": ctrl.extrapolating,
        "velocity": ctrl.config.velocity if ctrl.obs_spec.senses_lin_vel else None,
        "trained_velocity": ctrl.obs_spec.velocity_source,
        "distance_m": round(dist, 4),
        "speed_mps": round(dist / secs, 4) if secs > 0 else 0.0,
        "displacement_m": round(ctrl.displacement(), 4),
        "heading_change_rad": round(ctrl.heading_change, 4),
        "fell": bool(ctrl.fell),
        "seconds": round(secs, 4),
        "policy_steps": s.policy_steps,
        "clock": clock,
        "loop_hz": round(loop_hz, 3),
        "deadline_misses": s.deadline_misses,
        "skipped_periods": s.skipped_periods,
        "jitter_p99_ms": _pct(jitter, 99),
        "jitter_max_ms": round(max(jitter), 4) if jitter else None,
        "wake_lateness_p99_ms": _pct(s.wake_ms, 99),
        "period_jitter_p99_ms": _pct(period_jitter, 99),
        "inference_p50_ms": _pct(s.inference_ms, 50),
        "inference_p99_ms": _pct(s.inference_ms, 99),
        "state_to_command_p50_ms": _pct(s.state_to_command_ms, 50),
        "state_to_command_p99_ms": _pct(s.state_to_command_ms, 99),
        "state_to_command_max_ms": round(max(s.state_to_command_ms), 4) if s.state_to_command_ms else None,
        "clamped_steps": s.clamped_steps,
        "safety_events": [e.as_dict() for e in ctrl.events],
        "malformed_packets": dict(ctrl.state.malformed),
        "received": dict(ctrl.state.received),
        "telemetry_messages": ctrl.telemetry.sequence,
        "commands_sent": ctrl.commands_sent,
        "foreign_commands": ctrl.foreign_commands,
        "twin_embodiment_mismatch": ctrl.twin_embodiment_mismatch,
        "takes_command": ctrl.obs_spec.takes_command,
        "steering": "gamepad" if ctrl.steering is not None else "fixed" if ctrl.obs_spec.takes_command else None,
        "command": [round(float(v), 4) for v in ctrl.command] if ctrl.obs_spec.takes_command else None,
    }
