"""docs/figures/live-view-frame.png: one frame of the live view's topics, drawn twice.

A short in-process run (controller + twin over memq, ``--log``) is exported with ``replay --export-mcap``'s
exporter; the script takes the last policy frame of the MCAP and draws (left) the MuJoCo twin posed from that
frame's ``/tf`` (world -> trunk) and ``/joint_states`` (q), rendered offscreen (``MUJOCO_GL=egl``), and (right)
the frames of ``/tf`` themselves, chained parent -> child as Foxglove's 3D panel places the URDF's links.
Foxglove itself cannot be run headless here, hence the MuJoCo render of the same frame.

    MUJOCO_GL=egl python scripts/live_view_frame.py [--policy eat] [--seconds 2] [--out FILE.png]
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402


def frame_of(mcap: Path) -> tuple[dict, object]:
    """(joint name -> q, FrameTransforms) of the frame halfway through the policy phase (``/controller``)."""
    import json

    from mcap.reader import make_reader

    from eat_deploy.replay.export import protobuf_class

    states, tfs, policy = {}, {}, []
    with open(mcap, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(topics=["/joint_states", "/tf", "/controller"]):
            if channel.topic == "/controller":
                if json.loads(message.data)["mode_name"] == "policy":
                    policy.append(message.log_time)
                continue
            msg = protobuf_class(schema.name, schema.data).FromString(message.data)
            (states if channel.topic == "/joint_states" else tfs)[message.log_time] = msg
    middle = policy[len(policy) // 2]
    t = min(set(states) & set(tfs), key=lambda x: abs(x - middle))
    return {j.name: j.position for j in states[t].joints}, tfs[t]


def positions(tf) -> dict[str, np.ndarray]:
    """World position of every frame of the tree, composing the transforms from ``world``."""
    by_child = {t.child_frame_id: t for t in tf.transforms}
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {"world": (np.zeros(3), np.array([0, 0, 0, 1.0]))}

    def place(name: str):
        if name not in out:
            t = by_child[name]
            p, q = place(t.parent_frame_id)
            r = np.array([t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w])
            trans = np.array([t.translation.x, t.translation.y, t.translation.z])
            u, w = q[:3], q[3]
            moved = trans + 2.0 * np.cross(u, np.cross(u, trans) + w * trans)
            out[name] = (p + moved, _mul(q, r))
        return out[name]

    for name in by_child:
        place(name)
    return {k: v[0] for k, v in out.items()}


def _mul(a, b) -> np.ndarray:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])


def main() -> None:
    from eat_deploy.control.in_process import run_logged
    from eat_deploy.policy.base import load_policy
    from eat_deploy.replay.export import export_mcap
    from eat_deploy.replay.reader import scan_log
    from sim_twin import robot
    from sim_twin.embodiment import Embodiment
    from sim_twin.model import build_model

    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", default="eat")
    ap.add_argument("--embodiment", default="0.3,0.195,0.195")
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--out", type=Path, default=Path("docs/figures/live-view-frame.png"))
    args = ap.parse_args()
    e = Embodiment.parse(args.embodiment)
    with tempfile.TemporaryDirectory() as tmp:
        log, mcap = Path(tmp) / "run.lcmlog", Path(tmp) / "run.mcap"
        run_logged(load_policy(args.policy), e, seconds=args.seconds, log=log)
        export_mcap(scan_log(log).events, mcap)
        q_by_name, tf = frame_of(mcap)
    trunk = next(t for t in tf.transforms if t.child_frame_id == "trunk")
    model = build_model(e)
    data = mujoco.MjData(model)
    data.qpos[:3] = [trunk.translation.x, trunk.translation.y, trunk.translation.z]
    data.qpos[3:7] = [trunk.rotation.w, trunk.rotation.x, trunk.rotation.y, trunk.rotation.z]
    data.qpos[7:] = [q_by_name[n] for n in robot.JOINT_NAMES]
    mujoco.mj_forward(model, data)
    renderer = mujoco.Renderer(model, 480, 640)
    cam = mujoco.MjvCamera()
    cam.lookat[:] = data.qpos[:3]
    cam.distance, cam.azimuth, cam.elevation = 1.1, 135.0, -20.0
    renderer.update_scene(data, camera=cam)
    image = renderer.render()

    pos = positions(tf)
    fig = plt.figure(figsize=(11, 4.6))
    ax0 = fig.add_subplot(1, 2, 1)
    ax0.imshow(image)
    ax0.set_axis_off()
    ax0.set_title(f"MuJoCo twin {e} posed from /tf and /joint_states")
    ax1 = fig.add_subplot(1, 2, 2, projection="3d")
    for t in tf.transforms:
        if t.parent_frame_id == "world":
            continue
        a, b = pos[t.parent_frame_id], pos[t.child_frame_id]
        ax1.plot(*zip(a, b, strict=True), color="tab:red" if t.parent_frame_id == "trunk" else "0.3", lw=2)
    pts = np.array([p for k, p in pos.items() if k != "world"])
    ax1.scatter(*pts.T, s=8, color="k")
    c = pos["trunk"]
    for i, (lo, hi) in enumerate(zip(c - 0.35, c + 0.35, strict=True)):
        (ax1.set_xlim, ax1.set_ylim, ax1.set_zlim)[i](lo, hi)
    ax1.view_init(elev=20, azim=135 - 90)
    ax1.set_title("the same frame: /tf frames, parent -> child")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=90)
    print(args.out)


if __name__ == "__main__":
    main()
