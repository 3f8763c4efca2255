"""``eat-deploy twin`` (the LCM twin server) and ``eat-deploy bench twin``."""

from __future__ import annotations

import json
import signal
from pathlib import Path
from typing import Annotated

import typer

from eat_deploy.cli_common import DEFAULT_RT_PRIORITY, DEFAULT_SEED, AllowNetwork, Force, Json, LcmUrl, Log, Seed
from eat_deploy.errors import UserError
from eat_deploy.live import DEFAULT_HOST, DEFAULT_PORT, FoxgloveFlag, FoxgloveHost, FoxglovePort
from eat_deploy.paths import check_new_file, check_text


def twin(
    embodiment: Annotated[str | None, typer.Option(
        help="T,F,H in metres (torso, front tibia, hind tibia); default: the stock Mini Cheetah, "
        "0.30,0.195,0.195.")] = None,
    terrain: Annotated[str, typer.Option(
        help="flat, step (a step down ahead of the robot), rough (raised tiles ahead) or sill (a bar across "
        "the path).")] = "flat",
    step_height: Annotated[float, typer.Option(help="Step height (m) for --terrain step.")] = 0.10,
    step_distance: Annotated[float, typer.Option(help="Distance from the start to the step edge (m).")] = 0.5,
    friction: Annotated[float, typer.Option(help="Ground friction coefficient.")] = 1.0,
    lcm_url: LcmUrl = None,
    seconds: Annotated[float | None, typer.Option(help="Stop after this much simulated time.")] = None,
    realtime: Annotated[
        bool, typer.Option("--realtime/--free-run", help="Pace to the wall clock, or run free.")
    ] = True,
    lockstep: Annotated[bool, typer.Option(help="Deterministic: simulate 20 ms, publish eat_twin_status, wait for "
                                           "the controller's command.")] = False,
    seed: Seed = DEFAULT_SEED,
    noise: Annotated[bool, typer.Option(help="Add Cheetah-Software's IMU noise (seeded by --seed).")] = False,
    latency_ms: Annotated[float, typer.Option(help="Command latency (ms).")] = 0.0,
    dt: Annotated[float | None, typer.Option(help="Physics step (s) (default 0.00025).")] = None,
    params: Annotated[Path | None, typer.Option(help="Twin parameter file from `eat-deploy calibrate twin`.")] = None,
    log: Log = None,
    force: Force = False,
    viewer: Annotated[bool, typer.Option(help="Open the MuJoCo viewer (needs a display).")] = False,
    quiet: Annotated[bool, typer.Option(help="No status line.")] = False,
    json_out: Annotated[bool, typer.Option("--json", help="At exit, print one JSON object: simulated time, "
                                           "commands taken and rejected, fallen, the log.")] = False,
    rt_priority: Annotated[int, typer.Option(
        "--rt-priority", min=0, max=99,
        help="SCHED_FIFO priority 1-99 (an rtprio limit or CAP_SYS_NICE, docs/robot.md#real-time-priority); "
        "refused: a warning and normal priority. 0: normal. Keeps the 2 ms publishing steady on a loaded "
        "computer.")] = DEFAULT_RT_PRIORITY,
    robot_estimate: Annotated[bool, typer.Option(
        "--robot-estimate/--cheater", help="state_estimator carries what the robot publishes, its own estimator's "
        "output (the default: about zero velocity while walking), or ground truth (cheater mode; docs/twin.md). "
        "run observes its own velocity estimate either way.")] = True,
    allow_network: AllowNetwork = False,
    foxglove: FoxgloveFlag = False,
    foxglove_port: FoxglovePort = DEFAULT_PORT,
    foxglove_host: FoxgloveHost = DEFAULT_HOST,
) -> None:
    """Run the MuJoCo twin behind the Mini Cheetah's LCM channels (headless by default)."""
    from rich.console import Console
    from rich.markup import escape

    from eat_deploy.control.setup import default_embodiment, parse_embodiment
    from eat_deploy.lcm_url import open_lcm
    from sim_twin.lcm_net import network_refusal
    from sim_twin.server import TwinServer
    from sim_twin.terrain import Terrain
    from sim_twin.twin import TWIN_DT, SensorNoise, Twin

    problem = network_refusal(lcm_url, allow_network)  # before anything is built or opened
    if problem:
        raise UserError(problem)
    if log is not None:
        check_new_file(log, "LCM log", force)
    check_text(params, "twin parameter file")
    e = parse_embodiment(embodiment) if embodiment is not None else default_embodiment()
    quiet = quiet or json_out
    try:
        ground = Terrain(terrain, step_height, step_distance, friction)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    kwargs = {}
    if params is not None:
        from sim_twin.twin_params import load_twin_params

        kwargs = load_twin_params(params)
    sim = Twin(e, ground, dt=dt or TWIN_DT, latency_s=kwargs.pop("latency_s", latency_ms / 1000.0),
               noise=SensorNoise() if noise else None, seed=seed,
               estimator="robot" if robot_estimate else "cheater", **kwargs)
    lc, url = open_lcm(lcm_url)
    if log is not None:
        log.absolute().parent.mkdir(parents=True, exist_ok=True)
    server = TwinServer(sim, lc, record=log)
    console = Console(stderr=True, highlight=False)
    live = None
    if foxglove:
        from eat_deploy.live.server import start as start_live

        live = start_live(foxglove_port, e, foxglove_host, name="eat-deploy twin")
        server.observers.append(live.feed_and_flush_when_due)  # a frame per 10 leg_control_data (50 Hz)
        console.print(f"live view: ws://{foxglove_host}:{live.port} (Foxglove: Open connection; layout "
                      "eat_deploy/live/layout.json)", soft_wrap=True)
    from eat_deploy.realtime import refused_priority_line, set_realtime_priority

    problem = set_realtime_priority(rt_priority)  # the twin is a rehearsal tool: warn, keep going
    if problem:
        console.print(f"[yellow]warning: {escape(refused_priority_line(problem))}; running at normal priority[/]",
                      soft_wrap=True)
    pacing = "lockstep" if lockstep else ("realtime" if realtime else "free")
    if not quiet:
        console.print(f"twin: embodiment {e}, terrain {terrain}, {pacing}, dt {sim.dt:g} s, "
                      f"LCM {url or 'default (udpm ttl=0)'}")

    def status(srv: TwinServer, elapsed: float) -> None:
        if not quiet:
            console.print(f"\rsim {srv.twin.time:7.2f} s  rtf {srv.rtf:5.2f}  commands {srv.stats.commands}"
                          f"  {'FALLEN' if srv.twin.fallen() else ''}", end="")

    viewer_handle = None
    if viewer:
        try:
            import mujoco.viewer

            viewer_handle = mujoco.viewer.launch_passive(sim.model, sim.data)
        except Exception as exc:  # no display, no OpenGL
            raise UserError(f"cannot open the MuJoCo viewer ({exc}); run headless without --viewer") from None

        def status(srv: TwinServer, elapsed: float, _inner=status) -> None:  # noqa: F811
            _inner(srv, elapsed)
            viewer_handle.sync()

    def on_sigterm(signum, frame):  # finish the --log log cleanly when killed politely
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_sigterm)
    signal.signal(signal.SIGINT, signal.default_int_handler)  # even if started with SIGINT ignored
    try:
        server.run(seconds=seconds, pacing=pacing, on_tick=status)
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
        if viewer_handle is not None:
            viewer_handle.close()
        if live is not None:
            live.close()
    result = {"embodiment": e.to_list(), "terrain": terrain, "pacing": pacing, "estimator": sim.estimator,
              "sim_time_s": round(sim.time, 4),
              "commands": server.stats.commands, "bad_commands": server.stats.bad_commands,
              "fallen": bool(sim.fallen()), "true_position_m": [round(float(v), 4) for v in sim.true_position()[:2]],
              "log": str(log) if log else None}
    if json_out:
        print(json.dumps(result), flush=True)
    elif not quiet:
        console.print(f"\ntwin: stopped at sim {sim.time:.2f} s, {server.stats.commands} commands, "
                      f"{server.stats.bad_commands} rejected" + (f", log {log}" if log else ""))


def bench_twin(
    seconds: Annotated[float, typer.Option(help="Simulated seconds per measurement.")] = 10.0,
    json_out: Json = False,
    by_piece: Annotated[bool, typer.Option("--pieces", help="Time the loop's parts instead (µs).")] = False,
) -> None:
    """Real-time factor of the twin server loop (PD every step, robot publishing rates), one core."""
    from eat_deploy.bench.twin import measure, pieces

    result = pieces() if by_piece else measure(seconds)
    if json_out:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:>22}: {v}")


def register(app: typer.Typer, bench_app: typer.Typer) -> None:
    app.command("twin")(twin)
    bench_app.command("twin")(bench_twin)
