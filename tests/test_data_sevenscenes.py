"""7-Scenes reader on a written folder and on the real redkitchen frames."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from fusion_jax._config import FusionConfig
from fusion_jax.data import DataError, load_sevenscenes

SMALL = FusionConfig(width=32, height=24)


def write_frame(root: Path, i: int, *, depth_mm=1500, pose=None, ext="png", with_depth=True, with_pose=True):
    stem = root / f"frame-{i:06d}"
    img = np.full((60, 80, 3), (10, 20, 200), np.uint8)  # BGR: red
    cv2.imwrite(f"{stem}.color.{ext}", img)
    if with_depth:
        d = np.full((60, 80), depth_mm, np.uint16)
        d[:, :20] = 65535  # invalid in original 7-Scenes
        d[:, 20:22] = 0
        cv2.imwrite(f"{stem}.depth.png", d)
    if with_pose:
        m = np.eye(4) if pose is None else pose
        if m is not None:
            m = m.copy()
            m[0, 3] = i * 0.01 if pose is None else m[0, 3]
        np.savetxt(f"{stem}.pose.txt", m)


@pytest.fixture
def scene(tmp_path):
    root = tmp_path / "seq-01"
    root.mkdir()
    for i in range(6):
        write_frame(root, i, ext="jpg" if i % 2 else "png")
    return root


def test_load_small_scene(scene):
    seq = load_sevenscenes(scene, config=SMALL)
    assert len(seq) == 6 and seq.dropped == {"no_depth": 0, "no_pose": 0, "invalid_pose": 0}
    f = seq.frames[3]
    assert f.name == "frame-000003" and f.timestamp == pytest.approx(3 / 30)
    assert f.image.shape == (24, 32, 3) and f.image[..., 0].mean() > 0.7  # RGB order
    assert f.depth.shape == (24, 32)
    # Source columns 0-21 are missing (65535 and 0): output columns whose footprint is all missing are 0.
    assert np.all(f.depth[:, :8] == 0.0) and np.allclose(f.depth[:, 9:], 1.5)
    np.testing.assert_allclose(f.world_from_camera[0, 3], 0.03)
    assert float(f.intrinsics.fx) == pytest.approx(585 * 0.4)  # default 7-Scenes intrinsics
    assert float(f.intrinsics.cx) == pytest.approx(320.5 * 0.4 - 0.5)


def test_stride_and_max_frames(scene):
    seq = load_sevenscenes(scene, config=SMALL, stride=2, max_frames=2)
    assert [f.name for f in seq.frames] == ["frame-000000", "frame-000002"]
    with pytest.raises(DataError, match="max_frames"):
        load_sevenscenes(scene, config=SMALL, max_frames=0)
    with pytest.raises(DataError, match="stride"):
        load_sevenscenes(scene, config=SMALL, stride=0)


def test_intrinsics_file_matrix_or_four_numbers(scene):
    (scene / "camera-intrinsics.txt").write_text("500 0 40\n0 510 30\n0 0 1\n")
    f = load_sevenscenes(scene, config=SMALL, max_frames=1).frames[0]
    assert float(f.intrinsics.fx) == pytest.approx(200.0) and float(f.intrinsics.fy) == pytest.approx(204.0)
    (scene / "camera-intrinsics.txt").write_text("100 101 39.5 29.5\n")
    f = load_sevenscenes(scene, config=SMALL, max_frames=1).frames[0]
    assert float(f.intrinsics.cx) == pytest.approx(15.5)
    (scene / "camera-intrinsics.txt").write_text("1 2\n")
    with pytest.raises(DataError, match="camera-intrinsics.txt"):
        load_sevenscenes(scene, config=SMALL)


def test_dropped_frames_counted(scene):
    os.remove(scene / "frame-000001.depth.png")
    os.remove(scene / "frame-000002.pose.txt")
    bad = np.eye(4)
    bad[0, 0] = np.inf
    np.savetxt(scene / "frame-000003.pose.txt", bad)
    seq = load_sevenscenes(scene, config=SMALL)
    assert seq.dropped == {"no_depth": 1, "no_pose": 1, "invalid_pose": 1}
    assert [f.name for f in seq.frames] == ["frame-000000", "frame-000004", "frame-000005"]


def test_errors_name_the_file(scene, tmp_path):
    with pytest.raises(DataError, match="absent"):
        load_sevenscenes(tmp_path / "absent")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DataError, match="empty"):
        load_sevenscenes(empty)
    cv2.imwrite(str(scene / "frame-000000.depth.png"), np.zeros((60, 80), np.uint8))
    with pytest.raises(DataError, match=r"16-bit.*frame-000000\.depth\.png"):
        load_sevenscenes(scene, config=SMALL)
    p = scene / "frame-000000.depth.png"
    write_frame(scene, 0)
    p.write_bytes(p.read_bytes()[:-30])
    with pytest.raises(DataError, match=r"frame-000000\.depth\.png"):
        load_sevenscenes(scene, config=SMALL)
    (scene / "frame-000001.pose.txt").write_text("1 2 3\n")
    with pytest.raises(DataError, match=r"frame-000001\.pose\.txt"):
        load_sevenscenes(scene, config=SMALL, stride=1)
    c = scene / "frame-000000.color.png"
    c.write_bytes(b"not an image")
    with pytest.raises(DataError, match=r"frame-000000\.color\.png"):
        load_sevenscenes(scene, config=SMALL, max_frames=1)


def test_no_frame_has_depth_names_first_colour(tmp_path):
    root = tmp_path / "seq"
    root.mkdir()
    for i in range(3):
        write_frame(root, i, with_depth=False)
    with pytest.raises(DataError, match=r"frame-000000\.color\.png"):
        load_sevenscenes(root, config=SMALL)


def test_real_redkitchen_few_frames(shared_data):
    root = shared_data / "7scenes" / "redkitchen_even500"
    if not root.is_dir():
        pytest.skip(f"{root} absent")
    seq = load_sevenscenes(root, max_frames=3, stride=5)
    assert [f.name for f in seq.frames] == ["frame-000000", "frame-000010", "frame-000020"]
    f = seq.frames[0]
    assert f.image.shape == (192, 256, 3) and f.depth.shape == (192, 256)
    valid = f.depth > 0
    assert valid.mean() > 0.7
    assert 0.7 < np.percentile(f.depth[valid], 1) and np.percentile(f.depth[valid], 99) < 4.0
    assert float(f.intrinsics.fx) == pytest.approx(234.0) and float(f.intrinsics.cy) == pytest.approx(95.7)
    assert f.world_from_camera[0, 0] == pytest.approx(0.9093129)
    assert f.timestamp == 0.0 and seq.frames[1].timestamp == pytest.approx(10 / 30)
