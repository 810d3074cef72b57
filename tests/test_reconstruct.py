"""fj.reconstruct and `fusion-jax reconstruct`: a rendered plane in every pose format, the PLY read back
with plyfile, every bad input (one stderr line, exit 2, output untouched), Ctrl-C, the shipped network,
and a few real HoloLens frames."""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import plyfile
import pytest
from _scenes import Plane, look_pose
from _suite import sigint_for_children
from test_data_posed import tum_line, write_colmap, write_k, write_matrices

import fusion_jax as fj
from fusion_jax.cli import BAR, main
from fusion_jax.data import Fit, load_dvmvs

ROOT = Path(__file__).resolve().parents[1]
SMALL = fj.FusionConfig(width=64, height=48)
SOURCE = (100, 60)  # written images: centre-cropped to 80x60, then resized to 64x48
SOURCE_K = (80.0, 80.0, 49.5, 29.5)
PLANE = Plane(normal=(0.25, 0.0, -1.0), offset=-2.0, seed=5)  # slanted: depth 1.6 m to 2.5 m across the image
N = 6


def rendered():
    """Source-size images (uint8) and camera-to-world poses of the plane, cameras moving sideways."""
    poses = [look_pose((-0.04 * i, 0.01 * i, 0.0), (0.0, 0.5 * i, 0.0)) for i in range(N)]
    k = fj.Intrinsics(*SOURCE_K)
    images = [
        np.round(PLANE.render(p, k, SOURCE[1], SOURCE[0])[0] * 255).clip(0, 255).astype(np.uint8)
        for p in poses
    ]
    return images, np.stack(poses)


def true_depth(pose, k: fj.Intrinsics, config=SMALL) -> np.ndarray:
    return PLANE.render(pose, k, config.height, config.width)[1]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """One folder with the images and every pose format of the same trajectory."""
    root = tmp_path_factory.mktemp("scene")
    images, poses = rendered()
    names = [f"{1.0 + 0.1 * i:.6f}.png" for i in range(N)]  # TUM-style timestamp names
    (root / "images").mkdir()
    for name, img in zip(names, images, strict=True):
        cv2.imwrite(str(root / "images" / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    (root / "traj.txt").write_text("".join(tum_line(1.0 + 0.1 * i, p) for i, p in enumerate(poses)))
    write_matrices(root / "c2w.txt", poses)
    write_matrices(root / "w2c.txt", np.linalg.inv(poses))
    write_k(root / "K.txt", SOURCE_K)
    fx, fy, cx, cy = SOURCE_K
    camera = f"1 PINHOLE {SOURCE[0]} {SOURCE[1]} {fx} {fy} {cx + 0.5} {cy + 0.5}"
    write_colmap(root / "sparse", names, poses, camera)
    write_colmap(root / "sparse_missing_one", names[:-1], poses[:-1], camera)
    dv = root / "dvmvs"
    (dv / "images").mkdir(parents=True)
    for name, img in zip(names, images, strict=True):
        cv2.imwrite(str(dv / "images" / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    write_matrices(dv / "poses.txt", poses)
    write_k(dv / "K.txt", SOURCE_K)
    return root, poses, names


def fitted_k():
    return Fit.centre_crop(*SOURCE, SMALL.width, SMALL.height).intrinsics(fj.Intrinsics(*SOURCE_K))


def l1_rel(depth, gt, margin=4):
    d, g = depth[margin:-margin, margin:-margin], gt[margin:-margin, margin:-margin]
    return float(np.median(np.abs(d - g) / g))


# --- the library ------------------------------------------------------------------------------------


def test_library_reconstruct_and_point_cloud_on_a_plane():
    images, poses = rendered()
    k = fitted_k()
    fit = Fit.centre_crop(*SOURCE, SMALL.width, SMALL.height)
    arrays = np.stack([fit.color(i.astype(np.float32) / 255) for i in images])
    uniform = fj.uniform_prior(SMALL)
    result = fj.reconstruct(
        list(arrays),
        poses,
        k,
        lambda image, intrinsics: uniform,
        SMALL,
        regulariser=fj.TVRegulariser(),
        init="expected",
    )
    assert result.frames == N and result.keyframes and result.keyframes[0].index == 0
    kf = result.keyframes[0]
    assert kf.depth.shape == kf.std.shape == (48, 64) and isinstance(kf.converged, bool)
    assert kf.frames_fused >= 1 and np.all(kf.std >= 0) and np.all(np.isfinite(kf.std))
    assert l1_rel(kf.depth, true_depth(poses[kf.index], k)) < 0.05
    xyz, rgb, conf = fj.point_cloud(result, arrays, poses, k, max_relative_std=0.25)
    assert len(xyz) > 500 and rgb.dtype == np.uint8 and np.all((conf > 0) & (conf <= 1))
    off_plane = np.abs(xyz.astype(np.float64) @ PLANE.normal - PLANE.offset)
    assert np.median(off_plane) < 0.05
    # Our check, or first the suite's runtime shape checking (jaxtyping + beartype) as a TypeError; ours
    # alone is tested by the uninstrumented run of test_core_validation.py ("reconstruct poses count").
    with pytest.raises((ValueError, TypeError)) as e:
        fj.reconstruct(arrays, poses[:5], k, lambda image: uniform, SMALL)
    if isinstance(e.value, ValueError):
        assert str(e.value).startswith("poses: got shape (5, 4, 4), need (6, 4, 4)"), e.value


@pytest.mark.slow
def test_shipped_network_at_small_size():
    images, poses = rendered()
    fit = Fit.centre_crop(*SOURCE, SMALL.width, SMALL.height)
    arrays = np.stack([fit.color(i.astype(np.float32) / 255) for i in images[:3]])
    config = fj.FusionConfig(width=64, height=48)
    normals = functools.partial(fj.NormalRegulariser.from_prior, weight=100.0)  # a calibrated λ
    network, _ = fj.shipped_network_prior(config)
    result = fj.reconstruct(arrays, poses[:3], fitted_k(), network, config, regulariser=normals)
    assert result.prior == "network" and result.config == config
    kf = result.keyframes[0]
    assert np.all((kf.depth >= config.min_depth) & (kf.depth <= config.max_depth))
    assert l1_rel(kf.depth, true_depth(poses[0], fitted_k())) < 0.3
    # The network's fitted likelihood calibration is its model's, as its lambda: the paper's model gives
    # another (sharper) volume.
    paper_model = dataclasses.replace(network, likelihood=fj.PaperLikelihood(), scale=fj.FixedScale())
    paper = fj.reconstruct(arrays, poses[:3], fitted_k(), paper_model, config, regulariser=normals)
    assert not np.allclose(paper.keyframes[0].std, kf.std, atol=1e-3)
    assert float(np.median(paper.keyframes[0].std)) < float(np.median(kf.std))


# --- the command ------------------------------------------------------------------------------------


FORMATS = {
    "tum": lambda r: [str(r / "images"), "--poses", str(r / "traj.txt"), "--intrinsics", str(r / "K.txt")],
    "colmap": lambda r: [str(r / "images"), "--poses", str(r / "sparse"), "--format", "colmap"],
    "matrices": lambda r: (
        [str(r / "images"), "--poses", str(r / "c2w.txt"), "--format", "matrices"]
        + ["--fx", "80", "--fy", "80", "--cx", "49.5", "--cy", "29.5"]
    ),
    "matrices_w2c": lambda r: (
        [str(r / "images"), "--poses", str(r / "w2c.txt"), "--format", "matrices"]
        + ["--world-to-camera", "--intrinsics", str(r / "K.txt")]
    ),
    "dvmvs": lambda r: [str(r / "dvmvs"), "--format", "dvmvs"],
}


def run_cli(args, capsys):
    rc = main(["reconstruct", *args, "--prior", "uniform", "--resolution", "64x48", "--no-progress"])
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_cli_each_pose_format(scene, tmp_path, capsys, fmt):
    root, poses, names = scene
    out = tmp_path / "out"
    rc, stdout, err = run_cli([*FORMATS[fmt](root), "--out", str(out)], capsys)
    assert rc == 0, err
    assert stdout.startswith("done: ") and err == ""
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == N and summary["format"] == fmt.split("_")[0]
    assert summary["matched_by"] == {"tum": "timestamps", "colmap": "name"}.get(fmt, "order")
    assert set(summary["timings_s"]) == {"load", "reconstruct", "mesh", "write", "total"}
    assert summary["settings"]["crop_box"] == [10, 0, 80, 60]
    cal = summary["settings"]["likelihood_calibration"]  # the fitted one belongs to the network's prior
    if summary["settings"]["prior"] == "uniform":
        assert cal == "paper"
    else:
        assert {"prior_temperature", "parallax_scale"} <= set(cal)
    k = fitted_k()
    assert summary["settings"]["intrinsics"] == pytest.approx([float(v) for v in (k.fx, k.fy, k.cx, k.cy)])
    for kf in summary["keyframes"]:
        stem = kf["stem"]
        assert stem == Path(names[kf["index"]]).stem
        depth = np.load(out / "depth" / f"{stem}.npy")
        std = np.load(out / "uncertainty" / f"{stem}.npy")
        assert depth.dtype == std.dtype == np.float32 and depth.shape == (48, 64)
        png = cv2.imread(str(out / "depth" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        assert png.dtype == np.uint16 and np.array_equal(png, np.round(depth * 1000).astype(np.uint16))
        std_png = cv2.imread(str(out / "uncertainty" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        assert std_png.dtype == np.uint16 and np.abs(std_png / 1000.0 - std).max() <= 5e-4
        assert cv2.imread(str(out / "preview" / f"{stem}.png")).shape == (48 + BAR, 3 * 64, 3)
        assert l1_rel(depth, true_depth(poses[kf["index"]], k)) < 0.05
    # The PLY read back with a real reader: the declared layout, the points on the plane.
    ply = plyfile.PlyData.read(str(out / "cloud.ply"))
    assert not ply.text and ply.byte_order == "<"
    v = ply["vertex"]
    assert [p.name for p in v.properties] == ["x", "y", "z", "red", "green", "blue", "confidence"]
    assert v.data.dtype["x"] == np.dtype("<f4") and v.data.dtype["red"] == np.uint8
    assert len(v.data) == summary["points"] == sum(kf["points"] for kf in summary["keyframes"]) > 500
    xyz = np.stack([v["x"], v["y"], v["z"]], -1).astype(np.float64)
    assert np.median(np.abs(xyz @ PLANE.normal - PLANE.offset)) < 0.05
    assert np.all((v["confidence"] > 0) & (v["confidence"] <= 1))
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left


def test_cli_max_std_filters_the_cloud(scene, tmp_path, capsys):
    root, _, _ = scene
    counts = []
    for max_std in ("1e9", "0.02"):
        rc, _, err = run_cli(
            [*FORMATS["dvmvs"](root), "--out", str(tmp_path / max_std), "--max-std", max_std], capsys
        )
        assert rc == 0, err
        counts.append(json.loads((tmp_path / max_std / "summary.json").read_text())["points"])
    assert counts[0] > counts[1]


def _bad(root: Path, tmp: Path, case: str) -> list[str]:
    """Arguments of a run with one kind of bad input (files made in ``tmp``)."""
    images = tmp / "images"
    images.mkdir()
    for p in sorted((root / "images").iterdir()):
        (images / p.name).write_bytes(p.read_bytes())
    k = ["--intrinsics", str(root / "K.txt")]
    if case == "unreadable image":
        (images / sorted(os.listdir(images))[2]).write_bytes(b"not an image")
        return [str(images), "--poses", str(root / "c2w.txt"), "--format", "matrices", *k]
    if case == "pose count":
        lines = (root / "c2w.txt").read_text().splitlines()
        (tmp / "p.txt").write_text("\n".join(lines[:-1]) + "\n")
        return [str(images), "--poses", str(tmp / "p.txt"), "--format", "matrices", *k]
    if case == "non-rigid pose":
        rows = [np.array(line.split(), float) for line in (root / "c2w.txt").read_text().splitlines()]
        rows[3][0] *= 1.5
        (tmp / "p.txt").write_text("".join(" ".join(map(str, r)) + "\n" for r in rows))
        return [str(images), "--poses", str(tmp / "p.txt"), "--format", "matrices", *k]
    if case == "unknown format":
        return [str(images), "--poses", str(root / "c2w.txt"), "--format", "kitti", *k]
    if case == "mixed sizes":
        last = sorted(images.iterdir())[-1]
        cv2.imwrite(str(last), np.zeros((60, 120, 3), np.uint8))
        return [str(images), "--poses", str(root / "c2w.txt"), "--format", "matrices", *k]
    if case == "no intrinsics":
        return [str(images), "--poses", str(root / "c2w.txt"), "--format", "matrices"]
    if case == "empty folder":
        (tmp / "empty").mkdir()
        return [str(tmp / "empty"), "--poses", str(root / "c2w.txt"), *k]
    if case == "unregistered image":
        return [str(images), "--poses", str(root / "sparse_missing_one")]
    if case == "video cannot be opened":
        (tmp / "clip.mp4").write_bytes(b"not a video at all")
        return [str(tmp / "clip.mp4")]
    if case == "bad quaternion":
        lines = (root / "traj.txt").read_text().splitlines()
        (tmp / "t.txt").write_text("\n".join(lines[:1] + ["1.1 0 0 0 0 0 0.2 1.3"] + lines[2:]) + "\n")
        return [str(images), "--poses", str(tmp / "t.txt"), *k]
    raise AssertionError(case)


BAD = {
    "unreadable image": r"unreadable or truncated image: .*1\.200000\.png",
    "pose count": r"p\.txt has 5 poses for 6 images",
    "non-rigid pose": r"p\.txt:4: pose is not rigid",
    "unknown format": r"argument --format: invalid choice: 'kitti'",
    "mixed sizes": r"images of mixed sizes: .*1\.500000\.png is 120x60, 1\.000000\.png is 100x60",
    "no intrinsics": r"--format matrices needs intrinsics",
    "bad quaternion": r"t\.txt:2: quaternion norm is 1\.315",
    "empty folder": r"no PNG or JPG images in .*empty",
    "unregistered image": r"1\.500000\.png: no pose in .*sparse_missing_one \(1 of 6 images have none",
    "video cannot be opened": r"cannot open video .*clip\.mp4",
}


@pytest.mark.parametrize("case", list(BAD))
def test_cli_bad_input_one_line_exit_2_output_untouched(scene, tmp_path, capsys, case):
    root, _, _ = scene
    args = _bad(root, tmp_path, case)
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("previous run")
    try:
        rc = main(
            [
                "reconstruct",
                *args,
                "--out",
                str(out),
                "--overwrite",
                "--prior",
                "uniform",
                "--resolution",
                "64x48",
            ]
        )
    except SystemExit as e:  # argparse's errors
        rc = e.code
    _, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2 and len(lines) == 1, err
    assert lines[0].startswith("error: ") and re.search(BAD[case], lines[0]), lines[0]
    assert sorted(os.listdir(out)) == ["old.txt"]
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_console_entry_interrupted_leaves_output_unchanged(scene, tmp_path):
    """Ctrl-C (SIGINT) during the reconstruction: exit 130, one line, the old output folder intact."""
    root, _, _ = scene
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("previous run")
    args = [sys.executable, "-m", "fusion_jax.cli", "reconstruct", *FORMATS["dvmvs"](root), "--out", str(out)]
    args += ["--overwrite"]
    args += ["--prior", "uniform", "--resolution", "64x48"]
    with sigint_for_children():
        proc = subprocess.Popen(args, cwd=ROOT, stderr=subprocess.PIPE, stdout=subprocess.PIPE)
    seen = b""
    deadline = time.monotonic() + 120
    while b"frames" not in seen and time.monotonic() < deadline:  # the progress bar has started
        chunk = os.read(proc.stderr.fileno(), 4096)
        if not chunk:
            break
        seen += chunk
    proc.send_signal(signal.SIGINT)
    rest = proc.communicate(timeout=120)[1]
    err = (seen + rest).decode()
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1].split("\r")[-1].strip() == f"error: interrupted; {out} unchanged"
    assert sorted(os.listdir(out)) == ["old.txt"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


# --- real data --------------------------------------------------------------------------------------


def test_hololens_few_frames_against_ground_truth(shared_data, tmp_path, capsys):
    """8 HoloLens frames through the command (dvmvs format, photometric only, 64x48), scored with GT."""
    root = shared_data / "hololens" / "dvmvs_000"
    if not root.is_dir():
        pytest.skip(f"{root} absent")
    from eval.metrics import depth_metrics

    out = tmp_path / "holo"
    rc, _, err = run_cli([str(root), "--format", "dvmvs", "--max-frames", "8", "--out", str(out)], capsys)
    assert rc == 0, err
    summary = json.loads((out / "summary.json").read_text())
    gt = {f.name: f.depth for f in load_dvmvs(root, config=SMALL, max_frames=8).frames}
    scores = [
        depth_metrics(np.load(out / "depth" / f"{kf['stem']}.npy"), gt[kf["stem"]])["l1_rel"]
        for kf in summary["keyframes"]
    ]
    assert scores and np.mean(scores) < 0.5, scores
    ply = plyfile.PlyData.read(str(out / "cloud.ply"))
    assert len(ply["vertex"].data) == summary["points"] > 0


def test_existing_output_needs_overwrite_and_the_default_is_named_after_the_scene(scene, tmp_path, capsys):
    from fusion_jax.cli import scene_name

    root, _, _ = scene
    assert scene_name(root / "images") == root.name and scene_name(root / "dvmvs") == "dvmvs"
    assert scene_name(tmp_path / "kitchen" / "dense" / "images") == "kitchen"
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("previous run")
    rc, _, err = run_cli([*FORMATS["dvmvs"](root), "--out", str(out)], capsys)
    assert (
        rc == 2
        and err.strip() == f"error: {out} exists; pass --overwrite to replace it, or --out another folder"
    )
    assert sorted(os.listdir(out)) == ["old.txt"]


def test_poses_in_other_units_warn_of_an_empty_cloud(scene, tmp_path, capsys):
    """Poses in centimetres (x100): the scene lies beyond the 12 m depth range, the cloud is (nearly)
    empty, and stderr says why (depths at the range's end, or all too uncertain) and what to change;
    the run still writes its outputs (exit 0)."""
    root, poses, _ = scene
    scaled = poses.copy()
    scaled[:, :3, 3] *= 100.0
    write_matrices(tmp_path / "cm.txt", scaled)
    out = tmp_path / "out"
    args = [str(root / "images"), "--poses", str(tmp_path / "cm.txt"), "--intrinsics", str(root / "K.txt")]
    rc, _, err = run_cli([*args, "--out", str(out), "--no-mesh", "--no-viewer"], capsys)
    assert rc == 0
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("warning: the cloud has "), err
    assert "raise --max-std" in lines[0] or "give poses in metres" in lines[0]
    assert json.loads((out / "summary.json").read_text())["warning"] == lines[0][len("warning: ") :]


def test_console_script_and_make_target_are_declared():
    import tomllib

    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert meta["project"]["scripts"]["fusion-jax"] == "fusion_jax.cli:main"
    assert any(d.startswith("plyfile") for d in meta["project"]["optional-dependencies"]["dev"])
    assert "$(BIN)/fusion-jax reconstruct $(ARGS)" in (ROOT / "Makefile").read_text()


def test_readme_usage_block_lists_every_option():
    from fusion_jax.cli import build_parser

    sub = build_parser()._subparsers._group_actions[0].choices["reconstruct"]
    options = [o for a in sub._actions for o in a.option_strings if o.startswith("--") and o != "--help"]
    text = (ROOT / "README.md").read_text()
    block = text.split(".venv/bin/fusion-jax reconstruct IMAGES", 1)[1].split("```", 1)[0]
    assert [o for o in options if o not in block] == []


def test_pose_unit_scale_from_sparse_points():
    """A model in units of 1/10 m (points 20 units in front of the camera where the network sees 2 m)
    gives 10 pose units per metre, so the poses are mapped in metres; no points: no factor."""
    import dataclasses as dc

    from fusion_jax.cli import pose_unit_scale

    config = fj.FusionConfig(width=16, height=12)
    k = fj.Intrinsics(14.0, 14.0, 7.5, 5.5)
    depths = np.asarray(fj.bin_depths(config))
    p = np.zeros((12, 16, config.num_bins), np.float32)
    p[..., int(np.argmin(np.abs(depths - 2.0)))] = 1.0
    base = fj.uniform_prior(config)
    prior = fj.Prior(p, base.normals, base.boundaries)
    seen = depths[int(np.argmin(np.abs(depths - 2.0)))]
    rng = np.random.default_rng(0)
    poses = np.stack([np.eye(4)] * 3)
    poses[:, 0, 3] = [0.0, 1.0, 2.0]
    points = {i: np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), 20.0]) for i in range(50)}

    @dc.dataclass
    class Posed:
        poses: np.ndarray
        images: np.ndarray
        frame_intrinsics: list
        point_ids: list | None
        points_xyz: dict | None

        def __len__(self):
            return len(self.poses)

    posed = Posed(poses, np.zeros((3, 12, 16, 3), np.float32), [k] * 3, [np.arange(50)] * 3, points)
    assert pose_unit_scale(posed, lambda image, intrinsics: prior, config) == pytest.approx(
        20.0 / seen, rel=1e-3
    )
    assert pose_unit_scale(dc.replace(posed, point_ids=None), lambda image, intrinsics: prior, config) is None
