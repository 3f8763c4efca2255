"""The shipped Foxglove layout (``layout.json`` next to this file), built with foxglove-sdk's layout types.

3D panel (the URDF from the live server's asset, ``/tf``; a second URDF layer from ``/robot_description``,
off, for MCAP files), joint plots (measured against target, front-right and hind-left legs), the
controller's mode and safety event over time, its timing, and the event log.  Regenerate with
``python -m eat_deploy.live.layout`` after changing a topic.
"""

from __future__ import annotations

import json
from pathlib import Path

import foxglove.layouts as fl

from eat_deploy.live import scene as sc
from eat_deploy.live.server import URDF_URI
from sim_twin import robot

LAYOUT_FILE = Path(__file__).with_name("layout.json")


def _joint_plot(title: str, joints: tuple[str, ...]) -> fl.PlotPanel:
    paths = []
    for name in joints:
        i = robot.JOINT_NAMES.index(name)
        paths.append(fl.PlotSeries(value=f"{sc.JOINT_STATES}.joints[{i}].position", label=f"{name} q"))
        paths.append(fl.PlotSeries(value=f"{sc.JOINT_TARGETS}.joints[{i}].position", label=f"{name} q_des",
                                   line_style="dashed"))
    return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=paths, show_legend=True, following_view_width=10.0))


def _three_d() -> fl.ThreeDeePanel:
    layers = {
        "grid": fl.BaseRendererGridLayerSettings(instance_id="grid", frame_id=sc.WORLD, size=10, divisions=20),
        "urdf-live": fl.BaseRendererUrdfLayerSettings(instance_id="urdf-live", label="Mini Cheetah (live)",
                                                      source_type="url", url=URDF_URI),
        "urdf-mcap": fl.BaseRendererUrdfLayerSettings(instance_id="urdf-mcap", label="Mini Cheetah (MCAP)",
                                                      source_type="topic", topic=sc.ROBOT_DESCRIPTION,
                                                      visible=False),
    }
    return fl.ThreeDeePanel(title="Mini Cheetah", config=fl.ThreeDeeConfig(
        layers=layers, follow_tf="trunk", fixed_frame=sc.WORLD, follow_mode="follow-position",
        camera_state=fl.ThreeDeeCameraState(distance=1.5, phi=60.0, theta_offset=45.0, perspective=True)))


def layout() -> fl.Layout:
    timing = fl.PlotPanel(title="Timing (ms)", config=fl.PlotConfig(paths=[
        fl.PlotSeries(value=f"{sc.CONTROLLER}.period_ms", label="period"),
        fl.PlotSeries(value=f"{sc.CONTROLLER}.state_age_ms", label="state age"),
        fl.PlotSeries(value=f"{sc.CONTROLLER}.inference_ms", label="inference"),
    ], show_legend=True, following_view_width=10.0))
    safety = fl.StateTransitionsPanel(title="Mode and safety", config=fl.StateTransitionsConfig(paths=[
        fl.StateTransitionsSeries(value=f"{sc.CONTROLLER}.mode_name", label="mode"),
        fl.StateTransitionsSeries(value=f"{sc.CONTROLLER}.safety_event_name", label="safety event"),
    ]))
    events = fl.LogPanel(title="Events", config=fl.LogConfig(topic_to_render=sc.EVENTS))
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=1, content=_joint_plot("Front right", ("FR_abad", "FR_hip", "FR_knee"))),
        fl.SplitItem(proportion=1, content=_joint_plot("Hind left", ("HL_abad", "HL_hip", "HL_knee"))),
        fl.SplitItem(proportion=1, content=timing),
    ])
    left = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=3, content=_three_d()),
        fl.SplitItem(proportion=1, content=safety),
        fl.SplitItem(proportion=1, content=events),
    ])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=left), fl.SplitItem(proportion=2, content=right)]))


def layout_json() -> str:
    """The layout as the shipped file holds it (indented, one trailing newline)."""
    return json.dumps(json.loads(layout().to_json()), indent=2) + "\n"


if __name__ == "__main__":
    LAYOUT_FILE.write_text(layout_json())
    print(LAYOUT_FILE)
