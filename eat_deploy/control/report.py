"""The summary lines ``run`` and ``demo`` print at exit (the ``--json`` object, for a person)."""

from __future__ import annotations


def print_summary(console, summary: dict) -> None:
    """Stop reason and exit code, distance and speed, loop timing, safety events (rich ``console``)."""
    ok = summary["exit_code"] == 0
    style = "green" if ok else "bold red"
    console.print(f"[{style}]{summary['stop_reason'] or 'done'}[/] (exit {summary['exit_code']})")
    console.print(
        f"policy {summary['policy']}  embodiment {tuple(summary['embodiment'])}  {summary['seconds']:.2f} s under "
        f"the policy  distance {summary['distance_m']:+.3f} m  speed {summary['speed_mps']:+.3f} m/s  "
        f"fell {summary['fell']}"
    )
    loop = "steps/s (lock-step: simulated time, not real time)" if summary.get("clock") == "lockstep" else "Hz"
    console.print(
        f"loop {summary['loop_hz']:.1f} {loop}  deadline misses {summary['deadline_misses']}  inference p50/p99 "
        f"{summary['inference_p50_ms']}/{summary['inference_p99_ms']} ms  state->command p99 "
        f"{summary['state_to_command_p99_ms']} ms"
    )
    for e in summary["safety_events"]:
        console.print(f"[red]safety event[/] {e['name']} in {e['mode']} at {e['t']:.2f} s: {e['detail']}")
    bad = summary["malformed_packets"]
    if bad:
        console.print(f"malformed packets ignored: {bad}")
