"""Pictures of a biped episode from its recorded generalised positions (qpos [T, 17]): a
filmstrip of side-view stick figures and an animated GIF of the walk.

    points = skeleton(qpos)                 # [T, 7, 2, 3] segment end points, world frame
    draw_filmstrip(axes, qpos, frames)      # one stick figure per axis
    save_gif(qpos, "walk.gif", seconds=8)

The stick figures need no GL: they come from MuJoCo's forward kinematics (`mj_kinematics`)
drawn with matplotlib: the trunk, both legs (thigh and shank) and both feet (heel to toe), seen
from the side (x forward, z up), each frame centred on the pelvis. Where MuJoCo has an offscreen
GL context (MUJOCO_GL=egl on a GPU machine, osmesa in software), `save_video` and
`save_rendered_filmstrip` draw the same episode with MuJoCo's renderer.
"""

from __future__ import annotations

import os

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


def frame_steps(num_steps: int, seconds: float, fps: int, dt: float) -> np.ndarray:
    """The steps an animation of the first `seconds` at `fps` shows, of an episode of `num_steps`
    steps of `dt` seconds."""
    return np.arange(0, min(num_steps, int(seconds / dt) + 1), max(int(round(1.0 / (fps * dt))), 1))


def save_gif(qpos: np.ndarray, path: str, seconds: float = 8.0, fps: int = 10, dt: float = 0.02,
             title: str = "") -> int:
    """An animated GIF of the first `seconds` of qpos [T, nq] at `fps` frames per second
    (the pelvis followed, a marker on the ground every 0.5 m); returns the number of frames."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    frames = frame_steps(len(qpos), seconds, fps, dt)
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


# --------------------------------------------------------------------------- rendered frames (GL)

#: MuJoCo's offscreen backends. MuJoCo picks its GL backend when it is imported, so MUJOCO_GL
#: must be set before the process starts: egl on a GPU machine, osmesa (software) on a CPU one.
OFFSCREEN_GL = ("egl", "osmesa", "glx")


def gl_backend() -> str | None:
    """The offscreen GL backend MUJOCO_GL names, or None (then nothing here is tried: without
    one MuJoCo falls back to GLFW, which needs a display)."""
    value = os.environ.get("MUJOCO_GL", "").strip().lower()
    return value if value in OFFSCREEN_GL else None


def _render_model():
    """The biped's model with a checkered floor and a sky, for pictures only (textures change no
    physics): on a plain floor a camera that follows the pelvis shows no progress."""
    import mujoco

    xml = open(B.XML_PATH).read()
    assets = ('<asset><texture name="grid" type="2d" builtin="checker" width="256" height="256" '
              'rgb1="0.5 0.55 0.6" rgb2="0.36 0.4 0.45"/><material name="grid" texture="grid" texrepeat="2 2" '
              'texuniform="true"/><texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.7 0.85" '
              'rgb2="0.95 0.95 0.95" width="64" height="64"/></asset>')
    xml = xml.replace('<worldbody>', assets + '<worldbody>', 1)
    xml = xml.replace('<geom name="floor" type="plane" size="0 0 0.05"',
                      '<geom name="floor" type="plane" size="0 0 0.05" material="grid"', 1)
    return mujoco.MjModel.from_xml_string(xml)


def render_frames(qpos: np.ndarray, frames, width: int = 480, height: int = 360) -> np.ndarray:
    """[F, height, width, 3] uint8 images of qpos[frames] from MuJoCo's renderer, a camera at the
    biped's side following the pelvis. Needs gl_backend()."""
    import mujoco

    if gl_backend() is None:
        raise RuntimeError("no offscreen GL: start the process with MUJOCO_GL=egl (GPU) or MUJOCO_GL=osmesa")
    model = _render_model()
    model.vis.global_.offwidth, model.vis.global_.offheight = max(width, 640), max(height, 480)
    data = mujoco.MjData(model)
    cam = mujoco.MjvCamera()
    cam.type, cam.trackbodyid = mujoco.mjtCamera.mjCAMERA_TRACKING, model.body("pelvis").id
    cam.distance, cam.elevation, cam.azimuth, cam.lookat[:] = 2.4, -12.0, 90.0, (0.0, 0.0, 0.5)
    images = []
    with mujoco.Renderer(model, height, width) as renderer:
        for i in frames:
            data.qpos[:] = qpos[i]
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=cam)
            images.append(renderer.render().copy())
    return np.stack(images)


def save_video(qpos: np.ndarray, mp4_path: str, gif_path: str, seconds: float = 8.0, fps: int = 25,
               dt: float = 0.02) -> str:
    """The first `seconds` of qpos [T, nq] rendered at `fps` into `mp4_path` where OpenCV can
    encode one (the GPU image has it); else an animated GIF at `gif_path` of the first 4 s at
    10 fps, 320 x 240, which stays under 1 MB. Returns the path written."""
    try:
        import cv2
    except ImportError:
        cv2 = None
    if cv2 is None:
        seconds, fps, size = min(seconds, 4.0), min(fps, 10), (320, 240)
    else:
        size = (480, 360)
    images = render_frames(qpos, frame_steps(len(qpos), seconds, fps, dt), *size)
    if cv2 is not None:
        writer = cv2.VideoWriter(mp4_path, cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
        for image in images:
            writer.write(image[..., ::-1])  # OpenCV writes BGR
        writer.release()
        return mp4_path
    from PIL import Image

    first, *rest = [Image.fromarray(im).quantize(64) for im in images]
    first.save(gif_path, save_all=True, append_images=rest, duration=int(1000 / fps), loop=0, optimize=True)
    return gif_path


def save_rendered_filmstrip(qpos: np.ndarray, path: str, times=(0.0, 0.4, 0.8, 1.2, 1.6, 2.0), dt: float = 0.02,
                            width: int = 240, height: int = 300) -> str:
    """One PNG of rendered frames side by side at `times` (seconds) of qpos [T, nq]."""
    from PIL import Image

    frames = [min(int(round(t / dt)), len(qpos) - 1) for t in times]
    Image.fromarray(np.concatenate(list(render_frames(qpos, frames, width, height)), axis=1)).save(path, optimize=True)
    return path
