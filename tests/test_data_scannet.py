"""ScanNet (exported layout) reader on written folders: resolutions, intrinsics, invalid poses."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from fusion_jax._config import FusionConfig
from fusion_jax.data import DataError, load_scannet

SMALL = FusionConfig(width=32, height=24)
# Depth camera 80x60; colour 160x120 is the same camera at twice the resolution (centre convention).
KD = (60.0, 61.0, 39.5, 29.5)
KC = (120.0, 122.0, 79.5, 59.5)


def k44(k):
    m = np.eye(4)
    m[0, 0], m[1, 1], m[0, 2], m[1, 2] = k
    return m


def write_scene(root: Path, n=4, kc=KC, kd=KD, stripe_u=40.0):
    """Colour: a bright vertical stripe at depth-camera column stripe_u, drawn through the colour camera."""
    for sub in ("color", "depth", "pose", "intrinsic"):
        (root / sub).mkdir(parents=True)
    np.savetxt(root / "intrinsic" / "intrinsic_color.txt", k44(kc))
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", k44(kd))
    # A ray at depth column u has x/z = (u - cx_d)/fx_d; it lands at colour column fx_c x/z + cx_c.
    uc = kc[0] * (stripe_u - kd[2]) / kd[0] + kc[2]
    img = np.zeros((120, 160, 3), np.uint8)
    cols = np.abs(np.arange(160) - uc) <= 5
    img[:, cols] = 255
    for i in range(n):
        cv2.imwrite(str(root / "color" / f"{i * 10}.jpg"), img)
        cv2.imwrite(str(root / "depth" / f"{i * 10}.png"), np.full((60, 80), 2500 + i, np.uint16))
        m = np.eye(4)
        m[2, 3] = i
        np.savetxt(root / "pose" / f"{i * 10}.txt", m)
    return root


def stripe_centre(image):
    prof = image.mean(axis=(0, 2))
    return float((prof * np.arange(prof.size)).sum() / prof.sum())


def test_load_small_scannet(tmp_path):
    root = write_scene(tmp_path / "scene0000_00")
    seq = load_scannet(root, config=SMALL)
    assert len(seq) == 4 and seq.dropped == {"no_depth": 0, "no_pose": 0, "invalid_pose": 0}
    assert [f.name for f in seq.frames] == ["0", "10", "20", "30"]  # numeric order
    f = seq.frames[2]
    assert f.image.shape == (24, 32, 3) and f.depth.shape == (24, 32)
    np.testing.assert_allclose(f.depth, 2.502)
    assert f.timestamp == pytest.approx(20 / 30)
    np.testing.assert_allclose(f.world_from_camera[2, 3], 2.0)
    # Output intrinsics are the depth camera's, scaled 0.4.
    assert float(f.intrinsics.fx) == pytest.approx(24.0) and float(f.intrinsics.cx) == pytest.approx(15.5)
    # Depth column 40 -> output column 40.5 * 0.4 - 0.5 = 15.7.
    assert stripe_centre(f.image) == pytest.approx(15.7, abs=0.3)


def test_colour_camera_not_a_scaled_depth_camera_is_resampled(tmp_path):
    kc = (130.0, 122.0, 90.0, 59.5)  # other focal length and principal point than 2 x depth
    root = write_scene(tmp_path / "scene", n=1, kc=kc, stripe_u=50.0)
    f = load_scannet(root, config=SMALL).frames[0]
    assert float(f.intrinsics.fx) == pytest.approx(24.0)
    assert stripe_centre(f.image) == pytest.approx(50.5 * 0.4 - 0.5, abs=0.4)


def test_invalid_and_missing_frames_dropped(tmp_path):
    root = write_scene(tmp_path / "scene", n=5)
    bad = np.full((4, 4), -np.inf)
    np.savetxt(root / "pose" / "10.txt", bad)
    os.remove(root / "pose" / "20.txt")
    os.remove(root / "depth" / "30.png")
    seq = load_scannet(root, config=SMALL)
    assert seq.dropped == {"no_depth": 1, "no_pose": 1, "invalid_pose": 1}
    assert [f.name for f in seq.frames] == ["0", "40"]
    assert [f.name for f in load_scannet(root, config=SMALL, stride=2).frames] == ["0", "40"]
    assert len(load_scannet(root, config=SMALL, max_frames=1)) == 1


def test_scannet_errors(tmp_path):
    with pytest.raises(DataError, match="nothing"):
        load_scannet(tmp_path / "nothing")
    root = write_scene(tmp_path / "scene", n=2)
    os.remove(root / "intrinsic" / "intrinsic_depth.txt")
    with pytest.raises(DataError, match="intrinsic_depth.txt"):
        load_scannet(root, config=SMALL)
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", k44(KD))
    cv2.imwrite(str(root / "depth" / "0.png"), np.zeros((60, 80, 3), np.uint16))
    with pytest.raises(DataError, match=r"16-bit.*0\.png"):
        load_scannet(root, config=SMALL)
    for p in (root / "depth").iterdir():
        p.unlink()
    with pytest.raises(DataError, match=r"color/0\.jpg"):
        load_scannet(root, config=SMALL)
    with pytest.raises(DataError, match="max_frames"):
        load_scannet(root, max_frames=-2)
