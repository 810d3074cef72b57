"""`fusion-jax reconstruct` on captures as people have them: real HoloLens images with no poses (pycolmap
SfM), the binary COLMAP model that SfM wrote (one camera per image) as --poses, a video file; the mesh
and the rerun recording read back; per-frame intrinsics in the core; SfM failures as one line."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import plyfile
import pytest
from _scenes import Plane, look_pose

import fusion_jax as fj
from fusion_jax.cli import main
from fusion_jax.data import read_colmap_model
from fusion_jax.data._mesh import read_mesh_ply
from fusion_jax.data._viewer import read_recording

# One worker for the module: its SfM fixtures (20-30 s each) run once, not once per xdist worker.
pytestmark = pytest.mark.xdist_group("capture")

SMALL = fj.FusionConfig(width=64, height=48)
FAST = ["--prior", "uniform", "--resolution", "64x48", "--no-progress"]


def run(args, capsys):
    rc = main(["reconstruct", *args, *FAST])
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.fixture(scope="module")
def hololens_photos(tmp_path_factory):
    """8 HoloLens images 2 frames apart (16 cm: wide baselines for a photo set), in <tmp>/office/images."""
    from conftest import SHARED_DATA

    root = SHARED_DATA / "hololens" / "dvmvs_000"
    if not root.is_dir():
        pytest.skip(f"{root} absent")
    folder = tmp_path_factory.mktemp("photos") / "office" / "images"
    folder.mkdir(parents=True)
    for name in sorted(p.name for p in (root / "images").iterdir())[40:56:2]:
        shutil.copy(root / "images" / name, folder / name)
    return folder


@pytest.fixture(scope="module")
def sfm_run(hololens_photos, tmp_path_factory):
    """The command with no poses: SfM, covisibility views, mesh, recording (the uniform prior at 64x48 is
    uncertain: a lenient --max-std keeps enough pixels for the cloud and mesh)."""
    out = tmp_path_factory.mktemp("sfm") / "out"
    # A lenient mesh threshold too: at 64x48 with the uniform prior the fused confidence is near the
    # default's 0.5, and SfM's multi-threaded mapping gives a slightly different model on each machine
    # (one CI run's mesh had no voxel above 0.5).
    argv = ["reconstruct", str(hololens_photos), "--max-std", "0.5", "--mesh-min-confidence", "0.3"]
    rc = main([*argv, "--out", str(out), *FAST])
    assert rc == 0
    return out


def test_no_poses_runs_sfm_and_every_keyframe_fuses_at_least_3_frames(sfm_run):
    summary = json.loads((sfm_run / "summary.json").read_text())
    assert summary["format"] == "sfm" and summary["views"] == "covisible"
    assert summary["sfm"]["matching"] == "exhaustive" and summary["sfm"]["registered"] >= 6
    assert summary["frames"] + summary["dropped"].get("unregistered_by_sfm", 0) == 8
    assert summary["keyframes"] and all(kf["frames_fused"] >= 3 for kf in summary["keyframes"])
    assert all(len(kf["references"]) == kf["frames_fused"] for kf in summary["keyframes"])
    model = read_colmap_model(sfm_run / "sparse")  # the model is written beside the outputs, binary
    assert (sfm_run / "sparse" / "images.bin").is_file() and len(model.images) == summary["frames"]


def test_mesh_and_recording_read_back(sfm_run):
    summary = json.loads((sfm_run / "summary.json").read_text())
    vertices, triangles, colours = read_mesh_ply(sfm_run / "mesh.ply")
    assert len(triangles) == summary["mesh"]["triangles"] > 100 and len(colours) == len(vertices)
    assert triangles.max() < len(vertices) and colours.max() <= 1 and colours.std() > 0
    ply = plyfile.PlyData.read(str(sfm_run / "mesh.ply"))
    assert {"vertex", "face"} <= {e.name for e in ply.elements}
    rec = read_recording(sfm_run / "recording.rrd")
    assert rec["/world/cloud"]["Points3D:positions"] == summary["points"]
    assert rec["/world/mesh"]["Mesh3D:triangle_indices"] == len(triangles)
    for kf in summary["keyframes"]:
        base = f"/world/keyframes/{kf['stem']}"
        assert {"Pinhole:image_from_camera", "Image:buffer"} <= set(rec[f"{base}/image"])
        assert (
            "DepthImage:buffer" in rec[f"{base}/image/depth"]
            and "DepthImage:buffer" in rec[f"{base}/uncertainty"]
        )
        assert "Transform3D:translation" in rec[base]


def test_the_real_binary_model_as_poses_with_a_subset_of_its_images(
    sfm_run, hololens_photos, tmp_path, capsys
):
    """The binary model SfM wrote (pycolmap's) as --poses, no conversion step, on a folder holding a
    subset of its images: the rest are skipped and counted."""
    model = read_colmap_model(sfm_run / "sparse")
    subset = tmp_path / "subset"
    subset.mkdir()
    names = sorted(model.images)[:-1]
    for name in names:
        shutil.copy(hololens_photos / name, subset / name)
    args = [str(subset), "--poses", str(sfm_run / "sparse"), "--out", str(tmp_path / "o"), "--no-mesh"]
    rc, _, err = run(args, capsys)
    assert rc == 0, err
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["format"] == "colmap" and summary["frames"] == len(names)
    assert summary["dropped"] == {"not_in_folder": 1} and summary["views"] == "covisible"
    assert summary["settings"]["source_size"] == [540, 360]


def test_video_file_is_sampled_then_sfm(hololens_photos, tmp_path, capsys):
    frames = sorted(hololens_photos.iterdir())
    video = tmp_path / "walk.avi"
    first = cv2.imread(str(frames[0]))
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, first.shape[1::-1])
    for f in frames:  # each photo twice: a 10 fps video whose stride-2 samples are the photos
        writer.write(cv2.imread(str(f)))
        writer.write(cv2.imread(str(f)))
    writer.release()
    out = tmp_path / "o"
    rc, _, err = run(
        [str(video), "--video-stride", "2", "--out", str(out), "--no-mesh", "--no-viewer"], capsys
    )
    assert rc == 0, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sfm"]["images"] == len(frames) and summary["sfm"]["matching"] == "sequential"
    assert summary["sfm"]["camera_mode"] == "single" and summary["sfm"]["video_fps"] == pytest.approx(10.0)
    assert sorted(p.name for p in (out / "frames").iterdir())[:2] == ["frame_000000.png", "frame_000002.png"]
    assert (out / "sparse" / "cameras.bin").is_file()


def test_sfm_that_registers_too_few_images_is_one_line(tmp_path, capsys):
    rng = np.random.default_rng(0)
    folder = tmp_path / "noise"
    folder.mkdir()
    for i in range(4):  # unrelated noise: no two images match
        cv2.imwrite(str(folder / f"{i}.png"), rng.integers(0, 256, size=(60, 80, 3), dtype=np.uint8))
    out = tmp_path / "out"
    rc, _, err = run([str(folder), "--out", str(out)], capsys)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1, err
    assert lines[0].startswith("error: ") and "structure from motion registered" in lines[0]
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_per_frame_intrinsics_reach_the_cost_volume():
    """Frames of two cameras (different focal lengths and principal points) of a slanted plane: with
    each frame's own K the keyframe depth is right; with one K for all it is not."""
    plane = Plane(normal=(0.25, 0.0, -1.0), offset=-2.0, seed=5)
    ks = [fj.Intrinsics(52.0, 52.0, 31.5, 23.5), fj.Intrinsics(64.0, 63.0, 33.0, 22.0)] * 3
    poses = np.stack([look_pose((-0.04 * i, 0.01 * i, 0.0), (0.0, 0.5 * i, 0.0)) for i in range(6)])
    images = np.stack([plane.render(p, k, 48, 64)[0] for p, k in zip(poses, ks, strict=True)])
    truth = plane.render(poses[0], ks[0], 48, 64)[1]
    uniform = fj.uniform_prior(SMALL)

    def l1(intrinsics):
        result = fj.reconstruct(
            images,
            poses,
            intrinsics,
            lambda i, k: uniform,
            SMALL,
            regulariser=fj.TVRegulariser(),
            init="expected",
        )
        kf = result.keyframes[0]
        assert kf.index == 0
        return float(np.median(np.abs(kf.depth - truth)[4:-4, 4:-4] / truth[4:-4, 4:-4]))

    own, shared = l1(ks), l1(ks[0])
    assert own < 0.05 and shared > 2 * own, (own, shared)


def test_views_pick_covisible_frames_not_neighbours():
    """select_views on a model where frame order says nothing: frames 0, 2, 4 see one set of points, 1, 3,
    5 another; each keyframe's references come from its own set."""
    from fusion_jax._views import select_views

    rng = np.random.default_rng(1)
    xyz = {i: rng.normal(size=3) + np.array([0, 0, 5.0]) for i in range(200)}
    poses = np.stack([np.eye(4)] * 6)
    poses[:, 0, 3] = np.arange(6) * 0.3
    ids = [np.arange(0, 100) if i % 2 == 0 else np.arange(100, 200) for i in range(6)]
    plans = select_views(poses, ids, xyz, references=2)
    assert len(plans) == 2
    for plan in plans:
        assert len(plan.references) == 2 and all(r % 2 == plan.keyframe % 2 for r in plan.references)


def _plane_depth(z: float, h: int = 48, w: int = 64) -> np.ndarray:
    return np.full((h, w), z)


def test_mesh_weights_pull_the_surface_to_the_confident_keyframe():
    """Two keyframes at one pose see a fronto-parallel plane 4 cm apart (inside the truncation band):
    with inverse-variance weights 9 : 1 the surface is their weighted mean (2.004), not the plain mean
    (2.02) Open3D's own integration gives; only the confident half of a third map, and nothing of a
    map below the threshold, becomes surface."""
    from fusion_jax.data._mesh import inverse_variance_weights, tsdf_mesh, weight_threshold

    k = fj.Intrinsics(50.0, 50.0, 31.5, 23.5)
    pose = np.eye(4)
    grey = np.full((48, 64, 3), 0.5)
    near, far = _plane_depth(2.0), _plane_depth(2.04)
    weights = [np.full(near.shape, 9.0), np.full(far.shape, 1.0)]
    v, tri, _, voxel = tsdf_mesh(
        [near, far],
        [grey, grey],
        weights,
        [pose, pose],
        [k, k],
        min_weight=0.5,
        voxel_size=0.01,
        max_depth=10.0,
    )
    assert voxel == 0.01 and len(tri) > 100
    centre = np.abs(v[:, :2]).max(axis=1) < 0.5  # away from the frustum's edges
    assert abs(np.median(v[centre, 2]) - 2.004) < 0.002, np.median(v[centre, 2])

    # std / depth 0.1 on the left half (confidence 1 / 1.1), 0.5 on the right (1 / 1.5).
    std = np.where(np.arange(64)[None, :] < 32, 0.2, 1.0) * np.ones((48, 1))
    w = inverse_variance_weights(near, std, np.ones(near.shape, bool))
    assert w[0, 0] == pytest.approx(100.0) and w[0, -1] == pytest.approx(4.0)
    assert weight_threshold(1 / 1.2) == pytest.approx(25.0)  # fused std / depth <= 0.2
    v, tri, _, _ = tsdf_mesh(
        [near],
        [grey],
        [w],
        [pose],
        [k],
        min_weight=weight_threshold(1 / 1.2),
        voxel_size=0.01,
        max_depth=10.0,
    )
    assert len(tri) > 100 and v[:, 0].max() < 0.05  # x < 0: the left half of the image only
    v, tri, _, _ = tsdf_mesh(
        [near],
        [grey],
        [np.full(near.shape, 4.0)],
        [pose],
        [k],
        min_weight=25.0,
        voxel_size=0.01,
        max_depth=10.0,
    )
    assert len(tri) == 0


def test_mesh_grid_grows_past_its_initial_capacity():
    """The voxel-block hash map starts small (``BLOCK_COUNT``) and grows as the keyframes activate blocks:
    a grid started with room for 4 blocks gives the same mesh as the default start."""
    from fusion_jax.data._mesh import BLOCK_COUNT, tsdf_mesh

    k = fj.Intrinsics(50.0, 50.0, 31.5, 23.5)
    yy, xx = np.mgrid[0:48, 0:64]
    depths = [2.0 + 0.2 * np.sin(xx / 9.0 + i) + 0.1 * np.cos(yy / 7.0) for i in range(3)]
    poses = [np.eye(4) for _ in depths]
    for i, p in enumerate(poses):
        p[0, 3] = 0.05 * i
    colours = [np.full((48, 64, 3), 0.1 + 0.3 * i) for i in range(3)]
    weights = [np.full((48, 64), 10.0) for _ in depths]
    args = (depths, colours, weights, poses, [k] * 3)
    small = tsdf_mesh(*args, min_weight=1.0, voxel_size=0.03, max_depth=10.0, block_count=4)
    default = tsdf_mesh(*args, min_weight=1.0, voxel_size=0.03, max_depth=10.0)
    assert BLOCK_COUNT > 4 and len(small[1]) > 1000

    def canonical(mesh):
        """The triangles as rows of their corners' coordinates and colours, in a fixed order (the block
        order of the hash map numbers the vertices)."""
        v, tri, c, _ = mesh
        rows = np.concatenate([v[tri].reshape(len(tri), 9), c[tri].reshape(len(tri), 9)], axis=1)
        return rows[np.lexsort(rows.T[::-1])]

    np.testing.assert_array_equal(canonical(small), canonical(default))


def test_mesh_confidence_outside_0_1_is_one_line(hololens_photos, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:  # argparse's error, one line
        run([str(hololens_photos), "--mesh-min-confidence", "1.5", "--out", str(tmp_path / "o")], capsys)
    err = capsys.readouterr().err
    assert e.value.code == 2 and len(err.strip().splitlines()) == 1 and "(0, 1)" in err, err


def _camera_path(n: int, rng) -> np.ndarray:
    """Cameras along a nearly straight 30 cm path (x), looking along z with small turns: a HoloLens
    walk-by, whose centres barely constrain a rotation about x."""
    poses = np.stack(
        [
            look_pose((0.3 * i / n, 0.002 * rng.normal(), 0.0), (2.0 * rng.normal(), 10.0 * i / n, 0.0))
            for i in range(n)
        ]
    )
    return poses


def test_pose_alignment_uses_orientations_not_only_centres():
    """A similarity (scale 0.08, rotation with 20 degrees about the path's axis) of a nearly straight
    camera path with 5 mm centre noise: align_poses recovers the rotation within 0.5 degrees; a fit of
    the centres alone (the earlier record's) is degrees off."""
    from scipy.spatial.transform import Rotation

    from eval.colmap_reconstruction import align_poses, rotation_errors_deg, umeyama

    rng = np.random.default_rng(3)
    gt = _camera_path(40, rng)
    r = Rotation.from_euler("xyz", [20.0, 5.0, -10.0], degrees=True).as_matrix()
    s, t = 0.08, np.array([0.5, -1.0, 2.0])
    sfm = gt.copy()  # gt = s R sfm + t: sfm = R^T (gt - t) / s
    sfm[:, :3, :3] = np.einsum("ji,njk->nik", r, gt[:, :3, :3])
    sfm[:, :3, 3] = (gt[:, :3, 3] - t) @ r / s
    sfm[:, :3, 3] += rng.normal(scale=0.005 / s, size=(40, 3))  # 5 mm of SfM noise
    for i in range(40):  # 0.3 degrees of orientation noise
        sfm[i, :3, :3] = sfm[i, :3, :3] @ Rotation.from_rotvec(rng.normal(scale=0.005, size=3)).as_matrix()
    s_hat, r_hat, _ = align_poses(sfm, gt)
    assert s_hat == pytest.approx(s, rel=0.05)
    assert np.median(rotation_errors_deg(r_hat, sfm, gt)) < 0.5
    _, r_c, _ = umeyama(sfm[:, :3, 3], gt[:, :3, 3])
    assert np.median(rotation_errors_deg(r_c, sfm, gt)) > 2.0


def test_observed_region_is_where_the_ground_truth_has_depth():
    from eval.colmap_reconstruction import observed

    k = fj.Intrinsics(50.0, 50.0, 31.5, 23.5)
    valid = np.zeros((48, 64), bool)
    valid[:, :32] = True  # GT depth on the left half only
    pts = np.array([[-0.5, 0.0, 2.0], [0.5, 0.0, 2.0], [-0.5, 0.0, -2.0], [-5.0, 0.0, 2.0]])
    assert observed(pts, [valid], [np.eye(4)], [k]).tolist() == [True, False, False, False]
