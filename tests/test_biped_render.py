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
