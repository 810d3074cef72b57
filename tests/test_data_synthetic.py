"""Synthetic sequence generator: layout, determinism, caching, multi-view consistency, load_tum round trip."""

from __future__ import annotations

import json

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from fusion_jax._camera import as_pose, backproject, relative_pose
from fusion_jax.data import (
    DEFAULT_EVAL_SEED,
    DataError,
    load_tum,
    normals_from_depth,
    read_tum_list,
    write_synthetic_sequence,
)
from fusion_jax.data._synthetic import camera_pose, make_scene, render

N_FRAMES = 10


def warp_errors(src, dst) -> tuple[float, float, float, float]:
    """Warp src into dst with dst's depth and the poses (the core's camera conventions).

    Returns the mean grey error over all pixels landing in src, over those whose warped depth agrees
    with src's depth (not occluded), the fraction that agrees, and the error with no warp.
    """
    k = dst.intrinsics
    pts = np.asarray(backproject(jnp.asarray(dst.depth), k)).reshape(-1, 3)
    t_src_dst = relative_pose(as_pose(dst.world_from_camera), as_pose(src.world_from_camera))
    uv, z = src.intrinsics.project(t_src_dst.apply(jnp.asarray(pts)))
    uv, z = np.asarray(uv), np.asarray(z)
    h, w = dst.depth.shape
    ok = (dst.depth.reshape(-1) > 0) & (z > 0) & (uv[:, 0] > 1) & (uv[:, 0] < w - 2) & (uv[:, 1] > 1)
    ok &= uv[:, 1] < h - 2
    mx, my = uv[:, 0].reshape(h, w).astype(np.float32), uv[:, 1].reshape(h, w).astype(np.float32)
    src_depth = cv2.remap(src.depth, mx, my, cv2.INTER_NEAREST).reshape(-1)
    agree = ok & (np.abs(src_depth - z) < 0.02 * z)
    grey_src = src.image.mean(axis=-1).astype(np.float32)
    grey_dst = dst.image.mean(axis=-1).reshape(-1)
    err = np.abs(cv2.remap(grey_src, mx, my, cv2.INTER_LINEAR).reshape(-1) - grey_dst)
    identity = np.abs(grey_src.reshape(-1) - grey_dst)[ok].mean()
    return float(err[ok].mean()), float(err[agree].mean()), float(agree.sum() / ok.sum()), float(identity)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "scene"
    return write_synthetic_sequence(out, seed=7, num_frames=N_FRAMES)


@pytest.fixture(scope="module")
def loaded(written):
    return load_tum(written)


def test_layout_and_metadata(written):
    path = written
    meta = json.loads((path / "scene.json").read_text())
    assert (meta["seed"], meta["num_frames"], meta["version"]) == (7, N_FRAMES, 1)
    assert (path / "intrinsics.txt").read_text().split() == [
        "525.000000",
        "525.000000",
        "319.500000",
        "239.500000",
        "640",
        "480",
    ]
    rgb_t, rgb_f = read_tum_list(path / "rgb.txt")
    dep_t, dep_f = read_tum_list(path / "depth.txt")
    assert len(rgb_f) == len(dep_f) == N_FRAMES
    dt = np.abs(rgb_t - dep_t)
    assert np.all((dt > 0.001) & (dt < 0.01))  # a few ms: association is exercised
    gt = np.loadtxt(path / "groundtruth.txt")
    assert len(gt) > 2 * N_FRAMES and gt[0, 0] < rgb_t[0] and gt[-1, 0] > rgb_t[-1]
    for sub in ("rgb", "depth", "normals", "boundaries"):
        assert len(list((path / sub).iterdir())) == N_FRAMES
    raw_n = cv2.imread(str(path / "normals" / f"{rgb_f[0].split('/')[1]}"), cv2.IMREAD_UNCHANGED)
    assert raw_n.dtype == np.uint16 and raw_n.shape == (480, 640, 3)
    raw_b = cv2.imread(str(path / "boundaries" / rgb_f[0].split("/")[1]), cv2.IMREAD_UNCHANGED)
    assert raw_b.dtype == np.uint8 and set(np.unique(raw_b)) <= {0, 255} and raw_b.max() == 255
    assert not [p for p in path.parent.iterdir() if p.name.startswith(".")]  # no temporaries left


def test_round_trip_depth_within_1mm(written, loaded):
    path = written
    scene = make_scene(7)
    assert len(loaded) == N_FRAMES and loaded.dropped == {"no_depth": 0, "no_pose": 0}
    f = loaded.frames[3]
    _, dep_f = read_tum_list(path / "depth.txt")
    raw = cv2.imread(str(path / dep_f[3]), cv2.IMREAD_UNCHANGED).astype(np.float64) / 5000
    # The written poses, re-read and interpolated, are the rendered ones; so is the written depth.
    pose = camera_pose(scene, 3 / (N_FRAMES - 1))
    np.testing.assert_allclose(f.world_from_camera, pose, atol=1e-7)
    _, depth, _ = render(scene, pose, 640, 480)
    assert np.abs(raw - depth).max() < 1e-3
    # The loaded 256x192 depth is the full-resolution depth at the source pixel nearest each centre.
    v, u = np.meshgrid(np.arange(192), np.arange(256), indexing="ij")
    src = depth[np.round(2.5 * v + 0.75).astype(int), np.round(2.5 * u + 0.75).astype(int)]
    assert np.all(f.depth > 0)
    assert np.abs(f.depth - src).max() < 1e-3


def test_depths_and_motion_are_realistic(loaded):
    d = np.concatenate([f.depth.ravel() for f in loaded.frames])
    lo, hi = np.percentile(d, [5, 95])
    assert 0.4 < lo and hi < 6.5 and np.median(d) > 1.0
    poses = np.stack([f.world_from_camera for f in loaded.frames])
    travel = np.linalg.norm(poses[-1, :3, 3] - poses[0, :3, 3])
    assert 0.5 <= travel <= 1.0
    r = poses[0, :3, :3].T @ poses[-1, :3, :3]
    angle = np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))
    assert 3 < angle < 45


def test_warp_with_written_poses_beats_identity(loaded):
    for k in (3, N_FRAMES - 1):
        warped, unoccluded, agree, identity = warp_errors(loaded.frames[0], loaded.frames[k])
        assert agree > 0.6, (k, agree)  # rendered depths agree across views where not occluded
        assert unoccluded < 0.2 * identity, (k, unoccluded, identity)
        assert warped < 0.5 * identity, (k, warped, identity)


def test_normals_and_boundaries_loaded(loaded):
    f = loaded.frames[0]
    assert f.normals.shape == (192, 256, 3) and f.boundaries.shape == (192, 256)
    norm = np.linalg.norm(f.normals, axis=-1)
    np.testing.assert_allclose(norm[f.depth > 0], 1.0, atol=1e-3)
    est, valid = normals_from_depth(f.depth, f.intrinsics)
    ok = valid & (f.boundaries == 0)
    cos = np.sum(est * f.normals, axis=-1)[ok]
    assert np.median(cos) > 0.99  # finite differences of the loaded depth agree with the analytic normals
    assert 0.005 < f.boundaries.mean() < 0.2
    # Normals face the camera: n . ray < 0.
    assert np.median(f.normals[..., 2][f.depth > 0]) < 0


def test_deterministic_and_seed_dependent():
    pose = camera_pose(make_scene(3), 0.5)
    a = render(make_scene(3), pose, 160, 120)
    b = render(make_scene(3), pose, 160, 120)
    c = render(make_scene(4), pose, 160, 120)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert np.abs(a[0] - c[0]).mean() > 0.02
    assert DEFAULT_EVAL_SEED == 2020


def test_textured_and_textureless_surfaces(loaded):
    grey = loaded.frames[0].image.mean(axis=-1)
    mean = cv2.blur(grey, (7, 7))
    std = np.sqrt(np.maximum(cv2.blur(grey * grey, (7, 7)) - mean * mean, 0))  # 7x7 local contrast
    assert np.mean(std > 0.03) > 0.5  # most of the image is textured
    assert np.mean(std < 0.005) > 0.02  # some is deliberately flat


def test_reuse_replace_and_refuse(tmp_path):
    out = tmp_path / "s"
    write_synthetic_sequence(out, seed=1, num_frames=2, width=64, height=48)
    stamp = (out / "scene.json").stat().st_mtime_ns
    write_synthetic_sequence(out, seed=1, num_frames=2, width=64, height=48)
    assert (out / "scene.json").stat().st_mtime_ns == stamp  # reused, not re-rendered
    write_synthetic_sequence(out, seed=1, num_frames=3, width=64, height=48)
    assert json.loads((out / "scene.json").read_text())["num_frames"] == 3
    assert len(list((out / "rgb").iterdir())) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]
    small = load_tum(out)
    assert len(small) == 3 and small.frames[0].depth.shape == (192, 256)
    other = tmp_path / "user"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(DataError, match="user"):
        write_synthetic_sequence(other, seed=1, num_frames=2)
    assert (other / "keep.txt").read_text() == "mine"
    with pytest.raises(DataError, match="num_frames"):
        write_synthetic_sequence(tmp_path / "z", num_frames=0)


# --- opt-in realism (photo textures, lights, sensor noise) ------------------------------------------------

# The first frame of the default seed-2020 160x120 sequence, as the generator wrote it before the realism
# options existed (the default output must not change: it is the eval scene): each file's mean and its
# pixels on a 4x4 grid (rows 10::30, columns 10::40). Compared up to a few quantisation levels, not by a
# hash: the PNGs quantise rendered floats, and a one-ulp change of float rounding (another NumPy or CPU)
# flips a level here and there without changing the scene.
DEFAULT_2020 = {
    "rgb": (87.5309, [[92, 98, 60], [94, 100, 61], [93, 99, 61], [91, 96, 59], [140, 172, 133], [80, 78, 68],
                      [44, 42, 62], [157, 72, 116], [74, 72, 59], [120, 112, 73], [119, 156, 144],
                      [59, 68, 85], [87, 140, 106], [31, 48, 38], [79, 121, 94], [115, 145, 147]]),
    "depth": (19389.14, [23118, 23118, 23118, 23118, 11121, 26353, 7870, 28128, 25723, 26903, 14978, 17842,
                         9634, 10085, 17421, 17421]),
    "normals": (27077.35, [[35831, 65392, 32768], [35831, 65392, 32768], [35831, 65392, 32768],
                           [35831, 65392, 32768], [24984, 3423, 45097], [523, 35795, 37752],
                           [21672, 53296, 55771], [27804, 33234, 381], [523, 35795, 37752],
                           [523, 35795, 37752],
                           [24690, 59996, 49110], [10119, 34894, 9183], [523, 35795, 37752],
                           [523, 35795, 37752], [29704, 143, 32768], [29704, 143, 32768]]),
    "boundaries": (14.8219, [0, 0, 0, 0, 0, 0, 0, 0, 255, 255, 0, 0, 0, 0, 0, 0]),
}
# How far each may move by rounding: a level or two of the file's own quantisation; the mean by 0.5 %.
LEVELS = {"rgb": 2, "depth": 2, "normals": 4, "boundaries": 0}
SUBS = ("rgb", "depth", "normals", "boundaries")


def _files(path) -> dict:
    """Every file of a sequence folder (relative name -> bytes)."""
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def _first(path, sub) -> np.ndarray:
    return cv2.imread(str(sorted((path / sub).iterdir())[0]), cv2.IMREAD_UNCHANGED)


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    """Two tiny real PNG photos of distinct solid colours (RGB), as files on disk."""
    d = tmp_path_factory.mktemp("photos")
    colours = {"orange.png": (220, 110, 30), "blue.png": (40, 90, 210)}
    for name, rgb in colours.items():
        img = np.zeros((30, 40, 3), np.uint8)
        img[:] = rgb[::-1]  # cv2 writes BGR
        assert cv2.imwrite(str(d / name), img)
    return [d / n for n in colours], [np.array(c, float) for c in colours.values()]


def test_default_output_unchanged(tmp_path):
    a = write_synthetic_sequence(tmp_path / "a", seed=DEFAULT_EVAL_SEED, num_frames=2, width=160, height=120)
    for sub in SUBS:
        image = _first(a, sub)
        mean, grid = DEFAULT_2020[sub]
        assert abs(float(image.astype(np.float64).mean()) - mean) <= 5e-3 * mean, sub
        got = image[10::30, 10::40].astype(np.int64).reshape(np.shape(grid))
        assert np.abs(got - np.asarray(grid)).max() <= LEVELS[sub], (sub, got.tolist())
    b = write_synthetic_sequence(
        tmp_path / "b",
        seed=DEFAULT_EVAL_SEED,
        num_frames=2,
        width=160,
        height=120,
        realistic=False,
        photos=None,
    )
    assert _files(a) == _files(b)  # every file, scene.json included
    assert set(json.loads((a / "scene.json").read_text())) == {
        "generator",
        "version",
        "seed",
        "num_frames",
        "width",
        "height",
    }


def test_photo_textures_come_from_the_photos(tmp_path, photos):
    paths, colours = photos
    seed = 5
    out = write_synthetic_sequence(tmp_path / "p", seed=seed, num_frames=1, width=96, height=72, photos=paths)
    rgb = _first(out, "rgb")[..., ::-1].reshape(-1, 3).astype(float)
    chroma = rgb / np.maximum(rgb.sum(axis=1, keepdims=True), 1)
    # Not realistic: grey shading, so a pixel's chroma is its albedo's: a photo's or a flat face's colour.
    flat = [f["c0"] for b in make_scene(seed)["boxes"] for f in b["faces"] if f["kind"] == "flat"]
    refs = [c / c.sum() for c in colours] + [c / c.sum() for c in flat]
    dist = np.stack([np.abs(chroma - r).max(axis=1) for r in refs], axis=1)
    assert np.all(dist.min(axis=1) < 0.04)  # no procedural two-colour blend left anywhere
    nearest = dist.argmin(axis=1)
    assert np.mean(nearest == 0) > 0.05 and np.mean(nearest == 1) > 0.05  # both photos are used
    assert np.mean(nearest >= 2) > 0.02  # some faces stay flat
    meta = json.loads((out / "scene.json").read_text())
    assert meta["photos"]["count"] == 2 and "realistic" not in meta


def test_realistic_noise_and_holes_with_exact_ground_truth(tmp_path, photos):
    kw = {"seed": 6, "num_frames": 2, "width": 128, "height": 96}
    clean = write_synthetic_sequence(tmp_path / "clean", **kw)
    real = write_synthetic_sequence(tmp_path / "real", realistic=True, photos=photos[0], **kw)
    for sub in ("normals", "boundaries"):  # exact: from the clean geometry
        assert _files(clean / sub) == _files(real / sub)
    d0 = _first(clean, "depth").astype(float) / 5000
    d1 = _first(real, "depth").astype(float) / 5000
    holes = (d0 > 0) & (d1 == 0)
    assert 0.02 < holes.mean() < 0.4
    b = _first(clean, "boundaries") > 0
    assert holes[cv2.dilate(b.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0].mean() > 2 * holes.mean()
    both = (d0 > 0) & (d1 > 0) & ~b
    err = (d1 - d0)[both]
    assert np.mean(err != 0) > 0.9 and np.abs(np.median(err)) < 0.005
    near = both & (d0 < 1.5)  # noise + quantisation about as a Kinect's there: a few mm
    assert 0.0008 < np.std((d1 - d0)[near]) < 0.006
    assert np.mean((d1 == 0)[d0 > 4.5]) > 0.1  # far dropouts
    # Sensor noise: the solid-colour photos and the flat faces are smooth without it, never with it.
    smooth = write_synthetic_sequence(tmp_path / "smooth", photos=photos[0], **kw)

    def flat_fraction(path):
        grey = _first(path, "rgb").astype(np.float32).mean(axis=-1)
        mean = cv2.blur(grey, (5, 5))
        std = np.sqrt(np.maximum(cv2.blur(grey * grey, (5, 5)) - mean * mean, 0))
        return np.mean(std < 1.0)  # in 8-bit levels

    assert flat_fraction(smooth) > 0.3 and flat_fraction(real) < 0.01
    assert json.loads((real / "scene.json").read_text())["realistic"] is True


def test_realistic_deterministic_and_multi_view_consistent(tmp_path, photos):
    kw = {"seed": 8, "num_frames": 4, "width": 128, "height": 96, "realistic": True, "photos": photos[0]}
    a = write_synthetic_sequence(tmp_path / "a", **kw)
    b = write_synthetic_sequence(tmp_path / "b", **kw)
    assert _files(a) == _files(b)
    c = write_synthetic_sequence(tmp_path / "c", **{**kw, "photos": photos[0][::-1]})
    assert _files(a / "rgb") != _files(c / "rgb")
    seq = load_tum(a)
    _, unoccluded, _, identity = warp_errors(seq.frames[0], seq.frames[3])
    assert unoccluded < 0.5 * identity  # Lambertian lighting: still photometrically consistent


def test_cache_regenerated_when_realism_options_change(tmp_path, photos):
    out = tmp_path / "s"
    kw = {"seed": 1, "num_frames": 1, "width": 48, "height": 36}

    def meta():
        return json.loads((out / "scene.json").read_text())

    write_synthetic_sequence(out, **kw)
    assert "realistic" not in meta() and "photos" not in meta()
    write_synthetic_sequence(out, realistic=True, **kw)
    assert meta()["realistic"] is True
    write_synthetic_sequence(out, realistic=True, photos=photos[0], **kw)
    key = meta()["photos"]
    stamp = (out / "scene.json").stat().st_mtime_ns
    write_synthetic_sequence(out, realistic=True, photos=photos[0], **kw)
    assert (out / "scene.json").stat().st_mtime_ns == stamp  # same options: reused
    changed = tmp_path / "changed.png"
    img = cv2.imread(str(photos[0][0]))
    img[0, 0] = 0
    cv2.imwrite(str(changed), img)
    write_synthetic_sequence(out, realistic=True, photos=[changed, photos[0][1]], **kw)
    assert meta()["photos"]["sha256"] != key  # other photo content: regenerated
    write_synthetic_sequence(out, **kw)
    assert "realistic" not in meta() and "photos" not in meta()
    for bad in (str(photos[0][0]), [], [tmp_path / "missing.png"]):
        with pytest.raises(DataError, match="photo"):
            write_synthetic_sequence(tmp_path / "bad", photos=bad, **kw)
