"""envs.biped_render: stick figures from MuJoCo kinematics of the biped's recorded qpos."""

import numpy as np
import pytest

from envs import biped_render


def _poses(n=5, seed=0):
    rng = np.random.default_rng(seed)
    q = np.zeros((n, 17))
    q[:, :3] = rng.normal(size=(n, 3)) * [1.0, 0.1, 0.05] + [0.0, 0.0, 0.68]
    quat = rng.normal(size=(n, 4)) * 0.1 + [1.0, 0.0, 0.0, 0.0]
    q[:, 3:7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    q[:, 7:] = rng.uniform(-0.5, 0.5, size=(n, 10))
    return q


def test_skeleton_segments_have_the_lengths_of_the_model_in_any_pose():
    pts = biped_render.skeleton(_poses())
    assert pts.shape == (5, len(biped_render.SEGMENTS), 2, 3)
    length = np.linalg.norm(pts[:, :, 1] - pts[:, :, 0], axis=-1)
    expected = {"trunk": 0.29, "thigh": 0.31, "shank": 0.31, "foot": 0.2}  # envs/assets/biped.xml
    for j, name in enumerate(biped_render.SEGMENTS):
        np.testing.assert_allclose(length[:, j], expected[name.split()[-1]], atol=1e-9, err_msg=name)
    # the chain is connected: thigh ends where the shank starts, and the trunk starts at the pelvis
    np.testing.assert_allclose(pts[:, 1, 1], pts[:, 2, 0])
    np.testing.assert_allclose(pts[:, 0, 0], _poses()[:, :3])


def test_skeleton_of_the_nominal_pose_stands_on_the_floor_with_the_left_leg_on_the_left():
    q = np.concatenate([[0.0, 0.0, 0.681, 1.0, 0.0, 0.0, 0.0], np.zeros(10)])[None]
    pts = biped_render.skeleton(q)[0]
    left, right = biped_render.SEGMENTS.index("left thigh"), biped_render.SEGMENTS.index("right thigh")
    assert pts[left, 0, 1] > 0 > pts[right, 0, 1]  # y points left
    soles = pts[[biped_render.SEGMENTS.index("left foot"), biped_render.SEGMENTS.index("right foot")], :, 2]
    np.testing.assert_allclose(soles, 0.681 - 0.05 - 0.62 - 0.05, atol=1e-9)  # hip drop, legs, sole


def test_skeleton_rejects_qpos_of_another_shape():
    with pytest.raises(ValueError, match=r"qpos must be \[T, 17\]"):
        biped_render.skeleton(np.zeros((3, 10)))


def test_gif_and_filmstrip_are_written(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = biped_render.save_gif(_poses(30), str(tmp_path / "w.gif"), seconds=0.5, fps=10)
    assert n == 6 and (tmp_path / "w.gif").read_bytes()[:6] in (b"GIF89a", b"GIF87a")  # t = 0, 0.1, ..., 0.5 s
    fig, axes = plt.subplots(1, 3)
    biped_render.draw_filmstrip(axes, _poses(30), [0, 10, 20])
    assert [ax.get_title() for ax in axes] == ["t = 0.00 s", "t = 0.20 s", "t = 0.40 s"]
    assert all(len(ax.lines) == 1 + len(biped_render.SEGMENTS) for ax in axes)  # the ground and each segment
    plt.close(fig)


def test_without_offscreen_gl_nothing_is_rendered_and_the_reason_is_said(tmp_path, monkeypatch):
    from spffo_jax.evaluation import rollouts

    monkeypatch.delenv("MUJOCO_GL", raising=False)
    assert biped_render.gl_backend() is None
    with pytest.raises(RuntimeError, match="MUJOCO_GL"):
        biped_render.render_frames(_poses(), [0])
    said = []
    got = rollouts._rendered_walk(_poses(), tmp_path, said.append)
    assert got["video"] is None and "MUJOCO_GL" in got["reason"] and "MUJOCO_GL" in said[0]
    assert not any(tmp_path.iterdir())


_RENDER = """
import sys, numpy as np
from envs import biped_render
from tests.test_biped_render import _poses
q = _poses(30)
q[:, 0] = np.linspace(0.0, 1.0, 30)  # walking forward: the floor moves under the followed pelvis
frames = biped_render.render_frames(q, [0, 29], width=160, height=120)
assert frames.shape == (2, 120, 160, 3) and frames.dtype == np.uint8
assert frames.std() > 5 and np.abs(frames[0].astype(int) - frames[1]).mean() > 1  # a picture, and it changes
print(biped_render.save_video(q, sys.argv[1] + "/walk.mp4", sys.argv[1] + "/walk.gif", seconds=0.5, fps=10))
print(biped_render.save_rendered_filmstrip(q, sys.argv[1] + "/strip.png", times=(0.0, 0.5), width=80, height=100))
from pathlib import Path
from spffo_jax.evaluation import rollouts
got = rollouts._rendered_walk(q, Path(sys.argv[1]))  # never over the stick figures' biped_walk.gif
assert got["video"] in ("biped_walk.mp4", "biped_walk_rendered.gif") and got["filmstrip"] == "biped_walk_rendered.png"
"""


@pytest.mark.skipif(__import__("ctypes.util").util.find_library("OSMesa") is None,
                    reason="no OSMesa here for software offscreen GL")
def test_rendered_frames_video_and_filmstrip_with_software_gl(tmp_path):
    """MuJoCo picks its GL backend at import, so the rendering runs in a process started with
    MUJOCO_GL=osmesa."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, "-c", _RENDER, str(tmp_path)], cwd=root, capture_output=True, text=True,
                          env={**os.environ, "MUJOCO_GL": "osmesa"}, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    video, strip = done.stdout.split()[:2]
    assert Path(video).stat().st_size > 1000 and Path(video).suffix in (".mp4", ".gif")
    from PIL import Image

    assert Image.open(strip).size == (160, 100)
