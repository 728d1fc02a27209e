"""Pictures of a biped episode from its recorded generalised positions (qpos [T, 17]): a
filmstrip of side-view stick figures and an animated GIF of the walk.

    points = skeleton(qpos)                 # [T, 7, 2, 3] segment end points, world frame
    draw_filmstrip(axes, qpos, frames)      # one stick figure per axis
    save_gif(qpos, "walk.gif", seconds=8)

MuJoCo's OpenGL renderer needs a GL context (EGL or OSMesa), which our CPU machines lack, so
the figures come from MuJoCo's forward kinematics (`mj_kinematics`, no GL) drawn with
matplotlib: the trunk, both legs (thigh and shank) and both feet (heel to toe), seen from
the side (x forward, z up), each frame centred on the pelvis.
"""

from __future__ import annotations

import numpy as np

from envs import biped as B

SEGMENTS = ("trunk", "left thigh", "left shank", "left foot", "right thigh", "right shank", "right foot")
TRUNK_TOP = np.array([0.0, 0.0, 0.29])  # top of the torso box in the pelvis frame (envs/assets/biped.xml)
FOOT_HALF_LENGTH, SOLE = 0.1, -0.05  # the foot box: half length, sole height in the foot frame
COLORS = {"trunk": "0.3", "left": "tab:blue", "right": "tab:orange"}


def skeleton(qpos: np.ndarray) -> np.ndarray:
    """[T, 7, 2, 3] end points of the trunk and each leg's thigh, shank and foot for qpos [T, nq]."""
    import mujoco

    model = mujoco.MjModel.from_xml_path(B.XML_PATH)
    data = mujoco.MjData(model)
    body = {name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) for name in
            ("pelvis", "left_thigh", "left_shank", "left_foot", "right_thigh", "right_shank", "right_foot")}
    qpos = np.asarray(qpos, np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != model.nq:
        raise ValueError(f"skeleton: qpos must be [T, {model.nq}], got {qpos.shape}")
    out = np.zeros((len(qpos), len(SEGMENTS), 2, 3))
    for t, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        x, r = data.xpos, data.xmat.reshape(-1, 3, 3)
        pelvis = body["pelvis"]
        out[t, 0] = x[pelvis], x[pelvis] + r[pelvis] @ TRUNK_TOP
        for i, side in enumerate(("left", "right")):
            thigh, shank, foot = (body[f"{side}_{part}"] for part in ("thigh", "shank", "foot"))
            heel = x[foot] + r[foot] @ np.array([-FOOT_HALF_LENGTH, 0.0, SOLE])
            toe = x[foot] + r[foot] @ np.array([FOOT_HALF_LENGTH, 0.0, SOLE])
            out[t, 1 + 3 * i: 4 + 3 * i] = (x[thigh], x[shank]), (x[shank], x[foot]), (heel, toe)
    return out


def _draw(ax, points, t_label=None, half_width=0.5):
    """One stick figure (points [7, 2, 3]) on `ax`, side view centred on the pelvis."""
    cx = points[0, 0, 0]
    ax.axhline(0.0, color="0.5", lw=1)
    for name, (a, b) in zip(SEGMENTS, points):
        color = COLORS["trunk"] if name == "trunk" else COLORS[name.split()[0]]
        ax.plot([a[0], b[0]], [a[2], b[2]], color=color, lw=4 if name == "trunk" else 2.5, solid_capstyle="round")
    ax.set_xlim(cx - half_width, cx + half_width)
    ax.set_ylim(-0.05, 1.05)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    if t_label is not None:
        ax.set_title(t_label, fontsize=8)


def draw_filmstrip(axes, qpos: np.ndarray, frames, dt: float = 0.02) -> None:
    """A stick figure of step frames[i] of qpos [T, nq] on axes[i], titled with its time."""
    frames = list(frames)
    points = skeleton(np.asarray(qpos)[frames])
    for ax, frame, pts in zip(axes, frames, points):
        _draw(ax, pts, f"t = {frame * dt:.2f} s")


def save_gif(qpos: np.ndarray, path: str, seconds: float = 8.0, fps: int = 10, dt: float = 0.02,
             title: str = "") -> int:
    """An animated GIF of the first `seconds` of qpos [T, nq] at `fps` frames per second
    (the pelvis followed, a marker on the ground every 0.5 m); returns the number of frames."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    stride = max(int(round(1.0 / (fps * dt))), 1)
    frames = np.arange(0, min(len(qpos), int(seconds / dt) + 1), stride)
    points = skeleton(np.asarray(qpos)[frames])
    fig, ax = plt.subplots(figsize=(3.2, 3.2))

    def update(i):
        ax.clear()
        _draw(ax, points[i], f"{title} t = {frames[i] * dt:.1f} s".strip(), half_width=0.6)
        cx = points[i, 0, 0, 0]
        for m in np.arange(np.floor((cx - 0.6) * 2) / 2, cx + 0.6, 0.5):
            ax.plot([m, m], [-0.03, 0.0], color="0.4", lw=1)
        return ()

    FuncAnimation(fig, update, frames=len(frames)).save(path, writer=PillowWriter(fps=fps), dpi=60)
    plt.close(fig)
    return len(frames)
