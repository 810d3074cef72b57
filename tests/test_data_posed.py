"""Posed image folders: the four pose formats on files written here (COLMAP models both as text by hand
and by pycolmap's own writer, text and binary), the crop fit's intrinsics, load_dvmvs."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

import fusion_jax as fj
from fusion_jax.data import (
    ColmapCamera,
    DataError,
    Fit,
    load_dvmvs,
    load_posed_images,
    read_colmap_model,
    read_pose_lines,
    read_tum_trajectory,
    write_colmap_model,
)
from fusion_jax.data._tum import matrix_to_quat

SMALL = fj.FusionConfig(width=64, height=48)
SOURCE_K = (80.0, 78.0, 49.5, 29.5)  # of the 100x60 images written here


def trajectory(n: int, seed: int = 0) -> np.ndarray:
    """n camera-to-world poses: random rotations up to ~40 degrees and translations up to 1 m."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        r, _ = cv2.Rodrigues(axis * rng.uniform(0, 0.7))
        m = np.eye(4)
        m[:3, :3] = r
        m[:3, 3] = rng.uniform(-1, 1, size=3)
        out.append(m)
    return np.stack(out)


def write_images(folder: Path, names, size=(100, 60), seed=0) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    paths = []
    for name in names:
        p = folder / name
        cv2.imwrite(str(p), rng.integers(0, 256, size=(size[1], size[0], 3), dtype=np.uint8))
        paths.append(p)
    return paths


def write_matrices(path: Path, poses, fmt="{:.12g}") -> Path:
    path.write_text("".join(" ".join(fmt.format(v) for v in m.ravel()) + "\n" for m in poses))
    return path


def tum_line(t: float, m: np.ndarray) -> str:
    q = matrix_to_quat(m[:3, :3])
    return f"{t:.6f} " + " ".join(f"{v:.9f}" for v in (*m[:3, 3], *q)) + "\n"


def write_colmap(folder: Path, names, poses, camera="1 PINHOLE 100 60 80 78 50 30", empty_points=True):
    """A COLMAP text model of camera-to-world ``poses``: images.txt is world-to-camera, qw qx qy qz."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "cameras.txt").write_text(f"# Camera list\n{camera}\n")
    lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, ...",
    ]
    for i, (name, c2w) in enumerate(zip(names, poses, strict=True), start=1):
        r = c2w[:3, :3].T
        t = -r @ c2w[:3, 3]
        qx, qy, qz, qw = matrix_to_quat(r)
        lines.append(
            f"{i} {qw:.12f} {qx:.12f} {qy:.12f} {qz:.12f} {t[0]:.12f} {t[1]:.12f} {t[2]:.12f} 1 {name}"
        )
        lines.append("" if empty_points else "10.5 20.5 -1 30.25 40.75 7")
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    (folder / "points3D.txt").write_text("# 3D point list\n")
    return folder


def write_k(path: Path, k=SOURCE_K) -> Path:
    fx, fy, cx, cy = k
    path.write_text(f"{fx} 0 {cx}\n0 {fy} {cy}\n0 0 1\n")
    return path


# --- the crop fit -----------------------------------------------------------------------------------


@pytest.mark.parametrize("size", [(100, 60), (60, 100), (640, 480), (540, 360), (64, 48)])
def test_fit_crops_to_the_aspect_ratio_and_keeps_projections(size):
    w0, h0 = size
    fit = Fit.centre_crop(w0, h0, 64, 48)
    assert fit.crop_width * 48 == pytest.approx(fit.crop_height * 64, abs=64)  # 4:3 up to one pixel
    assert fit.crop_width <= w0 and fit.crop_height <= h0
    k = fj.Intrinsics(0.9 * w0, 0.9 * w0, w0 / 2 - 0.5, h0 / 2 - 0.5)
    kf = fit.intrinsics(k)
    # A 3D point's source pixel (u, v) lands at ((u - x0 + 1/2) s - 1/2) in the fitted image.
    x = np.array([0.3, -0.2, 2.0])
    u, v = float(k.fx) * x[0] / x[2] + float(k.cx), float(k.fy) * x[1] / x[2] + float(k.cy)
    uf, vf = float(kf.fx) * x[0] / x[2] + float(kf.cx), float(kf.fy) * x[1] / x[2] + float(kf.cy)
    assert uf == pytest.approx((u - fit.x0 + 0.5) * 64 / fit.crop_width - 0.5, abs=1e-4)
    assert vf == pytest.approx((v - fit.y0 + 0.5) * 48 / fit.crop_height - 0.5, abs=1e-4)


def test_fit_image_content_matches_the_crop():
    img = np.zeros((60, 100, 3), np.float32)
    img[:, 10:90] = 1.0  # the central 80 columns: exactly what a 4:3 crop of 100x60 keeps
    fit = Fit.centre_crop(100, 60, 64, 48)
    assert (fit.x0, fit.y0, fit.crop_width, fit.crop_height) == (10, 0, 80, 60)
    np.testing.assert_allclose(fit.color(img), 1.0)


# --- pose formats -----------------------------------------------------------------------------------


def test_matrices_camera_to_world_and_world_to_camera(tmp_path):
    poses = trajectory(4)
    write_images(tmp_path / "im", [f"f{i}.png" for i in range(4)])
    k = write_k(tmp_path / "K.txt")
    c2w = write_matrices(tmp_path / "c2w.txt", poses)
    w2c = write_matrices(tmp_path / "w2c.txt", np.linalg.inv(poses))
    a = load_posed_images(tmp_path / "im", c2w, format="matrices", intrinsics=k, config=SMALL)
    b = load_posed_images(
        tmp_path / "im", w2c, format="matrices", intrinsics=k, config=SMALL, world_to_camera=True
    )
    np.testing.assert_allclose(a.poses, poses, atol=1e-9)
    np.testing.assert_allclose(b.poses, poses, atol=1e-9)
    assert a.images.shape == (4, 48, 64, 3) and a.names == ["f0", "f1", "f2", "f3"]
    assert a.images.dtype == np.float32 and 0 <= a.images.min() and a.images.max() <= 1
    expected = Fit.centre_crop(100, 60, 64, 48).intrinsics(fj.Intrinsics(*SOURCE_K))
    assert float(a.intrinsics.cx) == pytest.approx(float(expected.cx))
    assert float(a.intrinsics.fx) == pytest.approx(80.0 * 64 / 80)


def test_tum_matched_by_timestamps_interpolates(tmp_path):
    poses = trajectory(3)
    # The trajectory at 0.0, 0.05, 0.1 s; images at 0.0, 0.025 (midway) and 0.1.
    traj = tmp_path / "traj.txt"
    traj.write_text(
        "# timestamp tx ty tz qx qy qz qw\n"
        + "".join(tum_line(t, m) for t, m in zip([0.0, 0.05, 0.1], poses, strict=True))
    )
    write_images(tmp_path / "rgb", ["0.000000.png", "0.025000.png", "0.100000.png"])
    p = load_posed_images(
        tmp_path / "rgb", traj, format="tum", intrinsics=fj.Intrinsics(*SOURCE_K), config=SMALL
    )
    assert p.matched_by == "timestamps"
    np.testing.assert_allclose(p.poses[0], poses[0], atol=1e-8)
    np.testing.assert_allclose(p.poses[2], poses[2], atol=1e-8)
    np.testing.assert_allclose(p.poses[1][:3, 3], (poses[0][:3, 3] + poses[1][:3, 3]) / 2, atol=1e-8)
    r = p.poses[1][:3, :3]
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-9)


def test_tum_images_far_from_every_trajectory_pose(tmp_path):
    traj = tmp_path / "traj.txt"
    traj.write_text("".join(tum_line(t, m) for t, m in zip([0.0, 10.0], trajectory(2), strict=True)))
    write_images(tmp_path / "rgb", ["5.000000.png", "5.500000.png"])
    k = fj.Intrinsics(*SOURCE_K)
    with pytest.raises(DataError, match=r"5\.000000\.png: no pose in .*traj\.txt \(2 of 2 images"):
        load_posed_images(tmp_path / "rgb", traj, format="tum", intrinsics=k, config=SMALL)
    with pytest.raises(DataError, match=r"no image of .*rgb has a pose in .*traj\.txt"):
        load_posed_images(tmp_path / "rgb", traj, format="tum", intrinsics=k, config=SMALL, skip_unposed=True)


def test_tum_matched_by_order(tmp_path):
    poses = trajectory(3)
    traj = tmp_path / "traj.txt"
    traj.write_text("".join(tum_line(1000.0 + t, m) for t, m in enumerate(poses)))
    write_images(tmp_path / "rgb", ["a.jpg", "b.jpg", "c.jpg"])
    p = load_posed_images(
        tmp_path / "rgb", traj, format="tum", intrinsics=write_k(tmp_path / "K.txt"), config=SMALL
    )
    assert p.matched_by == "order"
    np.testing.assert_allclose(p.poses, poses, atol=1e-8)
    t, q = read_tum_trajectory(traj)
    assert t.tolist() == [1000.0, 1001.0, 1002.0]


def test_colmap_round_trip_from_a_known_trajectory(tmp_path):
    poses = trajectory(5, seed=3)
    names = [f"img_{i:03d}.png" for i in range(5)]
    write_images(tmp_path / "images", names)
    model = write_colmap(tmp_path / "sparse", names, poses)
    images = read_colmap_model(model).images
    for name, c2w in zip(names, poses, strict=True):
        np.testing.assert_allclose(images[name].world_from_camera, c2w, atol=1e-9)
    p = load_posed_images(tmp_path / "images", model, format="colmap", config=SMALL)
    np.testing.assert_allclose(p.poses, poses, atol=1e-9)
    # COLMAP's principal point is in pixel-corner coordinates: ours is 0.5 less.
    k = p.source_intrinsics
    assert [float(v) for v in (k.fx, k.fy, k.cx, k.cy)] == [80.0, 78.0, 49.5, 29.5]


def test_colmap_names_with_folders_points_lines_and_simple_pinhole(tmp_path):
    poses = trajectory(3, seed=4)
    names = ["a.png", "b.png", "c.png"]
    write_images(tmp_path / "images", names)
    model = write_colmap(
        tmp_path / "sparse", [f"images/{n}" for n in names], poses, "7 SIMPLE_PINHOLE 100 60 80 50 30", False
    )
    (model / "images.txt").write_text((model / "images.txt").read_text().replace(" 1 images/", " 7 images/"))
    p = load_posed_images(tmp_path / "images", model, format="colmap", config=SMALL)
    np.testing.assert_allclose(p.poses, poses, atol=1e-9)
    assert float(p.source_intrinsics.fy) == 80.0


def test_colmap_opencv_is_undistorted(tmp_path):
    poses = trajectory(2)
    names = ["a.png", "b.png"]
    write_images(tmp_path / "images", names)
    dist = [-0.2, 0.05, 0.001, -0.002]
    model = write_colmap(
        tmp_path / "m", names, poses, "1 OPENCV 100 60 80 78 50 30 " + " ".join(map(str, dist))
    )
    p = load_posed_images(
        tmp_path / "images", model, format="colmap", config=fj.FusionConfig(width=80, height=60)
    )
    km = np.array([[80, 0, 49.5], [0, 78, 29.5], [0, 0, 1.0]])
    raw = (
        cv2.cvtColor(cv2.imread(str(tmp_path / "images" / "a.png")), cv2.COLOR_BGR2RGB).astype(np.float32)
        / 255
    )
    maps = cv2.initUndistortRectifyMap(km, np.array(dist), None, km, (100, 60), cv2.CV_32FC1)
    want = cv2.remap(raw, *maps, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[:, 10:90]
    np.testing.assert_allclose(p.images[0], want, atol=1e-5)
    assert p.distortion.tolist() == dist + [0.0] * 4
    full = write_colmap(
        tmp_path / "f",
        names,
        poses,
        "1 FULL_OPENCV 100 60 80 78 50 30 " + " ".join(map(str, dist)) + " 0.01 0 0 0",
    )
    q = load_posed_images(
        tmp_path / "images", full, format="colmap", config=fj.FusionConfig(width=80, height=60)
    )
    assert q.distortion.tolist() == dist + [0.01, 0.0, 0.0, 0.0]
    assert np.abs(q.images[0] - p.images[0]).max() > 1e-3


def test_colmap_unregistered_image_is_an_error_unless_skipped_and_a_subset_is_counted(tmp_path):
    poses = trajectory(3)
    names = ["a.png", "b.png", "c.png"]
    write_images(tmp_path / "images", names)
    model = write_colmap(tmp_path / "m", names[:2], poses[:2])
    with pytest.raises(DataError, match=r"c\.png: no pose .*1 of 3 images"):
        load_posed_images(tmp_path / "images", model, format="colmap", config=SMALL)
    p = load_posed_images(tmp_path / "images", model, format="colmap", config=SMALL, skip_unposed=True)
    assert p.names == ["a", "b"] and p.dropped == {"no_pose": 1}
    # A folder with a subset of the model's images: the others are skipped and counted.
    (tmp_path / "images" / "b.png").unlink()
    q = load_posed_images(tmp_path / "images", model, format="colmap", config=SMALL, skip_unposed=True)
    assert q.names == ["a"] and q.dropped == {"no_pose": 1, "not_in_folder": 1}


def test_pycolmap_binary_model_one_camera_per_image_of_mixed_sizes(tmp_path):
    """A binary model (pycolmap's writer) with one camera per image, two image sizes (as
    image_undistorter writes) and a non-OpenCV model (FOV): each frame keeps its own intrinsics."""
    poses = trajectory(3, seed=6)
    write_images(tmp_path / "images", ["a.png", "b.png"])
    write_images(tmp_path / "images", ["c.png"], size=(96, 62))
    cameras = [
        ColmapCamera("PINHOLE", 100, 60, (80.0, 78.0, 50.0, 30.0)),
        ColmapCamera("SIMPLE_RADIAL", 100, 60, (82.0, 50.0, 30.0, 0.0)),
        ColmapCamera("FOV", 96, 62, (75.0, 75.0, 48.0, 31.0, 0.3)),
    ]
    model = write_colmap_model(tmp_path / "sparse" / "0", ["a.png", "b.png", "c.png"], poses, cameras)
    assert (model / "images.bin").is_file() and not (model / "images.txt").exists()
    p = load_posed_images(tmp_path / "images", tmp_path, format="colmap", config=SMALL)  # finds sparse/0
    np.testing.assert_allclose(p.poses, poses, atol=1e-9)
    fx = [float(k.fx) for k in p.frame_intrinsics]
    assert fx == pytest.approx([80.0 * 64 / 80, 82.0 * 64 / 80, 75.0 * 64 / 83], abs=1e-3)  # 83x62 crop
    assert [f.source_width for f in p.fits] == [100, 100, 96] and not p.shared_intrinsics
    with pytest.raises(DataError, match=r"different intrinsics"):
        _ = p.intrinsics
    # FOV is undistorted through pycolmap's own projection (not a crop of the raw image).
    bgr = cv2.imread(str(tmp_path / "images" / "c.png"))
    raw = Fit.centre_crop(96, 62, 64, 48).color(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255)
    assert np.abs(p.images[2] - raw).mean() > 1e-2
    # The text model of the same writer reads back the same.
    text = write_colmap_model(tmp_path / "t", ["a.png", "b.png", "c.png"], poses, cameras, text=True)
    assert (text / "cameras.txt").is_file()
    q = load_posed_images(tmp_path / "images", text, format="colmap", config=SMALL)
    np.testing.assert_allclose(q.images, p.images, atol=1e-6)


def test_dvmvs_folder_and_load_dvmvs_ground_truth(tmp_path):
    poses = trajectory(3)
    root = tmp_path / "dv"
    names = [f"{i:05d}.jpg" for i in range(3)]
    write_images(root / "images", names)
    (root / "depth").mkdir()
    depth_mm = np.full((60, 100), 2000, np.uint16)
    depth_mm[:, 50:] = 3000
    depth_mm[0, 0] = 0
    for n in names:
        cv2.imwrite(str(root / "depth" / n.replace(".jpg", ".png")), depth_mm)
    write_matrices(root / "poses.txt", poses, "{:.18e}")
    write_k(root / "K.txt")
    p = load_posed_images(root, format="dvmvs", config=SMALL)
    np.testing.assert_allclose(p.poses, poses, atol=1e-12)
    seq = load_dvmvs(root, config=SMALL, max_frames=2)
    assert len(seq) == 2 and seq.frames[0].name == "00000"
    d = seq.frames[0].depth
    assert d.shape == (48, 64) and set(np.unique(d).tolist()) <= {0.0, 2.0, 3.0}
    assert d[24, 10] == 2.0 and d[24, 60] == 3.0
    k = seq.frames[0].intrinsics
    assert float(k.cx) == pytest.approx(float(p.intrinsics.cx))
    np.testing.assert_allclose(seq.frames[1].image, p.images[1])


# --- bad input --------------------------------------------------------------------------------------


def test_pose_count_differs_from_image_count(tmp_path):
    write_images(tmp_path / "im", ["a.png", "b.png", "c.png"])
    m = write_matrices(tmp_path / "p.txt", trajectory(2))
    with pytest.raises(DataError, match=r"p\.txt has 2 poses for 3 images"):
        load_posed_images(
            tmp_path / "im", m, format="matrices", intrinsics=fj.Intrinsics(*SOURCE_K), config=SMALL
        )
    t = tmp_path / "t.txt"
    t.write_text("".join(tum_line(i, q) for i, q in enumerate(trajectory(2))))
    with pytest.raises(DataError, match=r"t\.txt has 2 poses for 3 images"):
        load_posed_images(tmp_path / "im", t, format="tum", intrinsics=fj.Intrinsics(*SOURCE_K), config=SMALL)


def test_non_rigid_poses_name_file_and_line(tmp_path):
    poses = trajectory(3)
    bad = poses.copy()
    bad[1, :3, :3] *= 1.1  # a scaled rotation
    path = write_matrices(tmp_path / "p.txt", bad)
    with pytest.raises(DataError, match=r"p\.txt:2: pose is not rigid"):
        read_pose_lines(path)
    shear = poses.copy()
    shear[2, 0, 1] += 0.05
    with pytest.raises(DataError, match=r"p\.txt:3: pose is not rigid"):
        read_pose_lines(write_matrices(tmp_path / "p.txt", shear))
    row = poses.copy()
    row[0, 3, 0] = 0.5
    with pytest.raises(DataError, match=r"p\.txt:1: pose's last row"):
        read_pose_lines(write_matrices(tmp_path / "p.txt", row))
    mirror = poses.copy()
    mirror[0, :3, 0] *= -1  # det -1
    with pytest.raises(DataError, match=r"p\.txt:1: .*det R = -1"):
        read_pose_lines(write_matrices(tmp_path / "p.txt", mirror))
    (tmp_path / "short.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(DataError, match=r"short\.txt:1: expected 16 numbers"):
        read_pose_lines(tmp_path / "short.txt")


def test_bad_quaternions_and_tum_lines(tmp_path):
    t = tmp_path / "t.txt"
    t.write_text("0.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0.5 0.5\n")
    with pytest.raises(DataError, match=r"t\.txt:2: quaternion norm is 0\.7071"):
        read_tum_trajectory(t)
    t.write_text("0.0 0 0 0 0 0 0 1.004\n")  # 3 decimals of rounding are accepted
    read_tum_trajectory(t)
    t.write_text("0.0 0 0 0 0 0 1\n")
    with pytest.raises(DataError, match=r"t\.txt:1: expected 'timestamp tx ty tz qx qy qz qw'"):
        read_tum_trajectory(t)
    m = write_colmap(tmp_path / "m", ["a.png"], trajectory(1))
    (m / "images.txt").write_text("1 1 0 0 a.png\n\n")
    with pytest.raises(DataError, match=r"m: not a readable COLMAP model"):
        read_colmap_model(m)


def test_unreadable_image_mixed_sizes_unknown_format(tmp_path):
    k = fj.Intrinsics(*SOURCE_K)
    write_images(tmp_path / "im", ["a.png", "b.png"])
    m = write_matrices(tmp_path / "p.txt", trajectory(2))
    (tmp_path / "im" / "b.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    with pytest.raises(DataError, match=r"unreadable or truncated image: .*b\.png"):
        load_posed_images(tmp_path / "im", m, format="matrices", intrinsics=k, config=SMALL)
    write_images(tmp_path / "im", ["b.png"], size=(120, 60))
    with pytest.raises(DataError, match=r"images of mixed sizes: .*b\.png is 120x60, a\.png is 100x60"):
        load_posed_images(tmp_path / "im", m, format="matrices", intrinsics=k, config=SMALL)
    with pytest.raises(DataError, match=r"unknown pose format 'kitti'; known: tum, colmap, matrices, dvmvs"):
        load_posed_images(tmp_path / "im", m, format="kitti", intrinsics=k, config=SMALL)
    with pytest.raises(DataError, match=r"needs intrinsics"):
        load_posed_images(tmp_path / "im", m, format="matrices", config=SMALL)
    with pytest.raises(DataError, match=r"no PNG or JPG images in"):
        load_posed_images(tmp_path, m, format="matrices", intrinsics=k, config=SMALL)


def test_colmap_model_errors(tmp_path):
    names = ["a.png", "b.png"]
    write_images(tmp_path / "images", names)
    m = write_colmap(tmp_path / "m", names, trajectory(2), "1 EQUIRECTANGULAR 100 60")
    with pytest.raises(DataError, match=r"not a readable COLMAP model|EQUIRECTANGULAR is not a perspective"):
        load_posed_images(tmp_path / "images", m, format="colmap", config=SMALL)
    with pytest.raises(DataError, match=r"holds no COLMAP model"):
        load_posed_images(tmp_path / "images", tmp_path / "images", format="colmap", config=SMALL)
    m = write_colmap(tmp_path / "m", names, trajectory(2), "1 PINHOLE 200 120 80 78 50 30")
    with pytest.raises(DataError, match=r"a\.png is 100x60 but its COLMAP camera is 200x120"):
        load_posed_images(tmp_path / "images", m, format="colmap", config=SMALL)


# --- real data --------------------------------------------------------------------------------------


def test_load_dvmvs_hololens_reprojects(shared_data):
    root = shared_data / "hololens" / "dvmvs_000"
    if not root.is_dir():
        pytest.skip(f"{root} absent")
    seq = load_dvmvs(root, config=fj.FusionConfig(), max_frames=5)
    a, b = seq.frames[0], seq.frames[4]
    assert a.image.shape == (192, 256, 3) and 0.5 < np.mean(a.depth > 0) <= 1
    k = a.intrinsics
    fx, fy, cx, cy = (float(v) for v in (k.fx, k.fy, k.cx, k.cy))
    assert (cx, cy) == pytest.approx(
        ((269.503 - 30 + 0.5) * 256 / 480 - 0.5, (169.194 + 0.5) * 192 / 360 - 0.5), abs=1e-2
    )
    # Warp frame 0 into frame 4 with its GT depth: the photometric error drops well below the unwarped one.
    v, u = np.mgrid[0:192, 0:256]
    d = a.depth
    pts = np.stack([(u - cx) / fx * d, (v - cy) / fy * d, d], -1).reshape(-1, 3)
    t = np.linalg.inv(b.world_from_camera) @ a.world_from_camera
    q = pts @ t[:3, :3].T + t[:3, 3]
    uu = (fx * q[:, 0] / q[:, 2] + cx).reshape(192, 256).astype(np.float32)
    vv = (fy * q[:, 1] / q[:, 2] + cy).reshape(192, 256).astype(np.float32)
    gb, ga = b.image.mean(-1), a.image.mean(-1)
    warped = cv2.remap(gb, uu, vv, cv2.INTER_LINEAR)
    ok = (d > 0) & (uu > 0) & (uu < 255) & (vv > 0) & (vv < 191)
    assert np.abs(warped - ga)[ok].mean() < 0.5 * np.abs(gb - ga)[ok].mean()


def test_real_tum_frames_as_a_plain_folder_agree_with_load_tum(shared_data, tmp_path):
    """TUM fr1/xyz frames given as an image folder: with groundtruth.txt (tum, matched by timestamp) and
    with a COLMAP model written from the same poses (FULL_OPENCV with fr1's distortion), the images,
    poses and intrinsics equal load_tum's (which undistorts and resizes the same way)."""
    root = shared_data / "tum" / "fr1_xyz_two_frames"
    if not root.is_dir():
        pytest.skip(f"{root} absent")
    from fusion_jax.data import TUM_CALIBRATIONS, load_tum

    config = fj.FusionConfig(width=64, height=48)
    ref = load_tum(root, config=config)
    names = [f"{f.name}.png" for f in ref.frames]
    fx, fy, cx, cy, *dist = TUM_CALIBRATIONS["freiburg1"]
    a = load_posed_images(
        root / "rgb",
        root / "groundtruth.txt",
        format="tum",
        intrinsics=fj.Intrinsics(fx, fy, cx, cy),
        distortion=dist,
        config=config,
    )
    params = " ".join(map(str, [fx, fy, cx + 0.5, cy + 0.5, *dist[:4], dist[4], 0, 0, 0]))
    model = write_colmap(
        tmp_path / "sparse",
        names,
        [f.world_from_camera for f in ref.frames],
        f"1 FULL_OPENCV 640 480 {params}",
    )
    b = load_posed_images(root / "rgb", model, format="colmap", config=config)
    for p in (a, b):
        assert p.names == [f.name for f in ref.frames]
        np.testing.assert_allclose(p.poses, np.stack([f.world_from_camera for f in ref.frames]), atol=1e-7)
        np.testing.assert_allclose(p.images, np.stack([f.image for f in ref.frames]), atol=1e-6)
        k, kr = p.intrinsics, ref.frames[0].intrinsics
        assert [float(v) for v in (k.fx, k.fy, k.cx, k.cy)] == pytest.approx(
            [float(v) for v in (kr.fx, kr.fy, kr.cx, kr.cy)], abs=1e-4
        )
