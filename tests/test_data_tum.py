"""TUM reader: file lists, association, pose interpolation, calibration, resizing, load_tum and its errors."""

from __future__ import annotations

import itertools
import os
from pathlib import Path

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from fusion_jax._camera import Intrinsics, as_pose, backproject, relative_pose
from fusion_jax._config import FusionConfig
from fusion_jax.data import (
    TUM_CALIBRATIONS,
    DataError,
    associate,
    calibration_for,
    interpolate_pose,
    load_tum,
    read_groundtruth,
    read_tum_list,
)
from fusion_jax.data._io import resize_depth, resize_max
from fusion_jax.data._tum import matrix_to_quat, quat_to_matrix

SMALL = FusionConfig(width=32, height=24)


def need(shared_data: Path, rel: str) -> Path:
    """``shared_data / rel`` (the conftest fixture's folder), or a skip naming it when it is absent."""
    p = shared_data / rel
    if not p.is_dir():
        pytest.skip(f"{p} absent")
    return p


def rot_z(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def gt_line(t, m):
    q = matrix_to_quat(m[:3, :3])
    return f"{t:.6f} " + " ".join(f"{v:.9f}" for v in (*m[:3, 3], *q))


def write_tum(
    root: Path,
    rgb_times,
    depth_times,
    gt_times,
    *,
    size=(80, 60),
    intrinsics="60 60 39.5 29.5",
    depth_value=2.0,
):
    """A tiny TUM folder: constant-depth frames, colour = a gradient, gt = translation x = t."""
    w, h = size
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    if intrinsics is not None:
        (root / "intrinsics.txt").write_text(intrinsics + "\n")
    lines = ["# color images", "# timestamp filename"]
    for t in rgb_times:
        img = np.zeros((h, w, 3), np.uint8)
        img[..., 2] = np.linspace(0, 255, w, dtype=np.uint8)[None]  # red ramp (BGR file)
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), img)
        lines.append(f"{t:.6f} rgb/{t:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    lines = ["# depth maps", "# timestamp filename"]
    for t in depth_times:
        d = np.full((h, w), round(depth_value * 5000), np.uint16)
        d[0, 0] = 0
        cv2.imwrite(str(root / "depth" / f"{t:.6f}.png"), d)
        lines.append(f"{t:.6f} depth/{t:.6f}.png")
    (root / "depth.txt").write_text("\n".join(lines) + "\n")
    if gt_times is not None:
        lines = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
        for t in gt_times:
            m = np.eye(4)
            m[0, 3] = t
            lines.append(gt_line(t, m))
        (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    return root


# --- lists and ground truth -----------------------------------------------------------------------


def test_read_tum_list_skips_comments(tmp_path):
    p = tmp_path / "rgb.txt"
    p.write_text("# color images\n# timestamp filename\n\n1.5 rgb/1.5.png\n2.25 rgb/2.25.png\n")
    times, files = read_tum_list(p)
    np.testing.assert_array_equal(times, [1.5, 2.25])
    assert files == ["rgb/1.5.png", "rgb/2.25.png"]


def test_read_tum_list_bad_line_names_file_and_line(tmp_path):
    p = tmp_path / "rgb.txt"
    p.write_text("# x\n1.0 rgb/a.png\nnot-a-time rgb/b.png\n")
    with pytest.raises(DataError, match=r"rgb\.txt:3"):
        read_tum_list(p)


def test_read_groundtruth_pose_and_errors(tmp_path):
    p = tmp_path / "groundtruth.txt"
    m = np.eye(4)
    m[:3, :3] = rot_z(30)
    m[:3, 3] = [1, 2, 3]
    p.write_text("# gt\n" + gt_line(2.0, m) + "\n" + gt_line(1.0, np.eye(4)) + "\n")
    times, poses = read_groundtruth(p)
    np.testing.assert_array_equal(times, [1.0, 2.0])  # sorted
    np.testing.assert_allclose(poses[1], m, atol=1e-8)
    assert poses.dtype == np.float64
    empty = tmp_path / "empty.txt"
    empty.write_text("# ground truth\n# timestamp tx ty tz qx qy qz qw\n")
    with pytest.raises(DataError, match="empty.txt"):
        read_groundtruth(empty)
    with pytest.raises(DataError, match="missing.txt"):
        read_groundtruth(tmp_path / "missing.txt")
    bad = tmp_path / "bad.txt"
    bad.write_text("1.0 0 0 0 0 0 0\n")
    with pytest.raises(DataError, match=r"bad\.txt:1"):
        read_groundtruth(bad)


# --- association ----------------------------------------------------------------------------------


def test_associate_hand_case():
    rgb = [0.0, 0.033, 0.066, 0.100]
    depth = [0.005, 0.030, 0.031, 0.200]
    # rgb1 is nearest depth2 (2 ms) before depth1 (3 ms); rgb2 and rgb3 have nothing within 20 ms.
    assert associate(rgb, depth) == [(0, 0), (1, 2)]


def test_associate_greedy_smallest_dt_first():
    # One depth frame, two candidate rgb frames: the closer one (dt 2 ms) wins, the other gets none.
    assert associate([0.0, 0.010], [0.008]) == [(1, 0)]
    # Strictly below max_dt, as associate.py.
    assert associate([0.0], [0.02]) == []
    assert associate([0.0], [0.0199]) == [(0, 0)]


def _associate_py(first, second, max_difference):
    """TUM's associate.py (quadratic version), on indices."""
    cands = sorted(
        (abs(a - b), i, j)
        for (i, a), (j, b) in itertools.product(enumerate(first), enumerate(second))
        if abs(a - b) < max_difference
    )
    fa, fb, out = set(range(len(first))), set(range(len(second))), []
    for _, i, j in cands:
        if i in fa and j in fb:
            fa.remove(i)
            fb.remove(j)
            out.append((i, j))
    return sorted(out)


def test_associate_matches_reference_on_random_streams():
    rng = np.random.default_rng(0)
    for _ in range(20):
        rgb = np.sort(rng.uniform(0, 2, 40))
        depth = np.sort(rng.uniform(0, 2, 35))
        assert associate(rgb, depth, 0.02) == _associate_py(rgb, depth, 0.02)


# --- pose interpolation ---------------------------------------------------------------------------


def test_interpolate_pose_slerp_halfway():
    a, b = np.eye(4), np.eye(4)
    b[:3, :3] = rot_z(90)
    b[:3, 3] = [2.0, 0.0, -4.0]
    times, poses = np.array([10.0, 12.0]), np.stack([a, b])
    mid = interpolate_pose(times, poses, 11.0)
    np.testing.assert_allclose(mid[:3, :3], rot_z(45), atol=1e-12)
    np.testing.assert_allclose(mid[:3, 3], [1.0, 0.0, -2.0], atol=1e-12)
    quarter = interpolate_pose(times, poses, 10.5)
    np.testing.assert_allclose(quarter[:3, :3], rot_z(22.5), atol=1e-12)
    np.testing.assert_allclose(interpolate_pose(times, poses, 12.0), b)
    np.testing.assert_allclose(interpolate_pose(times, poses, 10.0), a)
    assert interpolate_pose(times, poses, 9.999) is None
    assert interpolate_pose(times, poses, 12.001) is None


def test_interpolate_pose_takes_short_arc():
    # 170 deg -> -170 deg about z: the short way passes through 180 deg, not 0.
    a, b = np.eye(4), np.eye(4)
    a[:3, :3], b[:3, :3] = rot_z(170), rot_z(-170)
    mid = interpolate_pose([0.0, 1.0], np.stack([a, b]), 0.5)
    np.testing.assert_allclose(mid[:3, :3], rot_z(180), atol=1e-12)


def test_quaternion_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        r = quat_to_matrix(q)
        np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(r)), r, atol=1e-12)


# --- calibration ----------------------------------------------------------------------------------


def test_calibrations_by_name(tmp_path):
    k, dist, size = calibration_for("rgbd_dataset_freiburg1_xyz")
    assert size == (640, 480)
    assert float(k.fx) == pytest.approx(517.306408) and float(k.cy) == pytest.approx(255.313989)
    np.testing.assert_allclose(dist, [0.262383, -0.953104, -0.005358, 0.002628, 1.163314])
    k2, _, _ = calibration_for(Path("/somewhere/rgbd_dataset_freiburg2_desk"))
    assert float(k2.fx) == pytest.approx(520.908620)
    k3, d3, _ = calibration_for("rgbd_dataset_freiburg3_long_office_household")
    assert (float(k3.fx), float(k3.fy), float(k3.cx), float(k3.cy)) == pytest.approx(
        (535.4, 539.2, 320.1, 247.6)
    )
    assert not np.any(d3)
    assert set(TUM_CALIBRATIONS) == {"freiburg1", "freiburg2", "freiburg3"}
    with pytest.raises(DataError, match="kitchen"):
        calibration_for("kitchen")


def test_intrinsics_file_takes_precedence(tmp_path):
    folder = tmp_path / "rgbd_dataset_freiburg1_fake"
    folder.mkdir()
    (folder / "intrinsics.txt").write_text("525 525 319.5 239.5\n")
    k, dist, size = calibration_for(folder)
    assert float(k.fx) == 525.0 and not np.any(dist) and size is None
    (folder / "intrinsics.txt").write_text("500 501 320 240 0.1 0 0 0 0\n")
    k, dist, size = calibration_for(folder)
    assert float(k.fy) == 501.0 and dist[0] == pytest.approx(0.1) and size is None
    (folder / "intrinsics.txt").write_text("500 501 320 240 0.1 0 0 0 0 640 480\n")
    assert calibration_for(folder)[2] == (640, 480)
    (folder / "intrinsics.txt").write_text("500 501 320 240 640 480\n")
    k, dist, size = calibration_for(folder)
    assert size == (640, 480) and not np.any(dist) and float(k.cx) == 320.0
    for bad in ("1 2 3", "0 500 320 240", "nan 500 320 240", "500 500 320 240 640.5 480"):
        (folder / "intrinsics.txt").write_text(bad + "\n")
        with pytest.raises(DataError, match="intrinsics.txt"):
            calibration_for(folder)


def test_fr1_intrinsics_scaled_to_keyframe():
    k, _, _ = calibration_for("rgbd_dataset_freiburg1_rpy")
    s = k.scaled(0.4, 0.4)
    assert float(s.fx) == pytest.approx(517.306408 * 0.4, rel=1e-6)
    assert float(s.fy) == pytest.approx(516.469215 * 0.4, rel=1e-6)
    assert float(s.cx) == pytest.approx((318.643040 + 0.5) * 0.4 - 0.5, rel=1e-6)
    assert float(s.cy) == pytest.approx((255.313989 + 0.5) * 0.4 - 0.5, rel=1e-6)


# --- depth resize rule ----------------------------------------------------------------------------


def test_resize_depth_nearest_valid_sample():
    src = (np.arange(60 * 80, dtype=np.float32) + 1).reshape(60, 80)
    out, _, found = resize_depth(src, 32, 24)
    assert found.all()
    # Target centre u' maps to source u = 2.5 u' + 0.75: u' = 0, 1, 2 -> 1, 3, 6 (nearest).
    np.testing.assert_array_equal(out[0, :3], [src[1, 1], src[1, 3], src[1, 6]])
    # Every output value is a real source sample: no averaging across edges.
    step = np.where(np.arange(80)[None] < 41, 1.0, 4.0).astype(np.float32).repeat(60, 0)
    out, _, _ = resize_depth(step, 32, 24)
    assert set(np.unique(out)) == {1.0, 4.0}
    # A hole is filled from the nearest valid pixel of the footprint; a hole larger than it stays empty.
    holes = src.copy()
    holes[1, 1] = 0.0
    out, _, _ = resize_depth(holes, 32, 24)
    assert out[0, 0] == src[0, 1]  # (0,1) and (1,0) tie at the same distance: row-major first
    holes[:5, :5] = 0.0
    out, _, found = resize_depth(holes, 32, 24)
    assert out[0, 0] == out[0, 1] == 0.0 and not found[0, 1] and out[0, 2] == src[1, 6]


def test_resize_max_keeps_thin_edges():
    b = np.zeros((60, 80), np.float32)
    b[:, 40] = 1.0
    out = resize_max(b, 32, 24)
    assert out.max() == 1.0 and out[:, 15:17].max(axis=1).min() == 1.0


# --- load_tum on written folders ------------------------------------------------------------------


def test_load_tum_small_folder(tmp_path):
    rgb = [1.000, 1.033, 1.066, 1.100, 1.133]
    depth = [1.004, 1.030, 1.070, 1.131]  # rgb 1.100 has nothing within 20 ms
    gt = [0.99, 1.05, 1.10]  # rgb 1.133 lies after the gt span
    root = write_tum(tmp_path / "seq", rgb, depth, gt)
    with pytest.raises(
        DataError, match=r"1\.100000\.png: no depth frame within 0\.02 s \(the nearest is 0\.030"
    ):
        load_tum(root, config=SMALL, strict=True)
    seq = load_tum(root, config=SMALL)
    assert seq.dropped == {"no_depth": 1, "no_pose": 1}
    assert [f.timestamp for f in seq.frames] == pytest.approx([1.000, 1.033, 1.066])
    f = seq.frames[1]
    assert f.name == "1.033000"
    assert f.image.shape == (24, 32, 3) and f.image.dtype == np.float32
    assert f.depth.shape == (24, 32) and f.depth.dtype == np.float32
    assert 0.0 <= f.image.min() and f.image.max() <= 1.0
    assert f.image[..., 0].mean(axis=0)[-1] > 0.9 and f.image[..., 2].max() == 0.0  # RGB order (red ramp)
    np.testing.assert_allclose(f.depth, 2.0)  # the missing (0,0) source pixel is filled from its footprint
    assert f.world_from_camera.dtype == np.float64
    np.testing.assert_allclose(f.world_from_camera[0, 3], 1.033, atol=1e-9)  # linear between gt samples
    assert float(f.intrinsics.fx) == pytest.approx(60 * 0.4)
    assert float(f.intrinsics.cx) == pytest.approx(40 * 0.4 - 0.5)
    assert f.normals is None and f.boundaries is None
    assert len(load_tum(root, config=SMALL, max_frames=2)) == 2


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "3"])
def test_load_tum_max_frames_must_be_positive_int(tmp_path, bad):
    root = write_tum(tmp_path / "seq", [1.0], [1.0], [0.9, 1.1])
    # A value of the wrong type is refused by our check, or under the test suite's runtime type checking
    # (jaxtyping + beartype, see pyproject.toml) as a TypeError first: either way an error naming it.
    with pytest.raises((DataError, TypeError), match="max_frames"):
        load_tum(root, config=SMALL, max_frames=bad)


def test_load_tum_missing_folder_and_files(tmp_path):
    with pytest.raises(DataError, match="nowhere"):
        load_tum(tmp_path / "nowhere")
    root = write_tum(tmp_path / "seq", [1.0], [1.0], None)
    with pytest.raises(DataError, match="groundtruth.txt"):
        load_tum(root, config=SMALL)
    (root / "groundtruth.txt").write_text("# ground truth trajectory\n")
    with pytest.raises(DataError, match="groundtruth.txt"):
        load_tum(root, config=SMALL)
    (root / "groundtruth.txt").write_text(gt_line(0.9, np.eye(4)) + "\n" + gt_line(1.1, np.eye(4)) + "\n")
    os.remove(root / "depth.txt")
    with pytest.raises(DataError, match="depth.txt"):
        load_tum(root, config=SMALL)


def test_load_tum_missing_image_named(tmp_path):
    root = write_tum(tmp_path / "seq", [1.0], [1.0], [0.9, 1.1])
    os.remove(root / "rgb" / "1.000000.png")
    with pytest.raises(DataError, match=r"1\.000000\.png"):
        load_tum(root, config=SMALL)


def test_load_tum_truncated_depth_png(tmp_path):
    root = write_tum(tmp_path / "seq", [1.0], [1.0], [0.9, 1.1])
    p = root / "depth" / "1.000000.png"
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match=r"truncated.*depth.*1\.000000\.png"):
        load_tum(root, config=SMALL)


def test_load_tum_depth_not_16_bit(tmp_path):
    root = write_tum(tmp_path / "seq", [1.0], [1.0], [0.9, 1.1])
    cv2.imwrite(str(root / "depth" / "1.000000.png"), np.full((60, 80), 10, np.uint8))
    with pytest.raises(DataError, match=r"16-bit.*1\.000000\.png"):
        load_tum(root, config=SMALL)


def write_tum_30hz(root: Path, n: int, *, size=(80, 60), seed=0) -> Path:
    """A TUM folder timed like a real one: RGB and depth at about 30 Hz with jitter, depth about 5 ms
    after its RGB frame. At a few frames k the sensor dropped the depth of frame k + 1 and the depth of
    frame k came 17 ms late, 15.5 ms before RGB k + 1: the one-to-one association gives it to RGB k + 1,
    the nearer, and RGB k is left without depth although a depth frame lies within 0.02 s of it (the
    case of TUM's own fr1 sequences)."""
    rng = np.random.default_rng(seed)
    rgb = 1305031102.0 + 0.0333 * np.arange(n) + rng.uniform(-0.001, 0.001, n)
    depth = rgb + 0.005 + rng.uniform(-0.001, 0.001, n)
    keep = np.ones(n, bool)
    for k in (7, 19, 31):
        depth[k] = rgb[k + 1] - 0.0155
        keep[k + 1] = False
    gt = np.linspace(rgb[0] - 0.1, rgb[-1] + 0.1, 3 * n)
    return write_tum(root, list(rgb), list(depth[keep]), list(gt), size=size)


def test_load_tum_30hz_folder_association_as_associate_py(tmp_path):
    root = write_tum_30hz(tmp_path / "seq", 40)
    rgb_t, _ = read_tum_list(root / "rgb.txt")
    dep_t, _ = read_tum_list(root / "depth.txt")
    pairs = associate(rgb_t, dep_t)
    assert pairs == _associate_py(rgb_t, dep_t, 0.02)
    lost = len(rgb_t) - len(pairs)
    assert lost == 3
    seq = load_tum(root, config=SMALL)  # default: skipped and counted, as associate.py
    assert seq.dropped == {"no_depth": lost, "no_pose": 0} and len(seq) == len(pairs)
    # --strict names the frame and the real cause: its nearest depth frame went to another RGB frame.
    with pytest.raises(
        DataError, match=r"its nearest depth frame \(0\.0\d\d s away\) is paired with rgb/"
    ) as e:
        load_tum(root, config=SMALL, strict=True)
    assert "nearer" in str(e.value) and "\n" not in str(e.value)


def test_load_tum_time_offset_reads_ground_truth_earlier(tmp_path):
    # gt: translation x = t. With time_offset 0.02 the pose of the frame at t is the trajectory at t - 0.02.
    root = write_tum(tmp_path / "seq", [1.0, 1.033], [1.0, 1.033], [0.9, 1.2])
    a = load_tum(root, config=SMALL)
    b = load_tum(root, config=SMALL, time_offset=0.02)
    np.testing.assert_allclose(a.frames[0].world_from_camera[0, 3], 1.0, atol=1e-9)
    np.testing.assert_allclose(b.frames[0].world_from_camera[0, 3], 0.98, atol=1e-9)
    # An offset can push frames out of the ground-truth span: counted as no_pose.
    c = load_tum(root, config=SMALL, time_offset=-0.18)
    assert c.dropped["no_pose"] == 1
    for bad in (float("nan"), "0.02", True):
        with pytest.raises((DataError, TypeError), match="time_offset"):
            load_tum(root, config=SMALL, time_offset=bad)


def test_load_tum_half_size_images_scale_the_calibration(tmp_path):
    # The same scene at 80x60 and 40x30, calibrated at 80x60: the keyframe intrinsics must agree.
    full = write_tum(tmp_path / "full", [1.0], [1.0], [0.9, 1.1], intrinsics="60 60 39.5 29.5 80 60")
    half = write_tum(
        tmp_path / "half", [1.0], [1.0], [0.9, 1.1], size=(40, 30), intrinsics="60 60 39.5 29.5 80 60"
    )
    kf, kh = (
        load_tum(full, config=SMALL).frames[0].intrinsics,
        load_tum(half, config=SMALL).frames[0].intrinsics,
    )
    for a, b in zip((kf.fx, kf.fy, kf.cx, kf.cy), (kh.fx, kh.fy, kh.cx, kh.cy), strict=True):
        assert float(a) == pytest.approx(float(b), rel=1e-6)
    # Another aspect ratio is an error naming the file and both sizes.
    crop = write_tum(
        tmp_path / "crop", [1.0], [1.0], [0.9, 1.1], size=(60, 60), intrinsics="60 60 39.5 29.5 80 60"
    )
    with pytest.raises(DataError, match=r"60x60 but the calibration is for 80x60.*1\.000000\.png"):
        load_tum(crop, config=SMALL)


def test_load_tum_fr1_calibration_scaled_for_320x240(tmp_path):
    # A freiburg1 folder with 320x240 images: K is the 640x480 factory calibration halved (centres mapped).
    root = write_tum(
        tmp_path / "rgbd_dataset_freiburg1_small", [1.0], [1.0], [0.9, 1.1], size=(320, 240), intrinsics=None
    )
    k = load_tum(root).frames[0].intrinsics
    k640, _, _ = calibration_for("freiburg1")
    want = k640.scaled(0.5, 0.5).scaled(256 / 320, 192 / 240)
    assert float(k.fx) == pytest.approx(float(want.fx), rel=1e-6)
    assert float(k.cx) == pytest.approx(float(want.cx), rel=1e-6)
    assert float(k.fx) == pytest.approx(517.306408 * 0.4, rel=1e-6)


def test_load_tum_no_rgb_has_depth(tmp_path):
    root = write_tum(tmp_path / "seq", [1.0, 2.0], [1.5], [0.9, 2.1])
    with pytest.raises(DataError, match=r"rgb/1\.000000\.png"):
        load_tum(root, config=SMALL)


def test_load_tum_all_outside_ground_truth(tmp_path):
    root = write_tum(tmp_path / "seq", [1.0], [1.0], [5.0, 6.0])
    with pytest.raises(DataError, match="groundtruth.txt"):
        load_tum(root, config=SMALL)


# --- real TUM data --------------------------------------------------------------------------------


def test_real_rpy_association_and_first_frames(shared_data):
    root = need(shared_data, "tum/rgbd_dataset_freiburg1_rpy")
    rgb_t, _ = read_tum_list(root / "rgb.txt")
    dep_t, _ = read_tum_list(root / "depth.txt")
    pairs = associate(rgb_t, dep_t)
    assert len(rgb_t) == 180 and len(pairs) == 180
    assert max(abs(rgb_t[i] - dep_t[j]) for i, j in pairs) < 0.0129  # SOURCE.md: within 12.8 ms
    seq = load_tum(root, max_frames=4)
    assert len(seq) == 4 and seq.name == "rgbd_dataset_freiburg1_rpy"
    assert seq.dropped == {"no_depth": 0, "no_pose": 0}
    f = seq.frames[0]
    assert f.timestamp == pytest.approx(1305031229.528748)
    assert f.image.shape == (192, 256, 3) and f.depth.shape == (192, 256)
    valid = f.depth > 0
    assert 0.55 < valid.mean() < 0.9
    assert 0.5 < f.depth[valid].min() and f.depth[valid].max() < 10.0
    assert float(f.intrinsics.fx) == pytest.approx(517.306408 * 0.4, rel=1e-6)
    np.testing.assert_allclose(f.world_from_camera[3], [0, 0, 0, 1])
    np.testing.assert_allclose(
        f.world_from_camera[:3, :3] @ f.world_from_camera[:3, :3].T, np.eye(3), atol=1e-9
    )


def warp_errors(src, dst) -> tuple[float, float]:
    """Mean grey error of dst against src warped by dst's depth and the poses, and against src unwarped."""
    k = dst.intrinsics
    pts = np.asarray(backproject(jnp.asarray(dst.depth), k)).reshape(-1, 3)
    t_src_dst = relative_pose(as_pose(dst.world_from_camera), as_pose(src.world_from_camera))
    q = np.asarray(t_src_dst.apply(jnp.asarray(pts)))
    uv, z = src.intrinsics.project(jnp.asarray(q))
    uv, z = np.asarray(uv), np.asarray(z)
    h, w = dst.depth.shape
    ok = (dst.depth.reshape(-1) > 0) & (z > 0) & (uv[:, 0] > 1) & (uv[:, 0] < w - 2) & (uv[:, 1] > 1)
    ok &= uv[:, 1] < h - 2
    grey_src = src.image.mean(axis=-1).astype(np.float32)
    grey_dst = dst.image.mean(axis=-1).reshape(-1)
    mx, my = uv[:, 0].reshape(h, w).astype(np.float32), uv[:, 1].reshape(h, w).astype(np.float32)
    warped = cv2.remap(grey_src, mx, my, cv2.INTER_LINEAR).reshape(-1)
    return float(np.abs(warped - grey_dst)[ok].mean()), float(
        np.abs(grey_src.reshape(-1) - grey_dst)[ok].mean()
    )


def test_real_fr1_xyz_pair_warps_consistently(shared_data):
    seq = load_tum(need(shared_data, "tum/fr1_xyz_two_frames"))
    assert len(seq) == 2 and seq.dropped == {"no_depth": 0, "no_pose": 0}
    warped, identity = warp_errors(seq.frames[0], seq.frames[1])
    assert warped < 0.7 * identity, (warped, identity)


def test_intrinsics_type():
    seq_k = calibration_for("fr1_xyz_two_frames")[0]
    assert isinstance(seq_k, Intrinsics)
