"""Make docs/img/see_it.png: the emulator mid-trot as MuJoCo renders it (offscreen, EGL),
next to what the live view and the log send Foxglove for the same instant (host_sdk.scene's
/tf link frames and /pupper/foot_targets, drawn with matplotlib).

    MUJOCO_GL=egl PYTHONPATH=. python3 docs/img/make_see_it.py [docs/img/see_it.png]
"""
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from firmware_py import robot  # noqa: E402
from host_sdk import scene, urdf  # noqa: E402
from host_sdk.cli_cmds.trot import ViewedSession  # noqa: E402
from host_sdk.locomotion import open_session, run_trot  # noqa: E402

TROT_S = 1.62          # the instant shown: seconds into the trot


class Capture:
    """Stands in for a LiveView: keeps what would be published last."""

    def publish_telemetry(self, telemetry, commanded=None, ground_truth=None):
        self.last = (telemetry, commanded, ground_truth)
        return True


def render_emulator(session, width=640, height=480):
    phys = session.emulator.plant.physics
    model, data = phys.model, phys.data
    # Display colours only (the URDF's), a lighter floor and a brighter headlight.
    for g in range(model.ngeom):
        name = model.geom(g).name
        if name == "floor":
            model.geom_rgba[g] = (0.82, 0.82, 0.8, 1.0)
        elif model.geom_bodyid[g] > 0:
            link = name if name in urdf.FOOT_LINKS else model.body(model.geom_bodyid[g]).name
            model.geom_rgba[g] = urdf.COLORS[urdf.link_kind(link)]
    model.vis.headlight.ambient[:] = (0.45, 0.45, 0.45)
    model.vis.headlight.diffuse[:] = (0.6, 0.6, 0.6)
    renderer = mujoco.Renderer(model, height, width)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = data.qpos[0:3]
    cam.distance, cam.azimuth, cam.elevation = 0.7, 135.0, -25.0
    renderer.update_scene(data, camera=cam)
    return renderer.render()


def poses(transforms):
    """World position of every frame from the /tf message."""
    by_child = {t["child_frame_id"]: t for t in transforms}
    out = {}
    for frame in by_child:
        m = np.eye(4)
        f = frame
        while f != "world":
            t = by_child[f]
            r = t["rotation"]
            step = np.eye(4)
            step[:3, :3] = urdf.rotation_matrix((r["w"], r["x"], r["y"], r["z"]))
            step[:3, 3] = [t["translation"][k] for k in "xyz"]
            m = step @ m
            f = t["parent_frame_id"]
        out[frame] = m
    return out


def draw_scene(ax, msgs):
    frames = poses(msgs[scene.TF_TOPIC]["transforms"])
    base = frames["base"]
    sx, sy, sz = (v / 2 for v in robot.CHASSIS_SIZE_M)
    corners = np.array([[x, y, z, 1] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)])
    c = (base @ corners.T).T[:, :3]
    for i in range(8):
        for j in range(i + 1, 8):
            if bin(i ^ j).count("1") == 1:
                ax.plot(*zip(c[i], c[j]), color="0.3", lw=1.5)
    colors = {"abduction_link": "tab:orange", "upper_leg": "tab:blue", "lower_leg": "0.5"}
    for leg in robot.LEG_NAMES:
        chain = ["base", leg + "_abduction_link", leg + "_upper_leg", leg + "_lower_leg",
                 leg + "_foot"]
        pts = [frames[f][:3, 3] for f in chain]
        for k, kind in enumerate(("abduction_link", "upper_leg", "lower_leg")):
            ax.plot(*zip(pts[k + 1], pts[k + 2]), color=colors[kind], lw=3)
        ax.scatter(*pts[-1], color="k", s=25)
    targets = msgs.get(scene.FOOT_TARGETS_TOPIC)
    if targets is not None:
        for s in targets["entities"][0]["spheres"]:
            p = base @ np.array([s["pose"]["position"][k] for k in "xyz"] + [1.0])
            ax.scatter(*p[:3], color="tab:green", s=60, alpha=0.8)
    lookat = base[:3, 3]
    r = 0.2
    ax.set_xlim(lookat[0] - r, lookat[0] + r)
    ax.set_ylim(lookat[1] - r, lookat[1] + r)
    ax.set_zlim(0.0, 2 * r)
    xx, yy = np.meshgrid(np.linspace(lookat[0] - r, lookat[0] + r, 5),
                         np.linspace(lookat[1] - r, lookat[1] + r, 5))
    ax.plot_wireframe(xx, yy, np.zeros_like(xx), color="0.8", lw=0.5)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=25, azim=135 - 180)     # the MuJoCo camera's direction
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")


def main(path):
    capture = Capture()
    with open_session("sim") as session:
        driven = ViewedSession(session, capture)
        run_trot(driven, vx=0.4, seconds=TROT_S, progress=driven.progress(
            lambda *a: None))
        image = render_emulator(session)
        telemetry, commanded, gt = capture.last
        msgs = dict(scene.RobotScene().messages(telemetry, 0, commanded, gt))
    fig = plt.figure(figsize=(12, 4.8))
    ax1 = fig.add_subplot(1, 2, 1)
    ax1.imshow(image)
    ax1.set_axis_off()
    ax1.set_title("emulator (MuJoCo, offscreen), %.2f s into a 0.4 m/s trot" % TROT_S)
    ax2 = fig.add_subplot(1, 2, 2, projection="3d")
    draw_scene(ax2, msgs)
    ax2.set_title("what Foxglove gets: /tf (%d link frames) and foot targets (green)"
                  % len(urdf.robot_description().joints))
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    print("wrote %s" % path)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else os.path.join(os.path.dirname(__file__),
                                                             "see_it.png"))
